"""The crank-slider of the paper's Section VI: a planar closed loop (crank, coupler, slider: three
revolute joints and a translational one) driven at one crank turn per second, 9 markers with 1 cm
noise, reconstructed per frame by the constrained Gauss–Newton and by the UKF, and checked against
the simulated motion and the constrained Cramér–Rao bound.

The coordinates compared are the paper's: (x₂, y₂, φ₂) and (x₃, y₃, φ₃), the planar positions [m]
and angles [rad] of the crank's and the coupler's body frames (``crank_centre``,
``coupler_centre``). The helpers are shared with ``scripts/crank_slider_figures.py``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from recon3d.cli import main
from recon3d.io import read_result_csv, write_c3d
from recon3d.kinematics import Kinematics
from recon3d.markers import load_marker_map
from recon3d.model import load_skeleton, models_dir
from recon3d.solvers.filtering import FilterResult, run_filter
from recon3d.solvers.gauss_newton import CONVERGED, GNSettings, TrajectoryFit, fit_trajectory
from recon3d.synthetic import SyntheticTrial, crank_slider_motion, simulate

RATE = 100.0  # [Hz]
SECONDS = 10.0  # 1000 independent frames: an RMS has a relative standard error ≈ 1/√2000 ≈ 2.2 %
SIGMA = 0.01  # marker noise [m], every coordinate
SEED = 3
BODIES = ("crank_centre", "coupler_centre")
COORDINATES = ("x2", "y2", "phi2", "x3", "y3", "phi3")
ANGLE_COLUMNS = [2, 5]
CRANK, COUPLER = 0.2, 0.5  # [m], as in models/crank_slider.urdf and its map
URDF = models_dir() / "crank_slider.urdf"
# White-jerk spectral density of the UKF [(rad or m)²/s⁵]: run_filter's innovation-likelihood search
# picks 6.0e2 on the test trial; fixed here so that these tests do not depend on the search.
PROCESS_NOISE = 1e3
SETTLING_WINDOW = 0.5  # [s]
MAX_SETTLING = 1.0  # [s], one crank turn


@dataclass(frozen=True)
class Scenario:
    """A simulated crank-slider trial and its Gauss–Newton reconstruction."""

    kin: Kinematics
    sim: SyntheticTrial
    gn: TrajectoryFit


def crank_slider() -> Kinematics:
    """Kinematics of the bundled crank-slider (root welded to the world) with its marker map."""
    skeleton = load_skeleton(URDF, root="fixed")
    return Kinematics(skeleton, load_marker_map(models_dir() / "crank_slider.yaml"))


def make_scenario(seconds: float = SECONDS, seed: int = SEED) -> Scenario:
    """φ₂ driven at one turn per second, sampled at ``RATE``, ``SIGMA`` noise, fitted by GN."""
    kin = crank_slider()
    truth = crank_slider_motion(kin, seconds, RATE)
    sim = simulate(kin, truth, RATE, noise_m=SIGMA, seed=seed)
    return Scenario(kin, sim, fit_trajectory(kin, sim.trial.positions, kin.marker_map.weights))


def planar_coordinates(kin: Kinematics, Q: np.ndarray) -> np.ndarray:
    """(x, y [m], φ [rad] in (−π, π]) of the crank's then the coupler's body frame, world frame,
    from Pinocchio's frame placements along ``Q`` (n, nq); shape (n, 6), NaN rows stay NaN."""
    model, data = kin.model, kin.model.createData()
    frames = [model.getFrameId(body) for body in BODIES]
    out = np.full((len(Q), 6), np.nan)
    for k, q in enumerate(Q):
        if np.all(np.isfinite(q)):
            pin.framesForwardKinematics(model, data, q)
            placements = [data.oMf[f] for f in frames]
            out[k] = [
                value
                for M in placements
                for value in (*M.translation[:2], np.arctan2(M.rotation[1, 0], M.rotation[0, 0]))
            ]
    return out


def planar_jacobian(kin: Kinematics, q: np.ndarray) -> np.ndarray:
    """d(x₂, y₂, φ₂, x₃, y₃, φ₃)/dδ, shape (6, nv), δ the tangent increment of ``pin.integrate``:
    rows (v_x, v_y, ω_z) of the body frames' LOCAL_WORLD_ALIGNED Jacobians."""
    model, data = kin.model, kin.model.createData()
    pin.computeJointJacobians(model, data, q)
    pin.updateFramePlacements(model, data)
    return np.vstack(
        [
            pin.getFrameJacobian(model, data, model.getFrameId(body), pin.LOCAL_WORLD_ALIGNED)[
                [0, 1, 5]
            ]
            for body in BODIES
        ]
    )


