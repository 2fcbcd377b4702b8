"""Marker and loop-closure Jacobians against central finite differences through ``pin.integrate``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from recon3d.kinematics import Kinematics, curved_coordinates, curved_joints, joint_copies
from recon3d.markers import MarkerMap, MarkerSpec, PointConstraint
from recon3d.model import Skeleton


def _mixed_skeleton() -> Skeleton:
    """Free flyer → spherical → continuous (unbounded revolute) → prismatic, each with a body frame."""
    model = pin.Model()
    parent = 0
    joints = [
        ("root_joint", pin.JointModelFreeFlyer(), pin.SE3.Identity()),
        ("shoulder", pin.JointModelSpherical(), pin.SE3(np.eye(3), np.array([0.1, 0.2, 0.0]))),
        (
            "wheel",
            pin.JointModelRUBZ(),
            pin.SE3(pin.rpy.rpyToMatrix(0.3, 0.1, 0.0), np.array([0.0, 0.0, -0.3])),
        ),
        ("slide", pin.JointModelPY(), pin.SE3(np.eye(3), np.array([0.2, 0.0, 0.0]))),
    ]
    for name, joint, placement in joints:
        parent = model.addJoint(parent, joint, placement, name)
        model.addJointFrame(parent)
        model.addBodyFrame(f"{name}_link", parent, pin.SE3.Identity(), -1)
    return Skeleton(model, Path("mixed"), "free")


@pytest.fixture(scope="module")
def mixed() -> Kinematics:
    links = ["root_joint_link", "shoulder_link", "wheel_link", "slide_link"]
    rng = np.random.default_rng(3)
    markers = tuple(MarkerSpec(f"M{i}", links[i % 4], rng.uniform(-0.2, 0.2, 3)) for i in range(12))
    constraints = (
        PointConstraint(
            "wheel_link", np.array([0.1, 0.0, 0.05]), "slide_link", np.array([0.0, 0.1, 0.0])
        ),
    )
    return Kinematics(_mixed_skeleton(), MarkerMap(markers, constraints, "test"))


def _finite_difference(f, model: pin.Model, q: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """d f(integrate(q, δ)) / dδ by central differences, shape f(q).shape + (nv,)."""
    columns = []
    for i in range(model.nv):
        d = np.zeros(model.nv)
        d[i] = eps
        columns.append((f(pin.integrate(model, q, d)) - f(pin.integrate(model, q, -d))) / (2 * eps))
    return np.stack(columns, axis=-1)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_marker_jacobian_matches_finite_differences(mixed: Kinematics, seed: int) -> None:
    """The marker Jacobian equals central differences of the marker positions on the manifold."""
    model = mixed.model
    rng = np.random.default_rng(seed)
    q = pin.integrate(model, pin.neutral(model), rng.normal(0.0, 1.0, model.nv))
    ev = mixed.evaluate(q)
    fd = _finite_difference(mixed.marker_positions, model, q)
    assert ev.marker_jacobian.shape == (12, 3, model.nv)
    np.testing.assert_allclose(ev.marker_jacobian, fd, atol=1e-8)
    np.testing.assert_allclose(ev.markers, mixed.marker_positions(q), atol=1e-14)


def test_constraint_jacobian_matches_finite_differences(mixed: Kinematics) -> None:
    """Φ_q equals central differences of Φ(q) = p_a − p_b."""
    model = mixed.model
    q = pin.integrate(model, pin.neutral(model), np.linspace(-1, 1, model.nv))
    ev = mixed.evaluate(q)
    fd = _finite_difference(mixed.constraint_residual, model, q)
    np.testing.assert_allclose(ev.phi_jacobian, fd, atol=1e-8)
    np.testing.assert_allclose(ev.phi, mixed.constraint_residual(q), atol=1e-14)


def test_leg_jacobian_matches_finite_differences(leg) -> None:
    """The bundled leg's marker Jacobian (free flyer + 6 revolute joints) against differences."""
    skeleton, _, kin = leg
    q = pin.integrate(skeleton.model, pin.neutral(skeleton.model), np.full(kin.nv, 0.3))
    fd = _finite_difference(kin.marker_positions, skeleton.model, q)
    np.testing.assert_allclose(kin.evaluate(q).marker_jacobian, fd, atol=1e-8)


def test_marker_at_frame_origin_follows_frame_placement(leg) -> None:
    """A marker's position is its frame's placement applied to its local position."""
    skeleton, marker_map, kin = leg
    model, data = skeleton.model, skeleton.model.createData()
    q = pin.integrate(model, pin.neutral(model), np.full(kin.nv, -0.2))
    pin.framesForwardKinematics(model, data, q)
    expected = np.array(
        [data.oMf[model.getFrameId(m.frame)].act(m.position) for m in marker_map.markers]
    )
    np.testing.assert_allclose(kin.marker_positions(q), expected, atol=1e-14)


def test_joint_copies_do_the_lie_group_arithmetic_of_each_point(mixed: Kinematics) -> None:
    """One pin.integrate / pin.difference on copies of the free flyer, spherical, unbounded and
    prismatic joints equals the same operation point by point on the model."""
    model = mixed.model
    rng = np.random.default_rng(5)
    Q = np.array([pin.randomConfiguration(model, -np.ones(model.nq), np.ones(model.nq))
                  for _ in range(4)])
    V = rng.normal(0.0, 0.7, (4, model.nv))
    copies = joint_copies(model, list(range(1, model.njoints)), 4)
    moved = pin.integrate(copies, Q.ravel(), V.ravel()).reshape(4, -1)
    np.testing.assert_allclose(moved, [pin.integrate(model, q, v) for q, v in zip(Q, V, strict=True)],
                               atol=1e-15)
    back = pin.difference(copies, Q.ravel(), moved.ravel()).reshape(4, -1)
    np.testing.assert_allclose(back, V, atol=1e-12)
    # a subset of joints: the curved ones, their coordinates end to end
    curved = curved_joints(model)
    assert [model.joints[j].shortname() for j in curved] == [
        "JointModelFreeFlyer", "JointModelSpherical", "JointModelRUBZ"]
    q_index = np.concatenate([np.arange(model.joints[j].idx_q, model.joints[j].idx_q
                                        + model.joints[j].nq) for j in curved])
    v_index = curved_coordinates(model)
    sub = joint_copies(model, curved, 4)
    np.testing.assert_allclose(
        pin.integrate(sub, Q[:, q_index].ravel(), V[:, v_index].ravel()).reshape(4, -1),
        moved[:, q_index], atol=1e-15)


def test_markers_at_many_steps(mixed: Kinematics) -> None:
    """Markers at q ⊕ δ for many δ at once equal the markers at each configuration."""
    model = mixed.model
    rng = np.random.default_rng(6)
    q = pin.randomConfiguration(model, -np.ones(model.nq), np.ones(model.nq))
    steps = np.vstack([np.zeros(model.nv), rng.normal(0.0, 0.5, (7, model.nv))])
    expected = [mixed.marker_positions(pin.integrate(model, q, d)) for d in steps]
    np.testing.assert_allclose(mixed.marker_positions_at(q, steps), expected, atol=1e-14)
