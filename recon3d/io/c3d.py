"""C3D marker files (ezc3d): read into a ``Trial`` [m], write from positions [m]."""

from __future__ import annotations

import errno
import os
import re
import struct
import subprocess
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path

import ezc3d
import numpy as np

from ..exceptions import Recon3dError
from ..trial import Trial
from .atomic import atomic_path
from .common import base_name, clean_labels, require_file, unit_scale

#: POINT parameters listing points that are model outputs (angles, forces, …), not markers.
NON_MARKER_GROUPS = (
    "ANGLES",
    "FORCES",
    "MOMENTS",
    "POWERS",
    "SCALARS",
    "REACTIONS",
    "MODELED_MARKERS",
)
_UNLABELLED = re.compile(r"\*\d+")
_BLOCK = 512
_MAX_WORD = 0xFFFF  # largest frame number of the header and of an integer POINT:FRAMES
_PROBE_SECONDS = 300
_PROCESSORS = {84: "<", 85: "<", 86: ">"}  # Intel, DEC (little-endian words), MIPS


def _header_frames(path: Path) -> int:
    """Validate the header and parameter-section bytes before ezc3d sees the file.

    Returns the number of frames the header announces; a file shorter than they need is an error.
    """
    size = path.stat().st_size
    if size == 0:
        raise Recon3dError(f"{path}: empty file")
    with path.open("rb") as f:
        head = f.read(_BLOCK)
        if len(head) < _BLOCK or head[1] != 0x50 or head[0] < 2:
            raise Recon3dError(f"{path}: not a C3D file (bad header)")
        f.seek((head[0] - 1) * _BLOCK)
        param = f.read(4)
    if len(param) < 4 or param[3] not in _PROCESSORS:
        raise Recon3dError(f"{path}: not a C3D file (bad parameter section)")
    order = _PROCESSORS[param[3]]
    words = struct.unpack(f"{order}12H", head[:24])
    n_points, n_analog, first, last, data_start = words[1], words[2], words[3], words[4], words[8]
    sign_byte = {"<": 15, ">": 12}[order] if param[3] != 85 else 13
    value_bytes = 4 if head[sign_byte] & 0x80 else 2  # negative scale = float storage
    n_frames = last - first + 1
    if data_start <= head[0]:
        raise Recon3dError(f"{path}: not a C3D file (bad data start block {data_start})")
    frame_bytes = (4 * n_points + n_analog) * value_bytes
    expected = (data_start - 1) * _BLOCK + max(n_frames, 0) * frame_bytes
    if size < expected:
        raise Recon3dError(f"{path}: truncated C3D file ({size} bytes, expected {expected})")
    return n_frames


def _strings(point: dict, name: str) -> list[str]:
    """A POINT string parameter and its continuations ``name2``, ``name3``, … concatenated."""
    values: list[str] = []
    for key in [name] + [f"{name}{k}" for k in range(2, 100)]:
        if key not in point:
            break
        values.extend(str(v) for v in point[key]["value"])
    return values


def _probe(path: Path) -> None:
    """Parse the file with ezc3d in a child process first: a corrupt parameter section can
    make ezc3d crash the interpreter or run for ever, which must become a ``Recon3dError``."""
    command = [sys.executable, "-c", "import sys, ezc3d; ezc3d.c3d(sys.argv[1])", str(path)]
    try:
        done = subprocess.run(command, capture_output=True, timeout=_PROBE_SECONDS, check=False)
    except subprocess.TimeoutExpired:
        raise Recon3dError(f"{path}: corrupt C3D file (ezc3d did not finish reading it)") from None
    if done.returncode < 0:
        raise Recon3dError(f"{path}: corrupt C3D file (ezc3d crashed reading it)")


def _load(path: Path) -> dict:
    """Parse with ezc3d, turning its exceptions and crashes into ``Recon3dError``."""
    _probe(path)
    try:
        return ezc3d.c3d(str(path))
    except (RuntimeError, OSError, ValueError, IndexError) as err:
        raise Recon3dError(f"{path}: cannot read C3D file ({err})") from err


