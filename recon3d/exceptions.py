"""Errors raised for bad input; the command line turns each into one ``error: …`` line (exit 2)."""

from __future__ import annotations

import difflib
import math
import numbers
from collections.abc import Iterable


class Recon3dError(Exception):
    """Base class of every user-facing error of recon3d (bad files, bad maps, bad options)."""


def suggest(name: str, candidates: Iterable[str], n: int = 3) -> str:
    """Return ``" (did you mean A, B?)"`` for the closest candidates, or ``""`` when none is close."""
    close = difflib.get_close_matches(name, list(candidates), n=n, cutoff=0.6)
    return f" (did you mean {', '.join(close)}?)" if close else ""


class OutputError(Recon3dError):
    """An output path that cannot be written or would destroy something (an input, another output,
    a special file). ``option`` is the command-line option (``--out``), ``path`` the path given."""

    def __init__(self, message: str, option: str = "", path: object = None) -> None:
        super().__init__(message)
        self.option, self.path = option, path


class UnitError(Recon3dError):
    """Data whose size does not fit the model in the declared unit; ``fits`` is the unit that would."""

    def __init__(self, message: str, fits: str = "") -> None:
        super().__init__(message)
        self.fits = fits


class InputError(Recon3dError):
    """Bad input; ``names`` are the names it complains about (markers, frames, joints, files)."""

    def __init__(self, message: str, *names: str) -> None:
        super().__init__(message)
        self.names = tuple(str(n) for n in names)


class ModelError(InputError):
    """A model that cannot be used (missing or invalid URDF, unknown root choice)."""


class MapError(InputError):
    """A marker map that cannot be used (syntax, values, names that are not in the model)."""


class UnknownFrame(MapError):
    """A marker or loop constraint on a frame the model lacks; ``names`` = (marker or constraint,
    frame)."""


class UnknownJoint(MapError):
    """A coupling or coordinate task on a joint the model lacks or that is not 1-dof;
    ``names`` = (joint,)."""


class TrialError(InputError):
    """Marker data that cannot be fitted (shape, rate, no usable marker in common)."""


class NoSolution(Recon3dError):
    """No frame of the trial could be solved; ``reasons`` are the frames' failure reasons."""

    def __init__(self, message: str, reasons: tuple[str, ...] = ()) -> None:
        super().__init__(message)
        self.reasons = reasons


def number(name: str, value: object, *, positive: bool = False) -> float:
    """``value`` as a float: a finite real number (Python's or NumPy's; not a bool or a string),
    positive if asked; else an ``InputError`` naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise InputError(f"{name} must be a number, got {value!r}", name)
    result = float(value)
    if not math.isfinite(result) or (positive and not result > 0):
        raise InputError(f"{name} must be a {'positive' if positive else 'finite'} number, got "
                         f"{result:g}", name)
    return result