def constrained_crlb(kin: Kinematics, truth: np.ndarray, sigma: float) -> np.ndarray:
    """Cramér–Rao variances (n, 6) [m², rad²] of the planar coordinates for an unbiased per-frame
    estimator on Φ(q) = 0 from all markers with isotropic noise ``sigma`` [m]:
    G σ² N (Nᵀ JᵀJ N)⁻¹ Nᵀ Gᵀ at the true configuration, J the marker Jacobian, G the planar
    Jacobian, N an orthonormal basis of the null space of Φ_q (its rank from the SVD: the
    out-of-plane row of the planar loop is identically zero)."""
    variances = []
    for q in truth:
        ev = kin.evaluate(q)
        J = ev.marker_jacobian.reshape(-1, kin.nv)
        _, s, vt = np.linalg.svd(ev.phi_jacobian)
        N = vt[int(np.sum(s > 1e-9 * s.max())) :].T
        G = planar_jacobian(kin, q) @ N
        variances.append(sigma**2 * np.diag(G @ np.linalg.solve(N.T @ J.T @ J @ N, G.T)))
    return np.array(variances)


def coordinate_errors(kin: Kinematics, estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Estimated minus true planar coordinates (n, 6) [m, rad], angle differences in (−π, π]."""
    error = planar_coordinates(kin, estimate) - planar_coordinates(kin, truth)
    error[:, ANGLE_COLUMNS] = np.angle(np.exp(1j * error[:, ANGLE_COLUMNS]))
    return error


def rms(error: np.ndarray) -> np.ndarray:
    """Root mean square over frames (axis 0)."""
    return np.sqrt(np.mean(error**2, axis=0))


def filter_scenario(scenario: Scenario) -> FilterResult:
    """The UKF (forward pass only) on the scenario's trial, started from its Gauss–Newton fit."""
    kin = scenario.kin
    return run_filter(
        kin,
        scenario.sim.trial.positions,
        kin.marker_map.weights,
        RATE,
        scenario.gn,
        smooth=False,
        process_noise=PROCESS_NOISE,
    )


def settling_time(
    errors: np.ndarray, variances: np.ndarray, window: float = SETTLING_WINDOW
) -> float:
    """Time [s] from which on the estimate beats every per-frame estimator: the end of the last
    ``window`` [s] (sliding) in which the RMS error of some coordinate exceeds the constrained
    Cramér–Rao bound over the same frames; 0 when no window does. ``errors`` and ``variances``
    (n, 6) as from ``coordinate_errors`` and ``constrained_crlb``."""
    w = int(round(window * RATE))
    kernel = np.ones(w)
    above = np.any(
        [
            np.convolve(e2, kernel, "valid") > np.convolve(v, kernel, "valid")
            for e2, v in zip((errors**2).T, variances.T, strict=True)
        ],
        axis=0,
    )
    late = np.flatnonzero(above)
    return (late[-1] + w) / RATE if len(late) else 0.0


def cli_fit(*args: str) -> int:
    """``recon3d fit --root fixed --urdf <the bundled crank-slider> --quiet`` plus ``args``."""
    return main(["fit", "--root", "fixed", "--urdf", str(URDF), "--quiet", *args])


def random_configurations(kin: Kinematics, n: int, seed: int) -> np.ndarray:
    """``n`` seeded configurations (not closing the loop): joint angles in (−π, π), slider in
    (0.25, 0.8) m."""
    rng = np.random.default_rng(seed)
    steps = rng.uniform([-np.pi, -np.pi, 0.25], [np.pi, np.pi, 0.8], (n, kin.nv))
    return np.array([pin.integrate(kin.model, pin.neutral(kin.model), v) for v in steps])


@pytest.fixture(scope="module")
def scenario() -> Scenario:
    """The 10 s test trial and its Gauss–Newton fit."""
    return make_scenario()


@pytest.fixture(scope="module")
def ukf(scenario: Scenario) -> FilterResult:
    """The UKF on the 10 s test trial."""
    return filter_scenario(scenario)


@pytest.fixture(scope="module")
def trial_c3d(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, SyntheticTrial]:
    """A 2 s crank-slider trial written as a real C3D file (mm), and its truth."""
    kin = crank_slider()
    sim = simulate(kin, crank_slider_motion(kin, 2.0, RATE), RATE, noise_m=SIGMA, seed=SEED + 1)
    path = tmp_path_factory.mktemp("crank") / "crank_slider.c3d"
    write_c3d(path, sim.trial.labels, sim.trial.time, sim.trial.positions)
    return path, sim


def test_motion_closes_the_loop_and_turns_once_per_second(scenario: Scenario) -> None:
    """The simulated motion satisfies Φ(q) = 0 exactly, φ₂ = 2π t, and the slider sweeps
    [coupler − crank, coupler + crank]."""
    kin, truth = scenario.kin, scenario.sim.truth
    assert max(np.abs(kin.constraint_residual(q)).max() for q in truth) < 1e-12
    coords = planar_coordinates(kin, truth)
    t = scenario.sim.trial.time
    assert np.allclose(np.unwrap(coords[:, 2]), 2 * np.pi * t, atol=1e-12)
    crank_centre = 0.5 * CRANK * np.c_[np.cos(2 * np.pi * t), np.sin(2 * np.pi * t)]
    assert np.allclose(coords[:, :2], crank_centre, atol=1e-12)
    slider = truth[:, kin.model.idx_qs[kin.model.getJointId("slider_position")]]
    assert slider.min() == pytest.approx(COUPLER - CRANK, abs=1e-6)
    assert slider.max() == pytest.approx(COUPLER + CRANK, abs=1e-12)


def test_markers_are_numbered_left_to_right() -> None:
    """In the reference pose (all angles 0, loop closed) M1 … M9 are ordered by increasing x."""
    kin = crank_slider()
    reference = crank_slider_motion(kin, 0.01, RATE)[0]
    assert kin.marker_map.names == [f"M{i}" for i in range(1, 10)]
    assert np.all(np.diff(kin.marker_positions(reference)[:, 0]) > 0)


def test_loop_jacobian_is_rank_deficient_out_of_plane() -> None:
    """Φ_q of the planar loop has an identically zero z row and rank 2 (3 rows, 3 dof)."""
    kin = crank_slider()
    for q in random_configurations(kin, 20, seed=0):
        ev = kin.evaluate(q)
        assert np.all(ev.phi_jacobian[2] == 0.0) and ev.phi[2] == 0.0
        assert np.linalg.matrix_rank(ev.phi_jacobian) == 2


def test_planar_jacobian_matches_finite_differences() -> None:
    """The Jacobian the bound maps through equals central differences through ``pin.integrate``."""
    kin = crank_slider()
    h = 1e-6
    for q in random_configurations(kin, 5, seed=1):
        fd = np.empty((6, kin.nv))
        for i, e in enumerate(np.eye(kin.nv)):
            plus, minus = (
                planar_coordinates(kin, pin.integrate(kin.model, q, s * h * e)[None])[0]
                for s in (1, -1)
            )
            fd[:, i] = (plus - minus) / (2 * h)
        assert np.allclose(planar_jacobian(kin, q), fd, atol=1e-7)


def test_gn_recovers_noiseless_motion_exactly() -> None:
    """Without noise the constrained Gauss–Newton returns the simulated motion (1e-8 m, rad)."""
    kin = crank_slider()
    truth = crank_slider_motion(kin, 1.0, RATE)
    fit = fit_trajectory(kin, simulate(kin, truth, RATE).trial.positions, kin.marker_map.weights)
    assert set(fit.status) == {CONVERGED}
    assert np.abs(coordinate_errors(kin, fit.q, truth)).max() < 1e-8


def test_gn_satisfies_the_loop_closure_at_every_frame(scenario: Scenario) -> None:
    """Every frame converges and |Φ(q)| ≤ 1e-9 m at every solved frame."""
    assert set(scenario.gn.status) == {CONVERGED}
    worst = max(np.abs(scenario.kin.constraint_residual(q)).max() for q in scenario.gn.q)
    assert worst <= 1e-9


def test_gn_errors_are_at_the_constrained_cramer_rao_bound(scenario: Scenario) -> None:
    """GN's RMS error of each of x₂, y₂, φ₂, x₃, y₃, φ₃ is within 10 % of the constrained CRLB
    (1000 frames: 10 % is 4.5 standard errors of an RMS)."""
    kin, truth = scenario.kin, scenario.sim.truth
    bound = np.sqrt(np.mean(constrained_crlb(kin, truth, SIGMA), axis=0))
    ratio = rms(coordinate_errors(kin, scenario.gn.q, truth)) / bound
    assert np.all(np.abs(ratio - 1.0) <= 0.10), dict(zip(COORDINATES, ratio.round(3), strict=True))


def test_ukf_satisfies_the_loop_closure_at_every_frame(
    scenario: Scenario, ukf: FilterResult
) -> None:
    """The filter's sigma points and estimates are projected onto Φ(q) = 0: |Φ| ≤ 1e-9 m at every
    frame, and every frame has an estimate."""
    assert np.isfinite(ukf.q).all()
    assert max(np.abs(scenario.kin.constraint_residual(q)).max() for q in ukf.q) <= 1e-9


def test_ukf_settles_then_removes_the_high_frequency_noise(
    scenario: Scenario, ukf: FilterResult, record_property: pytest.RecordProperty
) -> None:
    """The paper's claim for the UKF: after a settling time (measured here, bounded by one crank
    turn) its RMS error of every coordinate is at least 25 % below Gauss–Newton's."""
    kin, truth = scenario.kin, scenario.sim.truth
    errors = coordinate_errors(kin, ukf.q, truth)
    settled = settling_time(errors, constrained_crlb(kin, truth, SIGMA))
    record_property("ukf_settling_seconds", settled)
    print(f"UKF settling time: {settled:.2f} s")
    assert settled <= MAX_SETTLING
    after = scenario.sim.trial.time >= settled
    ratio = rms(errors[after]) / rms(coordinate_errors(kin, scenario.gn.q, truth)[after])
    assert np.all(ratio <= 0.75), dict(zip(COORDINATES, ratio.round(3), strict=True))


def test_settling_time_finds_the_end_of_a_transient() -> None:
    """Errors of 3 bounds for the first 1.2 s, then of half a bound: the last window above the
    bound is the one that still holds k transient frames, k the smallest with
    (9k + 0.25 (w − k)) / w > 1, and the settling time is its end."""
    n, transient, w = 1000, 120, int(SETTLING_WINDOW * RATE)
    variances = np.full((n, 6), 1e-4)
    errors = np.full((n, 6), 0.5e-2)
    errors[:transient] = 3e-2
    k = int(np.floor(0.75 * w / 8.75)) + 1
    assert settling_time(errors, variances) == pytest.approx((transient - k + w) / RATE)
    errors[:transient] = 0.5e-2
    assert settling_time(errors, variances) == 0.0


@pytest.mark.parametrize(
    "point_b", [[0.0, 0.8, 0.0], [0.0, 0.0, 0.05]], ids=["beyond-reach", "out-of-plane"]
)
def test_inconsistent_geometry_is_reported_not_looped_on(
    tmp_path: Path, point_b: list[float]
) -> None:
    """A slider pin the coupler cannot reach (0.8 m off the slider line, crank + coupler = 0.7 m),
    or out of the mechanism's plane (the zero row of Φ_q against a nonzero Φ_z): every frame fails
    with ``constraints cannot be satisfied`` within max_iterations."""
    text = (models_dir() / "crank_slider.yaml").read_text()
    bad = tmp_path / "bad.yaml"
    bad.write_text(text.replace("point_b: [0.0, 0.0, 0.0]", f"point_b: {point_b}"))
    skeleton = load_skeleton(URDF, root="fixed")
    kin = Kinematics(skeleton, load_marker_map(bad))
    good = crank_slider()
    positions = simulate(good, crank_slider_motion(good, 0.2, RATE), RATE).trial.positions
    settings = GNSettings(max_iterations=30)
    fit = fit_trajectory(kin, positions, kin.marker_map.weights, settings)
    assert set(fit.status) == {"constraints cannot be satisfied"}
    assert np.all(fit.iterations <= settings.max_iterations)
    assert np.isnan(fit.q).all()


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        (
            "frame_b: slider",
            "frame_b: slidr",
            "constraint 1: unknown frame 'slidr' (did you mean slider?)",
        ),
        (
            "point_a: [0.5, 0.0, 0.0]",
            "point_a: [0.5, 0.0]",
            "constraint 1: point_a must be three numbers [x, y, z] in metres, got [0.5, 0.0]",
        ),
        ("type: point", "type: hinge", "constraint 1: unknown constraint type 'hinge'"),
    ],
    ids=["unknown-frame", "malformed-point", "unknown-type"],
)
def test_bad_constraint_exits_2_with_one_line(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    trial_c3d: tuple[Path, SyntheticTrial],
    old: str,
    new: str,
    message: str,
) -> None:
    """A constraint naming an unknown frame, a malformed point or an unknown type: exit 2 and one
    ``error:`` line that names the problem; no result file."""
    text = (models_dir() / "crank_slider.yaml").read_text()
    assert old in text
    bad = tmp_path / "bad.yaml"
    bad.write_text(text.replace(old, new))
    out = tmp_path / "result.csv"
    code = cli_fit("--map", str(bad), "--markers", str(trial_c3d[0]), "--out", str(out))
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and err.startswith("error: ") and message in err
    assert not out.exists()


