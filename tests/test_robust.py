"""Robust reconstruction on synthetic trials with known faults: two neighbouring markers swapped for
1 s, single-frame spikes of 5–50 cm on 1 % of the samples, a ghost 20 cm away for 0.5 s. Every
method (gn, ukf, smooth) stays within 1.1× its joint-angle RMS error on the same trial without
faults, flags ≥ 95 % of the faulty samples, and flags < 0.5 % of the samples of a clean trial; the
leave-one-out statistic is χ²(3) on clean data and agrees with an explicit leave-one-out fit."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from conftest import crlb_std, tangent_errors
from test_viz import Recording

import recon3d
from recon3d.cli import main
from recon3d.io import read_trial, write_c3d
from recon3d.kinematics import Kinematics
from recon3d.model import models_dir
from recon3d.pipeline import FitResult, run_fit
from recon3d.solvers.gauss_newton import CONVERGED, FrameSolver, fit_trajectory
from recon3d.solvers.robust import RobustSettings, flagged_samples, marker_statistics
from recon3d.synthetic import (
    add_ghost,
    add_spikes,
    closest_markers,
    simulate,
    swap_labels,
    walking_motion,
)
from recon3d.trial import Trial

RATE = 100.0  # [Hz]
SIGMA = 0.002  # [m]
SECONDS = 2.5
METHODS = ("gn", "ukf", "smooth")
FAULTS = ("swap", "spikes", "ghost")
PROCESS_NOISE = 300.0  # fixed white-jerk density for the filters (no tuning: a faster suite)


@dataclass
class Fits:
    """One ``smooth`` fit read as the three methods: its Gauss–Newton fit (``gn``), the forward
    pass (``ukf``: the same filter with the same decisions) and the smoother; configurations and
    flagged samples (n, m) per method."""

    result: FitResult
    q: dict[str, np.ndarray]
    flagged: dict[str, np.ndarray]


@dataclass
class Scene:
    """A clean trial of one model, its truth and its fits by every method."""

    name: str
    skeleton: object
    marker_map: object
    kin: Kinematics
    truth: np.ndarray
    trial: Trial
    clean: Fits | None = None


def _fit(scene: Scene, positions: np.ndarray, method: str = "smooth", **robust) -> FitResult:
    trial = Trial(scene.trial.labels, scene.trial.time, positions, source="synthetic")
    return run_fit(scene.skeleton, scene.marker_map, trial, method=method,
                   process_noise=PROCESS_NOISE, robust=RobustSettings(**robust))


def _fits(scene: Scene, positions: np.ndarray) -> Fits:
    """gn, ukf and smooth with the robust defaults, from one ``smooth`` fit."""
    r = _fit(scene, positions)
    swapped = _flagged(r, [])
    gn = swapped | _flagged(r, r.gn.outliers)
    filtered = swapped | _flagged(r, r.outliers)
    return Fits(r, {"gn": r.gn.q, "ukf": r.filter.filtered, "smooth": r.q},
                {"gn": gn, "ukf": filtered, "smooth": filtered})


def _joint_rms(scene: Scene, q: np.ndarray) -> float:
    """RMS error of the joint angles (tangent coordinates after the root's 6) [rad] over the
    solved frames."""
    solved = np.isfinite(q).all(axis=1)
    errors = tangent_errors(scene.kin.model, scene.truth[solved], q[solved])
    return float(np.sqrt(np.mean(errors[:, 6:] ** 2)))


def _flagged(result: FitResult, outliers: list) -> np.ndarray:
    """Samples (n, m) of ``outliers`` or relabelled by a fit's swaps."""
    return flagged_samples(result.measured.shape[:2], outliers, result.swaps)


@pytest.fixture(scope="module", params=["leg", "human"])
def scene(request) -> Scene:
    bundled = recon3d.load_model(request.param)  # the bundled model with its default map
    skeleton, marker_map, kin = bundled.skeleton, bundled.marker_map, bundled.kinematics
    truth = walking_motion(skeleton, SECONDS, RATE, seed=1)
    trial = simulate(kin, truth, RATE, noise_m=SIGMA, seed=2).trial
    scene = Scene(request.param, skeleton, marker_map, kin, truth, trial)
    scene.clean = _fits(scene, trial.positions)
    return scene


def _faulty(scene: Scene, fault: str) -> tuple[np.ndarray, np.ndarray]:
    """The scene's positions with ``fault`` injected, and the faulty samples (n, m)."""
    positions = scene.trial.positions.copy()
    n, rng = len(positions), np.random.default_rng(7)
    if fault == "swap":  # the two closest markers on different segments, for 1 s
        i, j = closest_markers(scene.kin, scene.truth[n // 4], different_segments=True)
        return positions, swap_labels(positions, i, j, slice(n // 4, n // 4 + int(RATE)))
    if fault == "spikes":
        return positions, add_spikes(positions, 0.01, 0.05, 0.5, rng)
    return positions, add_ghost(positions, 4, slice(n // 2, n // 2 + int(0.5 * RATE)), 0.2, rng)


def test_clean_trial_is_barely_flagged(scene) -> None:
    """Clean Gaussian data: every frame solved, < 0.5 % of the samples flagged by each method,
    no swap, and plain least squares gives the same Gauss–Newton error within 2 %."""
    samples = np.isfinite(scene.trial.positions).all(axis=2).sum()
    clean = scene.clean
    assert len(clean.result.failed) == 0 and len(clean.result.gn.failed) == 0
    assert not clean.result.swaps
    for method in METHODS:
        assert clean.flagged[method].sum() < 0.005 * samples, method
    plain = _fit(scene, scene.trial.positions, "gn", enabled=False)
    assert abs(_joint_rms(scene, clean.q["gn"]) / _joint_rms(scene, plain.q) - 1.0) < 0.02


@pytest.mark.parametrize("fault", FAULTS)
def test_faults_are_flagged_and_left_out(scene, fault: str) -> None:
    """With the fault injected, every method flags ≥ 95 % of the faulty samples, solves every
    frame, and keeps the joint-angle RMS error within 1.1× that of the clean trial; plain least
    squares (``robust`` off) is far worse, which shows the fault matters."""
    positions, faulty = _faulty(scene, fault)
    fits = _fits(scene, positions)
    assert len(fits.result.failed) == 0 and len(fits.result.gn.failed) == 0
    assert len(fits.result.swaps) == (fault == "swap"), fits.result.swaps
    for method in METHODS:
        flagged = fits.flagged[method]
        assert (flagged & faulty).sum() >= 0.95 * faulty.sum(), (method, flagged.sum(), faulty.sum())
        assert (flagged & ~faulty).sum() < 0.005 * faulty.size, method
        ratio = _joint_rms(scene, fits.q[method]) / _joint_rms(scene, scene.clean.q[method])
        assert ratio <= 1.1, (method, ratio)
    plain = _fit(scene, positions, "gn", enabled=False)
    worse = _joint_rms(scene, plain.q) / _joint_rms(scene, scene.clean.q["gn"])
    assert len(plain.failed) > 0 or worse > 1.2, worse


def test_innovation_gate_alone_keeps_spikes_out(scene) -> None:
    """The filter's own per-marker innovation gate, given the spiked samples (and a start and σ
    from a robust Gauss–Newton fit): ≥ 95 % of those in the frames it updates (the first three
    are its Gauss–Newton start) are gated and the smoother's joint error stays within 1.1× the
    clean one; without the gate it is more than 1.5× worse."""
    from recon3d.solvers.filtering import run_filter

    positions, faulty = _faulty(scene, "spikes")
    weights = scene.marker_map.weights
    gn = fit_trajectory(scene.kin, positions, weights)
    errors = {}
    for gate in (4.5, None):
        r = run_filter(scene.kin, positions, weights, RATE, gn, smooth=True,
                       process_noise=PROCESS_NOISE, outlier_sigma=gate)
        errors[gate] = _joint_rms(scene, r.q)
        if gate is not None:
            gated = np.zeros_like(faulty)
            gated[[o.frame for o in r.outliers], [o.marker for o in r.outliers]] = True
            updated = faulty & np.isfinite(r.nis)[:, None]
            assert (gated & updated).sum() >= 0.95 * updated.sum() > 0
            assert abs(r.marker_noise_m / SIGMA - 1.0) < 0.05  # σ from the clean samples
    clean = _joint_rms(scene, scene.clean.q["smooth"])
    assert errors[4.5] <= 1.1 * clean and errors[None] > 1.5 * clean


def test_statistic_is_chi2_3_and_equals_leave_one_out(leg) -> None:
    """On clean frames solved with all markers, t_i = ẽ_iᵀ(I − H_ii)⁺ẽ_i / σ² has mean 3 and the
    χ²(3) tail beyond 2.5² (3 % within 8 %); and for one marker it equals the predicted-residual
    statistic ẽᵀ(I + H)⁻¹ẽ / σ² of the fit without that marker (to 1 %: only the nonlinearity)."""
    skeleton, marker_map, kin = leg
    truth = walking_motion(skeleton, 4.0, RATE, seed=3)
    positions = simulate(kin, truth, RATE, noise_m=SIGMA, seed=4).trial.positions
    fit = fit_trajectory(kin, positions, marker_map.weights, robust=RobustSettings(enabled=False))
    sqrt_w = np.sqrt(marker_map.weights)
    everyone, nobody = np.ones(kin.n_markers, bool), np.zeros(kin.n_markers, bool)
    stats = np.array([marker_statistics(kin, q, z, everyone, nobody, sqrt_w)[0]
                      for q, z in zip(fit.q, positions, strict=True)]) / SIGMA**2
    assert abs(stats.mean() / 3.0 - 1.0) < 0.03
    from scipy.stats import chi2

    assert abs(np.mean(stats > 2.5**2) / chi2.sf(2.5**2, 3) - 1.0) < 0.08
    solver = FrameSolver(kin, marker_map.weights)
    for k, i in ((50, 6), (200, 12)):
        without = everyone.copy()
        without[i] = False
        sol = solver.solve(fit.q[k], positions[k], without)
        assert sol.status == CONVERGED
        tested = ~without
        predicted = marker_statistics(kin, sol.q, positions[k], without, tested, sqrt_w)[0][i]
        assert abs(predicted / SIGMA**2 / stats[k, i] - 1.0) < 0.01


def test_cramer_rao_ratio_unchanged_by_the_gate(leg) -> None:
    """10 s of clean leg walking with an occlusion: per coordinate, the RMS error over the
    Cramér–Rao bound with the gate on equals that of plain least squares within 2 %."""
    skeleton, marker_map, kin = leg
    truth = walking_motion(skeleton, 10.0, RATE, seed=5)
    sim = simulate(kin, truth, RATE, noise_m=SIGMA, gaps=True, dropout=0.005, seed=6)
    bound = crlb_std(kin, truth, sim.trial.positions, SIGMA)
    ratios = []
    for enabled in (True, False):
        fit = fit_trajectory(kin, sim.trial.positions, marker_map.weights,
                             robust=RobustSettings(enabled=enabled))
        rms = np.sqrt(np.mean(tangent_errors(skeleton.model, truth, fit.q) ** 2, axis=0))
        ratios.append(rms / bound)
    assert np.all(np.abs(ratios[0] / ratios[1] - 1.0) < 0.02), (ratios[0] / ratios[1]).round(4)
    assert np.all(np.abs(ratios[0] - 1.0) < 0.1), ratios[0].round(3)


def test_cli_reports_corrects_and_draws_the_faults(leg, tmp_path: Path) -> None:
    """``recon3d fit`` on a C3D with a swap and a spike: the report names the swap (markers, first
    and last frame) and the spike (frame, marker, residual in mm and σ); ``--corrected-out`` gives
    the trial's clean markers back where they were swapped, the model's marker at the spike; the
    recording shows the spike in ``world/markers/rejected`` at its frame only; ``--robust off``
    reports nothing; a bad ``--outlier-sigma`` is exit 2."""
    skeleton, marker_map, kin = leg
    truth = walking_motion(skeleton, 2.0, RATE, seed=8)
    clean = simulate(kin, truth, RATE, noise_m=SIGMA, seed=9).trial
    positions = clean.positions.copy()
    i, j = marker_map.names.index("RTHI"), marker_map.names.index("RTIB")
    swap_labels(positions, i, j, slice(60, 120))
    spike = positions[150, 2].copy()
    positions[150, 2] += [0.3, 0.0, 0.0]
    trial, out = tmp_path / "faulty.c3d", tmp_path / "r.csv"
    report, corrected, rrd = tmp_path / "r.json", tmp_path / "c.c3d", tmp_path / "r.rrd"
    write_c3d(trial, list(clean.labels), clean.time, positions)
    urdf = str(models_dir() / "leg.urdf")
    assert main(["fit", "--urdf", urdf, "--markers", str(trial), "--out", str(out), "--report",
                 str(report), "--corrected-out", str(corrected), "--rrd", str(rrd), "--quiet"]) == 0
    r = json.loads(report.read_text())
    assert r["swaps"] == [{"markers": ["RTHI", "RTIB"], "first": 60, "last": 119,
                           "first_time": 0.6, "last_time": 1.19}]
    spikes = [o for o in r["outliers"] if o["frame"] == 150]
    assert [o["marker"] for o in spikes] == ["RPSI"]
    assert abs(spikes[0]["residual_mm"] - 300) < 10 and spikes[0]["residual_sigma"] > 50
    assert len(r["outliers"]) <= 2
    fixed = read_trial(corrected).positions
    others = np.ones(fixed.shape[:2], bool)
    others[[o["frame"] for o in r["outliers"]], [marker_map.names.index(o["marker"])
                                                 for o in r["outliers"]]] = False
    assert np.abs(fixed[others] - clean.positions[others]).max() < 1e-5  # float32 in the C3D
    assert np.linalg.norm(fixed[150, 2] - spike) < 4 * SIGMA
    frames, _, values = Recording(rrd).temporal("world/markers/rejected", "Points3D:positions")
    shown = {int(f) for f, v in zip(frames, values, strict=True) if v}
    assert 150 in shown and shown <= {o["frame"] for o in r["outliers"]}
    assert main(["fit", "--urdf", urdf, "--markers", str(trial), "--out", str(out), "--report",
                 str(report), "--robust", "off", "--quiet"]) == 0
    r = json.loads(report.read_text())
    assert r["outliers"] == [] and r["swaps"] == []
    assert main(["fit", "--urdf", urdf, "--markers", str(trial), "--out", str(out),
                 "--outlier-sigma", "-1", "--quiet"]) == 2


def test_leverage_of_markers_that_do_not_fix_every_coordinate() -> None:
    """A pose where the markers leave a direction free (a zero Jacobian column): the hat blocks are
    those of the projection onto what the markers fix (pseudo-inverse), not a LinAlgError."""
    from recon3d.solvers.robust import Leverage

    rng = np.random.default_rng(3)
    J = rng.normal(size=(5, 3, 4))
    J[:, :, 3] = 0.0  # nothing sees the fourth coordinate
    used = np.ones(5, dtype=bool)
    hat = Leverage(J, np.zeros((0, 4)), used).hat
    A = J.reshape(-1, 4)[:, :3]
    P = A @ np.linalg.inv(A.T @ A) @ A.T  # the hat matrix of the coordinates that are seen
    blocks = np.array([P[3 * i : 3 * i + 3, 3 * i : 3 * i + 3] for i in range(5)])
    np.testing.assert_allclose(hat, blocks, atol=1e-10)


def test_screen_passes_exactly_the_residuals_its_matrices_pass(leg) -> None:
    """The screen's cheap test is only a shortcut: for residuals spread around the threshold, a
    frame passes the screen exactly when every used marker has eᵀ (w_i M_i / K²) e ≤ σ² with the
    kept matrices (1,000 draws, about half of them passing), and its per-marker bound is at least
    the largest eigenvalue (Gershgorin), so the limit on |e| never lets a marker through untested."""
    from recon3d.solvers.gauss_newton import FrameSolution
    from recon3d.solvers.robust import OUTLIER_SIGMA, Screen

    skeleton, marker_map, kin = leg
    truth = walking_motion(skeleton, 0.5, RATE, seed=21)
    z = simulate(kin, truth, RATE, noise_m=SIGMA, seed=22).trial.positions[10]
    used = np.ones(kin.n_markers, bool)
    used[4] = False
    w = np.asarray(marker_map.weights, dtype=float)
    M = marker_statistics(kin, truth[10], z, used, np.zeros_like(used), np.sqrt(w))[2]
    matrices = M * (w / OUTLIER_SIGMA**2)[:, None, None]
    screen = Screen(0, used, matrices)
    assert np.all(screen.bound[used] >= np.linalg.eigvalsh(matrices[used])[:, -1] * (1 - 1e-12))
    rng = np.random.default_rng(23)
    sigma2, passed = SIGMA**2, []
    for _ in range(1000):
        e = rng.normal(size=(kin.n_markers, 3)) * SIGMA * rng.uniform(0.5, 2.5)
        residuals = np.where(used, np.linalg.norm(e, axis=1), np.nan)
        sol = FrameSolution(truth[10], 1, CONVERGED, residuals, 0.0, None, e)
        exact = bool(np.all(np.einsum("ij,ijk,ik->i", e, matrices, e)[used] <= sigma2))
        assert screen.passes(sol, sigma2) == exact
        passed.append(exact)
    assert 0.2 < np.mean(passed) < 0.8


def test_frame_the_kept_matrices_fail_is_judged_by_its_own(leg) -> None:
    """A frame the kept matrices fail is judged by its own leave-one-out statistics at its solution
    (the leg with coordinate tasks and unequal weights): with kept matrices that fail marker 2
    whatever its residual, the screen passes the frame exactly when marker 2's statistic, computed
    again from the kinematics at the solution (``marker_statistics``), is at most K² (marker 2 moved
    by 0–12 σ, the others clean: both outcomes occur, none within 5 % of K²)."""
    from recon3d.solvers.robust import OUTLIER_SIGMA, RobustGate

    kin, weights = _leg_with_tasks(leg)
    truth = walking_motion(kin.skeleton, 0.5, RATE, seed=24)
    clean = simulate(kin, truth, RATE, noise_m=SIGMA, seed=25).trial.positions[15]
    solver = FrameSolver(kin, weights)
    used = np.ones(kin.n_markers, bool)
    direction = np.array([0.6, -0.48, 0.64])
    outcomes = []
    for size in np.linspace(0.0, 12.0, 25):
        gate = RobustGate(solver, RobustSettings(marker_noise=SIGMA))
        kept = np.zeros((kin.n_markers, 3, 3))
        kept[2] = 1e6 * np.eye(3)
        gate._keep_screen(used, kept, 0)
        z = clean.copy()
        z[2] += size * SIGMA * direction
        solver.reset()
        sol = solver.solve(truth[15], z, used)
        assert sol.status == CONVERGED
        t = marker_statistics(kin, sol.q, z, used, ~used, solver.sqrt_w,
                              solver.weight_scale)[0][2] / SIGMA**2
        if abs(t / OUTLIER_SIGMA**2 - 1.0) < 0.05:
            continue
        assert gate._passes_screen(sol, z, used) == (t <= OUTLIER_SIGMA**2), (size, t)
        outcomes.append(t <= OUTLIER_SIGMA**2)
    assert 5 <= sum(outcomes) <= len(outcomes) - 5


def test_exchange_is_solved_only_when_it_lowers_both_residuals(leg, monkeypatch) -> None:
    """Two markers the fit does not explain: the exchange of their labels is solved, and kept, when
    it lowers their weighted squared residuals at the fit (the two closest markers on different
    segments swapped: the trial's labels come back), and not solved at all for two spikes of 5 and
    8 cm on the two markers farthest apart."""
    from recon3d.solvers.robust import RobustGate

    skeleton, marker_map, kin = leg
    truth = walking_motion(skeleton, 0.5, RATE, seed=26)
    clean = simulate(kin, truth, RATE, noise_m=SIGMA, seed=27).trial.positions[20]
    solver = FrameSolver(kin, marker_map.weights)
    gate = RobustGate(solver, RobustSettings(marker_noise=SIGMA))
    used = np.ones(kin.n_markers, bool)
    solves = []
    original = FrameSolver.solve

    def counted(self, *args):
        solves.append(args)
        return original(self, *args)

    i, j = closest_markers(kin, truth[20], different_segments=True)
    swapped = clean.copy()
    swapped[[i, j]] = swapped[[j, i]]
    fit = solver.solve(truth[20], swapped, used)
    monkeypatch.setattr(FrameSolver, "solve", counted)
    exchanged = gate._try_exchange(truth[20], swapped, used, i, j, fit)
    assert exchanged is not None and len(solves) == 1
    np.testing.assert_array_equal(exchanged[1], clean)

    x = kin.marker_positions(truth[20])
    distance = np.linalg.norm(x[:, None] - x[None], axis=2)
    a, b = np.unravel_index(int(np.argmax(distance)), distance.shape)
    spiky = clean.copy()
    spiky[a] += [0.05, 0.0, 0.0]
    spiky[b] += [0.0, 0.08, 0.0]
    monkeypatch.setattr(FrameSolver, "solve", original)
    fit = solver.solve(truth[20], spiky, used)
    assert fit.status == CONVERGED
    monkeypatch.setattr(FrameSolver, "solve", counted)
    solves.clear()
    assert gate._try_exchange(truth[20], spiky, used, int(a), int(b), fit) is None
    assert not solves


def _leg_with_tasks(leg) -> tuple[Kinematics, np.ndarray]:
    """The leg with two coordinate tasks (ankle, subtalar) and marker weights averaging 4 (the
    solver's weight_scale is 1/4: markers and tasks must then both be scaled by it)."""
    import yaml

    from recon3d.markers import marker_map_from_dict

    doc = yaml.safe_load((models_dir() / "leg.yaml").read_text())
    for k, spec in enumerate(doc["markers"].values()):
        spec["weight"] = 2.0 if k % 2 else 6.0
    doc["coordinates"] = {"subtalar_angle_r": {"value": 0.0, "weight": 0.2},
                          "ankle_angle_r": {"value": 0.1, "weight": 0.5}}
    marker_map = marker_map_from_dict(doc, "leg with tasks")
    assert abs(np.mean(marker_map.weights) - 4.0) < 0.3
    return Kinematics(leg[0], marker_map), marker_map.weights


def test_gate_hat_matrix_is_the_solvers_normal_matrix(leg) -> None:
    """With coordinate tasks and marker weights not averaging 1, ``weighted_jacobian``'s AᵀA
    (weighted marker rows of the markers used and the task rows) equals the solver's Gauss–Newton
    matrix H without its damping, to 1e-9; and the gate's statistic matrices, made from the
    solver's last Gauss–Newton model, equal those from A at the solution (``marker_statistics``)
    to 2e-3 relative (that model's Jacobian is the one before the last, converged step; a task
    weighed differently moves them by tens of per cent)."""
    from recon3d.manifold import weighted_jacobian
    from recon3d.solvers.gauss_newton import GNSettings
    from recon3d.solvers.robust import RobustGate

    kin, weights = _leg_with_tasks(leg)
    truth = walking_motion(kin.skeleton, 0.5, RATE, seed=11)
    z = simulate(kin, truth, RATE, noise_m=SIGMA, seed=12).trial.positions[20]
    solver = FrameSolver(kin, weights, GNSettings(damping=0.0))
    assert abs(solver.weight_scale - 1.0 / np.mean(weights)) < 1e-12
    used = np.ones(kin.n_markers, bool)
    used[3] = False
    sol = solver.solve(truth[20], z, used)
    assert sol.status == CONVERGED
    _, J, tasks, _ = weighted_jacobian(kin, sol.q, solver.sqrt_w, solver.weight_scale)
    A = np.vstack([J[used].reshape(-1, kin.nv), tasks])
    H = solver._normal_equations(sol.q, kin.evaluate(sol.q), solver._visibility(used), z)[0].H
    np.testing.assert_allclose(A.T @ A + 1e-12 * np.eye(kin.nv), H, rtol=0, atol=1e-9)
    gate = RobustGate(solver, RobustSettings(marker_noise=SIGMA))
    fast = gate._matrices(sol, z, used, ~used)
    exact = marker_statistics(kin, sol.q, z, used, ~used, solver.sqrt_w, solver.weight_scale)[2]
    assert np.abs(fast - exact).max() < 2e-3 * np.abs(exact).max()


def test_statistic_with_coordinate_tasks_equals_leave_one_out(leg) -> None:
    """With coordinate tasks weighted as strongly as the foot markers, a foot marker's leave-one-out
    statistic at the fit with every marker equals its predicted-residual statistic at the fit
    without it (the identity holds only when the gate weighs the tasks as the solver does)."""
    from recon3d.solvers.robust import RobustGate

    kin, weights = _leg_with_tasks(leg)
    truth = walking_motion(kin.skeleton, 1.0, RATE, seed=13)
    positions = simulate(kin, truth, RATE, noise_m=SIGMA, seed=14).trial.positions
    solver = FrameSolver(kin, weights)
    gate = RobustGate(solver, RobustSettings(marker_noise=SIGMA))
    everyone = np.ones(kin.n_markers, bool)
    i = kin.marker_map.names.index("RMT5")
    without = everyone.copy()
    without[i] = False
    ratios = []
    for k in (10, 40, 70):
        full = solver.solve(truth[k], positions[k], everyone)
        left = solver.solve(truth[k], positions[k], without)
        assert full.status == left.status == CONVERGED
        t_full = gate._statistics(full, positions[k], everyone, ~everyone)[0][i]
        t_left = gate._statistics(left, positions[k], without, ~without)[0][i]
        ratios.append(t_left / t_full)
    np.testing.assert_allclose(ratios, 1.0, atol=0.01)


@pytest.mark.parametrize("method", ["gn", "ukf"])
def test_model_markers_computed_once_for_both_marker_outputs(leg, tmp_path: Path, monkeypatch,
                                                             method: str) -> None:
    """``--markers-out`` and ``--corrected-out`` share one model marker trajectory (gn: computed by
    the first writer; ukf: by the fit, for its residuals); the corrected file holds the model's
    marker at the left-out spike and the measured markers elsewhere."""
    import recon3d

    skeleton, marker_map, kin = leg
    truth = walking_motion(skeleton, 0.6, RATE, seed=15)
    trial = simulate(kin, truth, RATE, noise_m=SIGMA, seed=16).trial
    positions = trial.positions.copy()
    positions[30, 5] += [0.0, 0.25, 0.0]
    trial = Trial(trial.labels, trial.time, positions, source="spiked")
    calls = []
    original = Kinematics.marker_trajectory
    monkeypatch.setattr(Kinematics, "marker_trajectory",
                        lambda self, Q: calls.append(len(Q)) or original(self, Q))
    fit = recon3d.fit(recon3d.Model(skeleton, marker_map, kin), trial, method=method,
                      marker_noise=SIGMA, process_noise=PROCESS_NOISE)
    assert calls == ([] if method == "gn" else [len(truth)])
    fit.write_c3d(tmp_path / "model.c3d")
    fit.write_corrected_c3d(tmp_path / "corrected.c3d")
    assert calls == [len(truth)]
    model, corrected = (read_trial(tmp_path / f"{n}.c3d").positions for n in ("model", "corrected"))
    assert [(o.frame, o.marker) for o in fit.result.outliers] == [(30, 5)]
    np.testing.assert_allclose(corrected[30, 5], model[30, 5], atol=1e-6)
    others = np.ones(positions.shape[:2], bool)
    others[30, 5] = False
    np.testing.assert_allclose(corrected[others], positions[others], atol=1e-6)


def test_ghost_is_replaced_by_the_unlabelled_true_point(leg, tmp_path: Path) -> None:
    """A C3D whose RTIB is a ghost 20 cm away for 0.5 s while its true position is an unlabelled
    point ``*12`` (and ``*13`` is a stray reflection far from every marker): the reader keeps both
    apart from the markers; the fit measures RTIB by ``*12`` in every ghost frame (reported with the
    outlier), so its configurations there equal those of the clean trial, and ``--corrected-out``
    holds the true RTIB, as does the recording's ``world/markers/relabelled``. Without the unlabelled
    points the ghost is only left out: further from the clean fit."""
    skeleton, marker_map, kin = leg
    truth = walking_motion(skeleton, 2.0, RATE, seed=17)
    clean = simulate(kin, truth, RATE, noise_m=SIGMA, seed=18).trial
    n, i = clean.n_frames, marker_map.names.index("RTIB")
    ghost = slice(80, 130)
    positions = clean.positions.copy()
    add_ghost(positions, i, ghost, 0.2, np.random.default_rng(19))
    points = np.full((n, 2, 3), np.nan)
    points[ghost, 0] = clean.positions[ghost, i]
    points[:, 1] = [2.0, 3.0, 0.5]
    path = tmp_path / "ghost.c3d"
    write_c3d(path, [*clean.labels, "*12", "*13"], clean.time, np.concatenate([positions, points], 1))
    trial = read_trial(path)
    assert trial.labels == clean.labels and trial.meta["unlabelled_labels"] == ("*12", "*13")
    np.testing.assert_allclose(trial.unlabelled, points, atol=1e-5)

    report, corrected, out = tmp_path / "r.json", tmp_path / "c.c3d", tmp_path / "r.csv"
    urdf = str(models_dir() / "leg.urdf")
    rrd = tmp_path / "r.rrd"
    assert main(["fit", "--urdf", urdf, "--markers", str(path), "--out", str(out), "--report",
                 str(report), "--corrected-out", str(corrected), "--rrd", str(rrd), "--quiet"]) == 0
    outliers = json.loads(report.read_text())["outliers"]
    # the recording draws the point used in place of the ghost, at the true RTIB, in each frame
    frames, _, values = Recording(rrd).temporal("world/markers/relabelled", "Points3D:positions")
    shown = {int(f): np.asarray(v).reshape(-1, 3) for f, v in zip(frames, values, strict=True) if v}
    assert set(shown) == set(range(ghost.start, ghost.stop))
    assert max(np.abs(shown[f][0] - clean.positions[f, i]).max() for f in shown) < 1e-5
    relabelled = {o["frame"] for o in outliers if o.get("unlabelled") == "*12" and o["marker"] == "RTIB"}
    assert relabelled == set(range(ghost.start, ghost.stop)), sorted(relabelled)
    assert all(o["residual_mm"] > 150 for o in outliers if o.get("unlabelled"))
    assert not any(o.get("unlabelled") == "*13" for o in outliers)
    fixed = read_trial(corrected).positions
    np.testing.assert_allclose(fixed[ghost, i], clean.positions[ghost, i], atol=1e-5)

    def fit(t: Trial) -> FitResult:
        return run_fit(skeleton, marker_map, t, robust=RobustSettings(marker_noise=SIGMA))

    write_c3d(tmp_path / "clean.c3d", list(clean.labels), clean.time, clean.positions)
    reference = fit(read_trial(tmp_path / "clean.c3d")).q[ghost]  # the same float32 rounding
    relabelled_fit = fit(trial)
    from recon3d.report import summary

    assert "50 of them measured by a nearby unlabelled point" in summary(relabelled_fit)
    with_points = np.abs(tangent_errors(skeleton.model, reference, relabelled_fit.q[ghost])).max()
    left_out = np.abs(tangent_errors(skeleton.model, reference, fit(
        Trial(trial.labels, trial.time, trial.positions, "no unlabelled")).q[ghost])).max()
    # equal up to the solver's convergence tolerance (2 % of the statistical error, ~1e-2 rad here)
    assert with_points < 5e-4 < 0.1 * left_out, (with_points, left_out)


def test_c3d_reader_keeps_unlabelled_points_apart(tmp_path: Path) -> None:
    """A C3D written by ezc3d with a marker, an empty-label point, a ``*7`` point and a model output
    (``POINT:ANGLES``): the marker is the trial's only label, the two unlabelled points are
    ``Trial.unlabelled`` in file order (missing samples NaN), the angle is neither."""
    import ezc3d

    rng = np.random.default_rng(20)
    xyz = rng.uniform(100, 900, (3, 4, 6))  # [mm]
    residuals = np.zeros((1, 4, 6))
    residuals[0, 2, 3] = -1.0  # a missing sample of *7
    c3d = ezc3d.c3d()
    c3d["parameters"]["POINT"]["RATE"]["value"] = [100.0]
    c3d["parameters"]["POINT"]["LABELS"]["value"] = ("RASI", "", "*7", "LKneeAngles")
    c3d["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    c3d.add_parameter("POINT", "ANGLES", ["LKneeAngles"])
    c3d["data"]["points"] = np.concatenate([xyz, np.ones((1, 4, 6))])
    c3d["data"]["meta_points"] = {"residuals": residuals}
    path = tmp_path / "points.c3d"
    c3d.write(str(path))
    trial = read_trial(path)
    assert trial.labels == ("RASI",) and trial.meta["unlabelled_labels"] == ("", "*7")
    expected = xyz[:, 1:3].transpose(2, 1, 0) / 1000
    expected[3, 1] = np.nan
    np.testing.assert_allclose(trial.unlabelled, expected, atol=1e-6)
    np.testing.assert_allclose(trial.positions[:, 0], xyz[:, 0].T / 1000, atol=1e-6)


def test_leave_out_that_makes_the_frame_jump_keeps_every_marker(leg) -> None:
    """The jump rule: a fit with markers left out that moves a coordinate from the previous frame's
    solution by more than jump_floor, and more than twice as far as the fit with every marker,
    is the leave-out's doing (the markers left determine that direction poorly); when the fit with
    every marker moves as far (a fast motion, or a fault that drags it), it is not; nothing jumps
    when no marker is left out."""
    from recon3d.solvers.gauss_newton import FrameSolution
    from recon3d.solvers.robust import RobustGate

    skeleton, marker_map, kin = leg
    q_prev = walking_motion(skeleton, 0.2, RATE, seed=17)[10]
    gate = RobustGate(FrameSolver(kin, marker_map.weights), RobustSettings())
    gate._previous = q_prev
    floor = gate.solver.settings.jump_floor
    knee = kin.model.joints[kin.model.getJointId("knee_angle_r")].idx_v

    def solution(change: float) -> FrameSolution:
        dq = np.zeros(kin.nv)
        dq[knee] = change
        return FrameSolution(pin.integrate(kin.model, q_prev, dq), 2, CONVERGED,
                             np.zeros(kin.n_markers), 0.0)

    dropped = np.zeros(kin.n_markers, bool)
    dropped[3] = True
    gated, plain = solution(1.5 * floor), solution(0.2 * floor)
    assert gate._jumped(gated, dropped) and not gate._jumped(gated, np.zeros_like(dropped))
    assert not gate._jumped(solution(0.9 * floor), dropped)
    assert gate._follows_the_rest(gated, plain)
    assert not gate._follows_the_rest(gated, solution(0.8 * floor))  # the full fit moves too
