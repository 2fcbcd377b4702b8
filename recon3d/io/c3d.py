"""C3D marker files: read into a ``Trial`` [m] (NumPy: header, parameter section and POINT block),
written from positions [m] (ezc3d writes the header and parameters)."""

from __future__ import annotations

import errno
import math
import os
import re
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..exceptions import Recon3dError, TrialError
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
_INTEL, _DEC, _MIPS = 84, 85, 86  # parameter section byte 4: the processor that wrote the file


class _Corrupt(Exception):
    """A parameter section whose records do not chain up inside it."""


@dataclass(frozen=True)
class _Record:
    """One parameter: type (-1 char, 1 byte, 2 int16, 4 float), dimensions, and the byte offset
    of its first value in the parameter section."""

    kind: int
    dims: tuple[int, ...]
    at: int

    @property
    def count(self) -> int:
        """Number of values (characters for a char parameter)."""
        return math.prod(self.dims)


def _dec_floats(raw: np.ndarray) -> np.ndarray:
    """DEC (VAX F) floats, given as little-endian 32-bit words, as IEEE float32: the two 16-bit
    halves swapped and the value divided by 4 (the exponent bias differs by 2)."""
    halves = raw.view("<u2").reshape(raw.shape + (2,))[..., ::-1]
    return np.ascontiguousarray(halves).view("<f4").reshape(raw.shape) * np.float32(0.25)


class _Parameters:
    """The parameter section of a C3D file: every record walked once (C3D: name length (int8,
    negative when locked, 0 ends), group id (int8, negative for a group), name, int16 offset to
    the next record, then for a parameter a type, dimensions and values; a description ends
    both). Every record must lie inside the section and be followed directly by the next one.

    Raises:
        _Corrupt: the records do not chain up, a parameter has no group, or there is no POINT
            group.
    """

    def __init__(self, section: bytes, processor: int) -> None:
        self.section, self.processor = section, processor
        groups: dict[int, str] = {}
        found: dict[tuple[int, str], _Record] = {}
        end, pos = len(section), 4
        while True:
            if pos + 2 > end:
                raise _Corrupt
            length, group = struct.unpack_from("bb", section, pos)
            if length == 0:
                break
            name_end = pos + 2 + abs(length)
            if group == 0 or name_end + 3 > end:
                raise _Corrupt
            name = section[pos + 2 : name_end].decode("latin-1").upper()
            (offset,) = struct.unpack_from("<h", section, name_end)
            body = name_end + 2
            if group < 0:
                record_end = body + 1 + section[body]
                groups[-group] = name
            else:
                kind, n_dims = struct.unpack_from("bB", section, body)
                if kind not in (-1, 1, 2, 4) or n_dims > 7 or body + 2 + n_dims > end:
                    raise _Corrupt
                record = _Record(kind, tuple(section[body + 2 : body + 2 + n_dims]),
                                 body + 2 + n_dims)
                values_end = record.at + abs(kind) * record.count
                if values_end >= end:
                    raise _Corrupt
                record_end = values_end + 1 + section[values_end]
                found[(group, name)] = record
            if record_end > end:
                raise _Corrupt
            if offset == 0:
                break
            if name_end + offset != record_end:
                raise _Corrupt
            pos = record_end
        if any(g not in groups for g, _ in found) or "POINT" not in groups.values():
            raise _Corrupt
        self.records = {(groups[g], name): record for (g, name), record in found.items()}

    def numbers(self, group: str, name: str) -> np.ndarray:
        """The values of a numeric parameter as float64 (empty when absent or a char one)."""
        record = self.records.get((group, name))
        if record is None or record.kind == -1:
            return np.empty(0)
        raw = np.frombuffer(self.section, {1: "i1", 2: "<i2", 4: "<u4"}[record.kind],
                            record.count, record.at)
        if record.kind != 4:
            return raw.astype(float)
        return (_dec_floats(raw) if self.processor == _DEC else raw.view("<f4")).astype(float)

    def first(self, group: str, name: str, default: float = 0.0) -> float:
        """The first value of a numeric parameter, or ``default`` when it has none."""
        values = self.numbers(group, name)
        return float(values[0]) if len(values) else default

    def strings(self, name: str, group: str = "POINT") -> list[str]:
        """A char parameter and its continuations ``name2``, ``name3``, … as strings (the first
        dimension is the length of each; NUL characters dropped, trailing spaces removed)."""
        values: list[str] = []
        for key in [name] + [f"{name}{k}" for k in range(2, 100)]:
            record = self.records.get((group, key))
            if record is None:
                break
            if record.kind != -1 or not record.count:
                continue
            width = record.dims[0] if record.dims else 1
            data = self.section[record.at : record.at + record.count]
            for k in range(0, len(data), width):
                values.append(_text(data[k : k + width]))
        return values


def _text(raw: bytes) -> str:
    """A parameter string: UTF-8 (Latin-1 if it is not), NULs dropped, trailing spaces removed."""
    raw = raw.replace(b"\0", b"")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        text = raw.decode("latin-1")
    return text.rstrip(" ")


