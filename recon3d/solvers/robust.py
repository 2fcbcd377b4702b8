"""Robust per-frame reconstruction: marker samples that do not fit the model are left out, swapped
labels are exchanged back, and every decision is recorded.

After a frame converges, each used marker i gets the leave-one-out statistic

    t_i = ẽ_iᵀ (I₃ − H_ii)⁻¹ ẽ_i / σ²,    ẽ_i = √w_i e_i,

with e_i = z_i − x_i(q) its residual [m], w_i its weight, σ the noise of a unit-weight marker and
H_ii the 3×3 diagonal block of the hat matrix A (AᵀA)⁻¹ Aᵀ of the weighted marker Jacobian A = W^½ J N
(N: the directions the constraints allow; coordinate-task rows count in AᵀA). t_i is the squared
distance between the measured marker and where the other markers put it, in units of its standard
deviation: χ²(3) for a Gaussian sample. A marker left out is tested the same way with I₃ + H_ii (its
predicted residual). The worst marker above K² (K = ``outlier_sigma``) is left out and the frame
solved again from the same start (from the fit itself when t < ``MARGINAL`` · K², a sample that
barely moved it), while the frame stays observable; when the two worst both exceed K², their labels
are exchanged first (when that lowers their weighted squared residuals at the fit) and the exchange
kept if both then fit. A frame that does not converge leaves
out the marker farthest from the model at its start. Exchanges and left-out markers (but the
marginal ones) carry over to the next frame, where they are tested again: a left-out marker that
fits is taken back, and a swap ends when the exchanged pair stops fitting and the trial's labels fit
(or when a frame cannot be solved with them). A frame whose fit, with markers left out, jumps from
the previous frame (a coordinate by more than ``jump_floor``, and more than twice as far as the fit
with every visible marker) keeps the fit with every marker: the markers left then determine a
direction poorly (a straight elbow leaves the upper arm's rotation to two markers) and the fit
without the others follows the model error of the rest. When the trial has unlabelled points (C3D
``*NN``), a marker still left out once the frame fits is tried with the nearest of them within
``RELABEL_RADIUS`` · K σ of its model position: the point takes the sample's place when the frame
solved with it has every statistic below K² (the labelled sample stays an outlier, recorded with the
point).

Every statistic comes from the frame's last Gauss–Newton model (its Jacobian and normal matrix,
within the negligible last step of the solution) and the solver's first-order residuals: judging a
frame costs no kinematics evaluation (with loop closures: one, at the solution, for the directions
they allow). The cheap path of a clean frame is one solve and a screen:
its statistics with the matrices M_i kept for the same visible markers, or, when some markers are
missing, for the widest kept set that holds the ones visible (at most ``REFRESH`` frames old); a
frame they do not pass is tested with its own, and only a frame with a t above K² by its own
matrices is gated. The screen compares each residual norm with √(σ²/λ_i), λ_i the largest
absolute row sum of the kept w_i M_i / K² (Gershgorin: at least its largest eigenvalue), and
evaluates the exact form only for the markers beyond it.
(Kept matrices drift with the posture, and a missing marker raises its
neighbours' leverage, which the wider set's M_i do not show: on clean walking a stale t is within
0.65–1.5× the exact one for 98 % of the samples, so a sample up to a few times beyond K² can pass
the screen; the faults this gate is for are hundreds of σ² away.)

σ is ``marker_noise`` when given, else the pooled estimate Σ w|e|² / Σ(3 m_used − d) over the frames
accepted so far (the degrees-of-freedom correction of ``uncertainty.estimate_marker_noise``); before
``MIN_DOF`` degrees of freedom are pooled, the frame's own median statistic over the median of χ²(3).
The screen uses the pooled σ from ``SCREEN_DOF`` degrees of freedom on (a few frames: a σ² 25 %
too large passes samples up to 1.1 K σ, while the faults are hundreds of σ away); the first frames
are gated by their own statistics.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from ..exceptions import InputError, number
from ..kinematics import Kinematics
from ..manifold import loop_dimension, weighted_jacobian
from .gauss_newton import CONVERGED, FrameSolution, FrameSolver

OUTLIER_SIGMA = 4.5  # default K: χ²(3) > 4.5² has probability 1.5e-4 for a Gaussian sample
MIN_DOF = 300  # pooled degrees of freedom before the pooled σ replaces the per-frame median
SCREEN_DOF = 30  # pooled degrees of freedom before the screen uses the pooled σ (module docstring)
MIN_SIGMA = 1e-4  # [m] floor of σ: below it the residuals are convergence error, not noise
REFRESH = 100  # frames the screen's matrices of a visibility set are kept (module docstring)
POOL_EVERY = 100  # accepted frames between updates of the pooled σ
CHI2_3_MEDIAN = 2.3659738843753377  # median of χ²(3) (a literal: scipy.special costs 0.3 s of start-up)
UNTESTABLE = 1e-3  # regularisation of I − H_ii: directions only marker i determines weigh 1/ε
# An unlabelled point is tried in place of a left-out marker within RELABEL_RADIUS · K σ/√w_i of the
# model marker (the fit with it then decides).
RELABEL_RADIUS = 3.0
# A sample left out with t below MARGINAL · K² (within 2K σ for the default 4) barely moved the
# fit: the frame is solved again from that fit, and the next frame starts with every marker (a
# Gaussian tail sample does not repeat; a fault that persists is left out there again).
MARGINAL = 4.0


@dataclass(frozen=True)
class RobustSettings:
    """Outlier and swap handling of the Gauss–Newton fit (and the filters' innovation gate).

    Attributes:
        enabled: False restores plain least squares.
        outlier_sigma: K, the threshold on the normalised residual √t (χ²(3) per marker).
        marker_noise: σ [m] of a unit-weight marker; estimated from the trial when None.
    """

    enabled: bool = True
    outlier_sigma: float = OUTLIER_SIGMA
    marker_noise: float | None = None

    def __post_init__(self) -> None:
        """``enabled`` a bool, K and σ (when given) positive numbers (an ``InputError`` otherwise)."""
        if not isinstance(self.enabled, bool):
            raise InputError(f"RobustSettings.enabled must be True or False, got {self.enabled!r}",
                             "enabled")
        number("RobustSettings.outlier_sigma", self.outlier_sigma, positive=True)
        if self.marker_noise is not None:
            number("RobustSettings.marker_noise", self.marker_noise, positive=True)


@dataclass(frozen=True)
class Outlier:
    """A marker sample left out: frame, marker index (map order), residual [m], √t [σ], the
    ``stage`` that left it out (``gn``, or ``filter`` for the innovation gate), and the unlabelled
    ``point`` (index in ``Trial.unlabelled``) the fit used in its place, if any."""

    frame: int
    marker: int
    residual_m: float
    residual_sigma: float
    stage: str = "gn"
    point: int | None = None


@dataclass
class Swap:
    """Two markers (map order) whose labels were exchanged from frame ``first`` to ``last``."""

    markers: tuple[int, int]
    first: int
    last: int


@dataclass(frozen=True)
class FrameDecision:
    """How a frame's solution used the measurements: ``labels`` (m,) measured row per map marker
    (the identity without swaps), ``used`` (m,) markers in the solution, ``statistics`` (m,) t and
    ``residuals`` (m,) [m] of the labelled samples (for a marker left out in this frame, t is the
    statistic that left it out), ``points`` (m,) the unlabelled point used in
    place of a marker's labelled sample (−1: none)."""

    labels: np.ndarray
    used: np.ndarray
    statistics: np.ndarray
    residuals: np.ndarray
    points: np.ndarray


def _inverse(S: np.ndarray) -> np.ndarray:
    """S⁻¹, or the pseudo-inverse when S is singular (a pose where the markers do not fix every
    degree of freedom: the hat matrix is then the projection onto what they do fix)."""
    try:
        return np.linalg.inv(S)
    except np.linalg.LinAlgError:
        return np.linalg.pinv(S)


def hat_blocks(J: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """Diagonal blocks J_i N⁻¹ J_iᵀ (m, 3, 3) of the rows of ``J`` (m, 3, d) with the normal matrix
    ``normal`` N (d, d) (its pseudo-inverse when singular: a pose where the markers do not fix
    every degree of freedom gives the projection onto what they do fix)."""
    m, _, d = J.shape
    JC = (J.reshape(-1, d) @ _inverse(normal)).reshape(m, 3, d)
    return JC @ J.transpose(0, 2, 1)


class Leverage:
    """Diagonal blocks H_ii = J_i (AᵀA)⁻¹ J_iᵀ (m, 3, 3) of the hat matrix of a weighted Jacobian
    ``J`` (m, 3, d) with coordinate-task rows ``tasks`` (t, d), A the rows of the ``used`` markers
    and the tasks; for a marker outside A, the same form gives its predicted-residual block."""

    def __init__(self, J: np.ndarray, tasks: np.ndarray, used: np.ndarray) -> None:
        A = J[used].reshape(-1, J.shape[2])
        self.J, self.tasks, self.used = J, tasks, used
        self.hat = hat_blocks(J, A.T @ A + tasks.T @ tasks)


def statistic_matrices(hat: np.ndarray, used: np.ndarray, tested: np.ndarray) -> np.ndarray:
    """M_i (m, 3, 3) of the statistics σ² t_i = ẽ_iᵀ M_i ẽ_i from the hat blocks H_ii: (I₃ − H_ii +
    εI₃)⁻¹ for the ``used`` markers (ε = ``UNTESTABLE`` bounds the weight of a direction only marker
    i determines, where its residual is zero), (I₃ + H_ii)⁻¹ for the ``tested`` ones left out, 0
    elsewhere."""
    sign = np.where(used, -1.0, 1.0)[:, None, None]
    M = np.linalg.inv(sign * hat + (1.0 + UNTESTABLE * used)[:, None, None] * np.eye(3))  # all PD
    M[~(used | tested)] = 0.0
    return M


def marker_statistics(
    kin: Kinematics,
    q: np.ndarray,
    z: np.ndarray,
    used: np.ndarray,
    tested: np.ndarray,
    sqrt_w: np.ndarray,
    weight_scale: float = 1.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, Leverage]:
    """Unnormalised statistics σ² t (m,) [m²] and residual norms (m,) [m] at ``q``: leave-one-out for
    the ``used`` markers, predicted residual for the ``tested`` ones left out; NaN elsewhere. Also
    their matrices M (m, 3, 3) (``statistic_matrices``) and the ``Leverage`` of the frame.

    Args:
        kin: kinematics of the model and marker map.
        q: the frame's solution (nq,).
        z: measured markers [m], world frame, (m, 3).
        used: (m,) bool, markers the solution used.
        tested: (m,) bool, markers left out to be tested.
        sqrt_w: √ of the marker weights (m,), as the solver scales them.
        weight_scale: the solver's scale of the coordinate-task weights (``FrameSolver.weight_scale``).
    """
    markers, J, tasks, _ = weighted_jacobian(kin, q, sqrt_w, weight_scale)
    leverage = Leverage(J, tasks, used)
    M = statistic_matrices(leverage.hat, used, tested)
    e = (z - markers) * sqrt_w[:, None]
    stat = np.einsum("ij,ijk,ik->i", e, M, e)
    considered = used | tested
    stat[~considered] = np.nan
    residuals = np.linalg.norm(z - markers, axis=1)
    residuals[~considered] = np.nan
    return stat, residuals, M, leverage


class Screen:
    """The kept matrices of a visibility set, with which a clean frame is passed without its own.

    Attributes:
        frame: the frame they were computed at.
        used: (m,) the markers of the set.
        matrices: w_i M_i / K² (m, 3, 3) (zero for markers outside the set).
        bound: each one's largest absolute row sum (m,), Gershgorin's bound on its largest
            eigenvalue (within 4–8 % of it at the median on walking): eᵀ (w_i M_i / K²) e ≤
            bound_i |e|².
    """

    __slots__ = ("frame", "used", "matrices", "bound", "_sigma2", "_limit")

    def __init__(self, frame: int, used: np.ndarray, matrices: np.ndarray) -> None:
        self.frame, self.used, self.matrices = frame, used, matrices
        self.bound = np.maximum.reduce(np.add.reduce(np.abs(matrices), axis=2), axis=1)
        self._sigma2, self._limit = math.nan, self.bound

    def passes(self, sol: FrameSolution, sigma2: float) -> bool:
        """Whether every marker the converged ``sol`` used has eᵀ (w_i M_i / K²) e ≤ ``sigma2``
        [m²]: first by the bound on the eigenvalues, as a limit √(σ²/bound_i) on its residual norm (NaN for
        markers it did not use), then the exact form for the few markers beyond their limit."""
        if sigma2 != self._sigma2:
            with np.errstate(divide="ignore"):
                self._sigma2, self._limit = sigma2, np.sqrt(sigma2 / self.bound)
        over = (sol.residuals > self._limit).nonzero()[0]
        if not len(over):
            return True
        e, M = sol.residual_vectors, self.matrices
        # (usually one marker: products of 3-vectors cost less than any array expression)
        for i in over:
            ei = e[i]
            if ei.dot(M[i].dot(ei)) > sigma2:
                return False
        return True


class RobustGate:
    """Per-frame gating around a ``FrameSolver``. ``solve`` is pure (it starts from the labels and
    left-out markers of the last accepted frame, so a frame may be solved more than once);
    ``accept`` commits the solution frame k keeps, records it and carries it to the next frame."""

    def __init__(self, solver: FrameSolver, settings: RobustSettings,
                 unlabelled: np.ndarray | None = None) -> None:
        self.solver = solver
        self.settings = settings
        self.unlabelled = unlabelled  # (n, u, 3) [m] the trial's unlabelled points, or None
        self.kin = solver.kin
        m = self.kin.n_markers
        self.outliers: list[Outlier] = []
        self.swaps: list[Swap] = []
        self.identity = np.arange(m)
        self.labels = self.identity
        self.left_out = np.zeros(m, dtype=bool)
        self.threshold = settings.outlier_sigma**2
        self.max_left_out = max(2, m // 4)
        self.weights = solver.sqrt_w**2
        self._sum = 0.0  # pooled Σ w|e|² [m²]
        self._dof = 0  # pooled degrees of freedom
        self._open: dict[tuple[int, int], Swap] = {}
        self._dimension: int | None = None
        self._screen: dict[bytes, Screen] = {}  # per marker set
        # the kept set with the most markers: the screen of a frame that lacks some of them
        self._widest: Screen | None = None
        self._frame = 0
        self._visible = np.zeros(m, dtype=bool)
        self._nobody = np.zeros(m, dtype=bool)  # no marker tested
        self._previous: np.ndarray | None = None  # the solution of the frame before
        self._identity = np.eye(self.kin.nv)
        # residuals [m] of the accepted frames not pooled yet (rows, NaN where unused): copied, so the
        # solutions' own arrays are not held
        self._pending = np.empty((POOL_EVERY, m))
        self._pending_count = 0
        self._carried = False  # a swap or a left-out marker carries over to the next frame
        # the matrices of the last solution judged with every marker it used (solution, M)
        self._own: tuple[FrameSolution, np.ndarray] | None = None
        # σ² of the screen: given, or pooled over SCREEN_DOF (MIN_DOF: then also the statistics'),
        # else None.
        self._screen_sigma2 = None if settings.marker_noise is None else self._sigma2()

    def _sigma2(self, stat: np.ndarray | None = None, used: np.ndarray | None = None) -> float:
        """σ² [m²] for the frame: given, pooled, or (``stat`` in m²) the frame's median statistic."""
        if self.settings.marker_noise is not None:
            return self.settings.marker_noise**2
        if self._dof >= MIN_DOF or stat is None:
            sigma2 = self._sum / max(self._dof, 1)
        else:
            sigma2 = float(np.median(stat[used])) / CHI2_3_MEDIAN if used.any() else 0.0
        return max(sigma2, MIN_SIGMA**2)

    def _matrices(self, sol: FrameSolution, z: np.ndarray, used: np.ndarray,
                  tested: np.ndarray) -> np.ndarray:
        """The statistic matrices M (m, 3, 3) (``statistic_matrices``) of a converged frame: from
        its last Gauss–Newton model (Jacobian and the factorised normal matrix, coordinate tasks
        included; no kinematics evaluation), or, with loop closures, at its ``q`` in the
        directions they allow."""
        own = not np.logical_or.reduce(tested)
        if own and self._own is not None and self._own[0] is sol:
            return self._own[1]  # (the screen's, for the same solution)
        lin = sol.linearisation
        if lin is None or lin.factor is None:
            M = marker_statistics(self.kin, sol.q, z, used, tested, self.solver.sqrt_w,
                                  self.solver.weight_scale)[2]
        else:
            J = lin.evaluation.marker_jacobian * self.solver.sqrt_w[:, None, None]
            m, _, d = J.shape
            JC = (J.reshape(-1, d) @ lin.factor.solve(self._identity)).reshape(m, 3, d)
            M = statistic_matrices(JC @ J.transpose(0, 2, 1), used, tested)
        if own:
            self._own = (sol, M)
        return M

    def _statistics(
        self, sol: FrameSolution, z: np.ndarray, used: np.ndarray, tested: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Statistics t (m,) in units of σ² and residual norms [m] of a converged frame (NaN for
        markers neither ``used`` nor ``tested``), to first order at its solution; the matrices of a
        frame without left-out markers are kept for the screen."""
        M = self._matrices(sol, z, used, tested)
        r = sol.residual_vectors.copy()  # x − z where used, x elsewhere
        r[tested] -= z[tested]
        considered = used | tested
        r[~considered] = 0.0
        e = r * self.solver.sqrt_w[:, None]
        stat = np.einsum("ij,ijk,ik->i", e, M, e)
        stat[~considered] = np.nan
        res = np.sqrt(np.add.reduce(r * r, axis=1))
        res[~considered] = np.nan
        if not tested.any():
            self._keep_screen(used, M, self._frame)
        return stat / self._sigma2(stat, used), res

    def _keep_screen(self, used: np.ndarray, M: np.ndarray, frame: int) -> Screen:
        """Keep the screen of frame ``frame`` for the markers ``used``: its matrices w_i M_i / K²
        (m, 3, 3), with which eᵀ (w_i M_i / K²) e ≤ σ² for every residual e [m] means every t ≤ K²."""
        matrices = M * (self.weights / self.threshold)[:, None, None]
        entry = Screen(frame, used.copy(), matrices)
        self._screen[used.tobytes()] = entry
        widest = self._widest
        if widest is None or frame - widest.frame > REFRESH or used.sum() >= widest.used.sum():
            self._widest = entry
        return entry

    def _passes_screen(self, sol: FrameSolution, z: np.ndarray, used: np.ndarray) -> bool:
        """Whether a converged frame without left-out markers has every t below K²: with the kept
        matrices of the same markers (at most ``REFRESH`` frames old), else, or when those do not
        pass it, with its own."""
        sigma2 = self._screen_sigma2
        if sigma2 is None:
            return False
        entry = self._screen.get(used.tobytes())
        if entry is not None and self._frame - entry.frame <= REFRESH:
            if entry.passes(sol, sigma2):
                return True
        elif (widest := self._widest) is not None and self._frame - widest.frame <= REFRESH and not (
            np.logical_or.reduce(used & ~widest.used)
        ):  # markers missing from the widest kept set: its matrices for the ones used
            if widest.passes(sol, sigma2):
                return True
        if not self.solver.observable(sol.q, used, sol.linearisation):
            return False  # the caller reports the frame; nothing to screen
        return self._keep_screen(used, self._matrices(sol, z, used, self._nobody), self._frame).passes(
            sol, sigma2)

    def _can_leave_out(self, q0: np.ndarray, used: np.ndarray, i: int) -> bool:
        """Whether marker i may be left out too: within the per-frame limit and still observable."""
        trial = used.copy()
        trial[i] = False
        return int((self._visible & ~trial).sum()) <= self.max_left_out and self.solver.observable(q0, trial)

    def solve(self, q0: np.ndarray, z: np.ndarray, visible: np.ndarray) -> FrameSolution:
        """Solve one frame from ``q0`` with the measured ``z`` (m, 3) [m] and ``visible`` (m,),
        leaving out and exchanging markers as described in the module's docstring."""
        solver = self.solver
        if not self._carried:
            self._visible = visible
            sol = solver.solve(q0, z, visible)
            if sol.status == CONVERGED and self._passes_screen(sol, z, visible):
                return sol  # the cheap path: one solve, no Jacobian
            return self._robust(q0, z, self.labels.copy(), visible.copy(), sol)
        labels = self.labels.copy()
        self._visible = visible[labels]
        zl, used = z[labels], self._visible & ~self.left_out
        sol = solver.solve(q0, zl, used) if solver.observable(q0, used) else None
        if sol is None or sol.status != CONVERGED:
            # What the previous frame carried does not fit this one: start from the trial's labels.
            labels, zl, self._visible = self.identity.copy(), z, visible
            used = visible.copy()
            sol = solver.solve(q0, z, used)
        return self._robust(q0, zl, labels, used, sol)

    def _robust(
        self,
        q0: np.ndarray,
        zl: np.ndarray,
        labels: np.ndarray,
        used: np.ndarray,
        sol: FrameSolution,
    ) -> FrameSolution:
        """The gating loop from a first solution ``sol`` with ``used`` markers of ``zl`` (measured
        rows in map order by ``labels``)."""
        solver, K2 = self.solver, self.threshold
        rejected = np.zeros_like(used)  # left out in this frame: not re-admitted in it
        stat = np.full(len(zl), np.nan)
        decided = np.full(len(zl), np.nan)  # the statistic that left a marker out in this frame
        points = np.full(len(zl), -1)
        res = sol.residuals
        best: tuple[FrameSolution, np.ndarray, np.ndarray, np.ndarray] | None = None
        initial = None  # the first converged solution with its markers, statistics and labels
        for _ in range(2 * self.max_left_out + 2):
            if sol.status != CONVERGED and best is not None:
                # Once more from the last converged solution; a converged solution is never traded
                # for a failure.
                sol = solver.solve(best[0].q, zl, used)
                if sol.status != CONVERGED:
                    sol, used, stat, res = best
                    break
            if sol.status != CONVERGED:
                # Not converged: leave out the marker farthest from the model at the start.
                far = np.linalg.norm(zl - self.kin.marker_positions(q0), axis=1)
                far = np.where(used, far * solver.sqrt_w, -1.0)
                i = int(np.argmax(far))
                if far[i] < 0 or not self._can_leave_out(q0, used, i):
                    break
                used[i], rejected[i] = False, True
                sol = solver.solve(q0, zl, used)
                continue
            if not solver.observable(sol.q, used, sol.linearisation):
                break  # the caller reports the frame; nothing can be tested
            left = self._visible & ~used
            stat, res = self._statistics(sol, zl, used, left)
            best = (sol, used.copy(), stat, res)
            if initial is None:
                initial = (sol, used.copy(), stat, res, zl, labels.copy())
            inside = np.where(used, stat, -np.inf)
            worst = int(np.argmax(inside))
            if (largest := inside[worst]) > K2:
                inside[worst] = -np.inf
                second = int(np.argmax(inside))
                if inside[second] > K2:
                    swapped = self._try_exchange(q0, zl, used, worst, second, sol)
                    if swapped is not None:
                        sol, zl = swapped
                        labels[[worst, second]] = labels[[second, worst]]
                        continue
                if not self._can_leave_out(q0, used, worst):
                    break
                used[worst], rejected[worst] = False, True
                decided[worst] = largest
                sol = solver.solve(sol.q if largest < MARGINAL * K2 else q0, zl, used)
                continue
            back = left & ~rejected & (stat <= K2)  # (NaN: not tested)
            if not back.any():
                if self.unlabelled is not None and left.any():
                    sol, zl, used, stat, res = self._try_unlabelled(sol, zl, used, left, stat, res,
                                                                    points)
                break
            used |= back
            sol = solver.solve(sol.q, zl, used)  # from the fit without them: a few steps away
        if sol.status == CONVERGED and self._jumped(sol, self._visible & ~used):
            # the fit with every visible marker (the first one when the labels did not change)
            same = initial is not None and np.array_equal(labels, initial[5]) and (
                np.array_equal(initial[1], self._visible))
            plain = initial[0] if same else solver.solve(q0, zl, self._visible.copy())
            if plain.status == CONVERGED and self._follows_the_rest(sol, plain):
                used = self._visible.copy()
                sol, (stat, res) = plain, self._statistics(plain, zl, used, self._nobody)
                decided[:], points[:] = np.nan, -1
        sol.residuals = np.where(used, sol.residuals, np.nan)
        stat = np.where(np.isnan(decided), stat, decided)
        sol.decision = FrameDecision(labels, used, stat, res, points)
        return sol

    def _jumped(self, sol: FrameSolution, dropped: np.ndarray) -> bool:
        """Whether ``sol``, fitted with the ``dropped`` markers left out, moves some coordinate by
        more than ``jump_floor`` from the previous frame's solution."""
        if self._previous is None or not dropped.any():
            return False
        step = np.abs(pin.difference(self.solver.model, self._previous, sol.q))
        return bool(np.max(step) > self.solver.settings.jump_floor)

    def _follows_the_rest(self, gated: FrameSolution, plain: FrameSolution) -> bool:
        """Whether the jump of ``gated`` (a fit with markers left out) is the leave-out's doing: in
        some coordinate it moves from the previous frame by more than ``jump_floor`` and more than
        twice as far as ``plain``, the fit with every visible marker. The markers left then
        determine that direction poorly and the fit follows their model error; a fault, instead,
        moves the fit that keeps it."""
        model, floor = self.solver.model, self.solver.settings.jump_floor
        gated_step = np.abs(pin.difference(model, self._previous, gated.q))
        step = np.abs(pin.difference(model, self._previous, plain.q))
        return bool(np.any((gated_step > floor) & (gated_step > 2.0 * step)))

    def _try_exchange(
        self, q0: np.ndarray, zl: np.ndarray, used: np.ndarray, i: int, j: int,
        fit: FrameSolution,
    ) -> tuple[FrameSolution, np.ndarray] | None:
        """The solution with the labels of markers i and j exchanged, when both then fit. Solved
        only when the exchange lowers the two markers' weighted squared residuals at the converged
        ``fit`` (with each other's model marker): two faults far apart (spikes) are not tried."""
        r, w = fit.residual_vectors, self.weights
        model_i, model_j = zl[i] + r[i], zl[j] + r[j]  # x = z + (x − z) [m]
        now = w[i] * r[i].dot(r[i]) + w[j] * r[j].dot(r[j])
        ei, ej = zl[j] - model_i, zl[i] - model_j
        if not w[i] * ei.dot(ei) + w[j] * ej.dot(ej) < now:
            return None
        zs = zl.copy()
        zs[[i, j]] = zs[[j, i]]
        sol = self.solver.solve(q0, zs, used)
        if sol.status != CONVERGED:
            return None
        stat, _ = self._statistics(sol, zs, used, np.zeros_like(used))
        return (sol, zs) if max(stat[i], stat[j]) <= self.threshold else None

    def _try_unlabelled(
        self,
        sol: FrameSolution,
        zl: np.ndarray,
        used: np.ndarray,
        left: np.ndarray,
        stat: np.ndarray,
        res: np.ndarray,
        points: np.ndarray,
    ) -> tuple[FrameSolution, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Each ``left`` marker's nearest unlabelled point of the frame, within ``RELABEL_RADIUS``
        · K σ/√w_i of the model marker at ``sol``, in place of its labelled sample: kept (its index
        in ``points``) when the frame solved with it has every statistic below K². Returns the
        solution, measurements, used markers, and the statistics and residuals (the labelled
        sample's for a replaced marker, for its outlier record)."""
        cloud = self.unlabelled[self._frame]
        seen = np.flatnonzero(np.isfinite(cloud).all(axis=1))
        if not len(seen):
            return sol, zl, used, stat, res
        radius = RELABEL_RADIUS * self.settings.outlier_sigma * math.sqrt(self._sigma2())
        model = self.kin.marker_positions(sol.q)
        for i in np.flatnonzero(left):
            distance = np.linalg.norm(cloud[seen] - model[i], axis=1)
            distance[np.isin(seen, points)] = np.inf  # a point measures one marker at most
            j = int(np.argmin(distance))
            if distance[j] * self.solver.sqrt_w[i] > radius:
                continue
            z_try, used_try = zl.copy(), used.copy()
            z_try[i], used_try[i] = cloud[seen[j]], True
            trial = self.solver.solve(sol.q, z_try, used_try)
            if trial.status != CONVERGED:
                continue
            t, r = self._statistics(trial, z_try, used_try, self._visible & ~used_try)
            if np.max(np.where(used_try, t, -np.inf)) > self.threshold:
                continue
            t[i], r[i] = stat[i], res[i]
            sol, zl, used, stat, res = trial, z_try, used_try, t, r
            points[i] = seen[j]
        return sol, zl, used, stat, res

    def accept(self, k: int, sol: FrameSolution) -> None:
        """Frame k keeps ``sol`` (one of this frame's ``solve`` results): record its left-out markers
        and exchanges, carry them to the next frame, pool its residuals into σ."""
        self._own = None
        self._frame = k + 1
        self._previous = sol.q if sol.status == CONVERGED else None
        if sol.status != CONVERGED:
            # A frame without a solution ends every swap and left-out marker carried so far.
            if self._carried:
                self.left_out[:] = False
                self._record_swaps(k - 1, self.identity)
            return
        decision = sol.decision
        if decision is not None:
            used, points = decision.used, decision.points
            # A marker measured by an unlabelled point stays left out: its own sample is tested
            # again in the next frame; a marginal one is not carried (``MARGINAL``).
            out = (self._visible & ~used) | (points >= 0)
            self.left_out = out & ~(decision.statistics < MARGINAL * self.threshold) | (points >= 0)
            for i in np.flatnonzero(out):
                t = decision.statistics[i]
                sigmas = float(np.sqrt(max(t, 0.0))) if np.isfinite(t) else math.nan
                point = int(points[i]) if points[i] >= 0 else None
                self.outliers.append(Outlier(k, int(i), float(decision.residuals[i]), sigmas,
                                             point=point))
            self._record_swaps(k, decision.labels)
        if self.settings.marker_noise is None:
            self._pending[self._pending_count] = sol.residuals
            self._pending_count += 1
            if self._dof < MIN_DOF or self._pending_count == POOL_EVERY:
                self._pool(sol.q)

    def _pool(self, q: np.ndarray) -> None:
        """Add the pending frames' residuals to the pooled Σ w|e|² and degrees of freedom."""
        if self._dimension is None:
            self._dimension = loop_dimension(self.kin, q)
        squares = self._pending[: self._pending_count] ** 2
        self._pending_count = 0
        used = np.isfinite(squares)
        dof = 3 * used.sum(axis=1) - self._dimension
        counted = dof > 0
        self._sum += float(np.nansum(squares[counted] * self.weights))
        self._dof += int(dof[counted].sum())
        if self._dof >= SCREEN_DOF:
            self._screen_sigma2 = self._sigma2()  # (the pooled σ², with no frame's statistics)

    def _record_swaps(self, k: int, labels: np.ndarray) -> None:
        """Open a swap for every exchanged pair of ``labels``, close the ones that ended."""
        changed = np.flatnonzero(labels != self.identity)
        pairs = {(int(i), int(labels[i])) for i in changed if i < labels[i]}
        for pair in list(self._open):
            if pair not in pairs:
                del self._open[pair]
        for pair in pairs:
            if pair in self._open:
                self._open[pair].last = k
            else:
                self._open[pair] = swap = Swap(pair, k, k)
                self.swaps.append(swap)
        self.labels = labels if len(changed) else self.identity
        self._carried = bool(len(changed)) or bool(self.left_out.any())

    def swaps_at(self, k: int) -> list[Swap]:
        """The exchanges in force at frame k, the last accepted one (a closed swap never reopens,
        so only the open ones are looked at)."""
        return [swap for swap in self._open.values() if swap.first <= k <= swap.last]


def flagged_samples(shape: tuple[int, int], outliers: list[Outlier], swaps: list[Swap]) -> np.ndarray:
    """The samples (n, m) bool a fit flagged: its ``outliers`` and the two markers of each swap
    over its frames."""
    flagged = np.zeros(shape, dtype=bool)
    for o in outliers:
        flagged[o.frame, o.marker] = True
    for s in swaps:
        flagged[s.first : s.last + 1, list(s.markers)] = True
    return flagged


def undo_swaps(positions: np.ndarray, swaps: list[Swap]) -> np.ndarray:
    """A copy of ``positions`` (n, m, 3) with each swap's two markers exchanged back over its frames."""
    out = positions.copy()
    for swap in swaps:
        i, j = swap.markers
        frames = slice(swap.first, swap.last + 1)
        out[frames, [i, j]] = out[frames, [j, i]]
    return out


def clean_positions(
    positions: np.ndarray,
    swaps: list[Swap],
    outliers: list[Outlier],
    unlabelled: np.ndarray | None = None,
) -> np.ndarray:
    """``positions`` (n, m, 3) [m] as the fit used them: swaps undone, left-out samples NaN, or the
    ``unlabelled`` point (n, u, 3) [m] used in their place."""
    out = undo_swaps(positions, swaps)
    if outliers:
        out[[o.frame for o in outliers], [o.marker for o in outliers]] = np.nan
    return _with_points(out, outliers, unlabelled)


def corrected_markers(
    positions: np.ndarray,
    swaps: list[Swap],
    outliers: list[Outlier],
    model_markers: np.ndarray,
    unlabelled: np.ndarray | None = None,
) -> np.ndarray:
    """The measured markers (n, m, 3) [m] corrected: swaps undone and each left-out sample replaced
    by the ``unlabelled`` point (n, u, 3) [m] the fit used in its place, else by the model's marker
    ``model_markers`` (n, m, 3) at the solution (NaN where unsolved)."""
    out = undo_swaps(positions, swaps)
    if outliers:
        frames, markers = [o.frame for o in outliers], [o.marker for o in outliers]
        out[frames, markers] = model_markers[frames, markers]
    return _with_points(out, outliers, unlabelled)


def _with_points(out: np.ndarray, outliers: list[Outlier], unlabelled: np.ndarray | None) -> np.ndarray:
    """``out`` (n, m, 3) with each outlier that has a ``point`` set to that unlabelled point, unless
    the innovation gate left the point out too."""
    gated = {(o.frame, o.marker) for o in outliers if o.point is None}
    replaced = [o for o in outliers if o.point is not None and (o.frame, o.marker) not in gated]
    if replaced and unlabelled is not None:
        frames = [o.frame for o in replaced]
        out[frames, [o.marker for o in replaced]] = unlabelled[frames, [o.point for o in replaced]]
    return out
