"""The start of the calibration: every frame's pose with a (generic or roughly scaled) model.

The first frame of a trial, and any frame whose warm-started fit is much worse than its
predecessors', is solved from several starts and the best fit kept: the root placed by a rigid fit
of its markers (any up axis, any unit: the trial is already in metres) with the joints at zero and
at mid-range, then seeded random joint angles inside the limits. Later frames start from the
previous solution.
"""

from __future__ import annotations

import numpy as np

from ..kinematics import Kinematics
from ..solvers.blas import one_blas_thread
from ..solvers.gauss_newton import FrameSolver, GNSettings, initial_configuration, start_configurations

# A few iterations per frame: the joint solve refines every pose with the calibrated model.
_SETTINGS = GNSettings(max_iterations=12, relative_tolerance=5e-2)


def _fit_rms(kin: Kinematics, q: np.ndarray, z: np.ndarray, w: np.ndarray) -> float:
    """Weighted marker RMS [m] of configuration ``q`` against ``z`` (weights ``w``, 0 = unseen)."""
    d = np.where(w[:, None] > 0, kin.marker_positions(q) - np.nan_to_num(z), 0.0)
    return float(np.sqrt(np.sum(w[:, None] * d * d) / max(np.sum(w > 0), 1)))


def _starts(kin: Kinematics, z: np.ndarray, visible: np.ndarray, rng: np.random.Generator,
            n_random: int) -> list[np.ndarray]:
    seed = int(rng.integers(1 << 31))
    root = initial_configuration(kin, z, visible)
    return [root, *start_configurations(kin, z, visible, n_random + 1, seed, root)]


class PoseTracker:
    """Per-frame poses of one model, with restarts where a frame falls in a bad basin."""

    def __init__(self, kin: Kinematics, weights: np.ndarray, restarts: int = 6, seed: int = 0) -> None:
        self.kin = kin
        self.weights = np.asarray(weights, dtype=float)
        self.solver = FrameSolver(kin, weights, _SETTINGS)
        self.rng = np.random.default_rng(seed)
        self.restarts = restarts

    def usable(self, visible: np.ndarray) -> np.ndarray:
        """Frames (n,) with enough weighted visible markers to determine the pose."""
        seen = visible & (self.weights > 0)[None, :]
        return 3 * seen.sum(axis=1) >= self.kin.nv + 3

    def solve_from(self, starts: list[np.ndarray], z: np.ndarray, visible: np.ndarray
                   ) -> tuple[np.ndarray, float]:
        """The best of the frame fits started at ``starts``: (q, weighted marker RMS [m])."""
        w = self.weights * visible
        best, best_rms = starts[0], np.inf
        for q0 in starts:
            self.solver.reset()
            q = self.solver.solve(q0, z, visible).q
            rms = _fit_rms(self.kin, q, z, w)
            if rms < best_rms:
                best, best_rms = q, rms
        return best, best_rms

    @one_blas_thread
    def track(self, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Poses (n, nq) of a trial's frames (NaN rows: unusable) and their marker RMS [m] (n,)."""
        n = len(positions)
        visible = np.all(np.isfinite(positions), axis=2) & (self.weights > 0)[None, :]
        usable = self.usable(visible)
        Q = np.full((n, self.kin.nq), np.nan)
        rms = np.full(n, np.nan)
        prev, recent = None, []
        for k in np.flatnonzero(usable):
            z, vis = positions[k], visible[k]
            if prev is not None:
                q, r = self.solve_from([prev], z, vis)
                typical = float(np.median(recent[-20:]))
                if r > 2.0 * typical + 0.005:  # much worse than its predecessors: a bad basin?
                    q2, r2 = self.solve_from(_starts(self.kin, z, vis, self.rng, self.restarts), z, vis)
                    if r2 < r:
                        q, r = q2, r2
            else:
                starts = _starts(self.kin, z, vis, self.rng, self.restarts)
                q, r = self.solve_from(starts, z, vis)
            Q[k], rms[k] = q, r
            prev = q
            recent.append(r)
        return Q, rms
