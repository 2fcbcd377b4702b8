"""Unscented Kalman filter on the model's configuration Lie group (the paper's eq. 12–14), with a
constant-acceleration motion model, started from the Gauss–Newton fit and with noise levels taken
from the trial.

State of frame k: the configuration q (on Φ(q) = 0 for closed loops) and the rates ν = vΔt, α = aΔt²
[rad or m per frame, per frame²] in the tangent space at q (the paper's u and K, scaled by the frame
time Δt so that the three blocks of the covariance have similar sizes). The uncertainty lives in
local coordinates x = (η, η_ν, η_α) ∈ R^{3d}:

    q = q̂ ⊕ Bη,   ν = ν̂ + Bη_ν,   α = α̂ + Bη_α,

with q ⊕ δ = ``pin.integrate(q, δ)`` projected back onto Φ = 0 and B (nv, d) an orthonormal basis of
the tangent directions the loop closures allow (the identity without loops, d = nv).

Motion, u̇ = K and K̇ = 0 driven by a white jerk of spectral density s [(rad or m)²/s⁵]:

    q⁺ = q ⊕ (ν + ½α),   ν⁺ = ν + α,   α⁺ = α + w,   Cov(w) = s Δt⁵ JERK_COVARIANCE ⊗ I_d.

Measurement: the visible markers' positions [m], marker j with standard deviation σ/√w_j per
coordinate (w_j its map weight); missing markers drop their rows, so a gap only widens the
covariance.

Sigma points: a central point and ±√3 times each column of a Cholesky factor, covariances taken
about the central point. The prediction draws them for the part of the state the next configuration
depends on (4d + 1 points), maps them with ``pin.integrate`` and averages them with the iterated
mean through ``pin.difference``. The markers depend on q only, so the update draws 2d + 1
configurations from the q block alone, one kinematics evaluation each; they are the full state's
sigma points along the first d Cholesky columns, which gives the state–measurement cross-covariance.

No settling period: the filter starts from the parabola through three consecutive Gauss–Newton
frames, with its covariance from their σ²(JᵀWJ)⁻¹, and while a prediction is too wide for one
linearisation the frame's Gauss–Newton solution is the measurement. No hand tuning: σ comes from
the Gauss–Newton residuals, s maximises the innovation likelihood.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin
from scipy.linalg import cho_solve
from scipy.linalg.lapack import dpotrf, dtrtrs
from scipy.stats import chi2

from ..exceptions import Recon3dError
from ..kinematics import Evaluation, Kinematics
from ..uncertainty import estimate_marker_noise, frame_covariance, loop_dimension, null_space
from .blas import one_blas_thread
from .gauss_newton import CONVERGED, GNSettings, TrajectoryFit
from .robust import OUTLIER_SIGMA, Outlier
from .smoother import ForwardTrack, smooth_track, tangent_std

# Covariance of (q, vΔt, aΔt²) after one frame of white jerk with unit spectral density, per Δt⁵.
JERK_COVARIANCE = np.array([[1 / 20, 1 / 8, 1 / 6], [1 / 8, 1 / 3, 1 / 2], [1 / 6, 1 / 2, 1.0]])
# (q, ν, α) at frame k of the parabola through frames k, k+1, k+2, as a map of their three values.
PARABOLA = np.array([[1.0, 0.0, 0.0], [-1.5, 2.0, -0.5], [1.0, -2.0, 1.0]])
# Sigma points at ± SPREAD columns of the Cholesky factor, each of weight POINT_WEIGHT; the central
# point has 1 − n/3 (Julier's κ = 3 − n: the Gaussian's fourth moments along every axis, and points
# as close to the mean in 42 dimensions as in 3).
SPREAD = math.sqrt(3.0)
POINT_WEIGHT = 1.0 / 6.0
# An innovation less likely than this under the filter restarts it from the Gauss–Newton fit.
RESTART_PROBABILITY = 1e-6
# Largest second-order term of the markers across the update's sigma points, |½(z₊ + z₋) − z₀|² in
# units of their noise variance, for which one unscented linearisation is trusted.
CURVATURE_LIMIT = 1.0
# Iterated mean: stop when the step is below this fraction of the points' spread; what remains is of
# the order of the step times the spread (a Lie bracket), far below the statistical error.
MEAN_TOLERANCE = 1e-3
MEAN_ITERATIONS = 10
NEWTON_ITERATIONS = 10
# Process-noise search over log10 s: uphill in steps of a decade from LOG_JERK_START within
# LOG_JERK_RANGE, then one parabolic step through the best decade and its neighbours.
LOG_JERK_START = 3.0
LOG_JERK_RANGE = (-3.0, 9.0)
TUNING_FRAMES = 300  # frames used to choose s, in TUNING_WINDOWS windows spread over the trial
TUNING_WINDOWS = 3


@dataclass(frozen=True)
class FilterResult:
    """A filtered (``ukf``) or smoothed (``smooth``) trial.

    Attributes:
        q: configurations (n, nq); NaN rows before the filter could start.
        std: tangent-space standard deviations (n, nv) [rad or m] from the covariance.
        marker_noise_m: marker noise σ [m] of a unit-weight marker used.
        process_noise: white-jerk spectral density s [(rad or m)²/s⁵] used.
        noise_estimated: at least one of the two was taken from the trial (not given).
        nis: normalised innovation squared per frame (NaN where no measurement was used).
        nis_dof: its expected value per frame: the number of measurement rows.
        solve_seconds: wall time of the filter (noise estimation, process-noise search, forward and
            backward passes) [s].
        marker_noise_estimated: σ was estimated from the Gauss–Newton residuals.
        process_noise_estimated: s was chosen by maximising the innovation likelihood.
        restarts: frames where the filter restarted from the Gauss–Newton fit (inconsistent
            innovation).
        tuning_seconds: the part of ``solve_seconds`` spent choosing s [s].
        outliers: marker samples the innovation gate kept out of the update (``residual_m`` the
            innovation [m], ``residual_sigma`` its normalised size √(νᵀS⁻¹ν)).
        filtered: for ``smooth``, the forward pass's configurations (n, nq): the ``ukf`` estimate
            with the same noise values and gate decisions; None for ``ukf``.
    """

    q: np.ndarray
    std: np.ndarray
    marker_noise_m: float
    process_noise: float
    noise_estimated: bool
    nis: np.ndarray
    nis_dof: np.ndarray
    solve_seconds: float
    marker_noise_estimated: bool = False
    process_noise_estimated: bool = False
    restarts: tuple[int, ...] = ()
    tuning_seconds: float = 0.0
    outliers: tuple[Outlier, ...] = ()
    filtered: np.ndarray | None = None

    @property
    def nis_ratio(self) -> float:
        """Mean NIS over its expected value (1 for a consistent filter); NaN without measurements."""
        used = np.isfinite(self.nis)
        return float(self.nis[used].sum() / self.nis_dof[used].sum()) if used.any() else math.nan


class LoopManifold:
    """Configurations that close the model's loops (every configuration without loops).

    ``retract(q, δ)`` is ``pin.integrate`` followed by Newton steps on Φ with the minimum-norm update;
    ``basis`` gives the orthonormal basis (nv, d) of the tangent directions that keep Φ = 0, from the
    d smallest right singular vectors of Φ_q (rank-revealing: identically zero rows do not count).
    """

    def __init__(self, kin: Kinematics, dimension: int) -> None:
        self.kin = kin
        self.model = kin.model
        self.dimension = dimension
        self.loops = kin.n_phi > 0
        self.tolerance = GNSettings().constraint_tolerance
        self.identity = np.eye(kin.nv)
        # move(q, δ) → q ⊕ δ alone, the prediction's hot path: plain integrate without loops.
        self.move: Callable[[np.ndarray, np.ndarray], np.ndarray] = (
            self._move_on_loops if self.loops else functools.partial(pin.integrate, self.model)
        )

    def _move_on_loops(self, q: np.ndarray, delta: np.ndarray) -> np.ndarray:
        return self.retract(q, delta)[0]

    def project(self, q: np.ndarray) -> tuple[np.ndarray, Evaluation | None]:
        """The configuration on Φ = 0 near ``q`` and the kinematics there (None without loops)."""
        if not self.loops:
            return q, None
        rank = self.kin.nv - self.dimension
        for _ in range(NEWTON_ITERATIONS):
            ev = self.kin.evaluate(q)
            if np.max(np.abs(ev.phi)) <= self.tolerance:
                return q, ev
            U, s, Vt = np.linalg.svd(ev.phi_jacobian, full_matrices=False)
            q = pin.integrate(self.model, q, -Vt[:rank].T @ ((U[:, :rank].T @ ev.phi) / s[:rank]))
        return q, self.kin.evaluate(q)

    def retract(self, q: np.ndarray, delta: np.ndarray) -> tuple[np.ndarray, Evaluation | None]:
        """q ⊕ δ on the loops' manifold and the kinematics there (None without loops)."""
        return self.project(pin.integrate(self.model, q, delta))

    def markers_around(self, q: np.ndarray, deltas: np.ndarray) -> np.ndarray:
        """Model marker positions [m] at q and at q ⊕ δ for every column δ of ``deltas``: one
        kinematics evaluation per configuration (the projection's last one with loops),
        shape (1 + p, m, 3)."""
        if not self.loops:
            integrate, model = pin.integrate, self.model
            return self.kin.marker_positions_many([q] + [integrate(model, q, delta) for delta in deltas.T])
        evaluations = [self.project(q)[1]] + [self.retract(q, delta)[1] for delta in deltas.T]
        return np.array([ev.markers for ev in evaluations])

    def basis(self, ev: Evaluation | None, reference: np.ndarray | None = None) -> np.ndarray:
        """Local basis (nv, d) at the configuration of ``ev``, rotated to be closest to
        ``reference`` (so that local coordinates change smoothly from frame to frame)."""
        if ev is None:
            return self.identity
        N = null_space(ev.phi_jacobian, self.dimension)
        if reference is None:
            return N
        U, _, Vt = np.linalg.svd(N.T @ reference)
        return N @ U @ Vt


