"""The unscented RTS smoother (``--method smooth``): exact on a linear-Gaussian model (against the
batch least-squares posterior), and on synthetic walking and crank-slider trials below 0.35 × the
per-frame Cramér–Rao bound, calibrated and free of jumps."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from conftest import crlb_std, tangent_errors
from test_ukf import (
    RATE,
    SECONDS,
    constrained_bound,
    crank_slider_trial,  # noqa: F401 (a fixture)
    one_dof_columns,
    rms_over_bound,
)

from recon3d.kinematics import Kinematics
from recon3d.markers import MarkerMap, MarkerSpec
from recon3d.model import load_skeleton
from recon3d.solvers.filtering import FilterResult, run_filter
from recon3d.solvers.gauss_newton import TrajectoryFit, fit_trajectory
from recon3d.synthetic import simulate, walking_motion


@dataclass(frozen=True)
class Smoothed:
    """A walking trial, its Gauss–Newton fit, the bound, the smoother's and the filter's result."""

    kin: Kinematics
    truth: np.ndarray
    gn: TrajectoryFit
    bound: np.ndarray
    result: FilterResult
    forward: FilterResult
    positions: np.ndarray


@pytest.fixture(scope="module", params=[0.01, 0.002], ids=["10mm", "2mm"])
def walk(request, leg) -> Smoothed:
    """The leg walking for 6 s (a 0.6 s gap on one marker, 2 % drop-outs), noise σ = 10 mm and
    2 mm, smoothed with both noise levels estimated; the forward filter with the same levels."""
    kin, sigma = leg[2], request.param
    truth = walking_motion(kin.skeleton, SECONDS, RATE)
    positions = simulate(kin, truth, RATE, noise_m=sigma, gaps=True, dropout=0.02,
                         seed=21).trial.positions
    gn = fit_trajectory(kin, positions, kin.marker_map.weights)
    result = run_filter(kin, positions, kin.marker_map.weights, RATE, gn, smooth=True)
    forward = run_filter(kin, positions, kin.marker_map.weights, RATE, gn, smooth=False,
                         marker_noise=result.marker_noise_m, process_noise=result.process_noise)
    return Smoothed(kin, truth, gn, crlb_std(kin, truth, positions, sigma), result, forward,
                    positions)


def test_accuracy_against_the_bound(walk) -> None:
    """Every joint angle's RMS error over the whole trial (its first frame included) is at most
    0.35 × its per-frame Cramér–Rao bound, and below the forward filter's in every coordinate."""
    err = tangent_errors(walk.kin.model, walk.truth, walk.result.q)
    rms = np.sqrt(np.mean(err**2, axis=0))
    joints = one_dof_columns(walk.kin)
    assert np.all(rms[joints] <= 0.35 * walk.bound[joints])
    forward = tangent_errors(walk.kin.model, walk.truth, walk.forward.q)
    assert np.all(rms < np.sqrt(np.mean(forward**2, axis=0)))


def test_standard_deviations_are_calibrated(walk) -> None:
    """The truth lies within ±2 smoothed standard deviations for 85–99 % of coordinate-frames,
    which are smaller than the filter's."""
    err = tangent_errors(walk.kin.model, walk.truth, walk.result.q)
    assert 0.85 <= np.mean(np.abs(err) <= 2 * walk.result.std) <= 0.99
    assert np.all(walk.result.std <= walk.forward.std * (1 + 1e-6))


def test_no_jumps_and_unit_quaternions(walk) -> None:
    """No frame-to-frame change larger than 5× the median change in any coordinate of q, and unit
    quaternions (1 ± 1e-9)."""
    step = np.abs(np.diff(walk.result.q, axis=0))
    assert np.all(step.max(axis=0) <= 5 * np.median(step, axis=0))
    assert np.abs(np.linalg.norm(walk.result.q[:, 3:7], axis=1) - 1).max() <= 1e-9


