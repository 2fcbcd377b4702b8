"""Result tables: the recon3d result CSV (time + configuration q) and OpenSim's .mot format."""

from __future__ import annotations

import csv
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..exceptions import Recon3dError
from .atomic import atomic_path
from .common import require_file


def _check_table(path: Path, time: np.ndarray, values: np.ndarray, names: Sequence[str]) -> None:
    """Raise ``Recon3dError`` unless ``values`` is (len(time), len(names))."""
    if values.shape != (len(time), len(names)):
        raise Recon3dError(
            f"{path}: values shape {values.shape} does not match {len(time)} times "
            f"and {len(names)} names"
        )


def write_result_csv(
    path: str | os.PathLike, time: np.ndarray, q: np.ndarray, names: Sequence[str]
) -> None:
    """Write ``time,<names…>`` then one row per frame: time [s] and q (radians / metres).

    A frame that failed (a NaN row of ``q``) is its time followed by empty values.
    """
    path = Path(path)
    time, q = np.asarray(time, dtype=float), np.asarray(q, dtype=float)
    _check_table(path, time, q, names)
    # Shortest round-trip decimal of every value (repr); NaN ('nan', no other cell contains it)
    # becomes an empty cell.
    rows = np.column_stack([time, q]).tolist()
    body = "\n".join(",".join(map(repr, row)) for row in rows).replace("nan", "")
    with atomic_path(path) as tmp:
        tmp.write_text(",".join(["time", *names]) + "\n" + body + ("\n" if rows else ""), encoding="utf-8")


def read_result_csv(path: str | os.PathLike) -> tuple[np.ndarray, list[str], np.ndarray]:
    """Read a result CSV: time [s] (n,), column names, q (n, nq) with NaN for empty cells."""
    path = require_file(path)
    with path.open(newline="", encoding="utf-8") as f:
        rows = list(csv.reader(f))
    if not rows or not rows[0] or rows[0][0].strip() != "time":
        raise Recon3dError(f"{path}: not a recon3d result CSV (the header must start with 'time')")
    names = [name.strip() for name in rows[0][1:]]
    data = []
    for line_no, row in enumerate(rows[1:], start=2):
        if not row:
            continue
        if len(row) != len(names) + 1 or not row[0].strip():
            raise Recon3dError(f"{path}: line {line_no}: expected a time and {len(names)} values")
        try:
            data.append([float(v) if v.strip() else np.nan for v in row])
        except ValueError:
            raise Recon3dError(f"{path}: line {line_no}: a value is not a number") from None
    table = np.array(data, dtype=float).reshape(len(data), len(names) + 1)
    return table[:, 0], names, table[:, 1:]


def write_mot(
    path: str | os.PathLike,
    time: np.ndarray,
    values: np.ndarray,
    names: Sequence[str],
    degrees_mask: Sequence[bool],
    title: str | None = None,
) -> None:
    """Write an OpenSim .mot motion file; columns where ``degrees_mask`` is True go rad → deg.
    ``title`` is the header's first line (default: the file's stem; pass the destination's stem
    when ``path`` is a temporary file).

    The header says ``inDegrees=yes``; NaN values (failed frames) are written as ``NaN``.
    """
    path = Path(path)
    time, values = np.asarray(time, dtype=float), np.asarray(values, dtype=float)
    _check_table(path, time, values, names)
    mask = np.asarray(degrees_mask, dtype=bool)
    if mask.shape != (len(names),):
        raise Recon3dError(f"{path}: degrees_mask has {mask.size} entries for {len(names)} names")
    table = np.column_stack([time, np.where(mask, np.degrees(values), values)])
    header = [
        path.stem if title is None else title,
        "version=1",
        f"nRows={len(time)}",
        f"nColumns={len(names) + 1}",
        "inDegrees=yes",
        "endheader",
        "\t".join(["time", *names]),
    ]
    body = ["\t".join(f"{v:.10g}" for v in row) for row in table]
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(header + body) + "\n", encoding="utf-8")
