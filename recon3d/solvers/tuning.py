"""The filters' process noise from the trial: the white-jerk density s that maximises the innovation
likelihood of a linear Kalman filter of the same motion model (the unscented filter's likelihood to
first order, without sigma points or retractions) on a few windows of the trial, with the
Gauss–Newton solutions as the measurements, in the local coordinates along their path.

The search starts from a closed-form estimate out of the Gauss–Newton solutions' third differences
(``first_estimate``), usually within half a decade of the maximum: then three evaluations of the
likelihood (the decades either side and the start) and the vertex of their parabola.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable

import numpy as np
import pinocchio as pin

from .motion import JERK_COVARIANCE, UNIFORM_STEP, parabola

# Third differences over a lag of L frames, Δ³_L q = q_{3L} − 3 q_{2L} + 3 q_L − q_0, of the motion
# model's q plus white noise of variance r: Var = s (LΔt)⁵ · 11/20 + 20 r. 11/20 = ∫ M₃² (M₃ the
# quadratic B-spline, the kernel that takes a white jerk to Δ³ of its triple integral); 20 = 1 + 9 + 9 + 1.
JERK_THIRD_DIFFERENCE = 11.0 / 20.0
NOISE_THIRD_DIFFERENCE = 20.0
# Lags [frames] tried, shortest first: a coordinate's estimate comes from the first at which its
# motion's part of the variance reaches its noise's (at 100 Hz and 10 mm, about 0.15 s), where the
# filter's bandwidth lies.
START_LAGS = (1, 2, 4, 8, 12, 16, 24, 32, 48, 64)
# Search on the decades of s within LOG_JERK_RANGE: the start's decade and its neighbours, one more
# while the best is at an end, then the vertex of the parabola through the best and its neighbours.
LOG_JERK_RANGE = (-3, 9)
LOG_JERK_DEFAULT = 3  # the start when the third differences show no motion above the noise
TUNING_FRAMES = 300  # frames used to choose s, in TUNING_WINDOWS windows spread over the trial
TUNING_WINDOWS = 3
FIRST_ESTIMATE_FRAMES = 3000  # the closed-form start reads at most this many frames, mid-trial


def tuning_windows(n: int) -> list[range]:
    """The whole trial if short, else ``TUNING_WINDOWS`` windows totalling ``TUNING_FRAMES``."""
    if n <= TUNING_FRAMES:
        return [range(n)]
    length = TUNING_FRAMES // TUNING_WINDOWS
    starts = np.linspace(0, n - length, TUNING_WINDOWS).astype(int)
    return [range(s, s + length) for s in starts]


def first_estimate_frames(n: int) -> range:
    """The frames the closed-form start reads: at most ``FIRST_ESTIMATE_FRAMES`` in the middle."""
    begin = max(n - FIRST_ESTIMATE_FRAMES, 0) // 2
    return range(begin, min(begin + FIRST_ESTIMATE_FRAMES, n))


def uniform_stretches(solved: np.ndarray, steps: np.ndarray) -> list[range]:
    """Runs of consecutive solved frames one frame apart (the third differences need uniform steps)."""
    # a stretch begins at a solved frame after an unsolved one or a gap, and ends before the next
    begins = solved & ~np.r_[False, solved[:-1] & (np.abs(steps[1:] - 1.0) <= UNIFORM_STEP)]
    ends = solved & ~np.r_[solved[1:] & (np.abs(steps[1:] - 1.0) <= UNIFORM_STEP), False]
    return [range(b, e + 1) for b, e in zip(np.flatnonzero(begins), np.flatnonzero(ends), strict=True)]


def first_estimate(paths: list[np.ndarray], noise: np.ndarray, dt: float) -> float | None:
    """Closed-form s [(rad or m)²/s⁵] from the third differences of Gauss–Newton paths.

    Args:
        paths: per stretch of uniform solved frames, its rows (frames, d) of ``tangent_path``
            (whose third differences are the configuration's, to first order).
        noise: the Gauss–Newton variance r_i of each local coordinate (d,) [rad² or m²].
        dt: frame time [s].

    For the motion model, Var Δ³_L q_i = s (LΔt)⁵ 11/20 + 20 r_i. Each coordinate gives
    s_i = (V_i − 20 r_i) / ((LΔt)⁵ 11/20) at the first lag L of ``START_LAGS`` where V_i − 20 r_i
    reaches 20 r_i (the motion as large as the noise); the estimate is their geometric mean. None
    when no coordinate gets there.
    """
    found = np.zeros(len(noise), dtype=bool)
    logs = []
    for lag in START_LAGS:
        third = [x[3 * lag :] - 3 * x[2 * lag : -lag] + 3 * x[lag : -2 * lag] - x[: -3 * lag]
                 for x in paths if len(x) > 3 * lag]
        if not third:
            break
        motion = np.mean(np.concatenate(third) ** 2, axis=0) - NOISE_THIRD_DIFFERENCE * noise
        now = ~found & (noise > 0) & (motion >= NOISE_THIRD_DIFFERENCE * noise)
        logs += list(np.log10(motion[now] / (JERK_THIRD_DIFFERENCE * (lag * dt) ** 5)))
        found |= now
    return 10.0 ** float(np.mean(logs)) if logs else None


def maximise_log_likelihood(log_likelihood: Callable[[np.ndarray], np.ndarray],
                            start: float | None) -> float:
    """Jerk spectral density s [(rad or m)²/s⁵] maximising ``log_likelihood`` (its values for an
    array of s): at the decade of ``start`` (``LOG_JERK_DEFAULT`` when None) and the two next to it
    in one call, one decade further per call while the best is at an end, then the vertex of the
    parabola in log10 s through the best and its neighbours."""
    low, high = LOG_JERK_RANGE
    best = LOG_JERK_DEFAULT if start is None else min(max(round(math.log10(start)), low), high)
    values: dict[int, float] = {}
    while True:
        new = [e for e in (best - 1, best, best + 1) if low <= e <= high and e not in values]
        values.update(zip(new, log_likelihood(10.0 ** np.array(new, dtype=float)), strict=True))
        top = max(values, key=values.get)
        if top == best:
            break
        best = top
    if best - 1 not in values or best + 1 not in values:
        return 10.0**best
    y0, y1, y2 = values[best - 1], values[best], values[best + 1]
    curvature = y0 - 2.0 * y1 + y2
    return 10.0 ** (best + (0.5 * (y0 - y2) / curvature if curvature < 0 else 0.0))


def tangent_path(ukf, frames: list) -> tuple[np.ndarray, list[np.ndarray | None]]:
    """The Gauss–Newton solutions as a path in local coordinates: the running sum (n, d) of the
    increments Bᵀ (q_b ⊖ q_a) between consecutive solved frames a < b (NaN rows where unsolved), and
    the local basis B (nv, d) of each solved frame (the identity without loops; with loops the basis
    where the frame is, turned to be closest to the previous one), in which its covariance is taken.
    To first order in the increments, the filter's local coordinates along the frames."""
    space, model = ukf.space, ukf.model
    path = np.full((len(frames), ukf.d), np.nan)
    bases: list[np.ndarray | None] = [None] * len(frames)
    position, previous, basis = np.zeros(ukf.d), None, None
    for k, gn in enumerate(frames):
        if gn is None:
            continue
        basis = space.basis(space.project(gn.q)[1], basis) if space.loops else space.identity
        if previous is not None:
            step = pin.difference(model, previous, gn.q)
            position = position + (step if basis is space.identity else step @ basis)
        path[k], bases[k], previous = position, basis, gn.q
    return path, bases


@functools.lru_cache(maxsize=64)
def _motion(steps: float) -> tuple[np.ndarray, np.ndarray]:
    """Transition (3, 3) of one coordinate's (q, ν, α) over ``steps`` frames in per-frame rates, and
    its process noise per unit of s (steps Δt)⁵."""
    r = steps
    F = np.array([[1.0, r, 0.5 * r * r], [0.0, 1.0, r], [0.0, 0.0, 1.0]])
    per_frame = np.array([1.0, 1 / r, 1 / r**2])
    return F, JERK_COVARIANCE * np.outer(per_frame, per_frame)


def linearised_log_likelihood(ukf, frames: list, path: np.ndarray, bases: list,
                              steps: np.ndarray, jerk_densities: np.ndarray) -> np.ndarray:
    """Innovation log-likelihood of each s of ``jerk_densities`` (k,) for the linear Kalman filter of
    the motion model with the Gauss–Newton solutions of one window as the measurements, in the
    coordinates of their ``tangent_path`` (no sigma points, no retraction: the unscented filter's
    likelihood to first order).

    F = F₃ ⊗ I and Q = s Q₃ ⊗ I are the same for every direction of the local coordinates, so in the
    eigenvectors V of the window's mean Gauss–Newton covariance the filter falls apart into one
    three-state filter per direction and s, measured with the variance diag(Vᵀ R_k V) of each frame
    (the off-diagonal terms of Vᵀ R_k V, which vanish on average over the window, are left out). All
    k·d of them run side by side as arrays.

    Args:
        ukf: the filter (``ukf.ManifoldUKF``): its frame time and Gauss–Newton covariances.
        frames: the window's Gauss–Newton solutions (``ukf.GNFrame``, None where unsolved).
        path, bases: their ``tangent_path``.
        steps: each frame's distance to the previous one in frames of Δt (len(frames),).
        jerk_densities: s [(rad or m)²/s⁵] (k,).

    Starts, like the filter, from the parabola through the first three solved frames.
    """
    n, d = len(frames), ukf.d
    densities = np.asarray(jerk_densities, dtype=float)
    k = len(densities)
    solved = [j for j in range(n) if frames[j] is not None]
    start = next((j for j in range(2, n) if all(f is not None for f in frames[j - 2 : j + 1])), None)
    if start is None:
        return np.zeros(k)
    covariances = np.array([ukf.frame_covariance(frames[j], bases[j]) for j in solved])
    V = np.linalg.eigh(covariances.mean(axis=0))[1]
    # per solved frame and filter (s-major, k·d of them): the measurement and its variance
    row = np.full(n, -1)
    row[solved] = np.arange(len(solved))
    z = np.tile(path[solved] @ V, k)
    variance = np.tile(np.einsum("ji,sjk,ki->si", V, covariances, V), k)
    density = np.repeat(densities, d)
    # the parabola through the first three frames (ManifoldUKF.start, one direction at a time);
    # state (3, k·d) and covariance (3, 3, k·d), the filters along the last axis
    weights = parabola((steps[start - 1], steps[start]))
    first = row[start - 2 : start + 1]
    x = weights @ z[first]
    P = np.einsum("aj,bj,ji->abi", weights, weights, variance[first])
    total = np.zeros(k * d)
    uniform = _motion(1.0)
    uniform_noise = uniform[1][:, :, None] * (density * ukf.dt**5)
    filters = len(density)
    for j in range(start + 1, n):
        r = float(steps[j])
        F, noise = uniform if r == 1.0 else _motion(r)
        x = F @ x
        # F P Fᵀ = F (F P)ᵀ for a symmetric P, each product one matrix product for all filters
        FP = (F @ P.reshape(3, -1)).reshape(3, 3, filters)
        P = (F @ FP.transpose(1, 0, 2).reshape(3, -1)).reshape(3, 3, filters)
        P += uniform_noise if r == 1.0 else noise[:, :, None] * (density * (r * ukf.dt) ** 5)
        i = row[j]
        if i < 0:
            continue
        S = P[0, 0] + variance[i]
        innovation = z[i] - x[0]
        gain = P[:, 0] / S
        x += gain * innovation
        P -= gain[:, None] * P[0]
        total -= innovation**2 / S + np.log(S)
    return 0.5 * total.reshape(k, d).sum(axis=1) - 0.5 * len(solved[solved.index(start) + 1 :]) * d * \
        math.log(2.0 * math.pi)
