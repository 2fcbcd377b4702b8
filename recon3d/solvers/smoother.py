"""Unscented Rauch–Tung–Striebel smoother: the backward pass over a forward filter's stored estimates
and predictions, on the configuration manifold.

For every frame k the forward filter (``ukf.py``) keeps its estimate x̂_k (configuration q̂_k, rates,
covariance P_k of the local coordinates), its prediction x̂⁻_{k+1} of the next frame, and the smoother
gain G_k = C_k (P⁻_{k+1})⁻¹, C_k the sigma points' cross-covariance of x_k and x_{k+1}. Backwards,

    x^s_k = x̂_k ⊕ G_k (x^s_{k+1} ⊖ x̂⁻_{k+1}),    P^s_k = Σ_k + G_k P^s_{k+1} G_kᵀ,

with Σ_k = P_k − G_k P⁻_{k+1} G_kᵀ the covariance of x_k given x_{k+1}; ⊖ is ``pin.difference`` read in
the prediction's local basis and ⊕ the filter's retraction in frame k's basis. Where the forward
chain breaks (before the filter starts, at a restart, at the end) the smoothed value is the
filtered one.

The forward pass stores these for a bounded segment of frames at a time (``ForwardTrack``); the
driver (``filtering.TrialFilter.smooth``) filters earlier segments again from checkpoints.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import pinocchio as pin

from .unscented import cholesky, solve_lower


class Retraction(Protocol):
    """The filter's configuration space: ``retract(q, δ)`` returns the moved configuration first."""

    model: pin.Model

    def retract(self, q: np.ndarray, delta: np.ndarray) -> tuple[np.ndarray, object]:
        """Configuration reached from ``q`` along the tangent vector ``delta``."""


@dataclass
class ForwardTrack:
    """What the forward filter stores for the backward pass over a run of frames; row r is frame
    ``start`` + r.

    Local coordinates have dimension d per block (q, ν, α); ν = vΔt and α = aΔt² are the rates.

    Attributes:
        start: the first frame of the rows.
        q: filtered configurations (n, nq); NaN rows where the filter had not started.
        rates: filtered rates (n, 2, nv) [rad or m per frame, per frame²].
        q_next: configuration of frame k + 1 predicted from frame k (n, nq).
        rates_next: rates predicted for frame k + 1 (n, 2, nv).
        gain: G_k (n, 3d, 3d), single precision (half the memory; its rounding is far below the
            statistical errors).
        conditional: Σ_k (n, 3d, 3d), or P_k where frame k + 1 is not linked; single precision.
        linked: (n,) frame k + 1 was predicted from frame k.
        basis: local bases of the estimates (n, nv, d); None means the identity (no loops).
        basis_next: local bases of the predictions of frame k + 1 (n, nv, d), or None.
    """

    start: int
    q: np.ndarray
    rates: np.ndarray
    q_next: np.ndarray
    rates_next: np.ndarray
    gain: np.ndarray
    conditional: np.ndarray
    linked: np.ndarray
    basis: np.ndarray | None
    basis_next: np.ndarray | None

    @classmethod
    def empty(cls, n: int, nq: int, nv: int, dimension: int, loops: bool) -> ForwardTrack:
        """Storage for ``n`` frames; bases are kept only with ``loops``."""
        s = 3 * dimension
        return cls(
            0,
            np.full((n, nq), np.nan),
            np.zeros((n, 2, nv)),
            np.full((n, nq), np.nan),
            np.zeros((n, 2, nv)),
            np.zeros((n, s, s), np.float32),
            np.zeros((n, s, s), np.float32),
            np.zeros(n, bool),
            np.zeros((n, nv, dimension)) if loops else None,
            np.zeros((n, nv, dimension)) if loops else None,
        )

    @staticmethod
    def frame_bytes(nq: int, nv: int, dimension: int, loops: bool) -> int:
        """Bytes stored per frame."""
        return 8 * (2 * nq + 4 * nv + (2 * nv * dimension if loops else 0)) + 8 * 9 * dimension**2

    def reset(self, start: int) -> None:
        """Reuse the storage for the frames from ``start`` on."""
        self.start = start
        self.q[:] = np.nan
        self.linked[:] = False


