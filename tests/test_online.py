"""The online filter: one frame at a time, the same results as the offline ukf, its own start and
restart after a long gap, the belief's covariance and innovation statistics."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

import recon3d
from recon3d.synthetic import simulate, walking_motion

RATE = 100.0


@pytest.fixture(scope="module")
def leg_model() -> recon3d.Model:
    return recon3d.load_model("leg")


@pytest.fixture(scope="module")
def offline(leg_model):
    truth = walking_motion(leg_model.skeleton, 3.0, RATE, seed=4)
    trial = simulate(leg_model.kinematics, truth, RATE, noise_m=0.003, gaps=True, dropout=0.01,
                     seed=4).trial
    return truth, trial, recon3d.fit(leg_model, trial, method="ukf")


def run_online(model, positions, result, times=None) -> list[recon3d.Belief]:
    report = result.report
    online = recon3d.OnlineFilter(model, RATE, marker_noise=report["marker_noise_m"],
                                  process_noise=report["process_noise"])
    if times is None:
        return [online.step(z) for z in positions]
    return [online.step(z, t) for z, t in zip(positions, times, strict=True)]


def test_online_equals_offline_ukf(leg_model, offline):
    truth, _, result = offline
    beliefs = run_online(leg_model, result.result.measured, result)
    q = np.array([b.q for b in beliefs])
    np.testing.assert_allclose(q, result.q, rtol=0, atol=1e-9)
    std = np.array([b.std for b in beliefs])
    np.testing.assert_allclose(std, result.std, rtol=1e-9, atol=1e-12)
    nis = np.array([b.nis for b in beliefs])
    np.testing.assert_allclose(nis, result.result.filter.nis, rtol=1e-9, equal_nan=True)
    # before the start (frames 0-1): Gauss–Newton alone; then the filter
    assert [b.status for b in beliefs[:3]] == [recon3d.FrameStatus.CONVERGED] * 3
    assert np.isnan(nis[:3]).all() and np.isfinite(nis[3])
    np.testing.assert_allclose(q[:2], result.result.gn.q[:2], rtol=0, atol=1e-12)
    # its innovations are consistent with its covariance (NIS / rows close to 1)
    used = np.isfinite(nis)
    rows = np.array([b.nis_dof for b in beliefs])[used]
    assert 0.7 < nis[used].sum() / rows.sum() < 1.3
    # the covariance is symmetric positive definite
    cov = beliefs[100].covariance
    np.testing.assert_allclose(cov, cov.T, atol=1e-15)
    assert np.linalg.eigvalsh(cov).min() > 0


def test_online_equals_offline_ukf_with_faulty_samples(leg_model):
    """With spikes in the trial, both of Gauss–Newton's gate (its σ pooled over the frames before,
    online as offline) and the filter's innovation gate leave samples out: the same ones, and the
    same poses."""
    truth = walking_motion(leg_model.skeleton, 3.0, RATE, seed=5)
    positions = simulate(leg_model.kinematics, truth, RATE, noise_m=0.003, seed=5).trial.positions
    rng = np.random.default_rng(5)
    frames, markers = rng.choice(len(truth), 8, replace=False), rng.integers(0, 15, 8)
    positions[frames, markers] += rng.uniform(0.05, 0.2, (8, 1)) * rng.choice([-1, 1], (8, 3))
    result = recon3d.fit(leg_model, positions, rate=RATE, method="ukf")
    flagged = {(o["frame"], o["marker"]) for o in result.report["outliers"]}
    assert {(int(k), leg_model.marker_names[j]) for k, j in zip(frames, markers, strict=True)} <= flagged
    online = recon3d.OnlineFilter(leg_model, RATE, marker_noise=result.report["marker_noise_m"],
                                  process_noise=result.report["process_noise"])
    beliefs = [online.step(z) for z in positions]
    np.testing.assert_allclose(np.array([b.q for b in beliefs]), result.q, rtol=0, atol=1e-9)
    gated = {(o.frame, leg_model.marker_names[o.marker]) for b in beliefs for o in b.outliers}
    assert gated == {(o["frame"], o["marker"]) for o in result.report["outliers"]
                     if o["stage"] == "filter"}


def test_online_with_times_equals_offline(leg_model, offline):
    """Dropped frames: the step spans the real time; same as the offline ukf with the trial's times."""
    _, trial, _ = offline
    keep = np.ones(trial.n_frames, bool)
    keep[[50, 51, 52, 120]] = False
    dropped = recon3d.Trial(trial.labels, trial.time[keep], trial.positions[keep], "dropped")
    result = recon3d.fit(leg_model, dropped, method="ukf")
    beliefs = run_online(leg_model, result.result.measured, result, dropped.time)
    np.testing.assert_allclose(np.array([b.q for b in beliefs]), result.q, rtol=0, atol=1e-9)


