"""Uncertainty of the Gauss–Newton fit: σ²(JᵀWJ)⁻¹ on the loops' null space against Monte Carlo
and against a finite-difference Jacobian, and the marker-noise estimate with its degrees-of-freedom
correction."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from recon3d.exceptions import Recon3dError
from recon3d.kinematics import Kinematics
from recon3d.manifold import constraint_rank, loop_dimension
from recon3d.markers import load_marker_map
from recon3d.model import load_skeleton, models_dir
from recon3d.solvers.gauss_newton import CONVERGED, fit_trajectory
from recon3d.synthetic import crank_slider_motion, walking_motion
from recon3d.uncertainty import estimate_marker_noise, frame_covariance, gn_std

FRAMES = 400  # independent noisy copies of one pose: a standard deviation to ±1/√(2·400) = 3.5 %


def static_trial(kin: Kinematics, q: np.ndarray, sigma: np.ndarray, seed: int) -> np.ndarray:
    """``FRAMES`` frames of the markers at ``q`` with noise ``sigma`` (m,) [m] per marker."""
    rng = np.random.default_rng(seed)
    clean = kin.marker_positions(q)
    return clean + sigma[None, :, None] * rng.standard_normal((FRAMES, kin.n_markers, 3))


def tangent_errors(kin: Kinematics, truth: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """``difference(truth, q)`` for every row of ``Q``, (n, nv)."""
    return np.array([pin.difference(kin.model, truth, q) for q in Q])


@pytest.fixture(scope="module")
def crank_slider() -> Kinematics:
    """The bundled closed-loop crank-slider (root welded to the world)."""
    skeleton = load_skeleton(models_dir() / "crank_slider.urdf", root="fixed")
    return Kinematics(skeleton, load_marker_map(models_dir() / "crank_slider.yaml"))


def test_gn_std_matches_monte_carlo(leg) -> None:
    """The standard deviations of 400 Gauss–Newton fits of one pose under 5 mm noise are those of
    σ²(JᵀJ)⁻¹ (within 12 %, 3.4 standard errors), coordinate by coordinate."""
    skeleton, marker_map, kin = leg
    q = walking_motion(skeleton, 1.0, 100.0)[60]
    sigma = 0.005
    positions = static_trial(kin, q, np.full(kin.n_markers, sigma), seed=4)
    gn = fit_trajectory(kin, positions, marker_map.weights)
    assert all(s == CONVERGED for s in gn.status)
    empirical = tangent_errors(kin, q, gn.q).std(axis=0)
    predicted = gn_std(kin, gn.q, gn.residuals, marker_map.weights, sigma)
    # Evaluated at each fit rather than at the truth, it varies only with the fits' scatter.
    assert np.all(predicted.std(axis=0) < 0.03 * predicted.mean(axis=0))
    np.testing.assert_allclose(empirical, predicted.mean(axis=0), rtol=0.12)


def test_frame_covariance_against_finite_differences(leg) -> None:
    """With a marker missing and unequal weights, the covariance equals σ²(JᵀWJ)⁻¹ built from a
    central-difference Jacobian of the marker positions along ``pin.integrate``."""
    skeleton, marker_map, kin = leg
    q = walking_motion(skeleton, 1.0, 100.0)[30]
    weights = np.linspace(0.5, 2.0, kin.n_markers)
    visible = np.ones(kin.n_markers, dtype=bool)
    visible[[2, 9]] = False
    h = 1e-6
    columns = [(kin.marker_positions(pin.integrate(kin.model, q, h * e))
                - kin.marker_positions(pin.integrate(kin.model, q, -h * e))) / (2 * h)
               for e in np.eye(kin.nv)]
    J = np.stack(columns, axis=-1)[visible].reshape(-1, kin.nv)
    W = np.repeat(weights[visible], 3)
    expected = 0.01**2 * np.linalg.inv(J.T @ (W[:, None] * J))
    actual = frame_covariance(kin, q, visible, weights, 0.01)
    np.testing.assert_allclose(actual, expected, rtol=1e-5, atol=1e-12)


def test_marker_noise_with_weights_and_dof_correction(leg) -> None:
    """With marker noise σ/√w_j, the weighted, degrees-of-freedom-corrected estimate is within
    2 % of σ (its standard error is 0.6 %); dividing by 3m instead of 3m − nv would be 14 % low."""
    skeleton, marker_map, kin = leg
    q = walking_motion(skeleton, 1.0, 100.0)[10]
    weights = np.where(np.arange(kin.n_markers) % 3 == 0, 4.0, 1.0)
    sigma = 0.004
    positions = static_trial(kin, q, sigma / np.sqrt(weights), seed=5)
    gn = fit_trajectory(kin, positions, weights)
    estimate = estimate_marker_noise(gn.residuals, weights, kin.nv)
    assert estimate == pytest.approx(sigma, rel=0.02)
    naive = np.sqrt(np.nansum(weights * gn.residuals**2) / (3 * kin.n_markers * FRAMES))
    assert naive < 0.9 * sigma


def test_closed_loop_covariance(crank_slider) -> None:
    """For the crank-slider the covariance lives in the null space of Φ_q (whose out-of-plane row
    is identically zero: rank 2, one degree of freedom) and matches 400 constrained fits."""
    kin = crank_slider
    q = crank_slider_motion(kin, 1.0, 100.0)[23]
    jacobian = kin.evaluate(q).phi_jacobian
    assert np.abs(jacobian[2]).max() == 0.0
    assert constraint_rank(jacobian) == 2 and loop_dimension(kin, q) == 1
    sigma = 0.01
    cov = frame_covariance(kin, q, np.ones(kin.n_markers, dtype=bool), kin.marker_map.weights,
                           sigma)
    assert np.abs(jacobian @ cov).max() < 1e-12 * np.abs(cov).max()
    positions = static_trial(kin, q, np.full(kin.n_markers, sigma), seed=6)
    gn = fit_trajectory(kin, positions, kin.marker_map.weights)
    assert all(s == CONVERGED for s in gn.status)
    empirical = tangent_errors(kin, q, gn.q).std(axis=0)
    np.testing.assert_allclose(empirical, np.sqrt(np.diag(cov)), rtol=0.12)
    std = gn_std(kin, gn.q, gn.residuals, kin.marker_map.weights)  # σ from the residuals (dof 26)
    np.testing.assert_allclose(std[0], np.sqrt(np.diag(cov)), rtol=0.03)


def test_unsolved_frames_are_nan_rows(leg) -> None:
    """A frame without markers has no solution and no standard deviation; the others do."""
    skeleton, marker_map, kin = leg
    q = walking_motion(skeleton, 1.0, 100.0)[0]
    positions = static_trial(kin, q, np.full(kin.n_markers, 0.005), seed=7)[:20]
    positions[7] = np.nan
    gn = fit_trajectory(kin, positions, marker_map.weights)
    std = gn_std(kin, gn.q, gn.residuals, marker_map.weights)
    assert np.isnan(std[7]).all()
    assert np.isfinite(np.delete(std, 7, axis=0)).all()


def test_noise_needs_redundant_markers(leg) -> None:
    """No solved frame with more marker coordinates than degrees of freedom: a clear error."""
    skeleton, marker_map, kin = leg
    q = walking_motion(skeleton, 1.0, 100.0)[0]
    positions = static_trial(kin, q, np.full(kin.n_markers, 0.005), seed=8)[:5]
    gn = fit_trajectory(kin, positions, marker_map.weights)
    with pytest.raises(Recon3dError, match="marker-noise"):
        estimate_marker_noise(gn.residuals, marker_map.weights, 3 * kin.n_markers)