def _extended_frame_count(c3d: dict) -> int:
    """Frames announced by TRIAL:ACTUAL_START_FIELD / ACTUAL_END_FIELD (0 when absent)."""
    trial = c3d["parameters"].get("TRIAL", {})
    try:
        start, end = (np.asarray(trial[k]["value"], dtype=np.int64) & _MAX_WORD
                      for k in ("ACTUAL_START_FIELD", "ACTUAL_END_FIELD"))
        return int((end[0] | end[1] << 16) - (start[0] | start[1] << 16) + 1)
    except (KeyError, IndexError, TypeError, ValueError):
        return 0


def _read_long_points(path: Path, c3d: dict, n_frames: int) -> np.ndarray:
    """The point block (n, m, 4) <f4 (x, y, z in file units, residual word) of a float C3D file of
    more than 65,535 frames (ezc3d reads the first 65,535 only), read straight from the file."""
    point = c3d["parameters"]["POINT"]
    with path.open("rb") as f:
        head = f.read(_BLOCK)
        f.seek((head[0] - 1) * _BLOCK + 3)
        processor = f.read(1)[0]
    words = struct.unpack_from("<12H", head)
    n_points, n_analog = words[1], words[2]  # analog samples per frame, all channels
    if processor != 84 or float(np.asarray(point["SCALE"]["value"]).ravel()[0]) >= 0:
        raise Recon3dError(
            f"{path}: more than 65,535 frames are only read from Intel float C3D files"
        )
    data_start = int(np.asarray(point["DATA_START"]["value"]).ravel()[0]) or words[8]
    width = 4 * n_points + n_analog
    offset = (data_start - 1) * _BLOCK
    if path.stat().st_size < offset + 4 * width * n_frames:
        raise Recon3dError(f"{path}: truncated C3D file ({n_frames} frames announced)")
    raw = np.fromfile(path, dtype="<f4", count=width * n_frames, offset=offset)
    return raw.reshape(n_frames, width)[:, : 4 * n_points].reshape(n_frames, n_points, 4)


def read_c3d(path: str | os.PathLike) -> Trial:
    """Read the markers of a C3D file; positions in metres in the lab frame, NaN = missing.

    Time [s] starts at ``first_frame / rate`` so the lab software's frame numbers are kept.
    Model outputs stored as points (``POINT:ANGLES``, ``FORCES``, …) and unlabelled ``*NN``
    trajectories are skipped; vendor prefixes (``Subject:RASI``) are stripped.
    """
    path = require_file(path)
    if _header_frames(path) <= 0:
        raise Recon3dError(f"{path}: no frames")
    c3d = _load(path)
    point = c3d["parameters"]["POINT"]
    points = c3d["data"]["points"]
    n_frames, n_points = points.shape[2], points.shape[1]
    if n_frames == 0:
        raise Recon3dError(f"{path}: no frames")
    units = _strings(point, "UNITS")
    if not units:
        raise Recon3dError(f"{path}: no POINT:UNITS parameter")
    scale = unit_scale(units[0], path)
    rate = float(point["RATE"]["value"][0]) if "RATE" in point else 0.0
    rate = rate if rate > 0 else float(c3d["header"]["points"]["frame_rate"])
    if not rate > 0:
        raise Recon3dError(f"{path}: no point rate")
    raw = _strings(point, "LABELS")[:n_points]
    raw += [f"*{i + 1}" for i in range(len(raw), n_points)]
    non_markers = {base_name(n) for group in NON_MARKER_GROUPS for n in _strings(point, group)}
    names = [base_name(label) for label in raw]
    unlabelled = [not name or bool(_UNLABELLED.fullmatch(name)) for name in names]
    keep = [i for i, n in enumerate(names) if n not in non_markers and not unlabelled[i]]
    labels, prefixes, duplicates = clean_labels([raw[i] for i in keep])

    long_frames = _extended_frame_count(c3d)
    if long_frames > n_frames:
        block, n_frames = _read_long_points(path, c3d, long_frames), long_frames
        xyz = block[:, keep, :3].astype(float) * scale
        residuals = block[:, keep, 3]
    else:
        xyz = points[:3, keep, :].transpose(2, 1, 0) * scale
        residuals = c3d["data"]["meta_points"]["residuals"][0, keep, :].T
    missing = np.isnan(xyz).any(axis=2) | (xyz == 0).all(axis=2) | (residuals < 0)
    xyz[missing] = np.nan
    first_frame = int(c3d["header"]["points"]["first_frame"])
    meta = {
        "format": "c3d",
        "unit": units[0].strip(),
        "rate": rate,
        "first_frame": first_frame,
        "raw_labels": tuple(raw[i] for i in keep),
        "prefixes": prefixes,
        "duplicates": duplicates,
        "skipped": tuple(raw[i] for i in range(n_points) if names[i] in non_markers),
        "unlabelled": sum(unlabelled),
    }
    time = (first_frame + np.arange(n_frames)) / rate
    return Trial(tuple(labels), time, xyz, source=str(path), meta=meta)


