"""Per-frame constrained Gauss–Newton on synthetic leg trials with known truth."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from conftest import crlb_std, tangent_errors

from recon3d.solvers.gauss_newton import CONVERGED, FrameSolver, fit_trajectory
from recon3d.solvers.robust import RobustSettings
from recon3d.synthetic import simulate, walking_motion

RATE = 100.0


@pytest.fixture(scope="module")
def walk(leg):
    """40 s of walking on a circle: the pelvis yaw passes through ±π several times."""
    skeleton, _, _ = leg
    return walking_motion(skeleton, 40.0, RATE, seed=4)


def test_walk_turns_through_pi(leg, walk) -> None:
    """The test motion really makes the pelvis yaw wrap around (the case Euler angles get wrong)."""
    yaw = np.array([pin.rpy.matrixToRpy(pin.Quaternion(q[3:7]).matrix())[2] for q in walk])
    assert np.ptp(np.unwrap(yaw)) > 4 * np.pi
    assert np.sum(np.abs(np.diff(yaw)) > np.pi) >= 2


def test_noiseless_trial_is_recovered(leg, walk) -> None:
    """Without noise every observable frame, including the ones in a gap, is recovered to 1e-6;
    the frames that fail are exactly those whose visible markers leave a dof undetermined."""
    skeleton, marker_map, kin = leg
    sim = simulate(kin, walk[:1000], RATE, noise_m=0.0, gaps=True, dropout=0.02, seed=1)
    fit = fit_trajectory(kin, sim.trial.positions, marker_map.weights)
    visible = np.isfinite(sim.trial.positions).all(axis=2)
    rank = [
        np.linalg.matrix_rank(
            (kin.evaluate(q).marker_jacobian * v[:, None, None]).reshape(-1, kin.nv)
        )
        for q, v in zip(sim.truth, visible, strict=True)
    ]
    unobservable = np.flatnonzero(np.array(rank) < kin.nv)
    assert 0 < len(unobservable) < 10
    assert list(fit.failed) == list(unobservable)
    good = fit.status == np.array(CONVERGED)
    err = tangent_errors(skeleton.model, sim.truth[good], fit.q[good])
    assert np.abs(err).max() < 1e-6
    assert np.nanmax(fit.residuals) < 1e-7


@pytest.mark.parametrize("sigma", [0.002, 0.010])
def test_error_matches_cramer_rao_bound(leg, walk, sigma: float) -> None:
    """With Gaussian noise σ the RMS error of every coordinate is within 5 % of the per-frame
    Cramér–Rao bound σ²(JᵀJ)⁻¹ (GN is an efficient estimator here); no frame fails."""
    skeleton, marker_map, kin = leg
    sim = simulate(kin, walk, RATE, noise_m=sigma, gaps=True, dropout=0.005, seed=2)
    fit = fit_trajectory(kin, sim.trial.positions, marker_map.weights)
    assert len(fit.failed) == 0
    rms = np.sqrt(np.mean(tangent_errors(skeleton.model, sim.truth, fit.q) ** 2, axis=0))
    bound = crlb_std(kin, sim.truth, sim.trial.positions, sigma)
    ratio = rms / bound
    assert np.all(np.abs(ratio - 1.0) < 0.05), ratio.round(3)
    # Missing and left-out markers never count: residual statistics only where a marker was
    # measured and used (clean Gaussian data: fewer than 0.5 % left out).
    missing = ~np.isfinite(sim.trial.positions).all(axis=2)
    left_out = np.zeros_like(missing)
    left_out[[o.frame for o in fit.outliers], [o.marker for o in fit.outliers]] = True
    assert left_out.sum() < 0.005 * (~missing).sum()
    unused = missing | left_out
    assert np.all(np.isnan(fit.residuals[unused])) and np.all(np.isfinite(fit.residuals[~unused]))
    assert abs(np.sqrt(np.nanmean(fit.residuals**2)) / sigma - np.sqrt(3 * (45 - 12) / 45)) < 0.05


def test_quaternion_stays_unit_and_no_wrap_jumps(leg, walk) -> None:
    """The root orientation stays a unit quaternion; no frame-to-frame jump at yaw = ±π."""
    skeleton, marker_map, kin = leg
    sim = simulate(kin, walk[:2000], RATE, noise_m=0.001, seed=5)
    fit = fit_trajectory(kin, sim.trial.positions, marker_map.weights)
    np.testing.assert_allclose(np.linalg.norm(fit.q[:, 3:7], axis=1), 1.0, atol=1e-12)
    steps = np.abs(tangent_errors(skeleton.model, fit.q[:-1], fit.q[1:]))
    true_steps = np.abs(tangent_errors(skeleton.model, walk[:1999], walk[1:2000]))
    assert true_steps[:, 3:6].max() < 0.02
    assert steps[:, 3:6].max() < 0.06  # noise-level changes only; a wrap-around would be ~2π


def test_joint_limits_are_hard(leg, walk) -> None:
    """A trial driven past a joint limit is solved at the limit, never beyond it."""
    skeleton, marker_map, kin = leg
    model = skeleton.model
    j = model.getJointId("knee_angle_r")
    iq = model.joints[j].idx_q
    truth = walk[:300].copy()
    truth[:, iq] = model.lowerPositionLimit[iq] - 0.1  # hyper-extended beyond the limit
    sim = simulate(kin, truth, RATE, noise_m=0.0)
    fit = fit_trajectory(kin, sim.trial.positions, marker_map.weights)
    assert len(fit.failed) == 0
    assert np.all(fit.q[:, iq] >= model.lowerPositionLimit[iq])
    np.testing.assert_allclose(fit.q[:, iq], model.lowerPositionLimit[iq], atol=1e-9)
    assert all("knee_angle_r" in names for names in fit.at_limit)


def test_start_outside_limits_is_projected(leg, walk) -> None:
    """A start pose outside the limits is projected inside before iterating."""
    skeleton, marker_map, kin = leg
    model = skeleton.model
    sim = simulate(kin, walk[:1], RATE)
    start = walk[0].copy()
    start[7:] = model.upperPositionLimit[7:] + 1.0
    sol = FrameSolver(kin, marker_map.weights).solve(
        start, sim.trial.positions[0], np.ones(kin.n_markers, bool)
    )
    assert sol.status == CONVERGED
    np.testing.assert_allclose(pin.difference(model, walk[0], sol.q), 0.0, atol=1e-7)


def test_too_few_markers_fail_the_frame_and_the_next_recovers(leg, walk) -> None:
    """A frame with too few visible markers is an empty result with its reason; the trial goes on
    and the following frames are re-initialised and solved."""
    skeleton, marker_map, kin = leg
    sim = simulate(kin, walk[:200], RATE, noise_m=0.0)
    positions = sim.trial.positions.copy()
    positions[50:60, 2:] = np.nan  # only two pelvis markers left
    positions[120] = np.nan  # nothing at all
    fit = fit_trajectory(kin, positions, marker_map.weights)
    assert list(fit.failed) == [*range(50, 60), 120]
    assert {fit.status[k] for k in fit.failed} == {"too few visible markers"}
    assert np.all(np.isnan(fit.q[fit.failed]))
    good = np.setdiff1d(np.arange(200), fit.failed)
    assert np.abs(tangent_errors(skeleton.model, sim.truth[good], fit.q[good])).max() < 1e-6


def test_flipped_start_is_caught_as_a_jump(leg, walk) -> None:
    """A frame whose data suddenly belongs to a far-away pose is reported as a jump and solved."""
    skeleton, marker_map, kin = leg
    truth = walk[:100].copy()
    sim = simulate(kin, truth, RATE, noise_m=0.001, seed=3)
    fit = fit_trajectory(kin, sim.trial.positions, marker_map.weights)
    assert fit.jumps == []
    kin_truth = truth.copy()
    iq = skeleton.model.joints[skeleton.model.getJointId("knee_angle_r")].idx_q
    kin_truth[60:, iq] += 0.8  # the knee snaps 0.8 rad between two frames
    sim2 = simulate(kin, kin_truth, RATE, noise_m=0.001, seed=3)
    fit2 = fit_trajectory(kin, sim2.trial.positions, marker_map.weights)
    assert [j["frame"] for j in fit2.jumps] == [60]
    assert len(fit2.failed) == 0
    assert abs(fit2.q[60, iq] - kin_truth[60, iq]) < 0.05


@pytest.mark.parametrize("seed", [4, 5])
def test_first_frame_in_a_wrong_basin_is_recovered(seed: int) -> None:
    """A full-body trial that starts in a random pose and orientation (from which the root rigid
    fit alone leads the first frames into wrong basins, or to no convergence) and then stands up:
    the first-frame restarts and the backward/forward sweeps recover every frame."""
    from recon3d.kinematics import Kinematics
    from recon3d.limits import JointLimits
    from recon3d.markers import load_marker_map
    from recon3d.model import load_skeleton, models_dir

    skeleton, marker_map = load_skeleton("human"), load_marker_map(models_dir() / "human.yaml")
    kin, model = Kinematics(skeleton, marker_map), skeleton.model
    limits = JointLimits.from_model(model)
    rng = np.random.default_rng(seed)
    q = pin.neutral(model)
    q[:3] = rng.uniform(-2, 2, 3)
    q[3:7] = pin.Quaternion(pin.exp3(rng.normal(size=3) * 2.0)).coeffs()
    u = rng.uniform(0.1, 0.9, len(limits.lower))
    q[limits.q_index] = limits.lower + u * (limits.upper - limits.lower)
    stand = q.copy()
    stand[limits.q_index] = limits.clip(pin.neutral(model))[limits.q_index]
    truth = np.array([pin.interpolate(model, q, stand, min(t / 60, 1.0)) for t in range(100)])
    # Plain least squares: the start policy alone (noiseless data, nothing for the gate to do).
    fit = fit_trajectory(kin, kin.marker_trajectory(truth), marker_map.weights,
                         robust=RobustSettings(enabled=False))
    assert len(fit.failed) == 0
    assert np.nanmax(fit.residuals) < 1e-4