@dataclass
class Estimate:
    """The filter's belief at one frame: mean configuration ``q`` (nq,), rates (2, nv) = (ν, α) in its
    tangent space, local basis (nv, d) and covariance (3d, 3d) of the local coordinates."""

    q: np.ndarray
    rates: np.ndarray
    basis: np.ndarray
    cov: np.ndarray


@dataclass
class ForwardPass:
    """One forward run: per-frame estimates and diagnostics, and the innovation log-likelihood."""

    q: np.ndarray
    std: np.ndarray
    nis: np.ndarray
    nis_dof: np.ndarray
    log_likelihood: float = 0.0
    restarts: list[int] = field(default_factory=list)
    track: ForwardTrack | None = None
    outliers: list[Outlier] = field(default_factory=list)


def _cholesky(P: np.ndarray) -> np.ndarray:
    """Lower Cholesky factor of the symmetric part of P, with a growing diagonal jitter if needed.
    (LAPACK is called directly: the matrices are small and the call overhead is the cost.)"""
    P = 0.5 * (P + P.T)
    chol, info = dpotrf(P, lower=1)
    jitter = 1e-12 * max(float(np.trace(P)) / len(P), 1e-300)
    for _ in range(20):
        if info == 0:
            return chol
        chol, info = dpotrf(P + jitter * np.eye(len(P)), lower=1)
        jitter *= 10.0
    raise np.linalg.LinAlgError("covariance is not positive definite")


