"""Errors raised for bad input; the command line turns each into one ``error: …`` line (exit 2)."""

from __future__ import annotations

import difflib
from collections.abc import Iterable


class Recon3dError(Exception):
    """Base class of every user-facing error of recon3d (bad files, bad maps, bad options)."""


def suggest(name: str, candidates: Iterable[str], n: int = 3) -> str:
    """Return ``" (did you mean A, B?)"`` for the closest candidates, or ``""`` when none is close."""
    close = difflib.get_close_matches(name, list(candidates), n=n, cutoff=0.6)
    return f" (did you mean {', '.join(close)}?)" if close else ""
