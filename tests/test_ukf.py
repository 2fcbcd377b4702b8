"""The Lie-group UKF (``--method ukf``) on synthetic trials with known truth: accuracy against the
per-frame Cramér–Rao bound, calibration of its standard deviations, the noise levels it takes from
the trial, its diagnostics, a full occlusion, marker weights, a spherical joint and a closed loop."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from conftest import crlb_std, tangent_errors

from recon3d.exceptions import Recon3dError
from recon3d.kinematics import Kinematics
from recon3d.markers import MarkerMap, MarkerSpec, load_marker_map
from recon3d.model import Skeleton, load_skeleton, models_dir
from recon3d.solvers.filtering import FilterResult, TrialFilter, run_filter
from recon3d.solvers.gauss_newton import TrajectoryFit, fit_trajectory
from recon3d.synthetic import crank_slider_motion, simulate, walking_motion

RATE = 100.0  # [Hz]
SECONDS = 6.0  # the pelvis yaw turns by 3.6 rad and crosses ±π at 2.6 s
SETTLED = int(0.5 * RATE)  # frames after which the filter is compared with 0.6 × the bound
FIRST = int(0.1 * RATE)  # frames over which it must be no worse than Gauss–Newton


@dataclass(frozen=True)
class Scenario:
    """A simulated trial, its Gauss–Newton fit, the per-frame bound and the filter's result."""

    kin: Kinematics
    truth: np.ndarray
    positions: np.ndarray
    sigma: float
    gn: TrajectoryFit
    bound: np.ndarray
    result: FilterResult


def one_dof_columns(kin: Kinematics) -> np.ndarray:
    """Tangent indices of the 1-dof joints (the joint angles of the leg)."""
    return np.array([j.idx_v for j in list(kin.model.joints)[1:] if j.nv == 1])


def rms_over_bound(errors: np.ndarray, bound: np.ndarray, columns: np.ndarray) -> float:
    """RMS error of ``columns`` over their RMS bound."""
    return float(np.sqrt(np.mean(errors[:, columns] ** 2)) / np.sqrt(np.mean(bound[columns] ** 2)))


def filter_walk(kin: Kinematics, sigma: float, seconds: float = SECONDS, seed: int = 11,
                **options) -> Scenario:
    """Walking trial with a 0.6 s gap on one marker and 2 % drop-outs, filtered by ``ukf``."""
    truth = walking_motion(kin.skeleton, seconds, RATE)
    positions = simulate(kin, truth, RATE, noise_m=sigma, gaps=True, dropout=0.02,
                         seed=seed).trial.positions
    gn = fit_trajectory(kin, positions, kin.marker_map.weights)
    result = run_filter(kin, positions, kin.marker_map.weights, RATE, gn, smooth=False, **options)
    return Scenario(kin, truth, positions, sigma, gn, crlb_std(kin, truth, positions, sigma), result)


@pytest.fixture(scope="module", params=[0.01, 0.002], ids=["10mm", "2mm"])
def walk(request, leg) -> Scenario:
    """The bundled leg walking, noise σ = 10 mm and 2 mm, both noise levels estimated."""
    return filter_walk(leg[2], request.param)


def test_accuracy_against_the_bound(walk) -> None:
    """After 0.5 s the joint angles' RMS error is at most 0.6 × the per-frame Cramér–Rao bound;
    over the first 0.1 s (no settling period) it is no worse than Gauss–Newton's."""
    err = tangent_errors(walk.kin.model, walk.truth, walk.result.q)
    joints = one_dof_columns(walk.kin)
    assert rms_over_bound(err[SETTLED:], walk.bound, joints) <= 0.6
    gn_err = tangent_errors(walk.kin.model, walk.truth, walk.gn.q)
    every = np.arange(walk.kin.nv)
    assert rms_over_bound(err[:FIRST] / walk.bound, np.ones(walk.kin.nv), every) <= \
        rms_over_bound(gn_err[:FIRST] / walk.bound, np.ones(walk.kin.nv), every)


def test_standard_deviations_are_calibrated(walk) -> None:
    """The truth lies within ±2 reported standard deviations for 85–99 % of coordinate-frames."""
    err = tangent_errors(walk.kin.model, walk.truth, walk.result.q)
    inside = np.mean(np.abs(err) <= 2 * walk.result.std)
    assert 0.85 <= inside <= 0.99


