"""Levenberg–Marquardt on the block-arrow calibration problem, one Schur complement per step.

The Gauss–Newton matrix has one (nv × nv) block per frame, the global block (scale parameters and
marker offsets) and their couplings B_f. A step eliminates the frame blocks (batched dense solves),
solves the Schur complement S = H_gg − Σ_f B_fᵀ H_ff⁻¹ B_f for the global step, then back-substitutes
each frame's step: cost linear in the number of frames. Joint limits: a joint at a limit whose
gradient pushes outward is held for the step (active set); every step ends inside the limits.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..solvers.blas import one_blas_thread
from .problem import CalibrationProblem, Linearization, State


@dataclass(frozen=True)
class LMSettings:
    """Stopping and damping. The cost is ½χ² (residuals in units of their σ): stop when an
    accepted step lowers it by less than ``absolute`` or by less than ``tolerance`` times itself
    (a parameter move that changes χ² by 0.02 is a small fraction of its standard error), or
    after ``max_iterations`` linearisations. ``extrapolation``: the longest step multiple tried
    along an accepted step (Gauss–Newton converges linearly along directions that the data
    barely determine; doubling the step while the cost falls jumps along them)."""

    max_iterations: int = 100
    tolerance: float = 1e-10
    absolute: float = 1e-2
    damping: float = 1e-3
    extrapolation: float = 16.0


@dataclass
class LMResult:
    """The solution, its cost, the iterations used and whether the tolerance was met."""

    state: State
    cost: float
    iterations: int
    converged: bool


@dataclass
class NormalEquations:
    """Gauss–Newton blocks: H (F, nv, nv), B (F, nv, n_g), gf (F, nv), Hgg (n_g, n_g), gg (n_g,)."""

    H: np.ndarray
    B: np.ndarray
    gf: np.ndarray
    Hgg: np.ndarray
    gg: np.ndarray


def normal_equations(problem: CalibrationProblem, lin: Linearization, priors: bool = True) -> NormalEquations:
    """The Gauss–Newton blocks of ``lin`` (without the global priors when ``priors`` is False).

    Batched matrix products only: per frame (F), per marker (M) and over all rows at once."""
    F, M, _, nv = lin.J.shape
    nt = lin.Gs.shape[-1]
    J = lin.J.reshape(F, 3 * M, nv)
    Jt = J.transpose(0, 2, 1)
    H = Jt @ J
    gf = (Jt @ lin.e.reshape(F, 3 * M, 1))[..., 0]
    if lin.pose.shape[1]:
        vl = problem.v_limited
        inv = np.isfinite(problem.pose_target) / problem.priors.pose
        H[:, vl, vl] += inv**2
        gf[:, vl] += lin.pose * inv
    Bs = Jt @ lin.Gs.reshape(F, 3 * M, nt)
    Bd = (lin.J.transpose(0, 1, 3, 2) @ lin.Gd).transpose(0, 2, 1, 3).reshape(F, nv, 3 * M)
    B = np.concatenate([Bs, Bd], axis=2)
    # Per marker: its rows of every frame, (M, 3F, ·).
    Gs_m = lin.Gs.transpose(1, 0, 2, 3).reshape(M, 3 * F, nt)
    Gd_m = lin.Gd.transpose(1, 0, 2, 3).reshape(M, 3 * F, 3)
    e_m = lin.e.transpose(1, 0, 2).reshape(M, 3 * F, 1)
    n_g = nt + 3 * M
    Hgg = np.zeros((n_g, n_g))
    Gs = lin.Gs.reshape(F * 3 * M, nt)
    Hgg[:nt, :nt] = Gs.T @ Gs
    sd = (Gs_m.transpose(0, 2, 1) @ Gd_m).transpose(1, 0, 2).reshape(nt, 3 * M)
    Hgg[:nt, nt:] = sd
    Hgg[nt:, :nt] = sd.T
    dd = Gd_m.transpose(0, 2, 1) @ Gd_m
    for m in range(M):  # block diagonal: one 3 × 3 block per marker
        Hgg[nt + 3 * m : nt + 3 * m + 3, nt + 3 * m : nt + 3 * m + 3] = dd[m]
    gg = np.concatenate([Gs.T @ lin.e.ravel(), (Gd_m.transpose(0, 2, 1) @ e_m).ravel()])
    if lin.rows.shape[1]:  # couplings and coordinate tasks: pose rows, scale columns
        Jrt, Gr = lin.rows_jacobian.transpose(0, 2, 1), lin.rows_globals
        H += Jrt @ lin.rows_jacobian
        gf += (Jrt @ lin.rows[..., None])[..., 0]
        B[:, :, :nt] += Jrt @ Gr
        Grf = Gr.reshape(lin.rows.size, nt)  # (not -1: nt is 0 with --scale none)
        Hgg[:nt, :nt] += Grf.T @ Grf
        gg[:nt] += Grf.T @ lin.rows.ravel()
    if priors:
        A = lin.prior_jacobian
        Hgg += A.T @ A
        gg += A.T @ lin.prior
    return NormalEquations(H, B, gf, Hgg, gg)


def _held_joints(problem: CalibrationProblem, state: State, gf: np.ndarray) -> np.ndarray:
    """(F, nv) True for the joints at a limit whose gradient points out of the range."""
    lim = problem.limits
    q = state.Q[:, lim.q_index]
    g = gf[:, problem.v_limited]
    out = np.zeros(gf.shape, dtype=bool)
    out[:, problem.v_limited] = ((q - lim.lower < 1e-9) & (g > 0)) | ((lim.upper - q < 1e-9) & (g < 0))
    return out


def schur_solve(ne: NormalEquations, damping: float, held: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The damped step through the Schur complement: the frame steps (F, nv) split into their own
    part (the global parameters fixed) and the part that follows the global step, and the global
    step (n_g,)."""
    H, B, gf = ne.H.copy(), ne.B, ne.gf
    F, nv, n_g = B.shape
    idx = np.arange(nv)
    if held is not None and held.any():
        H[held, :] = 0.0
        H.transpose(0, 2, 1)[held, :] = 0.0
        B = np.where(held[..., None], 0.0, B)
        gf = np.where(held, 0.0, gf)
        H[:, idx, idx] = np.where(held, 1.0, H[:, idx, idx])
    H[:, idx, idx] = H[:, idx, idx] * (1.0 + damping) + 1e-9 * (1.0 + damping)
    Hinv = np.linalg.inv(H)  # small SPD blocks: one batched inverse, then matrix products
    Y, y = Hinv @ B, (Hinv @ gf[..., None])[..., 0]
    B2 = B.reshape(F * nv, n_g)
    S = ne.Hgg - B2.T @ Y.reshape(F * nv, n_g)
    S[np.diag_indices(n_g)] += damping * np.diag(ne.Hgg) + 1e-12
    r = ne.gg - B2.T @ y.ravel()
    try:
        dg = -np.linalg.solve(S, r)
    except np.linalg.LinAlgError:
        dg = -np.linalg.lstsq(S, r, rcond=None)[0]
    own, follow = -y, -(Y @ dg)
    if held is not None:
        own[held] = 0.0
        follow[held] = 0.0
    return own, follow, dg


