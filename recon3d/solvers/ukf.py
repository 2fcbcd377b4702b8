"""Unscented Kalman filter on the model's configuration Lie group (the paper's eq. 12–14) with the
constant-acceleration motion model of ``motion.py``: ``predict`` / ``update(z)`` of one frame, the
start from three per-frame Gauss–Newton solutions, and ``OnlineFilter``, one frame in, one belief
out. The offline ``ukf`` (``filtering.py``) is the same loop over a trial.

The uncertainty lives in local coordinates x = (η, η_ν, η_α) ∈ R^{3d}:

    q = q̂ ⊕ Bη,   ν = ν̂ + Bη_ν,   α = α̂ + Bη_α,

with ⊕ the retraction of ``manifold.LoopManifold`` and B (nv, d) an orthonormal basis of the tangent
directions the loop closures allow (the identity without loops, d = nv).

Measurement: the visible markers' positions [m], marker j with standard deviation σ/√w_j per
coordinate (w_j its map weight), and the coordinate tasks' values; missing markers drop their rows,
so a gap only widens the covariance.

The prediction is linear in the local coordinates except where ``pin.integrate`` curves (the free
flyer, spherical joints, every coordinate with loops): the linear rows get exact moments, and sigma
points are drawn only for the 2c curved coordinates the next configuration depends on (4c + 1
points), mapped with ``pin.integrate`` and averaged with the iterated mean. The markers depend on q
only, so the update draws 2d + 1 configurations from the q block alone, one forward kinematics
each (``Kinematics.marker_positions_at``); their statistical linearisation gives the
state–measurement cross-covariance.

No settling period: the filter starts from the parabola through the last three Gauss–Newton frames,
with its covariance from their σ²(JᵀWJ)⁻¹, and while a prediction is too wide for one linearisation
the frame's Gauss–Newton solution is the measurement. An innovation too unlikely under the filter,
or a gap without any measurement longer than ``RESTART_GAP_SECONDS``, restarts it.
"""

from __future__ import annotations

import copy
import math
from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
import pinocchio as pin

from ..exceptions import InputError, TrialError, number
from ..kinematics import Kinematics, span
from ..manifold import LoopManifold, loop_dimension, tangent_covariance
from ..status import FrameStatus
from ..uncertainty import check_noise_options, frame_covariance
from .blas import one_blas_thread
from .gauss_newton import CONVERGED, FrameTracker, GNSettings
from .motion import (
    DENSE_TRANSITION,
    UNIFORM_STEP,
    parabola,
    plus_minus,
    process_covariance,
    rate_scale,
    transition_rows,
    whole_steps,
)
from .robust import OUTLIER_SIGMA, Outlier, RobustSettings
from .unscented import (
    POINT_WEIGHT,
    SPREAD,
    RowNoise,
    chi2_quantile,
    cholesky,
    kalman,
    manifold_mean,
    sigma_point_update,
    solve_lower,
)

if TYPE_CHECKING:
    from ..api import Model

# An innovation less likely than this under the filter restarts it from the Gauss–Newton fit.
RESTART_PROBABILITY = 1e-6
# Largest second-order term of the markers across the update's sigma points, |½(z₊ + z₋) − z₀|² in
# units of their noise variance, for which one unscented linearisation is trusted.
CURVATURE_LIMIT = 1.0
# Without any measurement for longer than this [s] the filter stops and starts again afresh.
RESTART_GAP_SECONDS = 0.5
# One frame of the rates (ν, α) (2, nv): the step of q, and the next rates.
_DRIFT = np.array([1.0, 0.5])
_RATES = np.array([[1.0, 1.0], [0.0, 1.0]])


@dataclass
class Estimate:
    """The filter's belief at one frame: mean configuration ``q`` (nq,), rates (2, nv) = (ν, α) in its
    tangent space, local basis (nv, d) and covariance (3d, 3d) of the local coordinates."""

    q: np.ndarray
    rates: np.ndarray
    basis: np.ndarray
    cov: np.ndarray


@dataclass
class GNFrame:
    """A frame's Gauss–Newton solution: ``q`` (nq,), the ``visible`` (m,) markers it used (visible
    and not left out), their residual norms [m] (m,), and its covariance σ²(JᵀWJ)⁻¹ (nv, nv) once
    computed."""

    q: np.ndarray
    visible: np.ndarray
    residuals: np.ndarray
    cov: np.ndarray | None = None