def _fit_csv(trial: Path, method: str, out: Path) -> np.ndarray:
    """The configurations (n, nq) of ``recon3d fit … --method method`` on ``trial``."""
    assert cli_fit("--markers", str(trial), "--method", method, "--out", str(out)) == 0
    _, names, Q = read_result_csv(out)
    assert names == crank_slider().skeleton.q_names
    return Q


def test_cli_fit_gn_on_a_c3d_trial(tmp_path: Path, trial_c3d: tuple[Path, SyntheticTrial]) -> None:
    """``recon3d fit --root fixed --method gn`` on a C3D trial gives the library's fit of the same
    markers (to the C3D's float32 storage), closes the loop (≤ 1e-9 m), and its RMS errors are
    within 20 % of the constrained bound (200 frames: 4 standard errors of an RMS)."""
    path, sim = trial_c3d
    kin = crank_slider()
    Q = _fit_csv(path, "gn", tmp_path / "gn.csv")
    library = fit_trajectory(kin, sim.trial.positions, kin.marker_map.weights).q
    assert np.abs(coordinate_errors(kin, Q, library)).max() < 1e-6
    assert max(np.abs(kin.constraint_residual(q)).max() for q in Q) <= 1e-9
    bound = np.sqrt(np.mean(constrained_crlb(kin, sim.truth, SIGMA), axis=0))
    ratio = rms(coordinate_errors(kin, Q, sim.truth)) / bound
    assert np.all(np.abs(ratio - 1.0) <= 0.20), ratio