@one_blas_thread
def levenberg_marquardt(problem: CalibrationProblem, state: State,
                        settings: LMSettings | None = None) -> LMResult:
    """Minimise the problem's cost from ``state`` (a local minimum; start it in the right basin)."""
    s = settings or LMSettings()
    lam = s.damping
    lin = problem.linearize(state)
    cost = lin.cost
    nt = problem.n_theta
    for it in range(1, s.max_iterations + 1):
        ne = normal_equations(problem, lin)
        held = _held_joints(problem, state, ne.gf)
        while True:
            own, follow, dg = schur_solve(ne, lam, held)
            dQ = own + follow
            trial = problem.retract(state, dQ, dg[:nt], dg[nt:].reshape(-1, 3))
            _, new_cost = problem.residuals(trial)
            if np.isfinite(new_cost) and new_cost <= cost:
                break
            lam *= 4.0
            if lam > 1e10:
                return LMResult(state, cost, it, True)
        factor = 2.0
        while factor <= s.extrapolation:
            longer = problem.retract(state, own + factor * follow, factor * dg[:nt],
                                     factor * dg[nt:].reshape(-1, 3))
            _, longer_cost = problem.residuals(longer)
            if not longer_cost < new_cost:
                break
            trial, new_cost = longer, longer_cost
            factor *= 2.0
        decrease = (cost - new_cost) / max(cost, 1e-300)
        if cost - new_cost < s.absolute or decrease < s.tolerance:
            return LMResult(trial, new_cost, it, True)
        state, cost = trial, new_cost
        lam = max(lam / 3.0, 1e-9)
        lin = problem.linearize(state)
    return LMResult(state, cost, s.max_iterations, False)


def data_covariance(problem: CalibrationProblem, state: State, regularisation: float = 1e-2
                    ) -> np.ndarray:
    """Covariance of the global parameters from the data alone (poses marginalised), made finite by
    ``regularisation`` times the prior information: huge along what the data do not determine."""
    lin = problem.linearize(state)
    ne = normal_equations(problem, lin, priors=False)
    F, nv, n_g = ne.B.shape
    H = ne.H.copy()
    H[:, np.arange(nv), np.arange(nv)] += 1e-9
    Y = np.linalg.inv(H) @ ne.B
    S = ne.Hgg - ne.B.reshape(F * nv, n_g).T @ Y.reshape(F * nv, n_g)
    A = problem.prior_A
    S = 0.5 * (S + S.T) + regularisation * (A.T @ A)
    return np.linalg.pinv(S)