@dataclass(frozen=True)
class _C3D:
    """What ``read_c3d`` needs of a C3D file: its parameters and the layout of the POINT block.

    Attributes:
        parameters: the parameter section.
        n_frames, n_points: frames and points stored (POINT:FRAMES / POINT:USED over the header,
            the TRIAL extended count beyond 65,535 frames).
        first_frame: the first frame's number (0-based).
        rate: point rate [Hz].
        scale: POINT:SCALE; negative = 32-bit floats, else int16 values times ``scale``.
        frame_values: values (4 per point, then the analog samples) per frame.
        offset: byte offset of the first frame.
    """

    parameters: _Parameters
    n_frames: int
    n_points: int
    first_frame: int
    rate: float
    scale: float
    frame_values: int
    offset: int

    @property
    def value_bytes(self) -> int:
        """Bytes per stored value: 4 (float) or 2 (int16)."""
        return 4 if self.scale < 0 else 2

    @property
    def nbytes(self) -> int:
        """Bytes from the file's start to the end of the last frame."""
        return self.offset + self.n_frames * self.frame_values * self.value_bytes


def _header_float(head: bytes, at: int, processor: int) -> float:
    """The 32-bit float of the header at byte ``at`` (scale factor: 12, frame rate: 20)."""
    raw = np.frombuffer(head, "<u4", 1, at)
    return float((_dec_floats(raw) if processor == _DEC else raw.view("<f4"))[0])


def _read_structure(path: Path) -> _C3D:
    """Read and check the header and the parameter section; the point block is not read, the
    file's size must hold the frames that both announce.

    Raises:
        Recon3dError: empty, not a C3D file, truncated, a corrupt parameter section, no frames,
            or a processor type other than Intel and DEC.
    """
    size = path.stat().st_size
    if not size:
        raise TrialError(f"{path}: empty file", str(path))
    with path.open("rb") as f:
        head = f.read(_BLOCK)
        if len(head) < _BLOCK or head[1] != 0x50 or head[0] < 2:
            raise TrialError(f"{path}: not a C3D file (bad header)", str(path))
        words = struct.unpack_from("<12H", head)
        if words[8] <= head[0]:
            raise TrialError(f"{path}: not a C3D file (bad data start block {words[8]})", str(path))
        f.seek((head[0] - 1) * _BLOCK)
        section = f.read((words[8] - head[0]) * _BLOCK)
    if len(section) < 4 or section[3] not in (_INTEL, _DEC, _MIPS):
        raise TrialError(f"{path}: not a C3D file (bad parameter section)", str(path))
    processor = section[3]
    if processor == _MIPS:
        raise TrialError(f"{path}: C3D files of the MIPS (big-endian) processor type are not "
                         "supported (Intel and DEC are)", str(path))
    header_frames = words[4] - words[3] + 1
    header_scale = _header_float(head, 12, processor)
    offset = (words[8] - 1) * _BLOCK
    expected = offset + max(header_frames, 0) * (4 * words[1] + words[2]) * (
        4 if header_scale < 0 else 2)
    if size < expected:
        raise TrialError(f"{path}: truncated C3D file ({size} bytes, expected {expected})", str(path))
    try:
        parameters = _Parameters(section, processor)
    except _Corrupt:
        raise TrialError(f"{path}: corrupt C3D file (bad parameter section)", str(path)) from None
    if header_frames <= 0:
        raise TrialError(f"{path}: no frames", str(path))
    c3d = _layout(parameters, words, header_scale, _header_float(head, 20, processor), offset)
    if not (c3d.scale < 0 or math.isfinite(c3d.scale)):  # int16 values times a non-number
        raise TrialError(f"{path}: corrupt C3D file (POINT:SCALE {c3d.scale})", str(path))
    if size < c3d.nbytes:
        raise TrialError(f"{path}: truncated C3D file ({c3d.n_frames} frames announced, "
                         f"{size} bytes, expected {c3d.nbytes})", str(path))
    return c3d


def _layout(parameters: _Parameters, words: tuple[int, ...], header_scale: float,
            header_rate: float, offset: int) -> _C3D:
    """The point block's layout; the parameters win over the header where both say it (as in
    ezc3d), the TRIAL extended frame count over both when it is larger."""
    rate = parameters.first("POINT", "RATE")
    rate = rate if rate > 0 else header_rate
    frames = int(parameters.first("POINT", "FRAMES")) & _MAX_WORD  # int16 on disk, unsigned
    n_frames = max(frames or words[4] - words[3] + 1, _extended_frame_count(parameters))
    used = parameters.numbers("POINT", "USED")
    n_points = int(used[0]) & _MAX_WORD if len(used) else words[1]
    channels = parameters.numbers("ANALOG", "USED")
    analog_rate = parameters.first("ANALOG", "RATE")
    if len(channels) and rate > 0 and math.isfinite(analog_rate):
        analog = (int(channels[0]) & _MAX_WORD) * max(int(analog_rate / rate), 0)
    else:
        analog = words[2]  # analog samples per frame, all channels
    return _C3D(parameters, n_frames, n_points, max(words[3] - 1, 0), rate,
                parameters.first("POINT", "SCALE", header_scale), 4 * n_points + analog, offset)


