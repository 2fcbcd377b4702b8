"""The constraint manifold Φ(q) = 0 of a model's loop closures and couplings: the numerical rank of
Φ_q, the basis of the tangent directions that keep Φ = 0, the projection onto Φ = 0 and the retraction
q ⊕ δ built on it (``pin.integrate`` without constraints). The one implementation of these, used by
the Gauss–Newton observability check, the covariances and the filters."""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import NamedTuple

import numpy as np
import pinocchio as pin

from .kinematics import Evaluation, Kinematics

RANK_TOLERANCE = 1e-9  # singular values of Φ_q below this fraction of the largest count as zero
PROJECTION_TOLERANCE = 1e-10  # |Φ| [m or rad] accepted on the manifold (Gauss–Newton's tolerance)
NEWTON_ITERATIONS = 10


def constraint_rank(phi_jacobian: np.ndarray) -> int:
    """Numerical rank of Φ_q (rows, nv); an identically zero row (the out-of-plane row of a planar
    loop) does not count."""
    if phi_jacobian.size == 0:
        return 0
    s = np.linalg.svd(phi_jacobian, compute_uv=False)
    return int(np.sum(s > RANK_TOLERANCE * max(s[0], 1.0)))


def null_space(phi_jacobian: np.ndarray, dimension: int) -> np.ndarray:
    """Orthonormal basis (nv, ``dimension``) of the tangent directions that keep Φ = 0 to first
    order: the right singular vectors of Φ_q with the ``dimension`` smallest singular values."""
    nv = phi_jacobian.shape[1]
    if dimension == nv:
        return np.eye(nv)
    return np.linalg.svd(phi_jacobian)[2][nv - dimension :].T


class WeightedJacobian(NamedTuple):
    """The weighted Jacobian A of a frame's least squares (``weighted_jacobian``).

    Attributes:
        markers: model markers (m, 3) [m], world frame.
        J: weighted marker Jacobian W^½ J N (m, 3, d).
        tasks: coordinate-task rows √s J_t N (t, d).
        basis: N (nv, d), the directions the constraints allow; None without constraints (the
            identity).
    """

    markers: np.ndarray
    J: np.ndarray
    tasks: np.ndarray
    basis: np.ndarray | None

    def normal(self) -> np.ndarray:
        """AᵀA (d, d): the marker rows and the task rows (tasks fix their coordinates too)."""
        A = np.vstack([self.J.reshape(-1, self.J.shape[2]), self.tasks])
        return A.T @ A


def weighted_jacobian(
    kin: Kinematics, q: np.ndarray, sqrt_w: np.ndarray, weight_scale: float = 1.0,
    dimension: int | None = None,
) -> WeightedJacobian:
    """The weighted Jacobian A at ``q``: the model markers, W^½ J N and the coordinate-task rows
    √s J_t N, ``sqrt_w`` the √ of the marker weights (0 for markers left out), N the directions the
    constraints allow (``null_space``; ``dimension`` d = nv − rank Φ_q, found at ``q`` when None).
    With the Gauss–Newton solver's ``sqrt_w`` and ``weight_scale`` s (markers and tasks both scaled
    by s), AᵀA is its normal matrix H without the damping; with s = 1 and √w, σ²(AᵀA)⁻¹ is the
    frame's covariance. The one construction of A, used by the observability check, the robust
    gate's statistics and the covariances (``uncertainty.frame_covariance``)."""
    ev = kin.evaluate(q)
    J = ev.marker_jacobian * sqrt_w[:, None, None]
    tasks = math.sqrt(weight_scale) * kin.task_rows(q)[1] if kin.n_tasks else np.zeros((0, kin.nv))
    N = None
    if len(ev.phi):
        if dimension is None:
            dimension = kin.nv - constraint_rank(ev.phi_jacobian)
        N = null_space(ev.phi_jacobian, dimension)
        J, tasks = J @ N, tasks @ N
    return WeightedJacobian(ev.markers, J, tasks, N)


def tangent_covariance(basis: np.ndarray | None, cov: np.ndarray) -> np.ndarray:
    """Covariance (nv, nv) [rad² or m²] of the tangent increment δq = B η for η ~ N(0, ``cov``)
    (d, d); ``basis`` B (nv, d), None for the identity (no loops). ``tangent_variance`` is its
    diagonal."""
    return cov.copy() if basis is None else basis @ cov @ basis.T


