"""Marker trials and result tables: C3D and TRC readers/writers, result CSV, OpenSim .mot."""

from __future__ import annotations

import os
from pathlib import Path

from ..exceptions import TrialError
from ..trial import Trial
from .atomic import atomic_path
from .c3d import read_c3d, write_c3d
from .common import require_file
from .tables import read_result_csv, write_mot, write_result_csv
from .trc import read_trc, write_trc

_READERS = {".c3d": read_c3d, ".trc": read_trc}
TRIAL_SUFFIXES = tuple(_READERS)  # the marker files read_trial reads

__all__ = [
    "TRIAL_SUFFIXES",
    "atomic_path",
    "read_c3d",
    "read_result_csv",
    "read_trc",
    "read_trial",
    "write_c3d",
    "write_mot",
    "write_result_csv",
    "write_trc",
]


def read_trial(path: str | os.PathLike) -> Trial:
    """Read a marker trial (.c3d or .trc, any case); positions in metres, NaN = missing."""
    path = Path(path)
    reader = _READERS.get(path.suffix.lower())
    if reader is None:
        raise TrialError(
            f"{path}: unsupported extension {path.suffix or '(none)'!r} "
            f"(supported: {', '.join(_READERS)})", str(path)
        )
    return reader(require_file(path))