def _extended_frame_count(parameters: _Parameters) -> int:
    """Frames announced by TRIAL:ACTUAL_START_FIELD / ACTUAL_END_FIELD (0 when absent)."""
    start, end = (parameters.numbers("TRIAL", k).astype(np.int64) & _MAX_WORD
                  for k in ("ACTUAL_START_FIELD", "ACTUAL_END_FIELD"))
    if len(start) < 2 or len(end) < 2:
        return 0
    return int((end[0] | end[1] << 16) - (start[0] | start[1] << 16) + 1)


def _read_points(path: Path, c3d: _C3D) -> np.ndarray:
    """The POINT block's x, y, z (n, m, 3) in the file's unit, NaN where the point is invalid (a
    negative residual word: the sign of the fourth value, float or int16)."""
    n, m = c3d.n_frames, c3d.n_points
    dtype = "<u4" if c3d.value_bytes == 4 else "<i2"
    raw = np.fromfile(path, dtype, n * c3d.frame_values, offset=c3d.offset)
    block = raw.reshape(n, c3d.frame_values)[:, : 4 * m].reshape(n, m, 4)
    if c3d.value_bytes == 4:
        values = _dec_floats(block) if c3d.parameters.processor == _DEC else block.view("<f4")
        invalid = np.signbit(values[..., 3])
        xyz = values[..., :3].astype(float)
    else:
        invalid = block[..., 3] < 0
        xyz = block[..., :3] * c3d.scale
    xyz[invalid] = np.nan
    return xyz


def read_c3d(path: str | os.PathLike) -> Trial:
    """Read the markers of a C3D file; positions in metres in the lab frame, NaN = missing.

    Time [s] starts at ``first_frame / rate`` so the lab software's frame numbers are kept.
    Model outputs stored as points (``POINT:ANGLES``, ``FORCES``, …) are skipped; unlabelled
    ``*NN`` (or empty-label) trajectories are not markers but kept apart (``Trial.unlabelled``,
    their labels in ``meta["unlabelled_labels"]``); vendor prefixes (``Subject:RASI``) are stripped.
    Float and int16 point blocks of Intel and DEC files are read; a point is missing when its
    residual word is negative, a coordinate is NaN, or it is exactly (0, 0, 0).
    """
    path = require_file(path)
    c3d = _read_structure(path)
    parameters, n_points = c3d.parameters, c3d.n_points
    units = parameters.strings("UNITS")
    if not units:
        raise TrialError(f"{path}: no POINT:UNITS parameter", str(path))
    scale = unit_scale(units[0], path)
    if not c3d.rate > 0:
        raise TrialError(f"{path}: no point rate", str(path))
    raw = parameters.strings("LABELS")[:n_points]
    raw += [f"*{i + 1}" for i in range(len(raw), n_points)]
    non_markers = {base_name(n) for group in NON_MARKER_GROUPS for n in parameters.strings(group)}
    names = [base_name(label) for label in raw]
    unlabelled = [not name or bool(_UNLABELLED.fullmatch(name)) for name in names]
    keep = [i for i, n in enumerate(names) if n not in non_markers and not unlabelled[i]]
    labels, prefixes, duplicates = clean_labels([raw[i] for i in keep])
    extra = _unlabelled_points(names, unlabelled, non_markers)
    xyz = _read_points(path, c3d)[:, keep + extra] * scale  # unlabelled points split off below
    xyz[(xyz == 0).all(axis=2) | np.isnan(xyz).any(axis=2)] = np.nan
    xyz, free = xyz[:, : len(keep)], xyz[:, len(keep) :]
    meta = {
        "format": "c3d",
        "unit": units[0].strip(),
        "rate": c3d.rate,
        "first_frame": c3d.first_frame,
        "raw_labels": tuple(raw[i] for i in keep),
        "prefixes": prefixes,
        "duplicates": duplicates,
        "skipped": tuple(raw[i] for i in range(n_points) if names[i] in non_markers),
        "unlabelled": sum(unlabelled),
        "unlabelled_labels": tuple(raw[i] for i in extra),
    }
    time = (c3d.first_frame + np.arange(c3d.n_frames)) / c3d.rate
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
        try:
            frames = _Parameters(section, _INTEL).records.get(("POINT", "FRAMES"))
        except _Corrupt:
            frames = None
        if frames is None or frames.kind != 2 or not frames.count:
            raise OSError(errno.EIO, "ezc3d wrote no integer POINT:FRAMES parameter")
        frames_at = (head[0] - 1) * _BLOCK + frames.at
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
    import ezc3d  # 0.1 s of import: only when writing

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