def test_cli_fit_ukf_on_a_c3d_trial(tmp_path: Path, trial_c3d: tuple[Path, SyntheticTrial]) -> None:
    """``recon3d fit --root fixed --method ukf`` (noise levels chosen from the trial) closes the
    loop at every frame (≤ 1e-9 m) and its RMS errors are at most 0.75 of the constrained bound,
    which Gauss–Newton attains."""
    path, sim = trial_c3d
    kin = crank_slider()
    Q = _fit_csv(path, "ukf", tmp_path / "ukf.csv")
    assert max(np.abs(kin.constraint_residual(q)).max() for q in Q) <= 1e-9
    bound = np.sqrt(np.mean(constrained_crlb(kin, sim.truth, SIGMA), axis=0))
    ratio = rms(coordinate_errors(kin, Q, sim.truth)) / bound
    assert np.all(ratio <= 0.75), ratio


def test_simulate_on_the_command_line_closes_the_loop(tmp_path: Path) -> None:
    """``recon3d simulate`` moves its walking motion onto the loop (before, its truth left the loop
    open by up to 0.41 m and a fit of it failed 51 frames): the truth has Φ ≈ 0 in every frame, and
    Gauss–Newton recovers it at the noise level."""
    urdf = str(models_dir() / "crank_slider.urdf")
    trial, truth = tmp_path / "t.c3d", tmp_path / "truth.csv"
    assert main(["simulate", "--urdf", urdf, "--root", "fixed", "--out", str(trial),
                 "--truth", str(truth), "--seconds", "1", "--noise-mm", "1", "--quiet"]) == 0
    skeleton = load_skeleton(models_dir() / "crank_slider.urdf", root="fixed")
    kin = Kinematics(skeleton, load_marker_map(models_dir() / "crank_slider.yaml"))
    _, _, Q = read_result_csv(truth)
    assert max(np.abs(kin.constraint_residual(q)).max() for q in Q) < 1e-9
    out = tmp_path / "fit.csv"
    assert main(["fit", "--urdf", urdf, "--root", "fixed", "--markers", str(trial), "--out", str(out),
                 "--quiet"]) == 0
    _, _, fitted = read_result_csv(out)
    errors = np.array([pin.difference(skeleton.model, a, b) for a, b in zip(Q, fitted, strict=True)])
    assert np.isfinite(fitted).all() and np.sqrt(np.mean(errors**2)) < 0.01
