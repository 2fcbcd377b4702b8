"""The per-frame Cramér–Rao bound ``configuration_std`` (the accuracy reference of
``scripts/bench.py``) along trajectories: for the crank-slider against the bound of its single
degree of freedom, the crank angle, moved along the loop by ``crank_slider_motion``; for the leg
against ``gn_std`` at a fit of a trial with an occlusion. (``frame_covariance`` itself is checked
against finite differences and Monte Carlo in ``test_uncertainty.py``.)"""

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
H = 1e-6  # finite-difference step [rad]


def test_crank_slider_bound_is_that_of_the_crank_angle() -> None:
    """On the loop q(φ) the bound is var φ · t tᵀ with t = dq/dφ (a tangent vector) and
    var φ = σ² / Σ_j |dx_j/dφ|², both by central differences along ``crank_slider_motion``; the
    null-space projection reproduces it to 1e-5 relative at four crank angles, and a NaN
    configuration gives a NaN row."""
    skeleton = load_skeleton(models_dir() / "crank_slider.urdf", root="fixed")
    kin = Kinematics(skeleton, load_marker_map(models_dir() / "crank_slider.yaml"))
    sigma = 0.01
    phis = (0.3, 1.7, 3.5, 5.2)
    at = np.array([[crank_slider_motion(kin, 1 / RATE, RATE, phase=phi + s)[0]
                    for s in (-H, 0.0, H)] for phi in phis])
    Q = np.vstack([at[:, 1], np.full(kin.nq, np.nan)])
    visible = np.ones((len(Q), kin.n_markers), dtype=bool)
    std = configuration_std(kin, Q, visible, kin.marker_map.weights, sigma)
    for k, (before, _, after) in enumerate(at):
        tangent = pin.difference(kin.model, before, after) / (2 * H)
        dx = (kin.marker_positions(after) - kin.marker_positions(before)) / (2 * H)
        expected = sigma / np.sqrt(np.sum(dx**2)) * np.abs(tangent)
        assert np.allclose(std[k], expected, rtol=1e-5, atol=1e-12), (phis[k], std[k], expected)
    assert np.isnan(std[-1]).all()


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
    at_fit = gn_std(kin, fit.q, fit.residuals, marker_map.weights, sigma=SIGMA) / bound
    assert np.abs(at_fit - 1.0).max() < 0.08
    estimated = gn_std(kin, fit.q, fit.residuals, marker_map.weights) / bound
    assert abs(np.median(estimated) - 1.0) < 0.03