def test_restart_after_a_long_gap(leg_model, offline):
    """A 1 s gap without any marker: predictions at its start, no estimate once it exceeds
    RESTART_GAP_SECONDS, then Gauss–Newton alone for two frames and the filter again (a restart),
    accurate from the start; the statuses are those of the offline fit."""
    truth, trial, result = offline
    positions = result.result.measured.copy()
    positions[100:200] = np.nan
    beliefs = run_online(leg_model, positions, result)
    status = [b.status for b in beliefs]
    Status = recon3d.FrameStatus
    assert all(s is Status.CONVERGED for s in status[:100])
    predicted = [k for k, s in enumerate(status) if s is Status.PREDICTED]
    assert predicted == list(range(100, 150))  # 0.5 s of predictions, then nothing
    assert all(s is Status.NOT_STARTED and np.isnan(b.q).all()
               for s, b in zip(status[150:200], beliefs[150:200], strict=True))
    assert status[200:] == [Status.CONVERGED] * (len(status) - 200)
    assert [k for k, b in enumerate(beliefs) if b.restarted] == [202]
    assert np.isnan([b.nis for b in beliefs[200:203]]).all()  # Gauss–Newton alone, then the start
    offline_fit = recon3d.fit(leg_model, positions, rate=RATE, method="ukf",
                              marker_noise=result.report["marker_noise_m"],
                              process_noise=result.report["process_noise"])
    assert list(offline_fit.status) == status
    assert offline_fit.result.filter.restarts == (202,)
    assert offline_fit.report["failed_frames"] == 50
    assert offline_fit.report["predicted_frames"] == list(range(100, 150))
    assert "predicted frames  50 without any marker" in offline_fit.summary()
    q = np.array([b.q for b in beliefs[202:]])
    err = np.array([pin.difference(leg_model.skeleton.model, a, b)
                    for a, b in zip(truth[202:], q, strict=True)])
    assert np.sqrt(np.mean(err[:, :3] ** 2)) < 0.01  # root position within 1 cm right away


def test_bad_input(leg_model):
    """Bad arguments raise typed errors that name them; NumPy numbers are numbers."""
    with pytest.raises(recon3d.InputError, match="rate") as err:
        recon3d.OnlineFilter(leg_model, 0.0, marker_noise=0.002, process_noise=1e3)
    assert err.value.names == ("rate",)
    with pytest.raises(recon3d.InputError, match="marker_noise") as err:
        recon3d.OnlineFilter(leg_model, RATE, marker_noise=-1.0, process_noise=1e3)
    assert err.value.names == ("marker_noise",)
    with pytest.raises(recon3d.InputError, match="marker_noise 5: σ is in metres"):
        recon3d.OnlineFilter(leg_model, RATE, marker_noise=5.0, process_noise=1e3)  # as fit does
    with pytest.raises(recon3d.InputError, match="process_noise must be a number"):
        recon3d.OnlineFilter(leg_model, RATE, marker_noise=0.002, process_noise="1e3")
    with pytest.raises(recon3d.InputError, match="expected a recon3d.Model"):
        recon3d.OnlineFilter("leg", RATE, marker_noise=0.002, process_noise=1e3)
    online = recon3d.OnlineFilter(leg_model, np.float32(RATE), marker_noise=np.float32(0.002),
                                  process_noise=1e3)
    with pytest.raises(recon3d.TrialError, match="frame must be"):
        online.step(np.zeros((3, 3)))
    with pytest.raises(recon3d.TrialError, match="frame must be numbers"):
        online.step("abc")
    with pytest.raises(recon3d.InputError, match="time must be a number"):
        online.step(np.zeros((len(leg_model.marker_names), 3)), "1.5")
    belief = online.step(np.full((len(leg_model.marker_names), 3), np.nan))
    assert belief.status is recon3d.FrameStatus.NOT_STARTED and np.isnan(belief.q).all()


def test_swaps_in_force_are_the_open_ones(leg_model):
    """Two labels exchanged for frames 60–119: the online filter undoes exactly that swap on exactly
    those frames, the same set a scan of every swap recorded so far gives at each frame."""
    from recon3d.synthetic import swap_labels

    truth = walking_motion(leg_model.skeleton, 1.6, RATE, seed=9)
    positions = simulate(leg_model.kinematics, truth, RATE, noise_m=0.002, seed=9).trial.positions
    names = leg_model.marker_map.names
    i, j = names.index("RTHI"), names.index("RTIB")
    swap_labels(positions, i, j, slice(60, 120))
    online = recon3d.OnlineFilter(leg_model, RATE, marker_noise=0.002, process_noise=300.0)
    in_force = []
    for k, z in enumerate(positions):
        online.step(z)
        gate = online.tracker.gate
        found = gate.swaps_at(k)
        assert found == [s for s in gate.swaps if s.first <= k <= s.last]
        in_force.append([s.markers for s in found])
    assert [k for k, s in enumerate(in_force) if s] == list(range(60, 120))
    assert all(s == [(min(i, j), max(i, j))] for s in in_force[60:120])
