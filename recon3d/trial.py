"""The marker trial container shared by readers, writers, solvers and visualisation."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from .exceptions import TrialError

# The ``source`` of a trial made from an array of numbers (``api.as_trial``), not read from a file.
ARRAY_SOURCE = "marker array"


@dataclass(frozen=True)
class Trial:
    """Measured marker trajectories.

    Attributes:
        labels: marker names, one per column of ``positions``.
        time: sample times [s], shape (n,).
        positions: marker positions [m] in the laboratory frame, shape (n, m, 3); NaN = missing.
        source: where the trial came from (a path), for messages.
        meta: what the reader found (unit, rate, skipped labels, …).
        unlabelled: positions [m] of the trial's unlabelled points (C3D ``*NN`` or empty labels),
            shape (n, u, 3), NaN = missing; None when the trial has none.
    """

    labels: tuple[str, ...]
    time: np.ndarray
    positions: np.ndarray
    source: str = ""
    meta: dict = field(default_factory=dict, compare=False)
    unlabelled: np.ndarray | None = field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        n, name = len(self.time), self.source or "trial"
        if self.positions.shape != (n, len(self.labels), 3):
            raise TrialError(
                f"{name}: positions shape {self.positions.shape} does not match "
                f"{n} frames and {len(self.labels)} labels", name
            )
        if self.unlabelled is not None and (self.unlabelled.ndim != 3
                                            or self.unlabelled.shape[::2] != (n, 3)):
            raise TrialError(f"{name}: unlabelled points of shape {self.unlabelled.shape} do not "
                             f"match {n} frames", name)
        step = np.diff(self.time)
        if not np.isfinite(self.time).all() or (step <= 0).any():
            bad = np.flatnonzero(~np.isfinite(self.time))
            k = int(bad[0]) if len(bad) else int(np.flatnonzero(step <= 0)[0]) + 1
            raise TrialError(
                f"{name}: sample times must increase: frame {k + 1} has time "
                f"{self.time[k]:g} s after {self.time[k - 1] if k else float('nan'):g} s", name
            )

    @property
    def n_frames(self) -> int:
        """Number of samples."""
        return len(self.time)

    @property
    def rate(self) -> float:
        """Sampling rate [Hz] from the median time step (0 for a single frame)."""
        if self.n_frames < 2:
            return 0.0
        return float(1.0 / np.median(np.diff(self.time)))

    def select(self, names: Sequence[str | None]) -> np.ndarray:
        """Positions [m] of ``names`` in that order, shape (n, len(names), 3).

        A name that is ``None`` or absent from the trial gives an all-NaN column.
        """
        index = {label: i for i, label in enumerate(self.labels)}
        out = np.full((self.n_frames, len(names), 3), np.nan)
        for k, name in enumerate(names):
            i = index.get(name) if name is not None else None
            if i is not None:
                out[:, k] = self.positions[:, i]
        return out
