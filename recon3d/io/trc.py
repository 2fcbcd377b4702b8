"""OpenSim TRC marker files (tab-separated text): read into a ``Trial`` [m], write from metres."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..exceptions import Recon3dError, TrialError
from ..trial import Trial
from .atomic import atomic_path, published_name
from .common import clean_labels, require_file, unit_scale

_HEADER_LINES = 5


def _number(text: str, path: Path, line: int) -> float:
    """A float field of a data row; an empty field is NaN (missing)."""
    text = text.strip()
    if not text:
        return np.nan
    try:
        return float(text)
    except ValueError:
        raise TrialError(f"{path}: line {line}: {text!r} is not a number", str(path)) from None


def _parse_rows(lines: list[str], n_markers: int, path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Sample times [s], shape (n,), and coordinates in file units, shape (n, m, 3)."""
    width = 3 * n_markers
    times, rows = [], []
    for line_no, line in enumerate(lines[_HEADER_LINES:], start=_HEADER_LINES + 1):
        if not line.strip():
            continue
        fields = line.rstrip("\r\n").split("\t")
        if len(fields) < 2 or not fields[1].strip():
            raise TrialError(f"{path}: line {line_no}: no time value", str(path))
        extra = [f for f in fields[2 + width :] if f.strip()]
        if extra:
            raise TrialError(
                f"{path}: line {line_no}: {len(fields) - 2} values for {n_markers} markers", str(path)
            )
        given = fields[2 : 2 + width]
        while given and not given[-1].strip():
            given.pop()  # (trailing empty fields: missing markers)
        if len(given) % 3:
            raise TrialError(f"{path}: line {line_no}: {len(given)} values, not three per marker "
                             "(a field missing or the row cut short)", str(path))
        values = [_number(f, path, line_no) for f in given]
        values += [np.nan] * (width - len(values))
        times.append(_number(fields[1], path, line_no))
        rows.append(values)
    if not rows:
        raise TrialError(f"{path}: no data rows", str(path))
    return np.array(times), np.array(rows, dtype=float).reshape(len(rows), n_markers, 3)


def read_trc(path: str | os.PathLike) -> Trial:
    """Read an OpenSim TRC file; positions in metres in the file's frame, NaN = missing.

    Empty fields, and markers past the end of a short row, are missing; a row whose values are not
    three per marker is an error (a damaged file). Marker names are the non-empty fields of line 4
    after ``Frame#`` and ``Time``. ``meta["announced_frames"]`` is the header's ``NumFrames``.
    """
    path = require_file(path)
    try:
        lines = path.read_text(encoding="utf-8-sig", errors="replace").splitlines()
    except OSError as err:
        raise TrialError(f"{path}: cannot read ({err.strerror or err})", str(path)) from err
    if len(lines) < _HEADER_LINES - 1 or not lines[0].startswith("PathFileType"):
        raise TrialError(f"{path}: not a TRC file (no PathFileType header)", str(path))
    keys = [k.strip() for k in lines[1].split("\t")]
    header = dict(zip(keys, (v.strip() for v in lines[2].split("\t")), strict=False))
    if "Units" not in header:
        raise TrialError(f"{path}: line 3: no Units value", str(path))
    scale = unit_scale(header["Units"], path)
    raw = [name for name in lines[3].split("\t")[2:] if name.strip()]
    if not raw:
        raise TrialError(f"{path}: line 4: no marker names", str(path))
    labels, prefixes, duplicates = clean_labels(raw)
    time, xyz = _parse_rows(lines, len(labels), path)
    xyz[np.isnan(xyz).any(axis=2)] = np.nan
    meta = {
        "format": "trc",
        "unit": header["Units"],
        "rate": _number(header.get("DataRate", ""), path, 3),
        "raw_labels": tuple(s.strip() for s in raw),
        "prefixes": prefixes,
        "duplicates": duplicates,
    }
    if header.get("NumFrames", "").isdigit():
        meta["announced_frames"] = int(header["NumFrames"])  # (more than read: a truncated file?)
    return Trial(tuple(labels), time, xyz * scale, source=str(path), meta=meta)


def _format(value: float) -> str:
    """A number for a text table; NaN becomes an empty field."""
    return "" if np.isnan(value) else f"{value:.10g}"


def write_trc(
    path: str | os.PathLike,
    labels: Sequence[str],
    time: np.ndarray,
    positions_m: np.ndarray,
    unit: str = "mm",
) -> None:
    """Write marker positions [m], shape (n, m, 3), NaN = missing (empty fields), as TRC."""
    path = Path(path)
    time = np.asarray(time, dtype=float)
    positions = np.asarray(positions_m, dtype=float)
    if positions.shape != (len(time), len(labels), 3) or len(time) == 0:
        raise Recon3dError(
            f"{path}: positions shape {positions.shape} does not match {len(time)} times "
            f"and {len(labels)} labels"
        )
    scale = unit_scale(unit, path)
    step = np.diff(time)
    if not np.all(step > 0):
        raise Recon3dError(f"{path}: sample times must increase")
    rate = 1.0 / float(np.median(step)) if len(time) > 1 else 0.0
    n, m = positions.shape[:2]
    values = positions.reshape(n, 3 * m) / scale
    lines = [
        f"PathFileType\t4\t(X/Y/Z)\t{published_name(path)}",
        "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame"
        "\tOrigNumFrames",
        f"{rate:.10g}\t{rate:.10g}\t{n}\t{m}\t{unit}\t{rate:.10g}\t1\t{n}",
        "\t".join(["Frame#", "Time"] + [f"{name}\t\t" for name in labels]),
        "\t".join(["", ""] + [f"X{k}\tY{k}\tZ{k}" for k in range(1, m + 1)]),
        "",
    ]
    lines += [
        "\t".join([str(i + 1), _format(t)] + [_format(v) for v in row])
        for i, (t, row) in enumerate(zip(time, values, strict=True))
    ]
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")
