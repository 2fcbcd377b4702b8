"""The per-frame Cramér–Rao bound ``configuration_std`` (the accuracy reference of the benchmarks)
against independent computations: finite-difference marker Jacobians for the leg, and for the
crank-slider the bound of its single degree of freedom, the crank angle, moved along the loop by
``crank_slider_motion``."""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from recon3d.kinematics import Kinematics
from recon3d.markers import load_marker_map
from recon3d.model import load_skeleton, models_dir
from recon3d.solvers.gauss_newton import CONVERGED, fit_trajectory
from recon3d.synthetic import crank_slider_motion, simulate, walking_motion
from recon3d.uncertainty import configuration_std, gn_std

RATE = 100.0  # [Hz]
SIGMA = 0.002  # [m]
H = 1e-6  # finite-difference step [rad or m]


def _finite_difference_jacobian(kin: Kinematics, q: np.ndarray) -> np.ndarray:
    """d markers / dδ (m, 3, nv) by central differences through ``pin.integrate``."""
    columns = [(kin.marker_positions(pin.integrate(kin.model, q, H * e))
                - kin.marker_positions(pin.integrate(kin.model, q, -H * e))) / (2 * H)
               for e in np.eye(kin.nv)]
    return np.stack(columns, axis=-1)


def test_leg_bound_matches_finite_differences(leg) -> None:
    """With three markers hidden and unequal weights, σ·sqrt(diag (JᵀWJ)⁻¹) equals the same
    expression with a finite-difference J to 1e-6 relative; a NaN configuration gives a NaN row."""
    skeleton, _, kin = leg
    Q = walking_motion(skeleton, 0.3, RATE)[[0, 17]]
    Q = np.vstack([Q, np.full(kin.nq, np.nan)])
    weights = 1.0 + np.arange(kin.n_markers) % 3
    visible = np.ones((len(Q), kin.n_markers), dtype=bool)
    visible[0, [2, 7, 11]] = False
    std = configuration_std(kin, Q, visible, weights, SIGMA)
    for k in range(2):
        J = _finite_difference_jacobian(kin, Q[k]) * (np.sqrt(weights) * visible[k])[:, None, None]
        J = J.reshape(-1, kin.nv)
        expected = SIGMA * np.sqrt(np.diag(np.linalg.inv(J.T @ J)))
        assert np.allclose(std[k], expected, rtol=1e-6, atol=0.0)
    assert np.isnan(std[2]).all()


def test_crank_slider_bound_is_that_of_the_crank_angle() -> None:
    """On the loop q(φ) the bound is var φ · t tᵀ with t = dq/dφ (a tangent vector) and
    var φ = σ² / Σ_j |dx_j/dφ|², both by central differences along ``crank_slider_motion``; the
    null-space projection reproduces it to 1e-5 relative at four crank angles."""
    skeleton = load_skeleton(models_dir() / "crank_slider.urdf", root="fixed")
    kin = Kinematics(skeleton, load_marker_map(models_dir() / "crank_slider.yaml"))
    sigma = 0.01
    for phi in (0.3, 1.7, 3.5, 5.2):
        at = [crank_slider_motion(kin, 1 / RATE, RATE, phase=phi + s)[0] for s in (-H, 0.0, H)]
        tangent = pin.difference(kin.model, at[0], at[2]) / (2 * H)
        dx = (kin.marker_positions(at[2]) - kin.marker_positions(at[0])) / (2 * H)
        expected = sigma / np.sqrt(np.sum(dx**2)) * np.abs(tangent)
        visible = np.ones((1, kin.n_markers), dtype=bool)
        std = configuration_std(kin, at[1][None], visible, kin.marker_map.weights, sigma)[0]
        assert np.allclose(std, expected, rtol=1e-5, atol=1e-12), (phi, std, expected)


def test_gn_std_at_the_fit_matches_the_bound_at_the_truth(leg) -> None:
    """A 2 s leg trial with 2 mm noise and an occlusion: with the true σ, ``gn_std`` (the bound at
    the fitted configurations) is within 8 % of the bound at the true ones in every frame and
    coordinate; with σ estimated from the residuals (6,600 degrees of freedom: 0.9 % standard
    error) its median ratio to the bound is within 3 % of 1."""
    skeleton, marker_map, kin = leg
    truth = walking_motion(skeleton, 2.0, RATE)
    sim = simulate(kin, truth, RATE, noise_m=SIGMA, gaps=True, seed=4)
    fit = fit_trajectory(kin, sim.trial.positions, marker_map.weights)
    assert set(fit.status) == {CONVERGED}
    visible = np.isfinite(sim.trial.positions).all(axis=2)
    bound = configuration_std(kin, truth, visible, marker_map.weights, SIGMA)
    at_fit = gn_std(kin, fit, marker_map.weights, sigma=SIGMA) / bound
    assert np.abs(at_fit - 1.0).max() < 0.08
    estimated = gn_std(kin, fit, marker_map.weights) / bound
    assert abs(np.median(estimated) - 1.0) < 0.03
