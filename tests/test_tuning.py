"""The process-noise search against known truth: the third-difference variance of the motion model,
the closed-form start on simulated white-jerk paths with known density and noise, and the search on
a likelihood with a known maximum."""

from __future__ import annotations

import numpy as np
import pytest

from recon3d.solvers.motion import JERK_COVARIANCE
from recon3d.solvers.tuning import (
    JERK_THIRD_DIFFERENCE,
    NOISE_THIRD_DIFFERENCE,
    first_estimate,
    maximise_log_likelihood,
    uniform_stretches,
)

DT = 0.01  # [s]


def white_jerk_path(density: float, noise: np.ndarray, n: int, seed: int) -> np.ndarray:
    """q (n, d) of the motion model's frames for d = len(noise) coordinates, driven by a white jerk
    of spectral density ``density`` (the filter's process noise), plus white noise of variance
    ``noise`` (d,)."""
    rng = np.random.default_rng(seed)
    F = np.array([[1.0, 1.0, 0.5], [0.0, 1.0, 1.0], [0.0, 0.0, 1.0]])
    L = np.linalg.cholesky(density * DT**5 * JERK_COVARIANCE)
    x = np.zeros((3, len(noise)))
    q = np.empty((n, len(noise)))
    for k, w in enumerate(rng.standard_normal((n, 3, len(noise)))):
        x = F @ x + L @ w
        q[k] = x[0]
    return q + rng.standard_normal(q.shape) * np.sqrt(noise)


def third_difference(q: np.ndarray, lag: int) -> np.ndarray:
    return q[3 * lag :] - 3 * q[2 * lag : -lag] + 3 * q[lag : -2 * lag] - q[: -3 * lag]


@pytest.mark.parametrize("lag", [1, 4])
def test_third_difference_variance_of_the_motion_model(lag) -> None:
    """Var Δ³_L q = s (LΔt)⁵ · 11/20 for the model's own frames (its discretised process noise), and
    20 r for white noise of variance r, to the sampling error of 40,000 differences (here within 3 %)."""
    density, noise = 300.0, np.array([2e-8])
    motion = third_difference(white_jerk_path(density, np.zeros(4), 40_000, seed=1), lag)
    ratio = motion.var(axis=0) / (density * (lag * DT) ** 5)
    np.testing.assert_allclose(ratio, JERK_THIRD_DIFFERENCE, rtol=0.05)
    white = third_difference(np.random.default_rng(2).standard_normal((40_000, 4)) * np.sqrt(noise),
                             lag)
    np.testing.assert_allclose(white.var(axis=0) / noise, NOISE_THIRD_DIFFERENCE, rtol=0.05)


def test_first_estimate_recovers_the_density() -> None:
    """On white-jerk paths whose noise ranges over two decades, the closed form is within 15 % of the
    true density (here within 4 %), from each coordinate where its motion reaches its noise, over two
    stretches."""
    density = 300.0
    noise = np.array([1e-8, 1e-7, 1e-6])
    paths = [white_jerk_path(density, noise, 3000, seed=s) for s in (3, 4)]
    estimate = first_estimate(paths, noise, DT)
    assert estimate == pytest.approx(density, rel=0.15)
    assert first_estimate([np.zeros((3, 3))], noise, DT) is None  # too short for any lag


def test_search_lands_on_the_vertex() -> None:
    """On a likelihood parabolic in log10 s the search returns its maximum exactly: in one call of
    three values from a start in the right decade, two from a start a decade off."""
    calls = []

    def log_likelihood(s: np.ndarray) -> np.ndarray:
        calls.append(len(s))
        return -((np.log10(s) - 2.3) ** 2)

    assert maximise_log_likelihood(log_likelihood, 150.0) == pytest.approx(10**2.3, rel=1e-12)
    assert calls == [3]
    calls.clear()
    assert maximise_log_likelihood(log_likelihood, 2e3) == pytest.approx(10**2.3, rel=1e-12)
    assert calls == [3, 1]


def test_uniform_stretches() -> None:
    """Runs of solved frames one frame apart: broken by unsolved frames and by time gaps."""
    solved = np.array([1, 1, 0, 1, 1, 1, 0, 0, 1, 1], dtype=bool)
    steps = np.array([1, 1, 1, 1, 2, 1, 1, 1, 1, 1], dtype=float)
    assert uniform_stretches(solved, steps) == [range(0, 2), range(3, 4), range(4, 6), range(8, 10)]
