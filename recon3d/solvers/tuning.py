"""The filters' process noise from the trial: the white-jerk density s that maximises the innovation
likelihood, on a few windows of the trial with the measurements entering through their Gauss–Newton
solutions (``ForwardFilter(through_gn=True)``)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

# Search over log10 s: uphill in steps of a decade from LOG_JERK_START within LOG_JERK_RANGE, then
# one parabolic step through the best decade and its neighbours.
LOG_JERK_START = 3.0
LOG_JERK_RANGE = (-3.0, 9.0)
TUNING_FRAMES = 300  # frames used to choose s, in TUNING_WINDOWS windows spread over the trial
TUNING_WINDOWS = 3


def tuning_windows(n: int) -> list[range]:
    """The whole trial if short, else ``TUNING_WINDOWS`` windows totalling ``TUNING_FRAMES``."""
    if n <= TUNING_FRAMES:
        return [range(n)]
    length = TUNING_FRAMES // TUNING_WINDOWS
    starts = np.linspace(0, n - length, TUNING_WINDOWS).astype(int)
    return [range(s, s + length) for s in starts]


def maximise_log_likelihood(log_likelihood: Callable[[float], float]) -> float:
    """Jerk spectral density s [(rad or m)²/s⁵] maximising ``log_likelihood(s)``: uphill over decades
    of s, then a parabolic step in log10 s through the best decade and its neighbours."""
    values: dict[float, float] = {}

    def at(log_s: float) -> float:
        if log_s not in values:
            values[log_s] = log_likelihood(10.0**log_s)
        return values[log_s]

    low, high = LOG_JERK_RANGE
    best = LOG_JERK_START
    for direction in (1.0, -1.0):
        while low <= best + direction <= high and at(best + direction) > at(best):
            best += direction
    if low < best < high:
        y0, y1, y2 = (at(best + e) for e in (-1.0, 0.0, 1.0))
        curvature = y0 - 2.0 * y1 + y2
        if curvature < 0:
            at(best + 0.5 * (y0 - y2) / curvature)
    return 10.0 ** max(values, key=values.get)