def _rate_and_first_frame(
    time_or_rate: float | np.ndarray, n: int, path: Path
) -> tuple[float, int]:
    """Point rate [Hz] and first frame number from a rate or from uniform sample times [s]."""
    if np.ndim(time_or_rate) == 0:
        rate, first = float(time_or_rate), 0
    else:
        time = np.asarray(time_or_rate, dtype=float)
        if time.shape != (n,) or n < 2:
            raise Recon3dError(f"{path}: need one time per frame (at least 2) or a rate")
        step = np.diff(time)
        if not np.allclose(step, step.mean(), rtol=1e-3, atol=0):
            raise Recon3dError(f"{path}: C3D needs uniformly sampled times")
        rate = 1.0 / step.mean()
        first = int(round(time[0] * rate))
    if not rate > 0:
        raise Recon3dError(f"{path}: rate must be positive, got {rate}")
    return rate, first


def _parameter_records(buf: bytes, start: int) -> Iterator[tuple[int, str, int, int]]:
    """(group id, name, offset of the "next" field, its value) of each record of an Intel C3D
    parameter section beginning at byte ``start``; group records have negative ids."""
    pos = start + 4
    while pos + 2 <= len(buf):
        nchar, gid = struct.unpack_from("<bb", buf, pos)
        if nchar == 0:
            return
        name = buf[pos + 2 : pos + 2 + abs(nchar)].decode("ascii", errors="replace")
        offset_at = pos + 2 + abs(nchar)
        (step,) = struct.unpack_from("<h", buf, offset_at)
        yield gid, name, offset_at, step
        if step <= 0:
            return
        pos = offset_at + step


def _frames_parameter(buf: bytes, start: int) -> int:
    """Byte offset of the 2-byte integer value of POINT:FRAMES in an ezc3d-written file."""
    records = list(_parameter_records(buf, start))
    point = next(-gid for gid, name, _, _ in records if gid < 0 and name == "POINT")
    for gid, name, offset_at, _ in records:
        if gid == point and name == "FRAMES":
            kind, ndims = buf[offset_at + 2], buf[offset_at + 3]
            if kind == 2:
                return offset_at + 4 + ndims
    raise Recon3dError("ezc3d wrote no integer POINT:FRAMES parameter")


def _point_block(positions: np.ndarray, scale: float, path: Path) -> np.ndarray:
    """The C3D float point block (n, m, 4) <f4: x, y, z in file units, then the residual word
    (0 = measured, −1 = missing)."""
    missing = np.isnan(positions).any(axis=2)
    block = np.empty(positions.shape[:2] + (4,), dtype="<f4")
    with np.errstate(over="ignore", invalid="ignore"):
        np.divide(positions, scale, out=block[..., :3], casting="same_kind")
    block[missing] = (0.0, 0.0, 0.0, -1.0)
    block[~missing, 3] = 0.0
    if not np.isfinite(block).all():
        raise Recon3dError(f"{path}: coordinates too large for a C3D file (32-bit floats)")
    return block


