"""Per-frame constrained Gauss–Newton (the paper's eq. 9) with ProxSuite QP subproblems.

Each iteration solves, at the current q,

    min_δ ½‖W^½ (J δ − e)‖² + ½ μ‖δ‖²   s.t.  Φ_q δ = −Φ(q),   lo(q) ≤ δ ≤ hi(q)

with e = z − x(q) the marker residuals [m], then moves q ← integrate(q, δ). Without constraints
Φ, the unconstrained minimiser (Cholesky) is the QP's solution whenever it stays inside the
box, which is the common case; only a step that would cross a bound, or a model with constraints,
goes to ProxSuite. One ProxSuite dense QP object lives for the whole trial: its matrices are
updated in place and its previous result warm starts the next solve.

The first iteration of a frame reuses the previous frame's last Jacobian (a chord step: only the
marker positions are evaluated); the iterations after it, and so the accepted step, are exact
Gauss–Newton steps.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, NamedTuple

import eigenpy
import numpy as np
import pinocchio as pin
from proxsuite import proxqp

from ..exceptions import InputError, number
from ..kinematics import Evaluation, Kinematics
from ..limits import JointLimits
from ..manifold import weighted_jacobian
from ..status import FrameStatus
from .blas import one_blas_thread

if TYPE_CHECKING:
    from .robust import FrameDecision, RobustSettings

CONVERGED = FrameStatus.CONVERGED  # the status of a solved frame; any other is a failure reason
_UNSATISFIABLE = "constraints cannot be satisfied"
QP_BUDGET = "QP iteration budget reached"
NON_FINITE = "residuals too large to evaluate"
TOO_FEW = "too few visible markers"
_REFRESH = 25  # frames between fresh measurements of the convergence rate
_HUGE = 1e150  # [m] measured coordinates beyond this cannot be squared in double precision


@dataclass(frozen=True)
class GNSettings:
    """Gauss–Newton options (lengths [m], angles [rad]).

    Iterations stop when the step moves the weighted model markers by less than
    ``relative_tolerance`` times the residual standard deviation (so the remaining error is a tiny
    fraction of the statistical one), or by less than ``step_tolerance`` [m] in all, and Φ is below
    ``constraint_tolerance`` [m]. Work per frame is bounded: at most ``max_iterations`` Gauss–Newton
    iterations, each QP at most ``qp_max_iter`` ProxSuite iterations (``qp_max_iter_in`` inner).
    The first three frames tried, until one is solved, when they fail or leave a marker RMS above
    ``restart_rms`` [m], are solved again from ``restarts`` other starts
    (``start_configurations``), a restart kept only when it fits within ``restart_rms``. After a
    trial's pass, sweeps backward and forward re-solve the failed frames and those above
    ``restart_rms`` from their neighbours (``fit_trajectory``).
    """

    max_iterations: int = 30
    relative_tolerance: float = 2e-2
    step_tolerance: float = 1e-8
    constraint_tolerance: float = 1e-10
    damping: float = 1e-9
    max_step: float = 0.5
    hard_limits: bool = True
    jump_factor: float = 10.0
    jump_floor: float = 0.25
    restart_rms: float = 0.01
    restarts: int = 6
    qp_eps: float = 1e-10
    qp_max_iter: int = 200
    qp_max_iter_in: int = 100

    def __post_init__(self) -> None:
        """Every option a number in its range (an ``InputError`` naming it otherwise)."""
        for name in ("max_iterations", "qp_max_iter", "qp_max_iter_in", "restarts"):
            value = getattr(self, name)
            least = 0 if name == "restarts" else 1
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < least:
                raise InputError(f"GNSettings.{name} must be a whole number ≥ {least}, got {value!r}",
                                 name)
        for name in ("relative_tolerance", "step_tolerance", "constraint_tolerance", "max_step",
                     "jump_factor", "jump_floor", "restart_rms", "qp_eps"):
            number(f"GNSettings.{name}", getattr(self, name), positive=True)
        if number("GNSettings.damping", self.damping) < 0:
            raise InputError(f"GNSettings.damping must not be negative, got {self.damping:g}", "damping")
        if not isinstance(self.hard_limits, bool):
            raise InputError(f"GNSettings.hard_limits must be True or False, got {self.hard_limits!r}",
                             "hard_limits")


@dataclass
class FrameSolution:
    """Result of one frame: ``q`` (nq,), iterations used, ``status`` (``converged`` or why not),
    marker ``residuals`` |x(q) − z| [m] (m,) (NaN where not used), the weighted ``cost`` [m²]; a
    converged frame also keeps the Gauss–Newton model of its last iteration (``linearisation``,
    within that negligible last step of ``q``) and, to first order at ``q``, the residual vectors
    x(q) − z of the markers used and the model markers x(q) of the others [m] (m, 3), so the frame
    can be judged without another kinematics evaluation. ``decision``: how the robust gate used
    the measurements (``robust.FrameDecision``), None when it used every visible sample as is."""

    q: np.ndarray
    iterations: int
    status: str
    residuals: np.ndarray
    cost: float
    linearisation: Linearisation | None = None
    residual_vectors: np.ndarray | None = None
    decision: FrameDecision | None = None


@dataclass
class TrajectoryFit:
    """A whole trial's Gauss–Newton reconstruction.

    Attributes:
        q: configurations (n, nq); NaN rows for failed frames.
        status: per-frame status (``converged`` or the reason of failure).
        iterations: Gauss–Newton iterations per frame, (n,).
        residuals: marker residual norms [m], (n, m); NaN where missing or failed.
        at_limit: per frame, the joints at a limit.
        jumps: sudden changes detected and re-solved (frame, coordinate, size, resolved).
        solve_seconds: wall time of the solve alone [s].
        outliers: marker samples left out (``robust.Outlier``); their residuals are NaN.
        swaps: label exchanges undone (``robust.Swap``).
    """

    q: np.ndarray
    status: list[str]
    iterations: np.ndarray
    residuals: np.ndarray
    at_limit: list[list[str]]
    jumps: list[dict] = field(default_factory=list)
    solve_seconds: float = 0.0
    outliers: list = field(default_factory=list)
    swaps: list = field(default_factory=list)

    @property
    def failed(self) -> np.ndarray:
        """Indices of the frames that could not be solved."""
        return np.array([k for k, s in enumerate(self.status) if s != CONVERGED], dtype=int)


class _Visibility(NamedTuple):
    """What a set of visible markers gives the solver."""

    w: np.ndarray  # √weights of the visible markers, 0 for the others, (m,)
    w_column: np.ndarray  # the same as a column, (m, 1)
    w_jacobian: np.ndarray | None  # the same as (m, 1, 1) to weigh the Jacobian; None: all 1
    dof: int  # residual degrees of freedom: 3 × visible − nv + equality rows (at least 1)
    hidden: np.ndarray  # the markers not visible, (m,) bool


class Linearisation(NamedTuple):
    """A kinematics evaluation and the Gauss–Newton matrices assembled from it (weights scaled by
    ``weight_scale``; coordinate-task rows included in H)."""

    evaluation: Evaluation
    visibility: _Visibility
    Jw: np.ndarray  # weighted marker Jacobian, (3m, nv)
    H: np.ndarray  # damped Gauss–Newton matrix J_wᵀJ_w + λI, (nv, nv)
    factor: eigenpy.LLT | None  # its Cholesky factor (None with constraints Φ, H not finite or not PD)
    finite: bool  # whether H is finite
    damping: float  # λ [m²]


class FrameSolver:
    """Constrained Gauss–Newton for one frame at a time, with a persistent warm-started QP."""

    def __init__(self, kin: Kinematics, weights: np.ndarray, settings: GNSettings | None = None) -> None:
        self.kin = kin
        self.settings = settings or GNSettings()
        self.model = kin.model
        self.nv = kin.nv
        self.limits = JointLimits.from_model(self.model)
        # Only the weights' ratios matter: markers and coordinate tasks share one scale.
        self.weight_scale = weight_scale(weights)
        self.sqrt_w = np.sqrt(np.asarray(weights, dtype=float) * self.weight_scale)
        self.n_eq = kin.n_phi  # equality rows of Φ
        self.qp = self._new_qp(self.n_eq)
        self.qp.settings.initial_guess = proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
        self._initialised = False
        self._observable: dict[bytes, bool] = {}
        self._visibilities: dict[bytes, _Visibility] = {}
        self._eye = np.eye(self.nv)
        J_t = kin.task_rows(pin.neutral(kin.model))[1]  # constant
        self._task_normal = self.weight_scale * (J_t.T @ J_t)  # the tasks' part of H
        self._carried_rate: float | None = None
        self._elastic: proxqp.dense.QP | None = None
        self._carried_age = 0
        self._last: Linearisation | None = None  # the last full evaluation (no loop closures)
        self._end_q: np.ndarray | None = None  # where the last converged solve ended
        self._end_slack = -1.0  # a lower bound on its distance to the nearest limit (< 0: unknown)

    def _new_qp(self, n_eq: int) -> proxqp.dense.QP:
        """A dense box-constrained ProxSuite QP with the tolerance and iteration budget of the settings."""
        qp = proxqp.dense.QP(self.nv, n_eq, 0, True)
        qp.settings.eps_abs = self.settings.qp_eps
        qp.settings.eps_rel = 0.0
        qp.settings.verbose = False
        qp.settings.max_iter = self.settings.qp_max_iter
        qp.settings.max_iter_in = self.settings.qp_max_iter_in
        return qp

    def _qp_step(
        self,
        H: np.ndarray,
        g: np.ndarray,
        A: np.ndarray | None,
        b: np.ndarray | None,
        lo: np.ndarray,
        hi: np.ndarray,
    ) -> np.ndarray | None:
        if not self._initialised:
            self.qp.init(H, g, A, b, None, None, None, l_box=lo, u_box=hi)
            self._initialised = True
        else:
            self.qp.update(H=H, g=g, A=A, b=b, l_box=lo, u_box=hi, update_preconditioner=False)
        self.qp.solve()
        if self.qp.results.info.status != proxqp.PROXQP_SOLVED:
            # Once more from scratch: a warm start and a preconditioner from a very different
            # problem (a frame before a gross outlier was left out) can exhaust the budget.
            self.qp.init(H, g, A, b, None, None, None, l_box=lo, u_box=hi)
            self.qp.solve()
        if self.qp.results.info.status == proxqp.PROXQP_SOLVED:
            return self.qp.results.x
        if A is None:
            return None
        return self._elastic_step(H, g, A, b, lo, hi)

    def _elastic_step(
        self, H: np.ndarray, g: np.ndarray, A: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray
    ) -> np.ndarray | None:
        """The step when the linearised loop closures cannot be met inside the bounds: the
        equalities become a stiff penalty ρ‖Aδ − b‖² (always feasible), so Φ still shrinks."""
        if self._elastic is None:
            self._elastic = self._new_qp(0)
        rho = 1e6 * max(H.trace() / self.nv, 1.0)
        He, ge = H + rho * (A.T @ A), g - rho * (A.T @ b)
        self._elastic.init(He, ge, None, None, None, None, None, l_box=lo, u_box=hi)
        self._elastic.solve()
        if self._elastic.results.info.status != proxqp.PROXQP_SOLVED:
            return None
        return self._elastic.results.x

    def _box(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.settings.hard_limits:
            return self.limits.box(q, self.nv, self.settings.max_step)
        return np.full(self.nv, -self.settings.max_step), np.full(self.nv, self.settings.max_step)

    def _rate(self, iteration: int, move: float, previous_move: float, carry: bool) -> float:
        """Estimated linear convergence rate of the iteration (the contraction of the step).

        Two steps alone overestimate it (the first step is still in the fast, nearly quadratic
        phase), so at the second iteration the rate measured in the linear phase of a recent frame
        is used when smaller, but never below the quadratic-phase prediction (the local ratio
        squared); every ``_REFRESH`` frames, and after ``reset``, it is measured again. Without
        ``carry`` (noiseless data, where the absolute tolerance rules) only the local ratio counts.
        """
        if iteration == 1 or previous_move <= 0.0:
            return 0.9
        local = min(math.sqrt(move / previous_move), 0.9)
        if iteration >= 3:
            self._carried_rate, self._carried_age = local, 0
            return local
        self._carried_age += 1
        if not carry or self._carried_rate is None or self._carried_age > _REFRESH:
            return local
        return min(local, max(local * local, self._carried_rate))

    def reset(self) -> None:
        """Forget the carried convergence rate (the next frame does not follow the previous one)."""
        self._carried_rate = None
        self._end_q = None

    def _visibility(self, visible: np.ndarray) -> _Visibility:
        """The weights and residual degrees of freedom of a visibility set (one object per set)."""
        key = visible.tobytes()
        vis = self._visibilities.get(key)
        if vis is None:
            w = self.sqrt_w * visible
            dof = max(3 * int(visible.sum()) - self.nv + self.n_eq, 1)
            unit = bool(np.all(w == 1.0))  # (every marker visible, equal weights: the common case)
            vis = self._visibilities[key] = _Visibility(w, w[:, None], None if unit else w[:, None, None],
                                                        dof, ~visible)
        return vis

    def observable(self, q: np.ndarray, visible: np.ndarray,
                   linearisation: Linearisation | None = None) -> bool:
        """Whether the visible markers determine every degree of freedom (cached per visibility set):
        the smallest eigenvalue of AᵀA above 10⁻¹² times the largest, A the weighted marker
        Jacobian (and coordinate-task rows) at ``q`` in the directions the constraints allow; the
        Jacobian of ``linearisation`` (a solution's, made with the same markers) when given."""
        key = visible.tobytes()
        known = self._observable.get(key)
        if known is None:
            lin = linearisation
            if lin is not None and not self.n_eq and lin.visibility is self._visibility(visible):
                A = lin.H - lin.damping * self._eye  # (coordinate tasks included)
            else:
                A = weighted_jacobian(self.kin, q, self.sqrt_w * visible, self.weight_scale).normal()
            eigenvalues = np.linalg.eigvalsh(A)  # the squared singular values of the weighted Jacobian
            known = bool(eigenvalues.size and eigenvalues[0] > 1e-12 * max(eigenvalues[-1], 1e-24))
            self._observable[key] = known
        return known

    def _normal_equations(
        self,
        q: np.ndarray,
        ev: Evaluation,
        vis: _Visibility,
        zf: np.ndarray,
        last: Linearisation | None = None,
    ) -> tuple[Linearisation, np.ndarray, float]:
        """The damped Gauss–Newton model ½δᵀHδ − gᵀδ of the weighted cost ‖W^½ e‖² [m²] (plus the
        coordinate tasks' ‖r_t‖²) at the evaluated ``q``: (J_w, H), g = J_wᵀ W^½ (z − x) (minus the
        gradient; so the unconstrained step is H⁻¹g) and that cost; ``last``: J_w and H reused (same
        Jacobian and weights). Extra residual rows r(q) ≈ r + R δ (priors, soft tasks) belong here
        too: H += RᵀR, g −= Rᵀr, cost += rᵀr."""
        e = zf - ev.markers  # measured minus model [m], weighted below: g = J_wᵀ e
        if vis.w_jacobian is not None:
            e *= vis.w_column
        e = e.ravel()
        tasks = self.kin.n_tasks
        if last is None:
            Jw = ev.marker_jacobian if vis.w_jacobian is None else ev.marker_jacobian * vis.w_jacobian
            Jw = Jw.reshape(-1, self.nv)
            H = Jw.T @ Jw
            trace = float(np.vdot(Jw, Jw))  # = trace(H); finite iff every entry of H is (|H_ij|² ≤ H_ii H_jj)
            damping = self.settings.damping * trace / self.nv + 1e-12
            H += damping * self._eye
            if tasks:  # coordinate tasks: residual rows r_t + J_t δ, J_t constant
                H += self._task_normal
            finite = math.isfinite(trace)
            factor = None
            # with constraints always the QP; also with one coordinate (eigenpy's LLT.solve then
            # returns a (1, 1) matrix, not a vector)
            if finite and not self.n_eq and self.nv > 1:
                factor = eigenpy.LLT(H)
                if factor.info() != eigenpy.ComputationInfo.Success:
                    factor = None
            last = Linearisation(ev, vis, Jw, H, factor, finite, damping)
        g = last.Jw.T @ e
        cost = float(e @ e)
        if tasks:
            r_t, J_t = self.kin.task_rows(q)
            g -= self.weight_scale * (J_t.T @ r_t)
            cost += self.weight_scale * float(r_t @ r_t)
        return last, g, cost

    def _model(
        self, chord: bool, q: np.ndarray, vis: _Visibility, zf: np.ndarray
    ) -> tuple[Evaluation, Linearisation, np.ndarray, float]:
        """Kinematics and the Gauss–Newton model at ``q``.

        A ``chord`` step (the first iteration of a frame that starts where the previous solve
        ended) keeps the Jacobian of that solve's last evaluation, made within its last, converged
        step of ``q``, and evaluates only the marker positions. Every later iteration evaluates
        everything, so the accepted step is always an exact Gauss–Newton step.
        """
        last = self._last
        if chord and last is not None:
            old = last.evaluation
            ev = Evaluation(self.kin.marker_positions(q), old.marker_jacobian, old.phi, old.phi_jacobian)
            lin, g, cost = self._normal_equations(q, ev, vis, zf, last if vis is last.visibility else None)
            return ev, lin, g, cost
        ev = self.kin.evaluate(q)
        lin, g, cost = self._normal_equations(q, ev, vis, zf)
        self._last = None if self.n_eq else lin
        return ev, lin, g, cost

    def _step(
        self, lin: Linearisation, g: np.ndarray, ev: Evaluation, q: np.ndarray, slack: float
    ) -> tuple[np.ndarray | None, float | None]:
        """The Gauss–Newton step δ, and when it is unconstrained the ``_inside_box`` slack of q + δ
        (else None): the minimiser H⁻¹g (Cholesky) when there is no loop closure and it stays
        inside the box (then it is the QP's solution); the ProxSuite QP otherwise (bounds active,
        or loop closures Φ_q δ = −Φ)."""
        if lin.factor is not None:
            dq = lin.factor.solve(g)
            inside = self._inside_box(q, dq, slack)
            if inside is not None:
                return dq, inside
        lo, hi = self._box(q)
        if self.n_eq:
            return self._qp_step(lin.H, -g, ev.phi_jacobian, -ev.phi, lo, hi), None
        return self._qp_step(lin.H, -g, None, None, lo, hi), None

    def _inside_box(self, q: np.ndarray, dq: np.ndarray, slack: float) -> float | None:
        """Whether the step ``dq`` keeps |δ| ≤ max_step and (hard limits) q inside the limits: None
        when not, else the slack of q + δ, a lower bound [rad or m] on its distance to the nearest
        limit. ``slack`` is that of q (negative: unknown); a step no larger than it needs no test
        of the coordinates, each of which moves by at most max |δ|."""
        s = self.settings
        # (ufunc reductions: the ndarray methods cost a Python call more)
        size = float(np.maximum.reduce(np.abs(dq)))
        if not size <= s.max_step:
            return None
        limits = self.limits
        if not s.hard_limits or not limits.names:
            return math.inf
        if size <= slack:
            return slack - size
        moved = q[limits.q_index] + dq[limits.v_index]
        margin = float(np.minimum.reduce(np.minimum(moved - limits.lower, limits.upper - moved)))
        return margin if margin >= 0.0 else None

    def solve(self, q0: np.ndarray, z: np.ndarray, visible: np.ndarray) -> FrameSolution:
        """Fit one frame.

        Args:
            q0: start configuration (nq,); when it is the ``q`` of the previous converged solution
                (the same array), the first iteration is a cheap chord step.
            z: measured marker positions [m], world frame, (m, 3); rows of invisible markers ignored.
            visible: (m,) bool, the markers that count.
        """
        s = self.settings
        chord = q0 is self._end_q  # then q0 is inside the limits already
        vis = self._visibility(visible)
        zf = np.where(visible[:, None], z, 0.0)
        if not np.maximum.reduce(np.abs(zf), axis=None) < _HUGE:  # its squares would overflow
            return FrameSolution(q0, 0, NON_FINITE, np.full(len(z), np.nan), np.inf)
        q = q0 if chord or not s.hard_limits else self.limits.clip(q0)
        previous_move = np.inf
        slack = self._end_slack if chord else -1.0
        phi_history: list[float] = []
        for it in range(1, s.max_iterations + 1):
            ev, lin, g, residual_cost = self._model(chord and it == 1, q, vis, zf)
            # (a finite cost and H make g finite too: |g_j|² ≤ H_jj · cost)
            if not (lin.finite and math.isfinite(residual_cost)):
                return FrameSolution(q, it, NON_FINITE, np.full(len(z), np.nan), np.inf)
            dq, inside = self._step(lin, g, ev, q, slack)
            unconstrained = inside is not None
            slack = inside if unconstrained else -1.0
            if dq is None:
                status = _UNSATISFIABLE if self.n_eq else "QP failed"
                if self.qp.results.info.status == proxqp.PROXQP_MAX_ITER_REACHED:
                    status = QP_BUDGET
                return FrameSolution(q, it, status, np.full(len(z), np.nan), np.inf)
            q = pin.integrate(self.model, q, dq)  # a new array: q0 is never modified
            if s.hard_limits and not unconstrained:  # (inside the box, q + δ is within the limits)
                self.limits.clip_in_place(q)
            gd = float(g @ dq)
            move = gd if unconstrained else float(dq @ (lin.H @ dq))  # H δ = g unconstrained
            cost = max(residual_cost - 2.0 * gd + move, 0.0)  # after the step
            relative = s.relative_tolerance**2 * cost / vis.dof
            rate = self._rate(it, move, previous_move, carry=relative > s.step_tolerance**2)
            # Linear convergence at rate r leaves an error of about r / (1 − r) times the last step.
            remaining = move * (rate / (1.0 - rate)) ** 2 if it > 1 else move
            previous_move = move
            small_phi = True
            if self.n_eq:
                # With loop closures the accepted last step must be small enough that Φ, exact to
                # first order after it, stays below the tolerance (its second-order change ~ |δ|²).
                phi = float(np.max(np.abs(ev.phi)))
                small_phi = phi < s.constraint_tolerance and np.max(np.abs(dq)) ** 2 < s.constraint_tolerance
                phi_history.append(phi)
                if _stalled(phi_history, s.constraint_tolerance):
                    return FrameSolution(q, it, _UNSATISFIABLE, np.full(len(z), np.nan), np.inf)
            if small_phi and remaining < max(relative, s.step_tolerance**2):
                # Residuals after the last step, to first order (the step is negligibly small).
                r = (ev.marker_jacobian.reshape(-1, self.nv) @ dq).reshape(-1, 3)
                r += ev.markers
                r -= zf  # x − z to first order at the new q
                residuals = np.sqrt(np.add.reduce(r * r, axis=1))
                residuals[vis.hidden] = np.nan
                self._end_q, self._end_slack = q, slack
                return FrameSolution(q, it, CONVERGED, residuals, cost, lin, r)
            if not math.isfinite(move):
                break
        return FrameSolution(q, s.max_iterations, "did not converge", np.full(len(z), np.nan), np.inf)


def weight_scale(weights: np.ndarray) -> float:
    """1 / the mean positive marker weight: the solver multiplies every weight (markers and
    coordinate tasks) by it, so only their ratios matter and scaling all of them changes nothing
    (the QP keeps the scale of the markers' metres)."""
    w = np.asarray(weights, dtype=float)
    positive = w[w > 0]
    return 1.0 / float(positive.mean()) if positive.size else 1.0


def _stalled(history: list[float], tolerance: float, window: int = 6) -> bool:
    """Φ [m] above tolerance whose best value fell by less than 10 % in the last ``window`` iterations:
    the loop closures cannot be met together (inconsistent geometry), so iterating is pointless."""
    if len(history) <= window or history[-1] < max(tolerance, 1e-6):
        return False
    return min(history[-window:]) > 0.9 * min(history[:-window])


def _rigid_fit(local: np.ndarray, measured: np.ndarray) -> pin.SE3:
    """Least-squares rigid transform M with measured ≈ M · local (Kabsch), both (k, 3) [m]."""
    cl, cm = local.mean(axis=0), measured.mean(axis=0)
    U, _, Vt = np.linalg.svd((measured - cm).T @ (local - cl))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    return pin.SE3(R, cm - R @ cl)


def initial_configuration(kin: Kinematics, z: np.ndarray, visible: np.ndarray) -> np.ndarray:
    """A start pose for a frame with no usable neighbour: joints mid-range (or 0), and for a free-flyer
    root the rigid fit of the root segment's visible markers."""
    model = kin.model
    limits = JointLimits.from_model(model)
    q = pin.neutral(model)
    q = limits.clip(q)
    if kin.skeleton.root == "free":
        on_root = np.flatnonzero((kin.marker_joints == 1) & visible)
        if len(on_root) >= 3:
            M = _rigid_fit(kin.marker_local[on_root], z[on_root])
            q[:7] = pin.SE3ToXYZQUAT(M)
        elif visible.any():
            q[:3] = np.nanmean(z[visible], axis=0)
    return q


def start_configurations(kin: Kinematics, z: np.ndarray, visible: np.ndarray, count: int,
                         seed: int = 0, root: np.ndarray | None = None) -> list[np.ndarray]:
    """``count`` more start poses after ``initial_configuration`` (``root``, when already
    computed), the root placed the same way: the joints at mid-range, then seeded random joint
    angles in the middle half of their ranges."""
    limits = JointLimits.from_model(kin.model)
    root = initial_configuration(kin, z, visible) if root is None else root
    rng = np.random.default_rng(seed)
    starts = []
    for k in range(count):
        q = root.copy()
        u = np.full(len(limits.lower), 0.5) if k == 0 else rng.uniform(0.25, 0.75, len(limits.lower))
        q[limits.q_index] = limits.lower + u * (limits.upper - limits.lower)
        starts.append(q)
    return starts


def _rms(sol: FrameSolution) -> float:
    """Marker RMS [m] of a converged frame (inf otherwise)."""
    if sol.status != CONVERGED:
        return math.inf
    r = sol.residuals[np.isfinite(sol.residuals)]
    return float(np.sqrt(np.mean(r * r))) if r.size else 0.0


def _solve_afresh(solver: FrameSolver, solve: Callable[[np.ndarray, np.ndarray, np.ndarray], FrameSolution],
                  q0: np.ndarray, z: np.ndarray, vis: np.ndarray, restart: bool = True) -> FrameSolution:
    """A frame with no previous solution: from ``q0``, then (``restart``), when that fails or fits
    badly (a wrong basin: the limbs folded the wrong way), from other starts. A restart replaces
    the first fit only when it fits within ``restart_rms``: a merely better but still poor fit is
    often a wrong basin too, and would be passed on to the frames after it (the first fit, when
    it fails, lets a later frame start afresh, and the sweeps fill the frames before it in)."""
    settings = solver.settings
    solver.reset()
    best = solve(q0, z, vis)
    if not restart or _rms(best) <= settings.restart_rms or not settings.restarts:
        return best
    for q in start_configurations(solver.kin, z, vis, settings.restarts):
        solver.reset()
        sol = solve(q, z, vis)
        if _rms(sol) <= settings.restart_rms:
            solver.reset()
            return sol
    solver.reset()
    return best


class FrameTracker:
    """Gauss–Newton frame after frame, each starting from the previous solution: the per-frame policy
    of a trial (too few markers, observability, sudden jumps re-solved, a fresh start after a
    failure) with the state it carries from one frame to the next. ``fit_trajectory`` is this loop
    over a trial; the online filter calls ``step`` on each incoming frame."""

    def __init__(self, kin: Kinematics, weights: np.ndarray, settings: GNSettings | None = None,
                 robust: RobustSettings | None = None, unlabelled: np.ndarray | None = None) -> None:
        from .robust import RobustGate, RobustSettings

        self.kin = kin
        self.settings = settings or GNSettings()
        self.solver = FrameSolver(kin, weights, self.settings)
        robust = robust or RobustSettings()
        # outliers and label swaps (``robust.RobustGate``): its solve, and what it decided
        self.gate = RobustGate(self.solver, robust, unlabelled) if robust.enabled else None
        self.solve = self.gate.solve if self.gate else self.solver.solve
        self.positive = np.asarray(weights) > 0
        self.needed = kin.nv - kin.n_phi  # 3 × visible markers needed at least
        self.scale = np.zeros(kin.nv)  # running mean of |frame-to-frame change| per coordinate
        self.settled = 0
        self.prev: np.ndarray | None = None
        self.jumps: list[dict] = []
        self.frames = 0
        self.solved_any, self.fresh = False, 0  # restarts: only until a first frame is solved
        self.from_previous = False  # whether the last frame started from the previous solution

    def step(self, z: np.ndarray) -> FrameSolution:
        """Solve the next frame ``z`` (m, 3) [m], world frame, NaN = missing."""
        kin, solver, settings, model = self.kin, self.solver, self.settings, self.kin.model
        k = self.frames
        self.frames += 1
        vis = np.logical_and.reduce(np.isfinite(z), axis=1)
        vis &= self.positive
        prev = self.prev
        self.from_previous = prev is not None
        if 3 * np.count_nonzero(vis) < self.needed or (
            prev is None and not solver.observable(initial := initial_configuration(kin, z, vis), vis)
        ):
            sol = FrameSolution(np.full(kin.nq, np.nan), 0, TOO_FEW, np.full(len(z), np.nan), np.inf)
        elif prev is None:
            sol = _solve_afresh(solver, self.solve, initial, z, vis,
                                restart=not self.solved_any and self.fresh < 3)
            self.fresh += 1
        else:
            sol = self.solve(prev, z, vis)
            if sol.status == CONVERGED and not solver.observable(sol.q, vis, sol.linearisation):
                sol.status = TOO_FEW
        if sol.status == CONVERGED and prev is not None:
            step = np.abs(pin.difference(model, prev, sol.q))
            # (a jump exceeds jump_floor: a smaller change needs no test per coordinate)
            if self.settled >= 5 and np.maximum.reduce(step) > settings.jump_floor:
                bad = step > np.maximum(settings.jump_factor * self.scale, settings.jump_floor)
                if np.logical_or.reduce(bad):
                    sol, step = _resolve_jump(solver, self.solve, sol, prev, z, vis, step, bad, k,
                                              self.jumps)
            if self.settled >= 5:
                self.scale += 0.1 * (step - self.scale)
            else:
                self.scale += (step - self.scale) / (self.settled + 1)
            self.settled += 1
        if self.gate:
            self.gate.accept(k, sol)
        if sol.status == CONVERGED:
            self.prev = sol.q
            self.solved_any = True
        else:
            self.prev = None
            self.settled = 0
            self.scale[:] = 0.0
        return sol


@one_blas_thread
def fit_trajectory(
    kin: Kinematics,
    positions: np.ndarray,
    weights: np.ndarray,
    settings: GNSettings | None = None,
    progress: Callable[[int], None] | None = None,
    robust: RobustSettings | None = None,
    unlabelled: np.ndarray | None = None,
) -> TrajectoryFit:
    """Reconstruct every frame of a trial (``FrameTracker`` over its frames).

    Args:
        kin: kinematics of the model and marker map.
        positions: measured markers [m], world frame, (n, m, 3) in map order; NaN = missing.
        weights: marker weights (m,).
        settings: solver options.
        progress: called with the number of frames done, now and then.
        robust: outlier and swap handling (``robust.RobustSettings``; on by default).
        unlabelled: the trial's unlabelled points [m] (n, u, 3), NaN = missing: the gate tries the
            nearest in place of a marker it leaves out.

    A frame with too few visible markers, or that does not converge, is a NaN row with its reason in
    ``status``; the next frame starts afresh. Each frame starts from the previous solution (a
    constant-velocity prediction would amplify the previous frames' noise and cost iterations).
    """
    tracker = FrameTracker(kin, weights, settings, robust, unlabelled)
    n, m = positions.shape[:2]
    from_previous = np.zeros(n, dtype=bool)  # frames started from the previous frame's solution
    Q = np.full((n, kin.nq), np.nan)
    status: list[str] = []
    iterations = np.zeros(n, dtype=int)
    residuals = np.full((n, m), np.nan)
    t0 = time.perf_counter()
    for k in range(n):
        sol = tracker.step(positions[k])
        from_previous[k] = tracker.from_previous
        status.append(sol.status)
        iterations[k] = sol.iterations
        if sol.status == CONVERGED:
            Q[k] = sol.q
            residuals[k] = sol.residuals
        if progress is not None and (k % 256 == 255 or k == n - 1):
            progress(k + 1)
    # Backward from every successor; forward only where the pass above did not start from the
    # predecessor's solution as it now stands. Samples the gate left out stay out; frames with
    # exchanged labels are left as they are.
    gate, solver = tracker.gate, tracker.solver
    visible = np.all(np.isfinite(positions), axis=2) & (np.asarray(weights) > 0)[None, :]
    enough = 3 * visible.sum(axis=1) >= kin.nv - kin.n_phi
    usable, kept = visible.copy(), np.ones(n, dtype=bool)
    if gate:
        for o in gate.outliers:
            usable[o.frame, o.marker] = False
        for w in gate.swaps:
            kept[w.first : w.last + 1] = False
    changed = _sweep(solver, positions, usable, enough, range(n - 2, -1, -1), Q, status, iterations,
                     residuals, kept, weights)
    _sweep(solver, positions, usable, enough, range(1, n), Q, status, iterations, residuals,
           kept & (~from_previous | np.roll(changed, 1)), weights)
    seconds = time.perf_counter() - t0
    fit = TrajectoryFit(Q, status, iterations, residuals,
                        tracker.solver.limits.at_limit_trajectory(Q), tracker.jumps, seconds)
    if tracker.gate:
        fit.outliers, fit.swaps = tracker.gate.outliers, tracker.gate.swaps
    return fit


def _sweep(solver: FrameSolver, positions: np.ndarray, visible: np.ndarray, enough: np.ndarray,
           order: range, Q: np.ndarray, status: list[str], iterations: np.ndarray,
           residuals: np.ndarray, candidates: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Re-solve, in ``order`` (backward: step −1), each of the ``candidates`` frames that failed
    or fits worse than its neighbour just before it in that order and above ``restart_rms``
    (marker RMS) while more than ``jump_floor`` away from it in some coordinate, from the
    neighbour's solution; a better fit replaces it (in place). A run of
    frames that started in a wrong basin is recovered from the frames after it where the fit
    found the right one. Returns the frames replaced (n,)."""
    step = order.step
    model, jump_floor = solver.model, solver.settings.jump_floor
    changed = np.zeros(len(Q), dtype=bool)
    finite = np.isfinite(residuals)
    count = finite.sum(axis=1)
    squares = np.where(finite, residuals, 0.0) ** 2
    rms = np.sqrt(squares.sum(axis=1) / np.maximum(count, 1))
    # Only a failed frame or one above restart_rms can be re-solved: the rest are skipped at once.
    needs = candidates & enough & ((rms > solver.settings.restart_rms) | (count == 0))
    for k in order:
        j = k - step
        if not needs[k] or status[j] != CONVERGED or status[k] == TOO_FEW:
            continue
        if status[k] == CONVERGED and (
            rms[k] <= max(solver.settings.restart_rms, rms[j])
            # within jump_floor of the neighbour: already in its basin, a re-solve from it ends
            # where this fit is (on noisy trials most frames fit worse than a neighbour by chance)
            or np.maximum.reduce(np.abs(pin.difference(model, Q[j], Q[k]))) < jump_floor
        ):
            continue
        solver.reset()
        sol = solver.solve(Q[j], positions[k], visible[k])
        if sol.status != CONVERGED:  # once more with a QP that carries nothing over
            sol = FrameSolver(solver.kin, weights, solver.settings).solve(Q[j], positions[k], visible[k])
        if sol.status != CONVERGED or not solver.observable(sol.q, visible[k], sol.linearisation):
            continue
        if status[k] != CONVERGED or _rms(sol) < rms[k]:
            Q[k], status[k], iterations[k], residuals[k] = sol.q, CONVERGED, sol.iterations, sol.residuals
            rms[k] = _rms(sol)
            changed[k] = True
    solver.reset()
    return changed


def _resolve_jump(
    solver: FrameSolver,
    solve: Callable[[np.ndarray, np.ndarray, np.ndarray], FrameSolution],
    sol: FrameSolution,
    prev: np.ndarray,
    z: np.ndarray,
    vis: np.ndarray,
    step: np.ndarray,
    bad: np.ndarray,
    k: int,
    jumps: list[dict],
) -> tuple[FrameSolution, np.ndarray]:
    """Re-solve a frame whose solution jumped away from the previous one; keep the better fit."""
    retry = solve(prev, z, vis)
    resolved = retry.status == CONVERGED and retry.cost < sol.cost - 1e-12
    if resolved:
        sol = retry
        step = np.abs(pin.difference(solver.model, prev, sol.q))
    worst = int(np.argmax(np.where(bad, step, 0.0)))
    jumps.append({"frame": k, "coordinate": worst, "size": float(step[worst]), "resolved": resolved})
    return sol, step