def smoother_gain(cov: np.ndarray, cross: np.ndarray, predicted: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """The gain G = C (P⁻)⁻¹ and the conditional covariance Σ = P − G Cᵀ of a frame with covariance
    ``cov`` P, cross-covariance ``cross`` C with the next frame and that frame's prediction
    covariance ``predicted`` P⁻: with P⁻ = L Lᵀ and W = L⁻¹ Cᵀ, Σ = P − WᵀW and Gᵀ = L⁻ᵀ W."""
    chol = cholesky(predicted)
    W = solve_lower(chol, cross.T)
    return solve_lower(chol, W, transpose=True).T, cov - W.T @ W


def tangent_std(basis: np.ndarray | None, cov: np.ndarray) -> np.ndarray:
    """Standard deviations (nv,) of δq = B η for η ~ N(0, cov[:d, :d]) [rad or m]; ``basis``
    None is the identity (no loops)."""
    if basis is None:
        return np.sqrt(np.maximum(np.diag(cov)[: len(cov) // 3], 0.0))
    d = basis.shape[1]
    return np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", basis, cov[:d, :d], basis), 0.0))


Later = tuple[np.ndarray, np.ndarray, np.ndarray] | None  # smoothed (q, rates, cov) of the next frame


def smooth_track(track: ForwardTrack, space: Retraction, q: np.ndarray, std: np.ndarray,
                 rows: int, later: Later = None) -> Later:
    """Backward pass over the first ``rows`` rows of ``track``: writes the smoothed configurations
    into ``q`` (rows, nq) and the tangent standard deviations into ``std`` (rows, nv); ``later`` is
    the smoothed frame after the last row (None: none). Returns the smoothed first row, the
    ``later`` of the rows before."""
    d = track.gain.shape[1] // 3
    loops, model = track.basis is not None, space.model
    for r in range(rows - 1, -1, -1):
        if not np.isfinite(track.q[r, 0]):
            later = None
            continue
        cov = track.conditional[r].astype(float)
        if track.linked[r] and later is not None:
            q_next, rates_next, cov_next = later
            step = pin.difference(model, track.q_next[r], q_next)
            rate_step = rates_next - track.rates_next[r]
            if loops:  # in the prediction's local basis
                basis_next = track.basis_next[r]
                step, rate_step = step @ basis_next, rate_step @ basis_next
            gain = track.gain[r].astype(float)
            correction = gain @ np.concatenate([step, rate_step.ravel()])
            if loops:
                basis = track.basis[r]
                q[r] = space.retract(track.q[r], basis @ correction[:d])[0]
                rates = track.rates[r] + correction[d:].reshape(2, d) @ basis.T
            else:
                q[r] = space.retract(track.q[r], correction[:d])[0]
                rates = track.rates[r] + correction[d:].reshape(2, d)
            cov += gain @ cov_next @ gain.T
        else:
            q[r], rates = track.q[r], track.rates[r]
        std[r] = tangent_std(track.basis[r] if loops else None, cov)
        later = (q[r], rates, cov)
    return later


def extend_backwards(q: np.ndarray, std: np.ndarray, fallback: np.ndarray,
                     fallback_std: np.ndarray, space: Retraction) -> None:
    """Fill, in place, the frames just before each start of the filter (where the backward pass has
    nothing and ``fallback``, the Gauss–Newton solution, has a value): the straight line through
    the first three smoothed frames after them (their mean rate; a parabola's curvature,
    extrapolated, would amplify their noise), extended backwards, with the fallback's standard
    deviations. Frames with fewer than three smoothed frames after them keep the fallback."""
    n = len(q)
    missing = ~np.isfinite(q[:, 0]) & np.isfinite(fallback[:, 0])
    k = n - 1
    while k >= 0:
        if not missing[k]:
            k -= 1
            continue
        first = k + 1  # the start of the filter's run after these frames
        run = np.isfinite(q[first : first + 3, 0]) if first + 3 <= n else np.zeros(0, bool)
        if len(run) == 3 and run.all():
            nu = 0.5 * pin.difference(space.model, q[first], q[first + 2])
        while k >= 0 and missing[k]:
            t = float(k - first)
            if len(run) == 3 and run.all():
                q[k] = space.retract(q[first], nu * t)[0]
            else:
                q[k] = fallback[k]
            std[k] = fallback_std[k]
            k -= 1