def tangent_variance(basis: np.ndarray | None, cov: np.ndarray) -> np.ndarray:
    """Variances (nv,) of δq = B η for η ~ N(0, ``cov``) (d, d) [rad² or m²], or of each of a
    stack ((n, nv, d) bases, (n, d, d) covariances); ``basis`` None is the identity (no loops)."""
    if basis is None:
        return np.diagonal(cov, axis1=-2, axis2=-1)
    return np.einsum("...ij,...jk,...ik->...i", basis, cov, basis)


def tangent_std(basis: np.ndarray | None, cov: np.ndarray) -> np.ndarray:
    """Standard deviations [rad or m] of ``tangent_variance`` (negative rounding read as 0)."""
    return np.sqrt(np.maximum(tangent_variance(basis, cov), 0.0))


def loop_dimension(kin: Kinematics, q: np.ndarray) -> int:
    """Degrees of freedom d = nv − rank Φ_q of the model at ``q`` (nv without loop closures)."""
    if kin.n_phi == 0:
        return kin.nv
    return kin.nv - constraint_rank(kin.evaluate(q).phi_jacobian)


# |Φ| [m or rad] below which the loop closures count as closable (``closable``): Newton steps from
# an arbitrary start reach it when the closures can hold at all, far from any inconsistency.
CLOSABLE_PHI = 1e-6
CLOSABLE_TRIES = 8  # random starts of ``closable`` besides the neutral pose


def closable(kin: Kinematics, tries: int = CLOSABLE_TRIES, seed: int = 0) -> bool:
    """Whether the loop closures and couplings can hold together: ``LoopManifold.project`` reaches
    |Φ| ≤ ``CLOSABLE_PHI`` from the neutral configuration or from one of ``tries`` random
    perturbations of it (0.5 rad or m per coordinate). True without constraints."""
    if kin.n_phi == 0:
        return True
    rng = np.random.default_rng(seed)
    neutral = pin.neutral(kin.model)
    for k in range(tries + 1):
        q = neutral if k == 0 else pin.integrate(kin.model, neutral, rng.normal(0.0, 0.5, kin.nv))
        space = LoopManifold(kin, loop_dimension(kin, q), CLOSABLE_PHI)
        if space.closes(space.project(q)[1]):
            return True
    return False


class LoopManifold:
    """Configurations that close the model's loops (every configuration without loops).

    ``retract(q, δ)`` is ``pin.integrate`` followed by Newton steps on Φ with the minimum-norm update;
    ``basis`` gives the orthonormal basis (nv, d) of the tangent directions that keep Φ = 0, from the
    d smallest right singular vectors of Φ_q (rank-revealing: identically zero rows do not count).
    """

    def __init__(self, kin: Kinematics, dimension: int,
                 tolerance: float = PROJECTION_TOLERANCE) -> None:
        self.kin = kin
        self.model = kin.model
        self.dimension = dimension
        self.loops = kin.n_phi > 0
        self.tolerance = tolerance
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
            if self.closes(ev):
                return q, ev
            U, s, Vt = np.linalg.svd(ev.phi_jacobian, full_matrices=False)
            q = pin.integrate(self.model, q, -Vt[:rank].T @ ((U[:, :rank].T @ ev.phi) / s[:rank]))
        return q, self.kin.evaluate(q)

    def closes(self, ev: Evaluation | None) -> bool:
        """Whether the kinematics ``ev`` (of ``project``; None without loops) has |Φ| within the
        tolerance."""
        return ev is None or bool(np.max(np.abs(ev.phi)) <= self.tolerance)

    def retract(self, q: np.ndarray, delta: np.ndarray) -> tuple[np.ndarray, Evaluation | None]:
        """q ⊕ δ on the loops' manifold and the kinematics there (None without loops)."""
        return self.project(pin.integrate(self.model, q, delta))

    def local(self, q: np.ndarray, other: np.ndarray) -> np.ndarray:
        """other ⊖ q: the tangent vector (nv,) at ``q`` with q ⊕ (other ⊖ q) = other (``pin.difference``)."""
        return pin.difference(self.model, q, other)

    def markers_at(self, q: np.ndarray, steps: np.ndarray) -> np.ndarray:
        """Model marker positions [m] at q ⊕ δ for every row δ of ``steps`` (p, nv): one kinematics
        evaluation per configuration (the projection's last one with loops), shape (p, m, 3)."""
        if not self.loops:
            return self.kin.marker_positions_at(q, steps)
        return np.array([self.retract(q, delta)[1].markers for delta in steps])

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