def _write_points(tmp: Path, block: np.ndarray, first: int) -> None:
    """Put the frame count and the whole point block into the one-frame file ezc3d wrote."""
    n, m = block.shape[:2]
    with tmp.open("r+b") as f:
        head = f.read(_BLOCK)
        if len(head) < _BLOCK or head[1] != 0x50:
            raise OSError(errno.EIO, "ezc3d did not write a complete C3D header")
        data_start = struct.unpack_from("<H", head, 16)[0]
        f.seek((head[0] - 1) * _BLOCK)
        section = f.read((data_start - head[0]) * _BLOCK)
        frames_at = (head[0] - 1) * _BLOCK + _frames_parameter(section, 0)
        f.seek(8)  # header word 5: last frame (1-based); 65535 at most
        f.write(struct.pack("<H", min(first + n, _MAX_WORD)))
        f.seek(frames_at)
        f.write(struct.pack("<H", min(n, _MAX_WORD)))
        f.seek((data_start - 1) * _BLOCK)
        f.truncate()
        block.reshape(n, 4 * m).tofile(f)
        f.flush()
        os.fsync(f.fileno())
    expected = (data_start - 1) * _BLOCK + block.nbytes
    if tmp.stat().st_size != expected:
        raise OSError(errno.EIO, f"wrote {tmp.stat().st_size} of {expected} bytes")


def write_c3d(
    path: str | os.PathLike,
    labels: Sequence[str],
    time_or_rate: float | np.ndarray,
    positions_m: np.ndarray,
    unit: str = "mm",
) -> None:
    """Write marker positions [m], shape (n, m, 3), NaN = missing, as a C3D file in ``unit``.

    ``time_or_rate`` is a rate [Hz] or uniform sample times [s] (then the first frame number is
    ``time[0] * rate``). Missing points get residual -1 and zero coordinates, which every C3D
    reader treats as missing. ezc3d writes the header and parameters; the point block (32-bit
    floats) is written whole after them, so a trial of any length is stored: beyond 65,535 frames
    the count is in TRIAL:ACTUAL_START_FIELD / ACTUAL_END_FIELD (two 16-bit words each, the C3D
    extended frame count that ``read_c3d`` honours). The file's size is checked after writing.
    """
    path = Path(path)
    if path.suffix.lower() != ".c3d":
        raise Recon3dError(f"{path}: a C3D output file needs the extension .c3d")
    positions = np.asarray(positions_m, dtype=float)
    if positions.ndim != 3 or positions.shape[1:] != (len(labels), 3) or len(positions) == 0:
        raise Recon3dError(
            f"{path}: positions shape {positions.shape} does not match {len(labels)} labels"
        )
    scale = unit_scale(unit, path, allowed=("mm", "m"))
    n = len(positions)
    rate, first = _rate_and_first_frame(time_or_rate, n, path)
    block = _point_block(positions, scale, path)
    c3d = ezc3d.c3d()
    c3d["parameters"]["POINT"]["RATE"]["value"] = [rate]
    c3d["parameters"]["POINT"]["LABELS"]["value"] = tuple(labels)
    c3d["parameters"]["POINT"]["UNITS"]["value"] = [unit.strip().lower()]
    c3d["header"]["points"]["first_frame"] = first
    c3d["data"]["points"] = np.ones((4, len(labels), 1))  # the whole block is written below
    c3d["data"]["meta_points"] = {"residuals": np.zeros((1, len(labels), 1))}
    if n > _MAX_WORD:
        for name, frame in (("ACTUAL_START_FIELD", first + 1), ("ACTUAL_END_FIELD", first + n)):
            c3d.add_parameter("TRIAL", name, [frame & _MAX_WORD, frame >> 16])
            c3d["parameters"]["TRIAL"][name]["type"] = ezc3d.ezc3d.INT
    with atomic_path(path) as tmp:
        c3d.write(str(tmp))
        _write_points(tmp, block, first)
