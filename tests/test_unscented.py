"""Unscented algebra against closed forms: the sigma-point update of a linear measurement is the
linear Kalman update, the manifold mean on a vector space is the weighted mean, χ² quantiles, and
the motion model's parabola and process noise."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from recon3d.kinematics import joint_copies
from recon3d.solvers import motion
from recon3d.solvers.motion import JERK_COVARIANCE, parabola, process_covariance, transition_rows
from recon3d.solvers.unscented import (
    POINT_WEIGHT,
    SPREAD,
    RowNoise,
    chi2_quantile,
    cholesky,
    kalman,
    manifold_mean,
    sigma_point_update,
)


def test_unscented_update_of_a_linear_measurement_is_the_kalman_update():
    rng = np.random.default_rng(3)
    n, k, rows = 9, 6, 4  # the measurement sees the first k of n coordinates
    A = rng.standard_normal((n, n))
    P = A @ A.T + 0.1 * np.eye(n)
    x = rng.standard_normal(n)
    H = np.hstack([rng.standard_normal((rows, k)), np.zeros((rows, n - k))])
    R = np.diag(rng.uniform(0.1, 0.5, rows))
    z = rng.standard_normal(rows)
    L = cholesky(P[:k, :k])
    steps = SPREAD * L.T
    points = np.vstack([x[:k], x[:k] + steps, x[:k] - steps])
    Z = points @ H[:, :k].T
    z_mean = Z[0] + POINT_WEIGHT * (Z[1:] - Z[0]).sum(axis=0)
    correction, cov, nis, log_det = sigma_point_update(P, L, Z[1:] - Z[0], z - z_mean,
                                                       RowNoise.of(1.0 / np.diag(R)))
    # closed form
    S_ref = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S_ref)
    np.testing.assert_allclose(z_mean, H @ x, atol=1e-12)
    np.testing.assert_allclose(correction, K @ (z - H @ x), atol=1e-12)
    np.testing.assert_allclose(cov, (np.eye(n) - K @ H) @ P, atol=1e-12)
    innovation = z - H @ x
    assert nis == pytest.approx(innovation @ np.linalg.solve(S_ref, innovation), rel=1e-12)
    assert log_det == pytest.approx(np.linalg.slogdet(S_ref)[1], rel=1e-12)
    # the closed form with its linear measurement's Hᵀ (the Gauss–Newton update's ``kalman``)
    linear = kalman(P, H[:, :k].T, innovation, S_ref)
    for a, b in zip(linear, (correction, cov, nis, log_det), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12)
    # the weights: 2k points of POINT_WEIGHT and the central one sum to one, and reproduce P
    dev = points[1:] - x[:k]
    np.testing.assert_allclose(POINT_WEIGHT * dev.T @ dev, P[:k, :k], atol=1e-12)


def test_sigma_point_update_with_more_rows_than_points_and_curvature():
    """The 2k-dimensional (Woodbury) form against the innovation covariance S = w ΔZᵀΔZ + R formed
    in full, for a nonlinear measurement with more rows than sigma points."""
    rng = np.random.default_rng(5)
    n, k, rows = 7, 3, 11
    A = rng.standard_normal((n, n))
    P = A @ A.T + 0.1 * np.eye(n)
    L = cholesky(P[:k, :k])
    H = rng.standard_normal((rows, k))
    points = np.vstack([np.zeros(k), SPREAD * L.T, -SPREAD * L.T])
    Z = points @ H.T + 0.3 * (points**2) @ rng.standard_normal((k, rows))  # curved
    dZ = Z[1:] - Z[0]
    variance = rng.uniform(0.1, 0.5, rows)
    innovation = rng.standard_normal(rows)
    correction, cov, nis, log_det = sigma_point_update(P, L, dZ, innovation,
                                                       RowNoise.of(1.0 / variance))
    S = POINT_WEIGHT * dZ.T @ dZ + np.diag(variance)
    cross = P[:, :k] @ np.linalg.solve(L.T, POINT_WEIGHT * SPREAD * (dZ[:k] - dZ[k:]))
    K = cross @ np.linalg.inv(S)
    np.testing.assert_allclose(correction, K @ innovation, atol=1e-12)
    np.testing.assert_allclose(cov, P - K @ S @ K.T, atol=1e-12)
    assert nis == pytest.approx(innovation @ np.linalg.solve(S, innovation), rel=1e-12)
    assert log_det == pytest.approx(np.linalg.slogdet(S)[1], rel=1e-12)


def test_cholesky_of_a_semidefinite_matrix():
    v = np.array([1.0, 2.0, 3.0])
    L = cholesky(np.outer(v, v))  # rank 1: jitter makes it factorable
    np.testing.assert_allclose(L @ L.T, np.outer(v, v), atol=1e-9)


def test_manifold_mean_on_a_vector_space_and_on_a_rotation():
    model = pin.Model()
    model.addJoint(0, pin.JointModelTranslation(), pin.SE3.Identity(), "t")
    rng = np.random.default_rng(4)
    points = rng.standard_normal((5, 3))
    weights = np.array([0.4, 0.3, 0.1, 0.1, 0.1])
    mean, dev = manifold_mean(joint_copies(model, [1], 5), model, points, weights)
    np.testing.assert_allclose(mean, weights @ points, atol=1e-12)
    np.testing.assert_allclose(weights @ dev, 0.0, atol=1e-12)
    sphere = pin.Model()
    sphere.addJoint(0, pin.JointModelSpherical(), pin.SE3.Identity(), "s")
    centre = pin.integrate(sphere, pin.neutral(sphere), np.array([0.4, -0.2, 0.9]))
    offsets = [np.array([0.3, 0, 0]), np.array([-0.3, 0, 0])]
    rotations = np.array([pin.integrate(sphere, centre, o) for o in offsets])
    mean, dev = manifold_mean(joint_copies(sphere, [1], 2), sphere, rotations, np.array([0.5, 0.5]))
    np.testing.assert_allclose(pin.difference(sphere, centre, mean), 0.0, atol=1e-9)
    # the batched deviations are the points' own pin.difference from the mean
    np.testing.assert_allclose(dev, [pin.difference(sphere, mean, r) for r in rotations], atol=1e-12)


def test_chi2_quantiles():
    # table values: χ²(1) 5 %, χ²(3) 1 %, χ²(10) 0.1 %
    np.testing.assert_allclose(chi2_quantile(0.05, [1]), [3.841458820694124], rtol=1e-12)
    np.testing.assert_allclose(chi2_quantile(0.01, [3]), [11.344866730144373], rtol=1e-12)
    np.testing.assert_allclose(chi2_quantile(0.001, [10]), [29.588298445074418], rtol=1e-12)
    from recon3d.solvers.robust import CHI2_3_MEDIAN  # the gate's literal median of χ²(3)

    np.testing.assert_allclose(chi2_quantile(0.5, [3]), [CHI2_3_MEDIAN], rtol=1e-12)


def test_parabola_is_exact_on_quadratics():
    for steps in ((1.0, 1.0), (2.0, 0.5)):
        s1, s2 = steps
        times = np.array([-(s1 + s2), -s2, 0.0])
        a, b, c = 0.3, -1.2, 0.7
        values = a + b * times + 0.5 * c * times**2
        np.testing.assert_allclose(parabola(steps) @ values, [a, b, c], atol=1e-12)


def test_motion_blocks(monkeypatch):
    d = 2
    M = np.arange(6 * 6, dtype=float).reshape(6, 6)
    F = np.kron([[1, 1, 0.5], [0, 1, 1], [0, 0, 1]], np.eye(d))
    np.testing.assert_allclose(transition_rows(M), F @ M)  # one product (small d)
    R = np.array([[0.0, -1.0], [1.0, 0.0]])  # the rates turned into another basis
    turned = np.block([[np.eye(d), np.eye(d), 0.5 * np.eye(d)], [np.zeros((d, d)), R, R],
                       [np.zeros((d, d)), np.zeros((d, d)), R]])
    np.testing.assert_allclose(transition_rows(M, R), turned @ M)
    monkeypatch.setattr(motion, "DENSE_TRANSITION", 0)  # block additions (large d)
    np.testing.assert_allclose(transition_rows(M), F @ M)
    Q = process_covariance(50.0, 0.01, d)
    np.testing.assert_allclose(Q, 50.0 * 1e-10 * np.kron(JERK_COVARIANCE, np.eye(d)))
    # white jerk over Δt: the discretised (q, vΔt, aΔt²) covariance of the continuous model
    dt, s = 0.01, 7.0
    F = lambda t: np.array([[1, t, t * t / 2], [0, 1, t], [0, 0, 1]])  # noqa: E731
    grid = np.linspace(0, dt, 20001)
    G = np.array([F(dt - t)[:, 2] for t in grid])
    continuous = s * np.trapezoid(G[:, :, None] * G[:, None, :], grid, axis=0)
    scale = np.diag([1, dt, dt * dt])
    np.testing.assert_allclose(scale @ continuous @ scale, process_covariance(s, dt, 1), rtol=1e-6)


def test_whole_steps_take_the_rounding_of_sample_times_out():
    """Steps from 100 Hz times (0.01 s is not a binary fraction) are whole frames, equal floats;
    a dropped frame is 2; a real fraction, and a step too short to round, stay as they are."""
    times = np.arange(2000) / 100.0
    raw = np.diff(times) * 100.0
    assert len(np.unique(raw)) > 1  # the rounding this removes
    np.testing.assert_array_equal(motion.whole_steps(raw), np.ones(len(raw)))
    np.testing.assert_array_equal(motion.whole_steps([2.0 + 3e-7, 1.5, 1e-9, 0.4]),
                                  [2.0, 1.5, 1e-9, 0.4])
