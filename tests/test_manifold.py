"""The constraint manifold: rank and null space of Φ_q, and the retraction's Lie-group axioms
(q ⊕ 0 = q, (q ⊕ δ) ⊖ q = δ, (q ⊕ δ) ⊕ −δ ≈ q to second order) with and without loop closures."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

import recon3d
from recon3d.manifold import LoopManifold, constraint_rank, loop_dimension, null_space
from recon3d.synthetic import crank_slider_motion


def test_rank_and_null_space():
    rng = np.random.default_rng(0)
    A = rng.standard_normal((2, 5))
    J = np.vstack([A, np.zeros((1, 5)), A[0] + A[1]])  # rank 2 with a zero and a dependent row
    assert constraint_rank(J) == 2 and constraint_rank(np.zeros((0, 5))) == 0
    N = null_space(J, 3)
    np.testing.assert_allclose(N.T @ N, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(J @ N, 0.0, atol=1e-12)
    np.testing.assert_array_equal(null_space(np.zeros((0, 4)), 4), np.eye(4))


def test_retraction_axioms_without_loops():
    model = recon3d.load_model("leg")
    space = LoopManifold(model.kinematics, model.kinematics.nv)
    rng = np.random.default_rng(1)
    pm = model.skeleton.model
    q = pin.integrate(pm, pin.neutral(pm), 0.5 * rng.standard_normal(pm.nv))
    assert np.array_equal(space.retract(q, np.zeros(pm.nv))[0], q)
    for scale in (1e-3, 0.3):
        delta = scale * rng.standard_normal(pm.nv)
        moved = space.retract(q, delta)[0]
        np.testing.assert_allclose(space.local(q, moved), delta, atol=1e-12)
        np.testing.assert_allclose(pin.difference(pm, q, space.retract(moved, -delta)[0]), 0.0,
                                   atol=1e-12)  # integrate is a group action along one direction
        assert np.linalg.norm(moved[3:7]) == pytest.approx(1.0, abs=1e-12)
    assert space.basis(None) is space.identity


@pytest.fixture(scope="module")
def crank():
    model = recon3d.load_model("crank_slider", root="fixed")
    Q = crank_slider_motion(model.kinematics, 0.2, 100.0)
    return model.kinematics, Q


def test_retraction_on_the_loops(crank):
    kin, Q = crank
    d = loop_dimension(kin, Q[0])
    assert d == 1  # one degree of freedom: the crank
    space = LoopManifold(kin, d)
    q0, ev = space.project(Q[0])
    B = space.basis(ev)
    np.testing.assert_allclose(B.T @ B, np.eye(d), atol=1e-12)
    np.testing.assert_allclose(ev.phi_jacobian @ B, 0.0, atol=1e-9)
    same, _ = space.retract(q0, np.zeros(kin.nv))
    np.testing.assert_allclose(same, q0, atol=1e-12)  # q ⊕ 0 = q on the manifold
    for step in (1e-4, 1e-2):
        moved, ev_moved = space.retract(q0, B @ np.full(d, step))
        assert np.abs(kin.constraint_residual(moved)).max() <= 1e-10  # stays on Φ = 0
        local = B.T @ space.local(q0, moved)
        np.testing.assert_allclose(local, step, rtol=10 * step)  # (q ⊕ Bη) ⊖ q = η + O(η²)
        back = space.retract(moved, space.local(moved, q0))[0]
        np.testing.assert_allclose(back, q0, atol=1e-9)
        # a reference basis keeps the local coordinates' orientation continuous
        assert np.all(np.sum(space.basis(ev_moved, B) * B, axis=0) > 0.99)