def test_noise_levels_from_the_trial(walk) -> None:
    """σ comes from the Gauss–Newton residuals within a factor 1.5 of the truth (here within 3 %),
    and the chosen process noise beats a third and three times its value in the likelihood it is
    chosen by and in the unscented filter's own innovation likelihood."""
    r = walk.result
    assert r.marker_noise_estimated and r.process_noise_estimated and r.noise_estimated
    assert 1 / 1.5 <= r.marker_noise_m / walk.sigma <= 1.5
    assert r.marker_noise_m == pytest.approx(walk.sigma, rel=0.03)
    filt = TrialFilter(walk.kin, walk.positions, walk.kin.marker_map.weights, RATE, walk.gn,
                       r.marker_noise_m, walk.kin.nv)
    best, third, thrice = filt.tuning_log_likelihood(r.process_noise * np.array([1.0, 1 / 3, 3.0]))
    assert best > third and best > thrice
    best, third, thrice = (filt.run(s).log_likelihood for s in r.process_noise * np.array([1, 1 / 3, 3]))
    assert best > third and best > thrice


def test_innovations_are_consistent(walk) -> None:
    """The normalised innovation squared averages its expected value (the measurement rows)."""
    r = walk.result
    used = np.isfinite(r.nis)
    visible = np.all(np.isfinite(walk.positions), axis=2).sum(axis=1)
    gated = np.bincount([o.frame for o in r.outliers], minlength=len(visible))
    gn_left_out = np.bincount([o.frame for o in walk.gn.outliers], minlength=len(visible))
    # Rows of the visible markers minus those the gate (or, through its solution, GN) left out.
    full = gn_left_out == 0
    np.testing.assert_array_equal(r.nis_dof[used & full], 3 * (visible - gated)[used & full])
    assert np.all(r.nis_dof[used] >= 3 * (visible - gated - gn_left_out)[used])
    assert gated.sum() + gn_left_out.sum() < 0.005 * visible.sum()
    assert used[3:].all() and not used[:3].any()  # frames 1-2 are in the Gauss–Newton start
    assert 0.9 <= r.nis_ratio <= 1.1


def test_on_the_manifold_and_continuous(walk) -> None:
    """Unit quaternions (1 ± 1e-9) through the ±π yaw crossing, and no frame-to-frame step larger
    than Gauss–Newton's largest in any coordinate of q (no wrap-around, no divergence)."""
    q = walk.result.q
    assert np.abs(np.linalg.norm(q[:, 3:7], axis=1) - 1).max() <= 1e-9
    yaw = np.unwrap([pin.rpy.matrixToRpy(pin.Quaternion(x[3:7]).matrix())[2] for x in q])
    assert yaw.max() - yaw.min() > np.pi
    assert np.all(np.abs(np.diff(q, axis=0)).max(axis=0) <= np.abs(np.diff(walk.gn.q, axis=0)).max(axis=0))


def test_full_occlusion_widens_then_recovers(leg) -> None:
    """Half a second without any marker: the filter predicts through it with a growing covariance
    that still covers the truth, and is back below the bound 0.2 s after the markers return."""
    kin = leg[2]
    sigma = 0.005
    truth = walking_motion(kin.skeleton, 4.0, RATE)
    positions = simulate(kin, truth, RATE, noise_m=sigma, seed=12).trial.positions
    hidden = slice(150, 200)
    positions[hidden] = np.nan
    gn = fit_trajectory(kin, positions, kin.marker_map.weights)
    r = run_filter(kin, positions, kin.marker_map.weights, RATE, gn, smooth=False,
                   marker_noise=sigma, process_noise=300.0)
    assert np.isfinite(r.q).all() and np.isnan(r.nis[hidden]).all()
    std = r.std[:, one_dof_columns(kin)]
    assert np.all(std[199] > 10 * std[149])
    err = tangent_errors(kin.model, truth, r.q)
    assert np.mean(np.abs(err[hidden]) <= 3 * r.std[hidden]) >= 0.95
    bound = crlb_std(kin, truth[220:], positions[220:], sigma)
    assert rms_over_bound(err[220:], bound, one_dof_columns(kin)) <= 1.0


def test_restart_after_an_impossible_jump(leg) -> None:
    """A trial spliced at frame 200 (every joint jumps to another phase): the innovation there is
    implausible, the filter restarts from Gauss–Newton at that frame, and both the filter and the
    smoother (which does not smooth across the splice) keep covering the truth on both sides."""
    kin = leg[2]
    sigma = 0.005
    truth = walking_motion(kin.skeleton, 4.0, RATE)
    truth[200:] = walking_motion(kin.skeleton, 4.0, RATE, seed=3)[200:]
    positions = simulate(kin, truth, RATE, noise_m=sigma, seed=17).trial.positions
    gn = fit_trajectory(kin, positions, kin.marker_map.weights)
    for smooth in (False, True):
        r = run_filter(kin, positions, kin.marker_map.weights, RATE, gn, smooth=smooth,
                       marker_noise=sigma, process_noise=300.0)
        assert r.restarts == (200,)
        err = tangent_errors(kin.model, truth, r.q)
        assert np.mean(np.abs(err) <= 3 * r.std) >= 0.97
        assert np.all(np.abs(err[190:210]) <= 4 * r.std[190:210])