@pytest.mark.parametrize("small", [True, False], ids=["rts", "bryson-frazier"])
def test_segments_filtered_again_give_the_same_result(small, walk, monkeypatch) -> None:
    """With room for only 70 frames at a time, the smoother filters each earlier part again
    from its checkpoint (with every P_k kept, the RTS form; or, as for a large model, the
    covariances computed again from priors kept every 6 frames, the Bryson–Frazier form): the same
    smoothed values as with the whole trial kept, to the rounding of the record
    (1e-9 in q, 1e-7 relative in the standard deviations; the filter's covariances are
    ill-conditioned: rates per frame² beside configurations), and the frames it keeps are bounded
    by the buffer, not the trial."""
    from recon3d.solvers import filtering, smoother
    from recon3d.solvers.smoother import ForwardTrack

    kin = walk.kin
    per_frame = ForwardTrack.frame_bytes(kin.nq, kin.nv, kin.nv, 6, False, small)
    monkeypatch.setattr(filtering, "SMOOTHER_BUFFER_BYTES", 70 * per_frame)
    monkeypatch.setattr(filtering, "SMOOTHER_WHOLE_BYTES", 100 * per_frame)  # the trial is longer
    if not small:
        monkeypatch.setattr(smoother, "DENSE_TRANSITION", 0)
    made = []
    empty = ForwardTrack.empty
    monkeypatch.setattr(ForwardTrack, "empty", lambda n, *a: made.append(n) or empty(n, *a))
    result = run_filter(kin, walk.positions, kin.marker_map.weights, RATE, walk.gn, smooth=True,
                        marker_noise=walk.result.marker_noise_m,
                        process_noise=walk.result.process_noise)
    assert made == [71] and len(walk.truth) > 8 * 70
    np.testing.assert_allclose(result.q, walk.result.q, rtol=0, atol=1e-9)
    np.testing.assert_allclose(result.std, walk.result.std, rtol=1e-7, atol=0)
    np.testing.assert_array_equal(result.filtered, walk.result.filtered)


def _bryson_frazier_equals_rts(kin, positions, gn, rts: FilterResult, monkeypatch,
                               times: np.ndarray | None = None) -> None:
    """The smoother with the Bryson–Frazier form and priors computed again equals ``rts``."""
    from recon3d.solvers import smoother

    monkeypatch.setattr(smoother, "DENSE_TRANSITION", 0)
    bf = run_filter(kin, positions, kin.marker_map.weights, RATE, gn, smooth=True,
                    marker_noise=rts.marker_noise_m, process_noise=rts.process_noise,
                    sample_times=times)
    np.testing.assert_allclose(bf.q, rts.q, rtol=0, atol=1e-9)
    np.testing.assert_allclose(bf.std, rts.std, rtol=1e-7, atol=0)
    assert np.abs(rts.q - rts.filtered).max() > 1e3 * 1e-9  # smoothing moved the estimates


def test_bryson_frazier_form_equals_the_rts_form(walk, monkeypatch) -> None:
    """The backward pass of large models (the Bryson–Frazier covariance recursion, the state
    dimension past ``DENSE_TRANSITION``, priors computed again every √(n/2) frames) gives the
    small models' RTS form (gains from every frame's kept prior): 1e-9 in q, 1e-7 relative in
    the standard deviations."""
    _bryson_frazier_equals_rts(walk.kin, walk.positions, walk.gn, walk.result, monkeypatch)


def test_the_two_forms_agree_across_time_gaps(walk, monkeypatch) -> None:
    """The same across dropped frames (steps of 3, 7 and 2 frames, so a segment of the RTS form
    holds links of different lengths, each with its own process noise)."""
    keep = np.r_[0:100, 103:200, 207:300, 302 : len(walk.positions)]
    positions, times = walk.positions[keep], keep / RATE
    gn = fit_trajectory(walk.kin, positions, walk.kin.marker_map.weights)
    rts = run_filter(walk.kin, positions, walk.kin.marker_map.weights, RATE, gn, smooth=True,
                     sample_times=times)
    _bryson_frazier_equals_rts(walk.kin, positions, gn, rts, monkeypatch, times)


def test_bryson_frazier_form_on_loops(crank_slider_trial, monkeypatch) -> None:  # noqa: F811
    """The same on the crank-slider (loops: local bases turning from frame to frame)."""
    kin, _, positions, gn = crank_slider_trial
    rts = run_filter(kin, positions, kin.marker_map.weights, RATE, gn, smooth=True)
    _bryson_frazier_equals_rts(kin, positions, gn, rts, monkeypatch)


