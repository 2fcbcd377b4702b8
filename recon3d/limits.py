"""Joint position limits of the 1-dof joints, as q clipping and tangent-space box bounds."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin


def _compact(index: np.ndarray) -> np.ndarray | slice:
    """A run of consecutive indices as a slice (much cheaper to apply than fancy indexing)."""
    if len(index) and np.array_equal(index, np.arange(index[0], index[0] + len(index))):
        return slice(int(index[0]), int(index[0]) + len(index))
    return index


@dataclass(frozen=True)
class JointLimits:
    """Finite limits [rad or m] of the 1-dof joints: q entries ``q_index`` ↔ tangent entries ``v_index``."""

    names: tuple[str, ...]
    q_index: np.ndarray | slice
    v_index: np.ndarray | slice
    lower: np.ndarray
    upper: np.ndarray

    @classmethod
    def from_model(cls, model: pin.Model) -> JointLimits:
        """Collect the finite limits of the model's 1-dof joints (free flyers etc. are unbounded)."""
        names, qi, vi = [], [], []
        lo, hi = np.asarray(model.lowerPositionLimit), np.asarray(model.upperPositionLimit)
        for joint, name in zip(list(model.joints)[1:], list(model.names)[1:], strict=True):
            if joint.nq == 1 and joint.nv == 1:
                i = joint.idx_q
                if np.isfinite(lo[i]) and np.isfinite(hi[i]) and hi[i] - lo[i] < 1e10 and hi[i] > lo[i]:
                    names.append(name)
                    qi.append(i)
                    vi.append(joint.idx_v)
        qi_arr = np.array(qi, dtype=int)
        return cls(
            tuple(names),
            _compact(qi_arr),
            _compact(np.array(vi, dtype=int)),
            lo[qi_arr].copy(),
            hi[qi_arr].copy(),
        )

    def clip(self, q: np.ndarray) -> np.ndarray:
        """``q`` with the limited entries clipped into their range (a copy)."""
        out = q.copy()
        out[self.q_index] = np.minimum(np.maximum(out[self.q_index], self.lower), self.upper)
        return out

    def clip_in_place(self, q: np.ndarray) -> None:
        """Clip the limited entries of ``q`` into their range, in place."""
        values = q[self.q_index]
        np.minimum(np.maximum(values, self.lower, out=values), self.upper, out=values)
        if not isinstance(self.q_index, slice):
            q[self.q_index] = values

    def box(self, q: np.ndarray, nv: int, max_step: float) -> tuple[np.ndarray, np.ndarray]:
        """Bounds ``(lo, hi)`` on a tangent step δ that keep q inside its limits, |δ| ≤ ``max_step``."""
        lo = np.full(nv, -max_step)
        hi = np.full(nv, max_step)
        values = q[self.q_index]
        np.maximum(self.lower - values, -max_step, out=lo[self.v_index])
        np.minimum(self.upper - values, max_step, out=hi[self.v_index])
        return lo, hi

    def at_limit_trajectory(self, Q: np.ndarray, tolerance: float = 1e-6) -> list[list[str]]:
        """Per row of ``Q`` (n, nq), the names of the joints within ``tolerance`` of a limit."""
        values = Q[:, self.q_index]
        hit = (values - self.lower < tolerance) | (self.upper - values < tolerance)
        return [[self.names[i] for i in np.flatnonzero(row)] for row in hit]