class ManifoldUKF:
    """The filter's algebra for one model and noise model: start, predict, update.

    Args:
        kin: kinematics of the model and marker map.
        weights: marker weights (m,); marker j has noise σ/√w_j.
        rate: sampling rate [Hz].
        marker_noise: σ [m] of a unit-weight marker.
        dimension: d = nv − rank Φ_q.
        outlier_sigma: K of the per-marker innovation gate (χ²(3) > K² stays out of the update);
            None: every sample enters.
    """

    def __init__(self, kin: Kinematics, weights: np.ndarray, rate: float, marker_noise: float,
                 dimension: int, outlier_sigma: float | None = OUTLIER_SIGMA) -> None:
        self.kin = kin
        self.model = kin.model
        self._nv = kin.nv
        self.space = LoopManifold(kin, dimension, GNSettings().constraint_tolerance)
        self.d = dimension
        self.dt = 1.0 / rate
        self.restart_gap = RESTART_GAP_SECONDS * rate  # [frames]
        self.weights = np.asarray(weights, dtype=float)
        self.sigma = marker_noise
        self.gate = chi2_quantile(RESTART_PROBABILITY, np.maximum(3 * np.arange(kin.n_markers + 1), 1))
        self._variance = marker_noise**2 / np.where(self.weights > 0, self.weights, 1.0)
        self._identity = np.eye(dimension)
        # per measurement row, coordinate-major (x of every marker, then y, then z)
        self._precision_rows = 1.0 / np.tile(self._variance, 3)
        self._complete_noise = RowNoise.of(self._precision_rows)  # a frame with every marker
        # its rows' precisions summed per marker by a product: |ν_i|² / σ_i² = (ν ∘ ν) @ this
        m = kin.n_markers
        self._marker_sums = np.zeros((3 * m, m))
        self._marker_sums[np.arange(3 * m), np.tile(np.arange(m), 3)] = self._precision_rows
        self.gate_threshold = None if outlier_sigma is None else outlier_sigma**2
        self.max_gated = max(2, kin.n_markers // 4)
        # Local q coordinates the motion moves nonlinearly (all of them on loops) and the weights of
        # the prediction's 4c + 1 sigma points.
        self.curved = np.arange(dimension) if self.space.loops else self.kin.curved_v
        c, curved = len(self.curved), self.curved
        self._curved_index = span(curved)  # (a slice for the free flyer's first six: views)
        # T (2c, 3d): local coordinates → y = (η_c, η_ν,c + ½η_α,c), what the curved rows depend on
        self._curved_rows = np.zeros((2 * c, 3 * dimension))
        self._curved_rows[np.arange(c), curved] = 1.0
        self._curved_rows[c + np.arange(c), dimension + curved] = 1.0
        self._curved_rows[c + np.arange(c), 2 * dimension + curved] = 0.5
        self._curved_columns = np.ascontiguousarray(self._curved_rows.T)  # Tᵀ
        # Fᵀ (3d, 3d) without rotation for products from the right, on small models (``motion``)
        self._transition_columns = (np.ascontiguousarray(transition_rows(np.eye(3 * dimension)).T)
                                    if dimension <= DENSE_TRANSITION and not self.space.loops
                                    else None)
        self._moves_q = [bool(i % (2 * c) < c) for i in range(4 * c)]  # (with loops) which points move q
        self._update_steps = np.vstack([np.zeros(dimension), plus_minus(SPREAD * np.eye(dimension))])
        self._update_weights = np.r_[1.0 - 2.0 * dimension * POINT_WEIGHT,
                                     np.full(2 * dimension, POINT_WEIGHT)]
        self._mean_weights = np.r_[1.0 - 2.0 * c / 3.0, np.full(4 * c, POINT_WEIGHT)]
        # The points' Lie-group arithmetic, batched: without loops on the curved joints alone (the
        # others move linearly, alike at every point), with loops on the whole configuration.
        loops = self.space.loops
        self._point_model = self.model if loops else kin.copies(1, curved=True)
        self._point_copies = kin.copies(4 * c + 1, curved=not loops) if c else None
        self._point_steps = np.vstack([np.zeros(2 * c), plus_minus(SPREAD * np.eye(2 * c))])
        self._curved_q = span(kin.curved_q)  # (without loops: the points' configuration)

    def _spread_along(self, basis: np.ndarray) -> np.ndarray:
        """[[A, 0], [0, A]] (2c, 2 nv), A = SPREAD × the curved columns of ``basis``, transposed: the
        map from y = (η_c, η_ν,c + ½η_α,c) to the q step and the drift's step of a sigma point."""
        c, nv = len(self.curved), self.kin.nv
        out = np.zeros((2 * c, 2 * nv))
        out[:c, :nv] = out[c:, nv:] = SPREAD * basis[:, self.curved].T
        return out

    def frame_covariance(self, gn: GNFrame, basis: np.ndarray) -> np.ndarray:
        """Gauss–Newton covariance of a frame in local coordinates (d, d)."""
        if gn.cov is None:
            gn.cov = frame_covariance(self.kin, gn.q, gn.visible, self.weights, self.sigma, self.d)
        return gn.cov if basis is self.space.identity else basis.T @ gn.cov @ basis

    def start(self, frames: list[GNFrame], steps: tuple[float, float] = (1.0, 1.0)) -> Estimate:
        """Belief at the newest of three Gauss–Newton frames (oldest first, ``steps`` frames apart):
        the parabola through them (configuration, rates) and its covariance from their σ²(JᵀWJ)⁻¹."""
        q0, ev = self.space.project(frames[-1].q)
        basis = self.space.basis(ev)
        P = parabola(steps)
        values = np.array([pin.difference(self.model, q0, f.q) for f in frames])
        rates = (P[1:] @ values) @ basis @ basis.T
        cov = sum(
            np.kron(np.outer(P[:, j], P[:, j]), self.frame_covariance(frames[j], basis))
            for j in range(3)
        )
        return Estimate(q0, rates, basis, cov)

    def predict(self, est: Estimate, process: np.ndarray, steps: float = 1.0
                ) -> tuple[Estimate, np.ndarray, np.ndarray | None]:
        """Unscented prediction ``steps`` frames ahead; returns it, the cross-covariance (3d, 3d)
        of this frame's and the next frame's local coordinates, and the curved rows' statistical
        linearisation η⁺_c ≈ A y + const, A (c, 2c) for y = (η_c, r η_ν,c + ½r² η_α,c) (None
        without curved coordinates). ``process``: one frame's Cov(w)."""
        if abs(steps - 1.0) < UNIFORM_STEP:
            return self._predict_frame(est, process)
        r, scale = rate_scale(steps, self.d)
        outer = np.outer(scale, scale)
        pred, cross, gain = self._predict_frame(
            Estimate(est.q, est.rates * r, est.basis, est.cov * outer), process * steps**5
        )
        # (A holds for any step: T_r = T S and the curved columns are unscaled)
        return (Estimate(pred.q, pred.rates / r, pred.basis, pred.cov / outer), cross / outer,
                gain)

    def _predict_frame(self, est: Estimate, process: np.ndarray
                       ) -> tuple[Estimate, np.ndarray, np.ndarray | None]:
        """One frame of prediction.

        The motion is linear in the local coordinates x = (η, η_ν, η_α) except where ``pin.integrate``
        curves (the free flyer's SE(3), spherical joints, every coordinate with loops): those
        coordinates of η⁺ depend on x only through y = (η_c, η_ν,c + ½η_α,c) of the ``curved`` ones.
        Sigma points are drawn for y (4c + 1 of them), each carried to the whole state by its
        conditional mean x = P Tᵀ (T P Tᵀ)⁻¹ y, mapped with ``pin.integrate`` and averaged on the
        manifold; every linear row of x⁺ = F x gets its exact moments, its covariance with the curved
        rows through the points."""
        space, P, curved = self.space, est.cov, self._curved_index
        drift = _DRIFT @ est.rates  # ν + ½α: the step of q
        c = len(self.curved)
        if c:
            TP = self._curved_rows @ P  # T P (2c, 3d)
            chol = cholesky(TP @ self._curved_columns)  # L, T P Tᵀ = L Lᵀ
            if space.loops:
                # the outer points' steps, one row each: T X = SPREAD [L, −L] (first the + points),
                # as [the step of q | the drift's step] in tangent coordinates (only the first c
                # columns of L move q); one projection per point (after both steps)
                steps = plus_minus(chol.T @ self._spread_along(est.basis))  # (4c, 2 nv)
                nv, move, q = self._nv, space.move, est.q
                drifts = steps[:, nv:] + drift
                points = np.array([move(q, drift)] + [
                    move(pin.integrate(self.model, q, step), shifted) if moving else move(q, shifted)
                    for moving, step, shifted in zip(self._moves_q, steps[:, :nv], drifts,
                                                     strict=True)])
            else:
                # the same steps on the curved joints alone (the basis is the identity): the q
                # step and the drift's step of point i are SPREAD Lᵀ[i] split in halves
                steps = self._point_steps @ chol.T  # (4c + 1, 2c): 0, then SPREAD Lᵀ, −SPREAD Lᵀ
                copies = self._point_copies
                start = np.empty((4 * c + 1, copies.nq // (4 * c + 1)))
                start[:] = est.q[self._curved_q]
                moved = pin.integrate(copies, start.ravel(), steps[:, :c].ravel())
                points = pin.integrate(copies, moved, (steps[:, c:] + drift[curved]).ravel()
                                       ).reshape(start.shape)
            mean, dev = manifold_mean(self._point_copies, self._point_model, points,
                                      self._mean_weights)
            if not space.loops:
                mean_c, mean = mean, space.move(est.q, drift)
                mean[self._curved_q] = mean_c
        else:
            mean = space.move(est.q, drift)
        mean, ev = space.project(mean)
        basis = space.basis(ev, est.basis)
        rates = _RATES @ est.rates  # (ν + α, α)
        rotation = None
        if space.loops:
            rotation = basis.T @ est.basis  # the old local rate coordinates in the new basis
            rates = rates @ basis @ basis.T
        FP = transition_rows(P, rotation)
        dense = self._transition_columns
        cov = FP @ dense if dense is not None else transition_rows(FP.T, rotation)
        cross = FP.T  # Cov(x_k, x_k+1) = P Fᵀ
        if c:
            local = dev @ basis[:, curved] if space.loops else dev
            # Deviations about the central point keep the covariance positive (its weight is < 0).
            Dq = local[1:] - local[0]  # (4c, c)
            # Cov(η⁺_c, x_k) = Σ w Dq_i X_iᵀ with X = SPREAD [Gᵀ, −Gᵀ], G = L⁻¹ T P the state per
            # unit of whitened y: a difference of halves, Dwᵀ G = A T P with A = Dwᵀ L⁻¹
            Dw = (POINT_WEIGHT * SPREAD) * (Dq[: 2 * c] - Dq[2 * c :])
            gain = solve_lower(chol, Dw, transpose=True).T  # A (c, 2c)
            with_previous = gain @ TP  # (c, 3d)
            block = (with_previous @ dense if dense is not None
                     else transition_rows(with_previous.T, rotation).T)  # (F Cov(x_k, η⁺_c))ᵀ
            block[:, curved] = POINT_WEIGHT * Dq.T @ Dq
            cov[curved] = block
            cov[:, curved] = block.T
            cross[:, curved] = with_previous.T
        cov += process
        return Estimate(mean, rates, basis, cov), cross, gain if c else None

    def _corrected(self, pred: Estimate, correction: np.ndarray, cov: np.ndarray) -> Estimate:
        """The prediction moved by a local ``correction`` (3d,), with covariance ``cov``."""
        d, space = self.d, self.space
        if not space.loops:  # the basis is the identity
            q = space.move(pred.q, correction[:d])
            rates = pred.rates + correction[d:].reshape(2, d)
            return Estimate(q, rates, pred.basis, 0.5 * (cov + cov.T))
        q, ev = space.retract(pred.q, pred.basis @ correction[:d])
        basis = space.basis(ev, pred.basis)
        rates = pred.rates + correction[d:].reshape(2, d) @ pred.basis.T
        return Estimate(q, rates @ basis @ basis.T, basis, 0.5 * (cov + cov.T))

    def update(self, pred: Estimate, z: np.ndarray, visible: np.ndarray, gn: GNFrame | None
               ) -> tuple[Estimate, float, int, float, list[tuple[int, float, float]]]:
        """Unscented update with the ``visible`` markers of ``z`` (m, 3) [m]. Returns the estimate,
        NIS, its degrees of freedom (measurement rows), the innovation log-likelihood and the
        markers the innovation gate kept out (marker, innovation [m], its normalised size
        √(νᵀS⁻¹ν)).

        Where the markers' second-order term across the sigma points exceeds their noise (a
        prediction too wide for one linearisation), the frame's Gauss–Newton solution ``gn`` is the
        measurement instead (``gn_update``)."""
        d, space, P = self.d, self.space, pred.cov
        chol = cholesky(P[:d, :d])
        # the points' tangent steps, one row each: 0, then ±SPREAD Lᵀ
        steps = self._update_steps @ (chol.T if not space.loops else chol.T @ pred.basis.T)
        # measurement rows coordinate-major: x of every visible marker, then y, then z
        Z = space.markers_at(pred.q, steps).transpose(0, 2, 1)
        if visible.all():  # the common case: no copies
            Z, measured, precision = Z.reshape(2 * d + 1, -1), z.T.ravel(), self._precision_rows
        else:
            Z, measured = Z[:, :, visible].reshape(2 * d + 1, -1), z.T[:, visible].ravel()
            precision = self._precision_rows.reshape(3, -1)[:, visible].ravel()
        if self.kin.n_tasks:  # coordinate tasks: q of 1-dof joints measured with variance σ²/w
            q_index, values, weights = self.kin.task_targets
            Z = np.hstack([Z, pred.q[q_index] + steps[:, self.kin.task_v]])
            precision = np.r_[precision, weights / self.sigma**2]
            measured = np.r_[measured, values]
        dZ = Z[1:] - Z[0]
        if gn is not None:
            second = dZ[:d] + dZ[d:]  # twice the second-order term along each sigma axis
            second *= second
            if (second @ precision).max() > 4.0 * CURVATURE_LIMIT:
                return (*self.gn_update(pred, gn), [])
        innovation = measured - self._update_weights @ Z  # (the points' weighted mean)
        gated: list[tuple[int, float, float]] = []
        if self.gate_threshold is not None:
            keep, gated = self._gate(dZ, innovation, precision, visible)
            if keep is not None:
                dZ, innovation, precision = dZ[:, keep], innovation[keep], precision[keep]
        # (a complete frame's rows, none added or gated: the noise kept for them)
        noise = self._complete_noise if precision is self._precision_rows else RowNoise.of(precision)
        correction, cov, nis, log_det = sigma_point_update(P, chol, dZ, innovation, noise)
        rows = len(innovation)
        log_likelihood = -0.5 * (nis + log_det + rows * math.log(2 * math.pi))
        return self._corrected(pred, correction, cov), nis, rows, log_likelihood, gated

    def _gate(self, deviations: np.ndarray, innovation: np.ndarray, precision: np.ndarray,
              visible: np.ndarray) -> tuple[np.ndarray | None, list[tuple[int, float, float]]]:
        """Innovation gate per marker of the ``visible`` (m,) ones: χ² of its 3-D innovation ν_i
        against its block S_ii = w ΔZ_iᵀ ΔZ_i + σ_i² I of the predicted innovation covariance
        (``deviations`` ΔZ (2d, rows) of the sigma points, rows coordinate-major, ``precision``
        1/σ² of each row). Returns the measurement rows to keep (None to keep all: none above K²,
        or more than ``max_gated`` markers above it, when the frame as a whole is implausible and
        the restart test decides) and the markers kept out."""
        m = int(np.count_nonzero(visible))  # the marker rows come first; task rows are never gated
        # S_ii ⪰ σ_i² I, so χ² ≤ |ν_i|² / σ_i²: nothing to gate when that bound is below K²
        nu = innovation[: 3 * m].reshape(3, m)
        if precision is self._precision_rows:  # a complete frame: one product with its rows' sums
            bound = innovation * innovation @ self._marker_sums
        else:
            bound = (nu * nu * precision[: 3 * m].reshape(3, m)).sum(axis=0)
        if bound.max() <= self.gate_threshold:
            return None, []
        variance = self._variance[visible]
        markers = np.flatnonzero(visible)
        D = deviations[:, : 3 * m].reshape(-1, 3, m)
        blocks = POINT_WEIGHT * np.einsum("pai,pbi->iab", D, D)
        blocks[:, np.arange(3), np.arange(3)] += variance[:, None]
        t = np.einsum("ji,ij->i", nu, np.linalg.solve(blocks, nu.T[:, :, None])[:, :, 0])
        out = t > self.gate_threshold
        if not out.any() or out.sum() > self.max_gated:
            return None, []
        gated = [(int(markers[i]), float(np.linalg.norm(nu[:, i])), float(np.sqrt(t[i])))
                 for i in np.flatnonzero(out)]
        return np.r_[np.tile(~out, 3), np.ones(len(innovation) - 3 * m, dtype=bool)], gated

    def gn_update(self, pred: Estimate, gn: GNFrame) -> tuple[Estimate, float, int, float]:
        """Update with a frame's Gauss–Newton solution as a measurement of q with covariance
        σ²(JᵀWJ)⁻¹: to first order the same information as its markers (their likelihood factors
        into this one and the fit's residuals, which the NIS and the log-likelihood include), but
        linearised where the frame's markers put q rather than across a wide prediction."""
        d = self.d
        gn_cov = self.frame_covariance(gn, pred.basis)
        innovation = pin.difference(self.model, pred.q, gn.q) @ pred.basis
        correction, cov, nis, log_det = kalman(pred.cov, self._identity, innovation,
                                               pred.cov[:d, :d] + gn_cov)
        variance = self._variance[gn.visible]
        residual_chi2 = float(np.sum(gn.residuals[gn.visible] ** 2 / variance))
        rows = 3 * int(gn.visible.sum())
        log_det_gn = float(np.linalg.slogdet(gn_cov)[1])
        log_likelihood = -0.5 * (
            nis
            + log_det
            + residual_chi2
            + 3.0 * np.log(variance).sum()
            - log_det_gn
            + rows * math.log(2 * math.pi)
        )
        return self._corrected(pred, correction, cov), nis + residual_chi2, rows, log_likelihood


class Link(NamedTuple):
    """What a prediction step leaves for the smoother: the previous estimate, the prediction, the
    cross-covariance of their local coordinates and the curved rows' linearisation A (c, 2c)
    (``ManifoldUKF.predict``; None without curved coordinates)."""

    previous: Estimate
    prediction: Estimate
    cross: np.ndarray
    curved: np.ndarray | None = None


class Step(NamedTuple):
    """One frame of the forward filter: the estimate (None before a start), how it was obtained,
    the NIS and its degrees of freedom (NaN, 0 without an update), the link to the previous frame
    (None at a start), and the samples the innovation gate kept out."""

    estimate: Estimate | None
    status: FrameStatus
    nis: float
    nis_dof: int
    link: Link | None
    restarted: bool
    outliers: tuple[Outlier, ...] = ()


class ForwardFilter:
    """The filter's state from frame to frame: the current estimate, the last three Gauss–Newton
    frames to start from, the gap since the last measurement, the innovation log-likelihood."""

    def __init__(self, ukf: ManifoldUKF, jerk_density: float) -> None:
        self.ukf = ukf
        self.process = process_covariance(jerk_density, ukf.dt, ukf.d)
        self.estimate: Estimate | None = None
        self.recent: deque[tuple[GNFrame | None, float]] = deque(maxlen=3)
        self.gap = 0.0  # frames since the last measurement
        self.dropped = False  # the estimate was dropped after a gap: the next start is a restart
        self.log_likelihood = 0.0

    def checkpoint(self) -> ForwardFilter:
        """A copy of the state from which ``step`` continues exactly as this filter would (the
        estimates are never changed in place, so they are shared)."""
        other = copy.copy(self)
        other.recent = self.recent.copy()
        return other

    def _start(self) -> Estimate | None:
        """An estimate from the last three frames if Gauss–Newton solved them all, else None."""
        if len(self.recent) < 3 or any(gn is None for gn, _ in self.recent):
            return None
        frames = [gn for gn, _ in self.recent]
        return self.ukf.start(frames, (self.recent[1][1], self.recent[2][1]))

    def step(self, z: np.ndarray, visible: np.ndarray, gn: GNFrame | None,
             steps: float = 1.0, frame: int = 0) -> Step:
        """Filter one frame: markers ``z`` (m, 3) [m] with their ``visible`` mask, the frame's
        Gauss–Newton solution (None where it failed), ``steps`` frames after the previous one;
        ``frame`` is its index (for the outliers' record)."""
        ukf = self.ukf
        self.recent.append((gn, steps))
        nan = math.nan
        # (in frames, to the steps' own tolerance: a gap of exactly RESTART_GAP_SECONDS is kept)
        if self.estimate is not None and self.gap + steps > ukf.restart_gap + UNIFORM_STEP:
            self.estimate, self.dropped = None, True  # too long without a measurement: start afresh
        if self.estimate is None:
            self.estimate = self._start()
            self.gap = 0.0
            if self.estimate is None:
                return Step(None, FrameStatus.NOT_STARTED, nan, 0, None, False)
            restarted, self.dropped = self.dropped, False
            return Step(self.estimate, FrameStatus.CONVERGED, nan, 0, None, restarted)
        previous = self.estimate
        pred, cross, curved = ukf.predict(previous, self.process, steps)
        new, nis, rows, outliers, status = pred, nan, 0, (), FrameStatus.PREDICTED
        if visible.any():
            new, nis, rows, log_likelihood, gated = ukf.update(pred, z, visible, gn)
            self.log_likelihood += log_likelihood
            if nis > ukf.gate[rows // 3] and (restart := self._start()) is not None:
                self.estimate, self.gap = restart, 0.0  # the restart replaces this update
                return Step(restart, FrameStatus.CONVERGED, nan, 0, None, True)
            outliers = tuple(Outlier(frame, *g, "filter") for g in gated) if gated else ()
            self.gap, status = 0.0, FrameStatus.CONVERGED
        else:
            self.gap += steps
        self.estimate = new
        return Step(new, status, nis, rows, Link(previous, pred, cross, curved), False, outliers)


class Belief(NamedTuple):
    """The online filter's answer for one frame.

    Attributes:
        q: configuration (nq,) [rad, m; the root in the world frame]; the frame's Gauss–Newton
            solution while the filter has no estimate, NaN when there is none either.
        covariance: covariance (nv, nv) of its tangent increment [rad² or m²] (a free-flyer
            root's in its own local frame, as ``pin.integrate`` applies it; NaN when q is NaN).
        nis: normalised innovation squared of the frame's markers (NaN without an update).
        nis_dof: its expected value: the number of measurement rows (0 without an update).
        status: CONVERGED (the filter's update with this frame's markers, or its Gauss–Newton
            solution while the filter has no estimate: then ``nis`` is NaN), PREDICTED (the
            filter's prediction: no marker in this frame), NOT_STARTED (no pose at all); the same
            as an offline ``ukf`` fit's.
        restarted: the filter started again at this frame.
        outliers: the marker samples the innovation gate kept out of this update.
    """

    q: np.ndarray
    covariance: np.ndarray
    nis: float
    nis_dof: int
    status: FrameStatus
    restarted: bool = False
    outliers: tuple[Outlier, ...] = ()

    @property
    def std(self) -> np.ndarray:
        """Standard deviations (nv,) [rad or m] of the tangent coordinates."""
        return np.sqrt(np.maximum(np.diag(self.covariance), 0.0))


class OnlineFilter:
    """One frame in, one pose out: Gauss–Newton on each frame, the unscented filter on top.

    Args:
        model: from ``recon3d.load_model``.
        rate: sampling rate [Hz].
        marker_noise: σ [m] of a unit-weight marker.
        process_noise: white-jerk spectral density s [(rad or m)²/s⁵] (``Fit.report['process_noise']``
            of an offline fit of similar motion gives one).
        settings: Gauss–Newton options.
        robust: outliers and label swaps (``robust.RobustSettings``; on by default): Gauss–Newton
            leaves samples out and undoes swaps, the filter measures what it kept and gates each
            marker's innovation. Gauss–Newton's gate pools its σ over the frames solved so far,
            as in an offline fit that estimates the noise (``RobustSettings(marker_noise=σ)`` fixes
            it, as an offline fit given ``marker_noise`` does).

    ``step(z)`` takes the frame's markers (m, 3) [m] in the map's order, NaN = missing. The filter
    starts by itself once three consecutive frames are solved, restarts after an implausible
    innovation or a gap of more than ``RESTART_GAP_SECONDS`` without any marker, and uses no future
    frame.
    """

    def __init__(self, model: Model | Kinematics, rate: float, *, marker_noise: float,
                 process_noise: float, settings: GNSettings | None = None,
                 robust: RobustSettings | None = None) -> None:
        self.kin = model.kinematics if hasattr(model, "kinematics") else model
        if not isinstance(self.kin, Kinematics):
            raise InputError(f"model: expected a recon3d.Model (from recon3d.load_model), got "
                             f"{type(model).__name__}", "model")
        self.rate = number("rate", rate, positive=True)
        self.marker_noise = number("marker_noise", marker_noise, positive=True)
        self.process_noise = number("process_noise", process_noise, positive=True)
        check_noise_options(self.marker_noise, self.process_noise, ("marker_noise", "process_noise"))
        self.weights = self.kin.marker_map.weights
        robust = robust or RobustSettings()
        self.tracker = FrameTracker(self.kin, self.weights, settings, robust)
        self.outlier_sigma = robust.outlier_sigma if robust.enabled else None
        self.frames = 0
        self._positive_weight = self.weights > 0
        self._forward: ForwardFilter | None = None
        self._time: float | None = None

    def _filter(self, q: np.ndarray) -> ForwardFilter:
        """The forward filter, made at the first solved frame (which fixes the loops' dimension d)."""
        if self._forward is None:
            ukf = ManifoldUKF(self.kin, self.weights, self.rate, self.marker_noise,
                              loop_dimension(self.kin, q), self.outlier_sigma)
            self._forward = ForwardFilter(ukf, self.process_noise)
        return self._forward

    def step(self, z: np.ndarray, time: float | None = None) -> Belief:
        """Filter one frame ``z`` (m, 3) [m], world frame, NaN = missing; ``time`` [s] for a step
        that is not 1/rate (dropped frames)."""
        try:
            z = np.asarray(z, dtype=float)
        except (TypeError, ValueError):
            raise TrialError(f"a frame must be numbers, ({self.kin.n_markers}, 3) marker positions "
                             f"[m], got {type(z).__name__}") from None
        if z.shape != (self.kin.n_markers, 3):
            raise TrialError(f"a frame must be ({self.kin.n_markers}, 3) marker positions, "
                             f"got shape {z.shape}")
        steps = 1.0
        if time is not None:
            time = number("time", time)
            if self._time is not None:
                steps = float(whole_steps((time - self._time) * self.rate))
                if not steps > 0:
                    raise TrialError(f"times must increase: {time:g} s after {self._time:g} s", "time")
            self._time = time
        return self._step(z, steps)

    @one_blas_thread
    def _step(self, z: np.ndarray, steps: float) -> Belief:
        k = self.frames
        self.frames += 1
        gate = self.tracker.gate
        before = len(gate.outliers) if gate else 0
        sol = self.tracker.step(z)
        if gate:  # measure what Gauss–Newton kept: its swaps undone, its left-out samples removed
            z = z.copy()
            for swap in gate.swaps_at(k):
                z[list(swap.markers)] = z[list(swap.markers[::-1])]
            z[[o.marker for o in gate.outliers[before:]]] = np.nan
        visible = np.all(np.isfinite(z), axis=1) & self._positive_weight
        gn = (GNFrame(sol.q, visible & np.isfinite(sol.residuals), sol.residuals)
              if sol.status == CONVERGED else None)
        if self._forward is None and gn is None:
            return _gn_belief(self.kin, None, self.marker_noise, self.weights)
        forward = self._filter(sol.q)
        result = forward.step(z, visible, gn, steps, k)
        if result.estimate is None:
            return _gn_belief(self.kin, gn, self.marker_noise, self.weights, forward.ukf)
        est, ukf = result.estimate, forward.ukf
        cov = tangent_covariance(est.basis if ukf.space.loops else None, est.cov[: ukf.d, : ukf.d])
        return Belief(est.q, cov, result.nis, result.nis_dof, result.status, result.restarted,
                      result.outliers)


def _gn_belief(kin: Kinematics, gn: GNFrame | None, sigma: float, weights: np.ndarray,
               ukf: ManifoldUKF | None = None) -> Belief:
    """A frame before the filter has started: its Gauss–Newton solution and covariance, or NaN."""
    if gn is None:
        nan = np.full((kin.nv, kin.nv), np.nan)
        return Belief(np.full(kin.nq, np.nan), nan, math.nan, 0, FrameStatus.NOT_STARTED)
    if ukf is not None:
        ukf.frame_covariance(gn, ukf.space.identity)
        cov = gn.cov
    else:
        cov = frame_covariance(kin, gn.q, gn.visible, weights, sigma)
    return Belief(gn.q, cov, math.nan, 0, FrameStatus.CONVERGED)
