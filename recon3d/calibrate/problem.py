"""The calibration least-squares problem: residuals and analytic Jacobians of all frames together.

Unknowns: the pose q_f of every frame used (tangent increments through ``pin.integrate``), the
scale parameters θ (segment factors s = S θ + s₀, plus the whole-body factor) and the offsets d_m
[m] of the free markers in their map frames. Marker m seen in frame f:

    x_fm = oMj(q_f; s) · (R_F (s_L p_m + d_m) + t_F(s))         (j its parent joint, F its frame)

    ∂x/∂s_k = Σ_{i on the chain to j} R_parent(i) c_ik + R_j ∂l_m/∂s_k,     ∂x/∂d_m = R_j R_F

with c_ik the translation basis of joint i's placement (``ScalableModel``). The residual of
marker m in frame f is √w_m / σ_t (x_fm − z_fm), σ_t the noise of the frame's trial. Priors (linear
in the global parameters): offsets toward 0 (σ_marker), segment factors toward the whole-body
factor (σ_scale), left toward right (σ_symmetry), the whole-body factor toward the height ratio
(σ_height, when given), and static frames' joint angles toward a given pose (σ_pose).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np
import pinocchio as pin

from ..kinematics import Kinematics
from ..limits import JointLimits
from ..markers import MarkerMap, MarkerSpec
from ..model import Skeleton
from ..osim.functions import Multiplier
from ..solvers.gauss_newton import weight_scale
from .scaling import ScalableModel

SCALE_MODES = ("segments", "uniform", "none")
COUPLING_STIFFNESS = 1e4  # couplings enter as stiff residuals 1e4·Φ (held to ~1e-4 rad per unit)


@dataclass(frozen=True)
class Priors:
    """Prior standard deviations: marker offsets [m], factors (``unmarked``: of a segment that
    carries no marker, whose factor only the chain through it shows), joint angles [rad].

    ``robust``: beyond ``robust`` × ``marker`` the offset prior has Cauchy tails (``cauchy``):
    most markers sit within a centimetre or two of their map position but a few were stuck
    elsewhere on their segment, and a Gaussian prior would bend the skeleton (scales, joint
    centres) toward those; None = Gaussian."""

    marker: float = 0.015
    robust: float | None = 2.0
    scale: float = 0.1
    unmarked: float = 0.03
    symmetry: float = 0.02
    height: float = 0.02
    pose: float = np.radians(3.0)


@dataclass
class State:
    """A point of the problem: poses ``Q`` (F, nq), scale parameters ``theta``, ``offsets`` (M, 3) [m]."""

    Q: np.ndarray
    theta: np.ndarray
    offsets: np.ndarray

    def copy(self) -> State:
        """An independent copy."""
        return State(self.Q.copy(), self.theta.copy(), self.offsets.copy())


class Linearization(NamedTuple):
    """Weighted residuals and Jacobians at one state (F frames, M markers, nv, nθ parameters).

    Attributes:
        e: marker residuals (F, M, 3); 0 where not seen.
        J: ∂e/∂δ_f (F, M, 3, nv).
        Gs: ∂e/∂θ (F, M, 3, nθ).
        Gd: ∂e_m/∂d_m (F, M, 3, 3) (zero for fixed markers).
        pose: pose-prior residuals (F, nl) and their tangent columns are the limited joints'.
        rows: per-frame coupling and coordinate-task residuals (F, k); ``rows_jacobian`` (F, k, nv),
            ``rows_globals`` (F, k, nθ).
        prior: global prior residuals (p,); ``prior_jacobian`` (p, nθ + 3M).
        cost: ½ of the squared norm of every residual.
    """

    e: np.ndarray
    J: np.ndarray
    Gs: np.ndarray
    Gd: np.ndarray
    pose: np.ndarray
    rows: np.ndarray
    rows_jacobian: np.ndarray
    rows_globals: np.ndarray
    prior: np.ndarray
    prior_jacobian: np.ndarray
    cost: float


class CalibrationProblem:
    """The joint problem over the frames of one or more trials.

    Args:
        scalable: the model and map as functions of the scale factors.
        measured: markers [m] (F, M, 3), map order, NaN = missing.
        trial_of_frame: trial index of each frame (F,).
        mode: ``segments``, ``uniform`` or ``none``.
        priors: prior standard deviations.
        height_factor: the whole-body factor implied by the subject's height, or None.
        pose_target: joint-angle targets of the limited joints (F, nl) [rad]; NaN = no prior.
        marker_sigma: prior σ [m] of each marker's offset (M,); default ``priors.marker``.
    """

    def __init__(
        self,
        scalable: ScalableModel,
        measured: np.ndarray,
        trial_of_frame: np.ndarray,
        mode: str = "segments",
        priors: Priors | None = None,
        height_factor: float | None = None,
        pose_target: np.ndarray | None = None,
        marker_sigma: np.ndarray | None = None,
    ) -> None:
        self.scalable = scalable
        self.skeleton = scalable.skeleton
        self.model = self.skeleton.model
        self.priors = priors or Priors()
        self.mode = mode
        markers = scalable.marker_map.markers
        self.M, self.K = len(markers), scalable.n_segments
        self.visible = np.all(np.isfinite(measured), axis=2)
        self.z = np.where(self.visible[..., None], measured, 0.0)
        self.trial_of_frame = np.asarray(trial_of_frame, dtype=int)
        self.n_trials = int(self.trial_of_frame.max(initial=0)) + 1
        self.sigma = np.full(self.n_trials, 0.01)
        # Only the weights' ratios count (as in the fit): the priors keep their meaning for a map
        # whose weights are 10 or 1000 (OpenSim IK setups).
        self.weights = np.array([m.weight for m in markers])
        self.weights = self.weights * weight_scale(self.weights)
        self.free = np.array([not m.fixed for m in markers])
        base = scalable.marker_map
        self.has_rows = bool(base.couplings or base.coordinates)
        self._scaled_couplings = self._translation_couplings()
        self.marker_sigma = (np.full(self.M, self.priors.marker) if marker_sigma is None
                             else np.asarray(marker_sigma, dtype=float))
        self.limits = JointLimits.from_model(self.model)
        self.v_limited = np.arange(self.model.nv)[self.limits.v_index]
        self.pose_target = pose_target
        K = self.K
        if mode == "segments":
            self.S = np.hstack([np.eye(K), np.zeros((K, 1))])
        elif mode == "uniform":
            self.S = np.ones((K, 1))
        else:
            self.S = np.zeros((K, 0))
        self.s_const = np.ones(K) if mode == "none" else np.zeros(K)
        self.n_theta = self.S.shape[1]
        self.n_global = self.n_theta + 3 * self.M
        self._prior_matrix(height_factor)
        self._local_basis = scalable.local_basis()

    def _translation_couplings(self) -> np.ndarray:
        """(row of Φ, q index, v index, segment) of each coupling that drives a translation
        joint: its function's value [m] is a length of the parent segment, scaled with it."""
        parent = {j.get("name"): j.find("parent").get("link")
                  for j in self.scalable.xml.iter("joint") if j.find("parent") is not None}
        out = []
        offset = 3 * len(self.scalable.marker_map.constraints)
        for i, c in enumerate(self.scalable.marker_map.couplings):
            joint = self.model.joints[self.model.getJointId(c.joint)]
            if joint.nq == 1 and joint.shortname().startswith("JointModelP") and c.joint in parent:
                k = self.scalable.segments.of_link[parent[c.joint]]
                out.append((offset + i, joint.idx_q, joint.idx_v, k))
        return np.array(out, dtype=int).reshape(-1, 4)

    def coupling_factors(self, state: State) -> dict[str, float]:
        """Factor applied to the function of each translation coupling, by coupled joint name."""
        s = self.scales(state)
        offset = 3 * len(self.scalable.marker_map.constraints)
        couplings = self.scalable.marker_map.couplings
        return {couplings[row - offset].joint: float(s[k]) for row, _, _, k in self._scaled_couplings}

    def _prior_matrix(self, height_factor: float | None) -> None:
        """The global priors r = A x − b (x = [θ, offsets])."""
        p = self.priors
        rows, targets = [], []

        def row(entries: dict[int, float], target: float) -> None:
            r = np.zeros(self.n_global)
            for k, v in entries.items():
                r[k] += v
            rows.append(r)
            targets.append(target)

        whole = self.n_theta - 1
        if self.mode == "segments":
            marked = set(self.scalable.marker_segment.tolist())
            for k in range(self.K):
                sigma = p.scale if k in marked else p.unmarked
                row({k: 1 / sigma, whole: -1 / sigma}, 0.0)
            for a, b in self.scalable.segments.pairs():
                row({a: 1 / p.symmetry, b: -1 / p.symmetry}, 0.0)
        if self.mode != "none" and height_factor is not None:
            row({whole: 1 / p.height}, height_factor / p.height)
        self._offset_rows = np.arange(len(rows), len(rows) + 3 * int(self.free.sum()))
        for m in np.flatnonzero(self.free):
            for c in range(3):
                row({self.n_theta + 3 * m + c: 1 / self.marker_sigma[m]}, 0.0)
        self.prior_A = np.array(rows).reshape(-1, self.n_global)
        self.prior_b = np.array(targets)

    def initial_state(self, Q: np.ndarray, height_factor: float | None = None) -> State:
        """The generic model (factors 1, or the height ratio) at poses ``Q``, no offsets."""
        start = 1.0 if height_factor is None else height_factor
        theta = np.full(self.n_theta, start)
        return State(Q.copy(), theta, np.zeros((self.M, 3)))

    def scales(self, state: State) -> np.ndarray:
        """Segment factors s (K,)."""
        return self.S @ state.theta + self.s_const

    def marker_map(self, state: State) -> MarkerMap:
        """The registered marker map at ``state`` (positions in the map frames [m])."""
        positions = self.scalable.marker_positions(self.scales(state), state.offsets)
        base = self.scalable.marker_map
        specs = tuple(MarkerSpec(m.name, m.frame, p, m.weight, m.fixed)
                      for m, p in zip(base.markers, positions, strict=True))
        return replace(base, markers=specs)

    def registered_map(self, state: State) -> MarkerMap:
        """The map the calibrated model is fitted with: ``marker_map(state)`` with the function of
        each translation coupling multiplied by its segment's factor (as the written map has it)."""
        factors = self.coupling_factors(state)
        base = self.marker_map(state)
        couplings = tuple(replace(c, function=Multiplier(factors[c.joint], c.function))
                          if c.joint in factors else c for c in base.couplings)
        return replace(base, couplings=couplings)

    def kinematics(self, state: State) -> Kinematics:
        """Kinematics of the scaled model with the registered markers."""
        model = self.scalable.model(self.scales(state))
        skeleton = Skeleton(model=model, urdf=self.skeleton.urdf, root=self.skeleton.root)
        return Kinematics(skeleton, self.marker_map(state))

    def row_weights(self) -> np.ndarray:
        """√w_m / σ_t per frame and marker (F, M); 0 where not seen."""
        return np.sqrt(self.weights)[None, :] / self.sigma[self.trial_of_frame][:, None] * self.visible

    def _pose_residual(self, Q: np.ndarray) -> np.ndarray:
        if self.pose_target is None:
            return np.zeros((len(Q), 0))
        r = (Q[:, self.limits.q_index] - self.pose_target) / self.priors.pose
        return np.where(np.isfinite(r), r, 0.0)

    def _prior_residual(self, state: State, jacobian: bool = False
                        ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """Global prior residuals (p,) (and their Jacobian (p, nθ + 3M)): linear, except the
        offsets' rows, which have Cauchy tails (``cauchy``)."""
        x = np.concatenate([state.theta, state.offsets.ravel()])
        r = self.prior_A @ x - self.prior_b
        A = self.prior_A
        if self.priors.robust is not None and len(self._offset_rows):
            rows = self._offset_rows
            u = r[rows].reshape(-1, 3)  # offsets in units of their σ
            f, df = cauchy(u, self.priors.robust)
            r = r.copy()
            r[rows] = (f[:, None] * u).ravel()
            if jacobian:
                block = f[:, None, None] * np.eye(3) + df[:, None, None] * (u[:, :, None] * u[:, None, :])
                A = A.copy()
                A[rows] = (block @ A[rows].reshape(-1, 3, self.n_global)).reshape(-1, self.n_global)
        return (r, A) if jacobian else r

    def _frame_rows(self, kin: Kinematics, q: np.ndarray, s: np.ndarray, ev: object = None
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Coupling (stiff) and coordinate-task residual rows of one frame and their Jacobians
        with respect to the pose (k, nv) and to the scale parameters (k, nθ). A translation
        coupling q_j = f(q_of) becomes q_j = s_k f(q_of) (``_translation_couplings``)."""
        if ev is None:
            phi, phi_jac = kin.constraint_residual(q), np.zeros((kin.n_phi, kin.nv))
        else:
            phi, phi_jac = ev.phi.copy(), ev.phi_jacobian.copy()
        dphi_ds = np.zeros((len(phi), self.K))
        for row, iq, iv, k in self._scaled_couplings:
            f = q[iq] - phi[row]
            phi[row] = q[iq] - s[k] * f
            phi_jac[row] *= s[k]
            phi_jac[row, iv] += 1.0 - s[k]
            dphi_ds[row, k] = -f
        task, task_jac = kin.task_rows(q)
        rows = np.concatenate([COUPLING_STIFFNESS * phi, task])
        jac = np.vstack([COUPLING_STIFFNESS * phi_jac, task_jac])
        globals_jac = np.vstack([COUPLING_STIFFNESS * dphi_ds @ self.S,
                                 np.zeros((len(task), self.n_theta))])
        return rows, jac, globals_jac

    def residuals(self, state: State) -> tuple[np.ndarray, float]:
        """Raw marker residuals x − z [m] (F, M, 3), NaN where not seen, and the cost."""
        kin = self.kinematics(state)
        x = kin.marker_positions_many(state.Q)
        raw = np.where(self.visible[..., None], x - self.z, np.nan)
        e = np.nan_to_num(raw) * self.row_weights()[..., None]
        rows = 0.0
        if self.has_rows:
            scales = self.scales(state)
            rows = sum(_sq(self._frame_rows(kin, q, scales)[0]) for q in state.Q)
        cost = 0.5 * (float(np.sum(e * e)) + _sq(self._pose_residual(state.Q))
                      + _sq(self._prior_residual(state)) + rows)
        return raw, cost

    def linearize(self, state: State) -> Linearization:
        """Residuals and every Jacobian at ``state`` (one kinematics pass per frame)."""
        kin = self.kinematics(state)
        F, nv, nj = len(state.Q), self.model.nv, self.model.njoints
        X = np.empty((F, self.M, 3))
        J = np.empty((F, self.M, 3, nv))
        R = np.empty((F, nj, 3, 3))
        n_rows = kin.n_phi + kin.n_tasks if self.has_rows else 0
        rows, rows_jac = np.zeros((F, n_rows)), np.zeros((F, n_rows, nv))
        rows_globals = np.zeros((F, n_rows, self.n_theta))
        scales = self.scales(state)
        for f, q in enumerate(state.Q):
            ev = kin.evaluate(q)
            X[f], J[f] = ev.markers, ev.marker_jacobian
            R[f] = [M.rotation for M in kin.data.oMi]
            if n_rows:
                rows[f], rows_jac[f], rows_globals[f] = self._frame_rows(kin, q, scales, ev)
        sc = self.scalable
        # Σ_i anc[m, i] R_parent(i) c_i  +  R_j ∂l/∂s, then through s = S θ.
        D = np.einsum("fiab,ibk->fiak", R[:, sc.parents], sc.joint_basis).reshape(F, nj, -1)
        dxds = (sc.ancestors @ D).reshape(F, self.M, 3, self.K)
        Rm = R[:, sc.marker_joint]
        dxds += Rm @ self._local_basis
        w = self.row_weights()[..., None]
        e = (X - self.z) * w
        J *= w[..., None]
        Gs = (dxds @ self.S) * w[..., None]
        Gd = (Rm @ sc.marker_rotation) * (w * self.free[None, :, None])[..., None]
        pose = self._pose_residual(state.Q)
        prior, prior_jacobian = self._prior_residual(state, jacobian=True)
        cost = 0.5 * (float(np.sum(e * e)) + _sq(pose) + _sq(prior) + _sq(rows))
        return Linearization(e, J, Gs, Gd, pose, rows, rows_jac, rows_globals, prior, prior_jacobian,
                             cost)

    def retract(self, state: State, dQ: np.ndarray, dtheta: np.ndarray, doffsets: np.ndarray) -> State:
        """The state moved by tangent steps ``dQ`` (F, nv) and global steps; joints kept in limits."""
        Q = np.array([pin.integrate(self.model, q, dq) for q, dq in zip(state.Q, dQ, strict=True)])
        Q[:, self.limits.q_index] = np.clip(Q[:, self.limits.q_index], self.limits.lower,
                                            self.limits.upper)
        offsets = state.offsets + doffsets * self.free[:, None]
        # Factors stay in (0.25, 4): a step cannot fold a segment through zero length.
        return State(Q, np.clip(state.theta + dtheta, 0.25, 4.0), offsets)


def cauchy(u: np.ndarray, c: float) -> tuple[np.ndarray, np.ndarray]:
    """The Cauchy-tailed form of Gaussian residual vectors ``u`` (n, 3): each becomes f(s) u,
    s = |u|², with ½|f u|² = ½ c² log(1 + s / c²) (≈ ½ s within c, growing like log s beyond).
    Returns f (n,) and df (n,) with ∂(f u)/∂u = f I + df u uᵀ."""
    s = np.einsum("ij,ij->i", u, u)
    c2 = c * c
    small = s < 1e-6 * c2
    ss = np.where(small, 1.0, s)
    g = np.where(small, 1.0 - s / (2 * c2), c2 * np.log1p(ss / c2) / ss)  # f²
    dg = np.where(small, -1.0 / (2 * c2) + 2 * s / (3 * c2 * c2),
                  (ss / (1.0 + ss / c2) - c2 * np.log1p(ss / c2)) / (ss * ss))
    f = np.sqrt(g)
    return f, dg / f  # ∂f/∂u = f'(s) 2u = (g'/(2f)) 2u


def _sq(x: np.ndarray) -> float:
    return float(np.sum(x * x))
