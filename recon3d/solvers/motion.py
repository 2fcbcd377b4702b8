"""Constant-acceleration motion in local coordinates, driven by a white jerk.

State of a frame: the configuration q and the rates ν = vΔt, α = aΔt² [rad or m per frame, per
frame²] in its tangent space; local coordinates x = (η, η_ν, η_α) ∈ R^{3d}. One frame:

    q⁺ = q ⊕ (ν + ½α),   ν⁺ = ν + α,   α⁺ = α + w,   Cov(w) = s Δt⁵ JERK_COVARIANCE ⊗ I_d,

s the jerk's spectral density [(rad or m)²/s⁵]. A step of r frames (a time gap) is the same with the
rates scaled to its length (ν r, α r²) and the noise × r⁵.
"""

from __future__ import annotations

import functools

import numpy as np

# Steps within this many frames of a whole number of frames are that number (sample times carry
# rounding: 0.01 s × 100 Hz is not exactly one frame).
UNIFORM_STEP = 1e-6

# Covariance of (q, vΔt, aΔt²) after one frame of white jerk with unit spectral density, per Δt⁵.
JERK_COVARIANCE = np.array([[1 / 20, 1 / 8, 1 / 6], [1 / 8, 1 / 3, 1 / 2], [1 / 6, 1 / 2, 1.0]])


def process_covariance(jerk_density: float, dt: float, dimension: int) -> np.ndarray:
    """Cov(w) of one frame (3d, 3d) for jerk spectral density s = ``jerk_density`` and frame time
    ``dt`` [s]."""
    return jerk_density * dt**5 * np.kron(JERK_COVARIANCE, np.eye(dimension))


def whole_steps(steps: np.ndarray) -> np.ndarray:
    """Step lengths [frames] (n,), each within ``UNIFORM_STEP`` of a whole number of frames (one or
    more) made that number (so that equal steps are equal floats)."""
    steps = np.asarray(steps, dtype=float)
    rounded = np.round(steps)
    return np.where((rounded >= 1.0) & (np.abs(steps - rounded) < UNIFORM_STEP), rounded, steps)


def parabola(steps: tuple[float, float] = (1.0, 1.0)) -> np.ndarray:
    """The map (3, 3) from the values of a coordinate at three frames, oldest first, ``steps`` frames
    apart, to (q, ν, α) of the parabola through them at the newest frame (ν per frame, α per frame²)."""
    s1, s2 = steps
    times = np.array([-(s1 + s2), -s2, 0.0])
    return np.linalg.inv(np.column_stack([np.ones(3), times, 0.5 * times**2]))


def plus_minus(M: np.ndarray) -> np.ndarray:
    """[M; −M] (2k, n) of M (k, n)."""
    return np.concatenate((M, -M))


def rate_scale(steps: float, dimension: int) -> tuple[np.ndarray, np.ndarray]:
    """Factors that express (ν, α) per step of ``steps`` frames: (2, 1) for the rates and (3d,)
    for the local coordinates."""
    return (np.array([[steps], [steps * steps]]),
            np.repeat([1.0, steps, steps * steps], dimension))


# Up to this many coordinates F M is one product with F itself (fewer array operations); above,
# block additions (no O(d³) product).
DENSE_TRANSITION = 16


@functools.cache
def _transition(d: int) -> np.ndarray:
    """F (3d, 3d) of ``transition_rows`` without rotation."""
    return np.kron(np.array([[1.0, 1.0, 0.5], [0.0, 1.0, 1.0], [0.0, 0.0, 1.0]]), np.eye(d))


def transition_rows(M: np.ndarray, rotation: np.ndarray | None = None) -> np.ndarray:
    """F M with F = [[I, I, ½I], [0, R, R], [0, 0, R]]: one frame of the motion in local coordinates
    (the q rows hold for the coordinates it moves linearly), applied to the three row blocks of M
    (3d, n), or of each matrix of a stack (…, 3d, n). ``rotation`` R (d, d) carries the rates into
    the next frame's local basis (None: the identity)."""
    d = M.shape[-2] // 3
    if rotation is None and d <= DENSE_TRANSITION:
        return _transition(d) @ M
    nu, alpha = M[..., d : 2 * d, :], M[..., 2 * d :, :]
    out = np.empty_like(M)
    np.add(M[..., :d, :], nu, out=out[..., :d, :])
    out[..., :d, :] += 0.5 * alpha
    if rotation is None:
        np.add(nu, alpha, out=out[..., d : 2 * d, :])
        out[..., 2 * d :, :] = alpha
    else:
        np.matmul(rotation, nu + alpha, out=out[..., d : 2 * d, :])
        np.matmul(rotation, alpha, out=out[..., 2 * d :, :])
    return out