def test_linear_gaussian_model_gives_the_batch_posterior(tmp_path) -> None:
    """A plate on two prismatic joints: markers are linear in q, so the filter and smoother must
    give exactly the posterior mean and standard deviation of the batch least-squares problem
    (prior at frame 2 from the first three Gauss–Newton frames, white-jerk motion, marker
    likelihoods)."""
    urdf = tmp_path / "xy.urdf"
    urdf.write_text("""<robot name="xy"><link name="base"/><link name="carriage"/><link name="plate"/>
      <joint name="x" type="prismatic"><parent link="base"/><child link="carriage"/>
        <axis xyz="1 0 0"/><limit lower="-5" upper="5" effort="1" velocity="1"/></joint>
      <joint name="y" type="prismatic"><parent link="carriage"/><child link="plate"/>
        <axis xyz="0 1 0"/><limit lower="-5" upper="5" effort="1" velocity="1"/></joint></robot>""")
    offsets = np.array([[0.1, 0.0, 0.0], [0.0, 0.1, 0.0], [-0.1, -0.1, 0.05]])
    kin = Kinematics(load_skeleton(urdf, root="fixed"),
                     MarkerMap(tuple(MarkerSpec(f"P{i}", "plate", o) for i, o in enumerate(offsets))))
    n, dt, sigma, s = 80, 1 / RATE, 0.005, 50.0
    t = np.arange(n) * dt
    truth = np.c_[0.3 * np.sin(2 * t), 0.2 * np.cos(3 * t)]
    rng = np.random.default_rng(22)
    positions = kin.marker_trajectory(truth) + sigma * rng.standard_normal((n, 3, 3))
    positions[[10, 11, 40], 0] = np.nan
    positions[55, :2] = np.nan
    gn = fit_trajectory(kin, positions, np.ones(3))
    result = run_filter(kin, positions, np.ones(3), RATE, gn, smooth=True, marker_noise=sigma,
                        process_noise=s)

    # Batch posterior of x_k = (q, v, a)_k ∈ R⁶, k ≥ 2: prior on x_2 from the parabola through the
    # Gauss–Newton frames 0-2 (where the filter starts), motion x_k = F x_{k-1} + w, and the visible
    # markers' (x, y) = offset + q from frame 3 on.
    I2 = np.eye(2)
    F = np.kron([[1, dt, dt**2 / 2], [0, 1, dt], [0, 0, 1]], I2)
    Q = s * np.kron([[dt**5 / 20, dt**4 / 8, dt**3 / 6], [dt**4 / 8, dt**3 / 3, dt**2 / 2],
                     [dt**3 / 6, dt**2 / 2, dt]], I2)
    g = gn.q[:3]
    counts = np.all(np.isfinite(positions[:3]), axis=2).sum(axis=1)
    A = np.kron([[0, 0, 1], [0.5 / dt, -2 / dt, 1.5 / dt], [1 / dt**2, -2 / dt**2, 1 / dt**2]], I2)
    mean0 = A @ g.ravel()
    P0 = A @ np.kron(np.diag(sigma**2 / counts), I2) @ A.T
    m = n - 2  # unknowns x_2 … x_{n-1}
    info = np.zeros((6 * m, 6 * m))
    rhs = np.zeros(6 * m)
    info[:6, :6] += np.linalg.inv(P0)
    rhs[:6] += np.linalg.solve(P0, mean0)
    Qi = np.linalg.inv(Q)
    for i in range(1, m):
        block = np.hstack([-F, np.eye(6)])  # x_k − F x_{k−1}
        rows = slice(6 * (i - 1), 6 * (i + 1))
        info[rows, rows] += block.T @ Qi @ block
    H = np.kron([1, 0, 0], I2)
    for k in range(3, n):
        i = k - 2
        for j in np.flatnonzero(np.all(np.isfinite(positions[k]), axis=1)):
            z = positions[k, j, :2] - offsets[j, :2]
            info[6 * i : 6 * i + 6, 6 * i : 6 * i + 6] += H.T @ H / sigma**2
            rhs[6 * i : 6 * i + 6] += H.T @ z / sigma**2
    cov = np.linalg.inv(info)
    mean = (cov @ rhs).reshape(m, 6)
    std = np.sqrt(np.diag(cov)).reshape(m, 6)
    np.testing.assert_allclose(result.q[2:], mean[:, :2], rtol=0, atol=1e-7)
    np.testing.assert_allclose(result.std[2:], std[:, :2], rtol=1e-4)
    # frames 0-1, before the start: the smoothed line through frames 2-4 extended backwards
    rate = (result.q[4] - result.q[2]) / 2
    np.testing.assert_allclose(result.q[:2], result.q[2] + np.outer([-2, -1], rate), atol=1e-12)
    assert np.abs(result.q - truth).max() > 100 * 1e-7  # the comparison is far below the noise


