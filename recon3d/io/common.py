"""Helpers shared by the marker readers and writers: input checks, units, label clean-up."""

from __future__ import annotations

import os
from collections import Counter
from pathlib import Path

from ..exceptions import InputError

#: Length units of marker files and their size in metres.
UNIT_SCALE = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}


def require_file(path: str | os.PathLike) -> Path:
    """Return ``path`` as a Path, or raise ``InputError`` (naming it) if it is not an existing file."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: not found", str(path))
    if not path.is_file():
        raise InputError(f"{path}: not a file", str(path))
    return path


def unit_scale(unit: str, source: object, allowed: tuple[str, ...] = tuple(UNIT_SCALE)) -> float:
    """Metres per ``unit`` (case-insensitive); an unknown unit raises ``InputError`` naming it."""
    key = unit.strip().lower()
    if key not in allowed:
        raise InputError(f"{source}: unknown unit {unit!r} (supported: {', '.join(allowed)})", unit)
    return UNIT_SCALE[key]


def base_name(label: str) -> str:
    """A label without whitespace and vendor prefix: ``" Subject:RASI "`` → ``"RASI"``."""
    return label.rpartition(":")[2].strip()


def clean_labels(raw: list[str]) -> tuple[list[str], list[str], dict[str, list[str]]]:
    """Strip whitespace and vendor prefixes (``Subject:RASI`` → ``RASI``); make labels unique.

    Returns the labels, the prefixes removed (sorted, unique), and the duplicates: each label that
    occurred more than once maps to the new names ``<label>_1``, ``<label>_2``, … given to all of
    its occurrences.
    """
    stripped = [label.strip() for label in raw]
    prefixes = sorted({s.rpartition(":")[0] + ":" for s in stripped if ":" in s})
    labels = [base_name(s) for s in stripped]
    counts = Counter(labels)
    taken = set(labels)
    duplicates: dict[str, list[str]] = {}
    for i, label in enumerate(labels):
        if counts[label] < 2:
            continue
        renamed = duplicates.setdefault(label, [])
        k = len(renamed) + 1
        while f"{label}_{k}" in taken:
            k += 1
        labels[i] = f"{label}_{k}"
        taken.add(labels[i])
        renamed.append(labels[i])
    return labels, prefixes, duplicates