def test_marker_weights_are_measurement_covariances(leg) -> None:
    """Markers with noise σ/√w_j: the weighted filter is consistent, recovers σ, stays below 0.6 ×
    the weighted bound, and beats the same filter that ignores the weights."""
    kin0 = leg[2]
    weights = np.where(np.arange(kin0.n_markers) % 3 == 0, 4.0, 1.0)
    weights[1::5] = 0.25
    specs = tuple(MarkerSpec(m.name, m.frame, m.position, float(w))
                  for m, w in zip(kin0.marker_map.markers, weights, strict=True))
    kin = Kinematics(kin0.skeleton, MarkerMap(specs, (), "weighted"))
    sigma = 0.004
    truth = walking_motion(kin.skeleton, 3.0, RATE)
    rng = np.random.default_rng(13)
    positions = kin.marker_trajectory(truth)
    positions += sigma / np.sqrt(weights)[None, :, None] * rng.standard_normal(positions.shape)
    runs = {}
    for name, w in (("weighted", weights), ("uniform", np.ones(kin.n_markers))):
        gn = fit_trajectory(kin, positions, w)
        runs[name] = run_filter(kin, positions, w, RATE, gn, smooth=False, process_noise=300.0)
    r = runs["weighted"]
    assert r.marker_noise_m == pytest.approx(sigma, rel=0.05)
    assert 0.9 <= r.nis_ratio <= 1.1
    joints = one_dof_columns(kin)
    bound = crlb_std(kin, truth, positions, sigma, weights)
    errors = {name: tangent_errors(kin.model, truth, run.q)[SETTLED:] for name, run in runs.items()}
    assert rms_over_bound(errors["weighted"], bound, joints) <= 0.6
    assert rms_over_bound(errors["weighted"], bound, joints) < \
        0.9 * rms_over_bound(errors["uniform"], bound, joints)


def arm_with_spherical_shoulder() -> Kinematics:
    """A free-flying trunk, a spherical shoulder (quaternion configuration) and a hinge elbow,
    ten markers; built directly in Pinocchio (URDF has no spherical joint)."""
    model = pin.Model()
    inertia = pin.Inertia.FromBox(1.0, 0.1, 0.1, 0.3)
    parent = 0
    for name, joint, placement in (
            ("root_joint", pin.JointModelFreeFlyer(), pin.SE3.Identity()),
            ("shoulder", pin.JointModelSpherical(), pin.SE3(np.eye(3), np.array([0.0, 0.2, 0.3]))),
            ("elbow", pin.JointModelRY(), pin.SE3(np.eye(3), np.array([0.0, 0.0, -0.3])))):
        parent = model.addJoint(parent, joint, placement, name)
        model.appendBodyToJoint(parent, inertia, pin.SE3.Identity())
        body = {"root_joint": "trunk", "shoulder": "upper_arm", "elbow": "forearm"}[name]
        model.addBodyFrame(body, parent, pin.SE3.Identity(), model.addJointFrame(parent))
    lower, upper = model.lowerPositionLimit.copy(), model.upperPositionLimit.copy()
    lower[-1], upper[-1] = -0.5, 2.5  # elbow [rad]
    model.lowerPositionLimit, model.upperPositionLimit = lower, upper
    points = {"trunk": [(0.1, 0.1, 0.2), (0.1, -0.1, 0.2), (-0.1, 0.0, 0.3), (0.0, 0.1, -0.2)],
              "upper_arm": [(0.05, 0.0, -0.1), (0.0, 0.05, -0.2), (-0.04, 0.0, -0.25)],
              "forearm": [(0.04, 0.0, -0.1), (0.0, -0.04, -0.2), (0.0, 0.04, -0.28)]}
    specs = tuple(MarkerSpec(f"{body}{i}", body, np.array(p)) for body, ps in points.items()
                  for i, p in enumerate(ps))
    skeleton = Skeleton(model=model, urdf=Path("arm"), root="free")
    return Kinematics(skeleton, MarkerMap(specs, (), "arm"))