def test_closed_loop(crank_slider_trial) -> None:  # noqa: F811
    """Smoothed crank-slider: the loop closes at every frame and the error is at most 0.35 × the
    constrained Cramér–Rao bound in every coordinate, with calibrated standard deviations."""
    kin, truth, positions, gn = crank_slider_trial
    r = run_filter(kin, positions, kin.marker_map.weights, RATE, gn, smooth=True)
    assert max(np.abs(kin.constraint_residual(q)).max() for q in r.q) <= 1e-9
    err = tangent_errors(kin.model, truth, r.q)
    bound = constrained_bound(kin, truth, positions, 0.01)
    assert np.all(np.sqrt(np.mean(err**2, axis=0)) <= 0.35 * bound)
    assert rms_over_bound(err, bound, np.arange(kin.nv)) <= 0.35
    assert 0.85 <= np.mean(np.abs(err) <= 2 * r.std) <= 0.99


def _recorded_chain(kin, positions, gn, sample_times=None):
    """The forward filter's prior and posterior covariances of every frame, and the priors the
    smoother computes again from its record (only the first kept)."""
    from recon3d.manifold import loop_dimension
    from recon3d.solvers.filtering import TrialFilter
    from recon3d.solvers.motion import process_covariance
    from recon3d.solvers.smoother import CovarianceChain, ForwardTrack
    from recon3d.solvers.ukf import ForwardFilter

    d = loop_dimension(kin, gn.q[0])
    filt = TrialFilter(kin, positions, kin.marker_map.weights, RATE, gn, 0.01, d, sample_times)
    ukf, n = filt.ukf, len(positions)
    track = ForwardTrack.empty(n, kin.nq, kin.nv, d, len(ukf.curved), ukf.space.loops, False)
    track.reset(0, n)
    track.stride = n
    chain = CovarianceChain(d, ukf.curved, process_covariance(1e4, ukf.dt, d))
    seen = {}
    record = chain.record

    def spy(track, r, est, link, *args):
        seen[r] = (est.cov if link is None else link.prediction.cov, est.cov)
        record(track, r, est, link, *args)

    chain.record = spy
    filt._steps(ForwardFilter(ukf, 1e4), range(n), None, (track, chain))
    s = 3 * d
    priors, gains = np.zeros((n, s, s)), np.zeros((n, d, d))
    chain._segment(track, 0, n - 1, priors, gains)
    return seen, priors, gains, chain


def _chain_is_the_forward_one(kin, positions, gn, times=None) -> None:
    seen, priors, gains, chain = _recorded_chain(kin, positions, gn, times)
    assert len(seen) > 0.9 * len(positions)
    worst = 0.0
    for r, (prior, posterior) in seen.items():
        scale = np.sqrt(np.outer(np.diag(prior), np.diag(prior)))
        worst = max(worst, np.max(np.abs(priors[r] - prior) / scale))
        again = chain.update(priors[r], gains[r])
        scale = np.sqrt(np.outer(np.diag(posterior), np.diag(posterior)))
        worst = max(worst, np.max(np.abs(again - posterior) / scale))
    assert worst <= 1e-9


@pytest.mark.parametrize("gap", [False, True], ids=["uniform", "gap"])
def test_record_gives_the_forward_covariances_again(gap, walk) -> None:
    """From the smoother's record (means, the filtered q block, the curved rows' linearisation)
    and one prior covariance, the covariance chain computed again equals the forward filter's
    priors and posteriors of every frame to 1e-9 (in units of their standard deviations): on the
    leg (free flyer: curved rows), and across a 5-frame time gap."""
    positions, times, gn = walk.positions, None, walk.gn
    if gap:
        keep = np.r_[0:100, 105 : len(positions)]
        positions, times = positions[keep], keep / RATE
        gn = fit_trajectory(walk.kin, positions, walk.kin.marker_map.weights)
    _chain_is_the_forward_one(walk.kin, positions, gn, times)


def test_record_gives_the_forward_covariances_on_loops(crank_slider_trial) -> None:  # noqa: F811
    """The same on the crank-slider (loops: rotated local bases)."""
    kin, _, positions, gn = crank_slider_trial
    _chain_is_the_forward_one(kin, positions, gn)