def _manifold_mean(
    model: pin.Model, points: list[np.ndarray], weights: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Weighted mean of configurations, iterated from the first point: q̄ ← q̄ ⊕ Σ w_i (q_i ⊖ q̄).
    Returns it and the points' tangent deviations from it (p, nv)."""
    mean = points[0]
    for _ in range(MEAN_ITERATIONS):
        dev = np.array([pin.difference(model, mean, p) for p in points])
        step = weights @ dev
        mean = pin.integrate(model, mean, step)
        dev -= step
        if np.max(np.abs(step)) <= MEAN_TOLERANCE * np.max(np.abs(dev)):
            break
    return mean, dev


def _step_rows(M: np.ndarray) -> np.ndarray:
    """T M with T = [[I, 0, 0], [0, I, ½I]]: local coordinates (η, η_ν, η_α) → the frame's step
    (η, η_ν + ½η_α), applied to the three row blocks of M."""
    d = len(M) // 3
    return np.vstack([M[:d], M[d : 2 * d] + 0.5 * M[2 * d :]])


def _rate_rows(M: np.ndarray) -> np.ndarray:
    """A M with A = [[0, I, I], [0, 0, I]]: local coordinates → the next frame's rates (ν + α, α)."""
    d = len(M) // 3
    return np.vstack([M[d : 2 * d] + M[2 * d :], M[2 * d :]])


def _kalman(
    cov: np.ndarray, cross: np.ndarray, innovation: np.ndarray, S: np.ndarray
) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Kalman correction of local coordinates with covariance ``cov``: state–measurement cross
    covariance ``cross``, innovation and its covariance ``S``. Returns the correction, the corrected
    covariance, the normalised innovation squared and log det S."""
    chol = _cholesky(S)
    W = dtrtrs(chol, np.column_stack([cross.T, innovation]), lower=1)[0]
    half_gain, white = W[:, :-1].T, W[:, -1]
    return (
        half_gain @ white,
        cov - half_gain @ half_gain.T,
        float(white @ white),
        2.0 * float(np.log(np.diag(chol)).sum()),
    )


class ManifoldUKF:
    """The filter of one trial: data, noise model, Gauss–Newton starting points, forward passes."""

    def __init__(
        self,
        kin: Kinematics,
        positions: np.ndarray,
        weights: np.ndarray,
        rate: float,
        gn: TrajectoryFit,
        marker_noise: float,
        dimension: int,
        sample_times: np.ndarray | None = None,
        outlier_sigma: float | None = OUTLIER_SIGMA,
    ) -> None:
        self.kin = kin
        self.model = kin.model
        self.space = LoopManifold(kin, dimension)
        self.d = dimension
        self.dt = 1.0 / rate
        # Each step's length in frames of Δt (1 for uniform sampling, more across a time gap).
        n = len(positions)
        self.steps = (
            np.ones(max(n - 1, 0)) if sample_times is None else np.diff(np.asarray(sample_times)) * rate
        )
        self.positions = positions
        self.weights = np.asarray(weights, dtype=float)
        self.visible = np.all(np.isfinite(positions), axis=2) & (self.weights > 0)[None, :]
        self.gn_used = self.visible & np.isfinite(gn.residuals)  # what each GN solution used
        self.sigma = marker_noise
        self.gate_threshold = None if outlier_sigma is None else outlier_sigma**2
        self.max_gated = max(2, kin.n_markers // 4)
        self._gated: list[Outlier] = []
        self.gn = gn
        self.solved = np.array([s == CONVERGED for s in gn.status])
        padded = np.r_[self.solved, False, False]
        self.can_start = padded[:-2] & padded[1:-1] & padded[2:]
        self.gate = chi2.isf(RESTART_PROBABILITY, np.maximum(3 * np.arange(kin.n_markers + 1), 1))
        self._variance = marker_noise**2 / np.where(self.weights > 0, self.weights, 1.0)
        self._covariances: dict[int, np.ndarray] = {}

    def _frame_covariance(self, k: int, basis: np.ndarray) -> np.ndarray:
        """Gauss–Newton covariance of frame k in local coordinates (d, d), cached."""
        if k not in self._covariances:
            self._covariances[k] = frame_covariance(
                self.kin, self.gn.q[k], self.gn_used[k], self.weights, self.sigma, self.d
            )
        return basis.T @ self._covariances[k] @ basis

    def start(self, k: int) -> Estimate:
        """Belief at frame k from the Gauss–Newton fit of frames k, k+1, k+2: the parabola through
        them (configuration, rates) and its covariance from their σ²(JᵀWJ)⁻¹. The next two frames'
        markers are already in it, so they are predicted, not updated."""
        q0, ev = self.space.project(self.gn.q[k])
        basis = self.space.basis(ev)
        d1 = pin.difference(self.model, q0, self.gn.q[k + 1])
        d2 = pin.difference(self.model, q0, self.gn.q[k + 2])
        rates = np.array([2.0 * d1 - 0.5 * d2, d2 - 2.0 * d1]) @ basis @ basis.T
        cov = sum(
            np.kron(np.outer(PARABOLA[:, j], PARABOLA[:, j]), self._frame_covariance(k + j, basis))
            for j in range(3)
        )
        return Estimate(q0, rates, basis, cov)

    def predict(self, est: Estimate, process: np.ndarray) -> tuple[Estimate, np.ndarray]:
        """Unscented prediction of the next frame; returns it and the cross-covariance (3d, 3d) of
        this frame's and the next frame's local coordinates.

        The frame moves q by ν + ½α, so the next configuration depends on the local coordinates x
        only through y = (η, η_ν + ½η_α): the sigma points are drawn for y (4d + 1 of them, not
        6d + 1), each carried to the whole state by its conditional mean x = P Tᵀ (T P Tᵀ)⁻¹ y,
        mapped with ``pin.integrate`` and averaged on the manifold. The new rates (ν + α, α) are
        linear in x and get exact moments; their covariance with q comes through the points."""
        d, space, P = self.d, self.space, est.cov
        TP = _step_rows(P)
        chol = _cholesky(_step_rows(TP.T))
        G = dtrtrs(chol, TP, lower=1)[0].T  # P Tᵀ L⁻ᵀ: the state per unit of whitened y
        X = SPREAD * np.hstack([G, -G])  # (3d, 4d) local deviations of the outer points
        dq = est.basis @ X[:d]
        dstep = est.basis @ _step_rows(X)[d:]
        nu, alpha = est.rates
        drift = nu + 0.5 * alpha
        # X[:d] = SPREAD [L, −L][:d] with L the lower-triangular factor: only the first d columns of
        # each half move q. One projection per point (after both steps) keeps it on the loops.
        moves_q = np.zeros(4 * d, dtype=bool)
        moves_q[:d] = moves_q[2 * d : 3 * d] = True
        move, integrate, model = space.move, pin.integrate, self.model
        points = [move(est.q, drift)]
        points += [
            move(integrate(model, est.q, dq[:, i]) if moves_q[i] else est.q, drift + dstep[:, i])
            for i in range(4 * d)
        ]
        weights = np.full(4 * d + 1, POINT_WEIGHT)
        weights[0] = 1.0 - 2.0 * d / 3.0
        mean, dev = _manifold_mean(self.model, points, weights)
        mean, ev = space.project(mean)
        basis = space.basis(ev, est.basis)
        rates = np.array([nu + alpha, alpha])
        if space.loops:
            dev = np.array([pin.difference(self.model, mean, p) for p in points])
            local = basis.T @ dev.T
            to_new = basis.T @ est.basis  # the old local rate coordinates in the new basis

            def next_rates(M: np.ndarray) -> np.ndarray:
                return (to_new @ _rate_rows(M).reshape(2, d, -1)).reshape(2 * d, -1)

            rates = rates @ basis @ basis.T
        else:
            local = dev.T
            next_rates = _rate_rows
        # Deviations about the central point keep the covariance positive (its weight is < 0).
        Dq = local[:, 1:] - local[:, :1]
        AP = next_rates(P)
        q_rates = POINT_WEIGHT * Dq @ next_rates(X).T
        cov = np.block([[POINT_WEIGHT * Dq @ Dq.T, q_rates], [q_rates.T, next_rates(AP.T)]])
        cross = np.hstack([POINT_WEIGHT * X @ Dq.T, AP.T])
        return Estimate(mean, rates, basis, cov + process), cross

    def predict_step(self, est: Estimate, process: np.ndarray, steps: float) -> tuple[Estimate, np.ndarray]:
        """``predict`` across ``steps`` frames of Δt (a time gap): the rates are rescaled to the
        step's length (ν·r, α·r², covariance likewise), predicted with the process noise of that
        length (× r⁵), and scaled back."""
        if abs(steps - 1.0) < 1e-6:
            return self.predict(est, process)
        r = np.array([[steps], [steps * steps]])
        scale = np.repeat([1.0, steps, steps * steps], self.d)
        outer = np.outer(scale, scale)
        pred, cross = self.predict(
            Estimate(est.q, est.rates * r, est.basis, est.cov * outer), process * steps**5
        )
        return Estimate(pred.q, pred.rates / r, pred.basis, pred.cov / outer), cross / outer

    def _corrected(self, pred: Estimate, correction: np.ndarray, cov: np.ndarray) -> Estimate:
        """The prediction moved by a local ``correction`` (3d,), with covariance ``cov``."""
        d, space = self.d, self.space
        q, ev = space.retract(pred.q, pred.basis @ correction[:d])
        basis = space.basis(ev, pred.basis)
        rates = pred.rates + correction[d:].reshape(2, d) @ pred.basis.T
        if space.loops:
            rates = rates @ basis @ basis.T
        return Estimate(q, rates, basis, 0.5 * (cov + cov.T))

    def update(self, pred: Estimate, chol: np.ndarray, k: int) -> tuple[Estimate, float, int, float]:
        """Unscented update with the markers visible in frame k; ``chol`` is the Cholesky factor of
        the prediction's covariance. Returns the estimate, NIS, its degrees of freedom (measurement
        rows) and the innovation log-likelihood.

        Where the markers' second-order term across the sigma points exceeds their noise (a
        prediction too wide for one linearisation, as right after a start), frame k's Gauss–Newton
        solution is the measurement instead (``gn_update``)."""
        d, space = self.d, self.space
        vis = self.visible[k]
        dq = SPREAD * pred.basis @ chol[:d, :d]
        Z = space.markers_around(pred.q, np.hstack([dq, -dq]))[:, vis].reshape(2 * d + 1, -1)
        variance = np.repeat(self._variance[vis], 3)
        measured = self.positions[k][vis].ravel()
        if self.kin.n_tasks:  # coordinate tasks: q of 1-dof joints measured with variance σ²/w
            q_index, values, weights = self.kin.task_targets
            steps = np.vstack([np.zeros(len(values)), dq[self.kin.task_v].T, -dq[self.kin.task_v].T])
            Z = np.hstack([Z, pred.q[q_index] + steps])
            variance = np.r_[variance, self.sigma**2 / weights]
            measured = np.r_[measured, values]
        dZ = Z[1:] - Z[0]
        curvature = (dZ[:d] + dZ[d:]) ** 2 @ (0.25 / variance)  # per sigma axis
        if self.solved[k] and curvature.max() > CURVATURE_LIMIT:
            return self.gn_update(pred, k)
        z_mean = Z[0] + POINT_WEIGHT * dZ.sum(axis=0)
        S = POINT_WEIGHT * dZ.T @ dZ
        S[np.diag_indices_from(S)] += variance
        cross = (POINT_WEIGHT * SPREAD) * chol[:, :d] @ (dZ[:d] - dZ[d:])  # (3d, rows)
        innovation = measured - z_mean
        if self.gate_threshold is not None:
            keep = self._gate(S, innovation, k, np.flatnonzero(vis))
            if keep is not None:
                S, cross, innovation = S[np.ix_(keep, keep)], cross[:, keep], innovation[keep]
        correction, cov, nis, log_det = _kalman(pred.cov, cross, innovation, S)
        rows = len(innovation)
        log_likelihood = -0.5 * (nis + log_det + rows * math.log(2 * math.pi))
        return self._corrected(pred, correction, cov), nis, rows, log_likelihood

    def _gate(self, S: np.ndarray, innovation: np.ndarray, k: int, markers: np.ndarray) -> np.ndarray | None:
        """Innovation gate per marker: χ² of its 3-D innovation ν_i against its block S_ii of the
        predicted innovation covariance. Returns the measurement rows to keep, or None to keep all
        (none above K², or more than ``max_gated`` markers above it: then the frame as a whole is
        implausible and the restart test decides)."""
        m = len(markers)  # the marker rows come first; coordinate-task rows are never gated
        nu = innovation[: 3 * m].reshape(m, 3)
        blocks = S[: 3 * m, : 3 * m].reshape(m, 3, m, 3)[np.arange(m), :, np.arange(m), :]
        t = np.einsum("ij,ij->i", nu, np.linalg.solve(blocks, nu[:, :, None])[:, :, 0])
        out = t > self.gate_threshold
        if not out.any() or out.sum() > self.max_gated:
            return None
        for i in np.flatnonzero(out):
            self._gated.append(
                Outlier(k, int(markers[i]), float(np.linalg.norm(nu[i])), float(np.sqrt(t[i])), "filter")
            )
        return np.r_[np.repeat(~out, 3), np.ones(len(innovation) - 3 * m, dtype=bool)]

    def gn_update(self, pred: Estimate, k: int) -> tuple[Estimate, float, int, float]:
        """Update with frame k's Gauss–Newton solution as a measurement of q with covariance
        σ²(JᵀWJ)⁻¹: to first order the same information as its markers (their likelihood factors
        into this one and the fit's residuals, which the NIS and the log-likelihood include), but
        linearised where the frame's markers put q rather than across a wide prediction."""
        d = self.d
        gn_cov = self._frame_covariance(k, pred.basis)
        innovation = pin.difference(self.model, pred.q, self.gn.q[k]) @ pred.basis
        correction, cov, nis, log_det = _kalman(
            pred.cov, pred.cov[:, :d], innovation, pred.cov[:d, :d] + gn_cov
        )
        vis = self.gn_used[k]
        variance = self._variance[vis]
        residual_chi2 = float(np.sum(self.gn.residuals[k][vis] ** 2 / variance))
        rows = 3 * int(vis.sum())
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

    @one_blas_thread
    def run(
        self, frames: range, jerk_density: float, keep_track: bool = False, through_gn: bool = False
    ) -> ForwardPass:
        """Filter ``frames`` with jerk spectral density ``jerk_density`` [(rad or m)²/s⁵]; with
        ``keep_track``, store what the smoother needs. With ``through_gn`` every measurement enters
        through its frame's Gauss–Newton solution (``gn_update``; frames it did not solve are only
        predicted): the same likelihood to first order, at a fraction of the cost."""
        n, nq, nv, d = len(self.positions), self.kin.nq, self.kin.nv, self.d
        out = ForwardPass(
            np.full((n, nq), np.nan), np.full((n, nv), np.nan), np.full(n, np.nan), np.zeros(n, dtype=int)
        )
        track = ForwardTrack.empty(n, nq, nv, d, self.space.loops) if keep_track else None
        out.track = track
        process = jerk_density * self.dt**5 * np.kron(JERK_COVARIANCE, np.eye(d))
        est: Estimate | None = None
        predicted_until = -1
        self._gated = out.outliers

        def record(k: int, e: Estimate) -> None:
            out.q[k] = e.q
            out.std[k] = tangent_std(e.basis if self.space.loops else None, e.cov)
            if track is not None:
                track.q[k], track.rates[k], track.conditional[k] = e.q, e.rates, e.cov
                if track.basis is not None:
                    track.basis[k] = e.basis

        for k in frames:
            if est is None:
                if self.can_start[k]:
                    est, predicted_until = self.start(k), k + 2
                    record(k, est)
                continue
            pred, cross = self.predict_step(est, process, self.steps[k - 1])
            chol = _cholesky(pred.cov)
            new = pred
            if k > predicted_until and self.visible[k].any() and (self.solved[k] or not through_gn):
                gated_before = len(out.outliers)
                if through_gn:
                    new, nis, rows, log_likelihood = self.gn_update(pred, k)
                else:
                    new, nis, rows, log_likelihood = self.update(pred, chol, k)
                out.log_likelihood += log_likelihood
                if nis > self.gate[rows // 3] and self.can_start[k]:
                    del out.outliers[gated_before:]  # the restart replaces this update
                    out.restarts.append(k)
                    est, predicted_until = self.start(k), k + 2
                    record(k, est)
                    continue
                out.nis[k], out.nis_dof[k] = nis, rows
            if track is not None:
                gain = cho_solve((chol, True), cross.T, check_finite=False).T
                track.gain[k - 1] = gain
                track.conditional[k - 1] = est.cov - gain @ cross.T
                track.linked[k - 1] = True
                track.q_pred[k], track.rates_pred[k] = pred.q, pred.rates
                if track.basis_pred is not None:
                    track.basis_pred[k] = pred.basis
            est = new
            record(k, est)
        return out

    def tuning_log_likelihood(self, jerk_density: float) -> float:
        """Innovation log-likelihood of s = ``jerk_density`` on up to ``TUNING_FRAMES`` frames
        (windows spread over the trial), the measurements entering through their Gauss–Newton
        solutions: it agrees with the markers' to first order, and the part it leaves out (the
        fits' residuals) does not depend on s."""
        return sum(
            self.run(w, jerk_density, through_gn=True).log_likelihood
            for w in _tuning_windows(len(self.positions))
        )

    def choose_process_noise(self) -> float:
        """Jerk spectral density s [(rad or m)²/s⁵] maximising ``tuning_log_likelihood``: uphill
        over decades of s, then a parabolic step in log10 s through the best decade and its
        neighbours."""
        values: dict[float, float] = {}

        def log_likelihood(log_s: float) -> float:
            if log_s not in values:
                values[log_s] = self.tuning_log_likelihood(10.0**log_s)
            return values[log_s]

        low, high = LOG_JERK_RANGE
        best = LOG_JERK_START
        for direction in (1.0, -1.0):
            while low <= best + direction <= high and log_likelihood(best + direction) > log_likelihood(best):
                best += direction
        if low < best < high:
            y0, y1, y2 = (log_likelihood(best + e) for e in (-1.0, 0.0, 1.0))
            curvature = y0 - 2.0 * y1 + y2
            if curvature < 0:
                log_likelihood(best + 0.5 * (y0 - y2) / curvature)
        return 10.0 ** max(values, key=values.get)


def _tuning_windows(n: int) -> list[range]:
    """The whole trial if short, else ``TUNING_WINDOWS`` windows totalling ``TUNING_FRAMES``."""
    if n <= TUNING_FRAMES:
        return [range(n)]
    length = TUNING_FRAMES // TUNING_WINDOWS
    starts = np.linspace(0, n - length, TUNING_WINDOWS).astype(int)
    return [range(s, s + length) for s in starts]


@one_blas_thread
def run_filter(
    kin: Kinematics,
    positions: np.ndarray,
    weights: np.ndarray,
    rate: float,
    gn: TrajectoryFit,
    *,
    smooth: bool,
    marker_noise: float | None = None,
    process_noise: float | None = None,
    sample_times: np.ndarray | None = None,
    outlier_sigma: float | None = OUTLIER_SIGMA,
) -> FilterResult:
    """Filter (``smooth=False``: ``--method ukf``) or smooth (``--method smooth``) a trial.

    Args:
        kin: kinematics of the model and marker map.
        positions: measured markers [m], world frame, (n, m, 3) in map order; NaN = missing.
        weights: marker weights (m,); marker j has noise σ/√w_j.
        rate: sampling rate [Hz].
        gn: the Gauss–Newton fit of the same trial: the starting points, and σ from its residuals.
        smooth: add the unscented RTS backward pass.
        marker_noise: σ [m] of a unit-weight marker; estimated from ``gn`` when None.
        process_noise: white-jerk spectral density s [(rad or m)²/s⁵]; chosen by maximising the
            innovation likelihood when None.
        sample_times: times [s] (n,); each prediction then spans its real time step (gaps).
            None: uniform steps of 1 / ``rate``.
        outlier_sigma: K of the per-marker innovation gate (χ²(3) > K² stays out of the update);
            None: every sample enters.

    Raises:
        Recon3dError: bad shapes or noise values, or no three consecutive solved frames to start.
    """
    t0 = time.perf_counter()
    positions = np.asarray(positions, dtype=float)
    weights = np.asarray(weights, dtype=float)
    n = len(positions)
    if positions.shape != (n, kin.n_markers, 3) or len(gn.status) != n:
        raise Recon3dError(
            f"the filter needs positions of shape (n, {kin.n_markers}, 3) and a "
            f"Gauss–Newton fit of the same n frames, got {positions.shape} and "
            f"{len(gn.status)} frames"
        )
    if not (math.isfinite(rate) and rate > 0):
        raise Recon3dError(f"the filter needs a positive sampling rate, got {rate}")
    for name, value in (("marker noise", marker_noise), ("process noise", process_noise)):
        if value is not None and not (math.isfinite(value) and value > 0):
            raise Recon3dError(f"the {name} must be a positive number, got {value}")
    solved = [k for k, s in enumerate(gn.status) if s == CONVERGED]
    if not solved:
        raise Recon3dError("the filter starts from Gauss–Newton, which solved no frame")
    dimension = loop_dimension(kin, gn.q[solved[0]])
    sigma = (
        marker_noise
        if marker_noise is not None
        else estimate_marker_noise(gn, weights, kin.nv, kin.nv - dimension)
    )
    filt = ManifoldUKF(kin, positions, weights, rate, gn, sigma, dimension, sample_times, outlier_sigma)
    if not filt.can_start.any():
        raise Recon3dError(
            "the filter needs three consecutive frames solved by Gauss–Newton to start; there are none"
        )
    t_tune = time.perf_counter()
    jerk = process_noise if process_noise is not None else filt.choose_process_noise()
    tuning_seconds = time.perf_counter() - t_tune
    forward = filt.run(range(n), jerk, keep_track=smooth)
    q, std = smooth_track(forward.track, filt.space) if smooth else (forward.q, forward.std)
    estimated = (marker_noise is None, process_noise is None)
    return FilterResult(
        q,
        std,
        sigma,
        jerk,
        any(estimated),
        forward.nis,
        forward.nis_dof,
        time.perf_counter() - t0,
        estimated[0],
        estimated[1],
        tuple(forward.restarts),
        tuning_seconds,
        tuple(forward.outliers),
        forward.q if smooth else None,
    )
