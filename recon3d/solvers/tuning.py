"""The filters' process noise from the trial: the white-jerk density s that maximises the innovation
likelihood, on a few windows of the trial, with the Gauss–Newton solutions as the measurements and a
linearised Kalman filter of the same motion model (the same likelihood as the unscented filter's to
first order, at a small fraction of its cost: no sigma points)."""

from __future__ import annotations

import functools
from collections.abc import Callable

import numpy as np

from .motion import JERK_COVARIANCE, transition_rows
from .unscented import kalman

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


@functools.lru_cache(maxsize=64)
def _motion(steps: float, d: int, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Transition (3d, 3d) of ``steps`` frames in per-frame rates, and its process noise × ``scale``."""
    r = steps
    F = np.kron(np.array([[1.0, r, 0.5 * r * r], [0.0, 1.0, r], [0.0, 0.0, 1.0]]), np.eye(d))
    per_frame = np.array([1.0, 1 / r, 1 / r**2])
    return F, scale * np.kron(JERK_COVARIANCE * np.outer(per_frame, per_frame), np.eye(d))


def linearised_log_likelihood(ukf, frames: list, steps: np.ndarray, jerk_density: float) -> float:
    """Innovation log-likelihood of s = ``jerk_density`` for a linearised Kalman filter of the motion
    model on one window of Gauss–Newton solutions (no sigma points): the mean moves with
    ``pin.integrate`` and is corrected with ``pin.difference`` as in the unscented filter, the
    covariance propagates with the linear motion model (identity Jacobians of the retraction).

    Args:
        ukf: the filter (``ukf.ManifoldUKF``): its manifold, frame time and Gauss–Newton covariances.
        frames: the window's Gauss–Newton solutions (``ukf.GNFrame``, None where unsolved).
        steps: each frame's distance to the previous one in frames of Δt (len(frames),).
        jerk_density: s [(rad or m)²/s⁵].

    Starts, like the filter, from the parabola through the first three solved frames.
    """
    n, d, space = len(frames), ukf.d, ukf.space
    start = next((k for k in range(2, n) if all(f is not None for f in frames[k - 2 : k + 1])), None)
    if start is None:
        return 0.0
    est = ukf.start(frames[start - 2 : start + 1], (steps[start - 1], steps[start]))
    q, basis, P = est.q, est.basis, est.cov
    rates = est.rates @ basis  # (2, d) local
    total = 0.0
    log_2pi = np.log(2.0 * np.pi)
    identity = np.eye(d)
    for k in range(start + 1, n):
        r = float(steps[k])
        F, noise = _motion(r, d, jerk_density * (r * ukf.dt) ** 5)
        q = space.move(q, basis @ (r * rates[0] + 0.5 * r * r * rates[1]))
        rates = np.array([rates[0] + r * rates[1], rates[1]])
        # F P Fᵀ; for a uniform step (the common case) by block additions
        P = (transition_rows(transition_rows(P).T) if r == 1.0 else F @ P @ F.T) + noise
        gn = frames[k]
        if gn is None:
            continue
        if space.loops:  # the local basis where the frame is, turned to be closest to the old one
            new = space.basis(space.project(q)[1], basis)
            rates = rates @ (basis.T @ new)
            basis = new
        S = P[:d, :d] + ukf.frame_covariance(gn, basis)
        innovation = space.local(q, gn.q) @ basis
        try:
            correction, P, nis, log_det = kalman(P, identity, innovation, S)
        except np.linalg.LinAlgError:
            continue
        q = space.move(q, basis @ correction[:d])
        rates = rates + correction[d:].reshape(2, d)
        total += -0.5 * (nis + log_det + d * log_2pi)
    return float(total)