def test_spherical_joint(leg) -> None:
    """A spherical shoulder swinging by 2.4 rad about a tilted axis while the trunk turns by π:
    both quaternions stay unit and the filter beats 0.6 × the bound on the arm's coordinates."""
    kin = arm_with_spherical_shoulder()
    n = int(3.0 * RATE)
    t = np.arange(n) / RATE
    truth = np.tile(pin.neutral(kin.model), (n, 1))
    axis = np.array([0.3, 1.0, 0.4]) / np.linalg.norm([0.3, 1.0, 0.4])
    for k, tk in enumerate(t):
        trunk = pin.SE3(pin.exp3(np.array([0.0, 0.0, np.pi * tk / 3.0])),
                        np.array([tk, 0.2 * np.sin(tk), 1.0]))
        truth[k, :7] = pin.SE3ToXYZQUAT(trunk)
        shoulder = pin.exp3(axis * 1.2 * (1.0 - np.cos(2.0 * tk)))
        truth[k, 7:11] = pin.Quaternion(shoulder).coeffs()
        truth[k, 11] = 0.8 + 0.5 * np.sin(3.0 * tk)
    sigma = 0.005
    positions = simulate(kin, truth, RATE, noise_m=sigma, dropout=0.02, seed=14).trial.positions
    gn = fit_trajectory(kin, positions, kin.marker_map.weights)
    r = run_filter(kin, positions, kin.marker_map.weights, RATE, gn, smooth=False)
    assert np.abs(np.linalg.norm(r.q[:, 3:7], axis=1) - 1).max() <= 1e-9
    assert np.abs(np.linalg.norm(r.q[:, 7:11], axis=1) - 1).max() <= 1e-9
    err = tangent_errors(kin.model, truth, r.q)
    arm = np.arange(6, kin.nv)
    assert rms_over_bound(err[SETTLED:], crlb_std(kin, truth, positions, sigma), arm) <= 0.6


def constrained_bound(kin: Kinematics, truth: np.ndarray, positions: np.ndarray,
                      sigma: float) -> np.ndarray:
    """Per-coordinate Cramér–Rao bound on the loop's null space N: σ² N (Nᵀ JᵀJ N)⁻¹ Nᵀ."""
    variances = []
    for q, z in zip(truth, positions, strict=True):
        ev = kin.evaluate(q)
        J = (ev.marker_jacobian * np.all(np.isfinite(z), axis=1)[:, None, None]).reshape(-1, kin.nv)
        _, s, vt = np.linalg.svd(ev.phi_jacobian)
        N = vt[int(np.sum(s > 1e-9 * s[0])) :].T
        variances.append(np.diag(N @ np.linalg.inv(N.T @ J.T @ J @ N) @ N.T))
    return sigma * np.sqrt(np.mean(variances, axis=0))


@pytest.fixture(scope="module")
def crank_slider_trial() -> tuple[Kinematics, np.ndarray, np.ndarray, TrajectoryFit]:
    """The bundled crank-slider (a planar closed loop, one degree of freedom) at one turn per
    second, 1 cm noise, 2 % drop-outs, fitted by Gauss–Newton."""
    skeleton = load_skeleton(models_dir() / "crank_slider.urdf", root="fixed")
    kin = Kinematics(skeleton, load_marker_map(models_dir() / "crank_slider.yaml"))
    truth = crank_slider_motion(kin, 4.0, RATE)
    positions = simulate(kin, truth, RATE, noise_m=0.01, dropout=0.02, seed=15).trial.positions
    return kin, truth, positions, fit_trajectory(kin, positions, kin.marker_map.weights)


def test_closed_loop(crank_slider_trial) -> None:
    """Every estimate closes the loop (|Φ| ≤ 1e-9 m) although Φ_q has an identically zero row;
    the filter is below 0.6 × the constrained bound after 0.5 s, calibrated and consistent."""
    kin, truth, positions, gn = crank_slider_trial
    r = run_filter(kin, positions, kin.marker_map.weights, RATE, gn, smooth=False)
    assert max(np.abs(kin.constraint_residual(q)).max() for q in r.q) <= 1e-9
    err = tangent_errors(kin.model, truth, r.q)
    bound = constrained_bound(kin, truth, positions, 0.01)
    assert rms_over_bound(err[SETTLED:], bound, np.arange(kin.nv)) <= 0.6
    assert 0.85 <= np.mean(np.abs(err) <= 2 * r.std) <= 0.99
    assert 0.9 <= r.nis_ratio <= 1.1


def test_bad_input(leg) -> None:
    """Wrong shapes, non-positive noise values and a fit with no three solved frames in a row are
    one-line errors."""
    kin = leg[2]
    truth = walking_motion(kin.skeleton, 0.2, RATE)
    positions = simulate(kin, truth, RATE, noise_m=0.005, seed=16).trial.positions
    gn = fit_trajectory(kin, positions, kin.marker_map.weights)
    w = kin.marker_map.weights
    with pytest.raises(Recon3dError, match="shape"):
        run_filter(kin, positions[:, :-1], w, RATE, gn, smooth=False)
    with pytest.raises(Recon3dError, match="marker noise"):
        run_filter(kin, positions, w, RATE, gn, smooth=True, marker_noise=-1.0)
    with pytest.raises(Recon3dError, match="process noise"):
        run_filter(kin, positions, w, RATE, gn, smooth=False, process_noise=0.0)
    positions[1::2] = np.nan
    sparse = fit_trajectory(kin, positions, w)
    with pytest.raises(Recon3dError, match="three consecutive"):
        run_filter(kin, positions, w, RATE, sparse, smooth=False)
