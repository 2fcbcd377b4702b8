"""Gauss–Newton in parallel chunks (``fit --jobs``): the same solution as the serial run."""

from __future__ import annotations

import numpy as np
from conftest import tangent_errors

from recon3d.cli import main
from recon3d.io import read_result_csv, write_c3d
from recon3d.model import models_dir
from recon3d.solvers.gauss_newton import fit_trajectory
from recon3d.solvers.parallel import MIN_CHUNK, chunk_bounds, fit_trajectory_parallel
from recon3d.solvers.robust import RobustSettings
from recon3d.synthetic import simulate, walking_motion

RATE = 100.0


def test_chunk_bounds_cover_the_trial_once() -> None:
    assert chunk_bounds(1000, 4) == [(0, 500), (500, 1000)]
    assert chunk_bounds(MIN_CHUNK - 1, 8) == [(0, MIN_CHUNK - 1)]
    bounds = chunk_bounds(6001, 3)
    assert bounds[0][0] == 0 and bounds[-1][1] == 6001 and len(bounds) == 3
    assert all(a[1] == b[0] for a, b in zip(bounds[:-1], bounds[1:], strict=True))


def test_chunks_match_the_serial_solve_and_see_a_jump_at_the_border(leg) -> None:
    """Two chunks (border at frame 600) give the serial run's solution to 1e-9, the same failed
    frames (unobservable ones in the second chunk's warm-up) and the same jumps: a knee snap at the
    border frame is detected by the second chunk, warmed up on the first chunk's data."""
    skeleton, marker_map, kin = leg
    model = skeleton.model
    truth = walking_motion(skeleton, 12.0, RATE, seed=6)
    iq = model.joints[model.getJointId("knee_angle_r")].idx_q
    truth[600:, iq] += 0.8  # the knee snaps at the chunk border
    sim = simulate(kin, truth, RATE, noise_m=0.002, gaps=True, dropout=0.005, seed=6)
    positions = sim.trial.positions.copy()
    positions[560:562, 2:] = np.nan  # two frames with only two markers, in the warm-up
    robust = RobustSettings(marker_noise=0.002)  # σ given: the outlier test is the same in every chunk
    serial = fit_trajectory(kin, positions, marker_map.weights, robust=robust)
    chunked = fit_trajectory_parallel(kin, positions, marker_map.weights, jobs=2, robust=robust)
    assert chunk_bounds(len(positions), 2) == [(0, 600), (600, 1200)]
    assert list(chunked.failed) == list(serial.failed) and {560, 561} <= set(serial.failed)
    assert chunked.status == serial.status
    solved = np.isfinite(serial.q).all(axis=1)
    assert np.abs(tangent_errors(model, serial.q[solved], chunked.q[solved])).max() < 1e-9
    np.testing.assert_allclose(chunked.residuals, serial.residuals, atol=1e-9)
    np.testing.assert_array_equal(chunked.iterations, serial.iterations)
    assert chunked.at_limit == serial.at_limit
    assert [j["frame"] for j in serial.jumps] == [j["frame"] for j in chunked.jumps] == [600]


def test_fit_jobs_writes_the_serial_result(leg, tmp_path) -> None:
    """``recon3d fit --jobs 2`` on a 12 s C3D writes the CSV of ``--jobs 1`` (to 1e-9)."""
    skeleton, _, kin = leg
    sim = simulate(kin, walking_motion(skeleton, 12.0, RATE, seed=8), RATE, noise_m=0.002, seed=8)
    c3d = tmp_path / "walk.c3d"
    write_c3d(c3d, sim.trial.labels, sim.trial.time, sim.trial.positions)
    results = []
    for jobs in ("1", "2"):
        out = tmp_path / f"r{jobs}.csv"
        assert main(["fit", "--urdf", str(models_dir() / "leg.urdf"), "--markers", str(c3d),
                     "--out", str(out), "--jobs", jobs, "--quiet"]) == 0
        results.append(read_result_csv(out))
    (t1, names1, q1), (t2, names2, q2) = results
    assert names1 == names2 and np.array_equal(t1, t2)
    np.testing.assert_allclose(q2, q1, atol=1e-9)
