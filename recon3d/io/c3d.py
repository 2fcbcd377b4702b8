"""C3D marker files (ezc3d): read into a ``Trial`` [m], write from positions [m]."""

from __future__ import annotations

import errno
import math
import os
import re
import struct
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
_MAX_ANALOG_RATIO = 10_000  # analog samples per point frame accepted (real systems: ≤ a few 100)
_PROCESSORS = {84: "<", 85: "<", 86: ">"}  # Intel, DEC (little-endian words), MIPS


def _header_frames(path: Path) -> int:
    """Validate the header and the parameter section in Python before ezc3d sees the file (ezc3d
    can crash the interpreter on a corrupt parameter section).

    Returns the number of frames the header announces; a file shorter than they need is an error.
    """
    data = path.read_bytes()
    if not data:
        raise Recon3dError(f"{path}: empty file")
    if len(data) < _BLOCK or data[1] != 0x50 or data[0] < 2:
        raise Recon3dError(f"{path}: not a C3D file (bad header)")
    start = (data[0] - 1) * _BLOCK
    if len(data) < start + 4 or data[start + 3] not in _PROCESSORS:
        raise Recon3dError(f"{path}: not a C3D file (bad parameter section)")
    order = _PROCESSORS[data[start + 3]]
    words = struct.unpack(f"{order}12H", data[:24])
    n_points, n_analog, first, last, data_start = words[1], words[2], words[3], words[4], words[8]
    sign_byte = {"<": 15, ">": 12}[order] if data[start + 3] != 85 else 13
    value_bytes = 4 if data[sign_byte] & 0x80 else 2  # negative scale = float storage
    n_frames = last - first + 1
    if data_start <= data[0]:
        raise Recon3dError(f"{path}: not a C3D file (bad data start block {data_start})")
    frame_bytes = (4 * n_points + n_analog) * value_bytes
    expected = (data_start - 1) * _BLOCK + max(n_frames, 0) * frame_bytes
    if len(data) < expected:
        raise Recon3dError(f"{path}: truncated C3D file ({len(data)} bytes, expected {expected})")
    if _parameter_section(data, start, order, (data_start - 1) * _BLOCK) is None:
        raise Recon3dError(f"{path}: corrupt C3D file (bad parameter section)")
    return n_frames


#: Parameters whose first value ezc3d reads unchecked (a crash when there is none).
_REQUIRED_VALUES = (
    ("POINT", ("USED", "FRAMES", "SCALE", "RATE", "DATA_START")),
    ("ANALOG", ("USED", "RATE", "GEN_SCALE")),
    ("ROTATION", ("USED", "DATA_START", "RATE", "RATIO")),
)


def _parameter_section(data: bytes, start: int, order: str, end: int) -> dict | None:
    """Walk the parameter section's records (C3D: each record is name length (int8, negative when
    locked, 0 ends), group id (int8, negative for a group), name, int16 offset to the next record,
    then for a group a description; for a parameter a type (-1 char, 1 byte, 2 int16, 4 float),
    dimensions and values, then a description). Every record must lie before ``end`` and be
    followed directly by the next one, as ezc3d assumes; parameters must belong to a group.

    Returns ``{(group, name): (value count, first int16 or Intel float value or None)}``, or
    None if the section is corrupt (ezc3d would crash on it or read it for ever).
    """
    int16 = struct.Struct(f"{order}h")
    groups: dict[int, str] = {}
    counts: dict[tuple[int, str], tuple[int, float | None]] = {}
    pos = start + 4
    while True:
        if pos + 2 > end:
            return None
        length, group = struct.unpack_from("bb", data, pos)
        if length == 0:
            break
        name_end = pos + 2 + abs(length)
        if group == 0 or name_end + 3 > end:
            return None
        name = data[pos + 2 : name_end].decode("latin-1")
        (offset,) = int16.unpack_from(data, name_end)
        body = name_end + 2
        if group < 0:
            record_end = body + 1 + data[body]
            groups[-group] = name
        else:
            kind, n_dims = struct.unpack_from("bB", data, body)
            if kind not in (-1, 1, 2, 4) or n_dims > 7 or body + 2 + n_dims > end:
                return None
            dims = data[body + 2 : body + 2 + n_dims]
            count = math.prod(dims)
            values_end = body + 2 + n_dims + abs(kind) * count
            if values_end >= end:
                return None
            record_end = values_end + 1 + data[values_end]
            # A character parameter's first dimension is the length of its strings.
            first: float | None = None
            if kind == 2 and count:
                first = int16.unpack_from(data, values_end - 2 * count)[0]
            elif kind == 4 and count and order == "<" and data[start + 3] == 84:  # Intel floats
                first = struct.unpack_from("<f", data, values_end - 4 * count)[0]
            counts[(group, name)] = (math.prod(dims[1:]) if kind == -1 else count, first)
        if record_end > end:
            return None
        if offset == 0:
            break
        if name_end + offset != record_end:
            return None
        pos = record_end
    if any(group not in groups for group, _ in counts) or "POINT" not in groups.values():
        return None
    named = {(groups[g], name): value for (g, name), value in counts.items()}
    for group, names in _REQUIRED_VALUES:
        if any(named.get((group, name), (1, None))[0] < 1 for name in names):
            return None
    ratio = named.get(("ROTATION", "RATIO"), (1, None))[1]  # ezc3d loops for ever when negative
    if ratio is not None and ratio < 0:
        return None
    # ezc3d sizes the analog block from ANALOG:RATE / POINT:RATE: an absurd ratio never finishes.
    analog = named.get(("ANALOG", "RATE"), (1, None))[1]
    point = named.get(("POINT", "RATE"), (1, None))[1]
    if analog is not None and not (0 <= analog <= _MAX_ANALOG_RATIO * max(point or 0.0, 1.0)):
        return None
    return named


def _strings(point: dict, name: str) -> list[str]:
    """A POINT string parameter and its continuations ``name2``, ``name3``, … concatenated."""
    values: list[str] = []
    for key in [name] + [f"{name}{k}" for k in range(2, 100)]:
        if key not in point:
            break
        values.extend(str(v) for v in point[key]["value"])
    return values


def _load(path: Path) -> dict:
    """Parse with ezc3d (after ``_header_frames``), turning its exceptions into ``Recon3dError``."""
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
    Model outputs stored as points (``POINT:ANGLES``, ``FORCES``, …) are skipped; unlabelled
    ``*NN`` (or empty-label) trajectories are not markers but kept apart (``Trial.unlabelled``,
    their labels in ``meta["unlabelled_labels"]``); vendor prefixes (``Subject:RASI``) are stripped.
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
    extra = _unlabelled_points(names, unlabelled, non_markers)
    n_markers = len(keep)
    keep += extra  # read with the markers, split off below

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
    keep, xyz, free = keep[:n_markers], xyz[:, :n_markers], xyz[:, n_markers:]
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
        "unlabelled_labels": tuple(raw[i] for i in extra),
    }
    time = (first_frame + np.arange(n_frames)) / rate
    return Trial(tuple(labels), time, xyz, source=str(path), meta=meta,
                 unlabelled=free if extra else None)


def _unlabelled_points(names: list[str], unlabelled: list[bool], non_markers: set[str]) -> list[int]:
    """Indices of the unlabelled points (``*NN`` or empty labels, not model outputs): their
    positions [m] become ``Trial.unlabelled``, candidates for a marker the robust fit leaves out."""
    return [i for i, name in enumerate(names) if unlabelled[i] and name not in non_markers]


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
