"""Subject calibration on synthetic subjects (the bundled leg scaled segment by segment, markers
moved) whose truth the tests know: factors, registered markers, joint errors on held-out trials,
derivatives against finite differences, the written URDF and map, bad inputs."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from recon3d.calibrate.output import scaled_import_info, write_calibration
from recon3d.calibrate.problem import CalibrationProblem, State
from recon3d.calibrate.run import CalibrationOptions, calibrate
from recon3d.calibrate.scaling import ScalableModel, mirror_name
from recon3d.calibrate.solver import normal_equations, schur_solve
from recon3d.calibrate.urdf_writer import read_urdf_xml
from recon3d.cli import main
from recon3d.io import write_c3d
from recon3d.kinematics import Kinematics
from recon3d.markers import MarkerMap, MarkerSpec, load_marker_map
from recon3d.model import Skeleton, load_skeleton, models_dir, resolve_urdf
from recon3d.osim.motion import import_info
from recon3d.pipeline import run_fit
from recon3d.synthetic import simulate, walking_motion
from recon3d.trial import Trial

NOISE = 0.002  # m
RATE = 100.0


class Subject:
    """A synthetic subject: the leg with segment factors ``s`` and marker offsets (joint frame)."""

    def __init__(self, leg, seed: int, offset_m: float) -> None:
        skeleton, marker_map, _ = leg
        self.generic = (skeleton, marker_map)
        self.scalable = ScalableModel(skeleton, marker_map)
        rng = np.random.default_rng(seed)
        self.s = rng.uniform(0.85, 1.15, self.scalable.n_segments)
        d = rng.standard_normal((len(marker_map.markers), 3))
        self.offsets = offset_m * d / np.linalg.norm(d, axis=1, keepdims=True)
        positions = self.scalable.marker_positions(self.s, self.offsets)
        self.map = MarkerMap(tuple(MarkerSpec(m.name, m.frame, p)
                                   for m, p in zip(marker_map.markers, positions, strict=True)))
        self.skeleton = Skeleton(self.scalable.model(self.s), skeleton.urdf, "free")
        self.kin = Kinematics(self.skeleton, self.map)

    def trial(self, seconds: float, seed: int, static: bool = False):
        """A walking (or standing still: ``static``) trial with 2 mm noise and its truth."""
        Q = walking_motion(self.skeleton, seconds, RATE, seed=seed)
        if static:
            Q[:] = Q[0]
            Q[:, 7:] = 0.0
        return simulate(self.kin, Q, RATE, noise_m=NOISE, seed=seed + 100)


def joint_rms(model: pin.Model, truth: np.ndarray, estimate: np.ndarray) -> float:
    """RMS [rad] of the joint-angle errors (tangent coordinates after the root)."""
    d = np.array([pin.difference(model, a, b) for a, b in zip(truth, estimate, strict=True)])
    return float(np.sqrt(np.mean(d[:, 6:] ** 2)))


def held_out(skeleton: Skeleton, marker_map: MarkerMap, sim) -> tuple[float, np.ndarray]:
    """Joint RMS [rad] of a fit of ``sim`` and the model markers along it (n, m, 3)."""
    fit = run_fit(skeleton, marker_map, sim.trial)
    assert len(fit.failed) == 0
    return joint_rms(skeleton.model, sim.truth, fit.q), fit.kin.marker_trajectory(fit.q)


@pytest.fixture(scope="module")
def registered_subject(leg):
    """Case (ii): every marker moved 10 mm; calibrated from a dynamic trial."""
    subject = Subject(leg, seed=3, offset_m=0.010)
    train, test = subject.trial(4.0, seed=1), subject.trial(2.0, seed=2)
    result = calibrate(*subject.generic, [train.trial], static=None)
    return subject, result, test


def test_segments_and_left_right_names(leg) -> None:
    """Empty links join their parent's segment; names pair across sides."""
    scalable = ScalableModel(*leg[:2])
    assert scalable.segments.names == ("pelvis", "femur_r", "tibia_r", "calcn_r")
    assert scalable.segments.of_link["hip_r_2"] == 0 and scalable.segments.of_link["talus_r"] == 2
    assert [mirror_name(n) for n in ("left_foot", "femur_r", "LThigh", "pelvis")] == [
        "right_foot", "femur_l", "RThigh", None]


def test_scaled_model_is_the_scaled_urdf(leg, tmp_path: Path) -> None:
    """The model of the factors equals the model Pinocchio builds from the written URDF."""
    subject = Subject(leg, seed=0, offset_m=0.0)
    path = tmp_path / "scaled.urdf"
    from recon3d.calibrate.urdf_writer import write_urdf

    write_urdf(path, subject.scalable.urdf(subject.s))
    reloaded = load_skeleton(path).model
    for a, b in zip(reloaded.jointPlacements, subject.skeleton.model.jointPlacements, strict=True):
        np.testing.assert_allclose(a.homogeneous, b.homogeneous, atol=1e-9)
    femur = ET.parse(path).getroot().find("link[@name='femur_r']/visual/geometry/cylinder")
    assert float(femur.get("length")) == pytest.approx(0.40 * subject.s[1], rel=1e-8)


def test_human_urdf_meshes_and_inertias_scale() -> None:
    """Mesh scale attributes multiply, masses follow --mass as the model's, inertia ∝ mass · s²."""
    root = read_urdf_xml(resolve_urdf("human"))
    skeleton = load_skeleton("human")
    scalable = ScalableModel(skeleton, load_marker_map(models_dir() / "human.yaml"))
    s = np.linspace(0.9, 1.1, scalable.n_segments)
    out = scalable.urdf(s, mass=70.0)
    k = scalable.segments.names.index("left_upperleg")
    before = root.find("link[@name='left_upperleg']")
    after = out.find("link[@name='left_upperleg']")
    scale = [float(v) for v in before.find("visual/geometry/mesh").get("scale").split()]
    np.testing.assert_allclose([float(v) for v in after.find("visual/geometry/mesh").get(
        "scale").split()], np.array(scale) * s[k], rtol=1e-8)
    masses = [float(m.get("value")) for m in out.iter("mass")]
    total = sum(float(m.get("value")) for m in root.iter("mass"))
    assert sum(masses) == pytest.approx(70.0)
    ratio = 70.0 / total
    assert float(after.find("inertial/inertia").get("ixx")) == pytest.approx(
        float(before.find("inertial/inertia").get("ixx")) * ratio * s[k] ** 2, rel=1e-8)
    assert after.find("visual/geometry/mesh").get("filename").startswith("package://")


def _check_derivatives(skeleton: Skeleton, marker_map: MarkerMap, F: int = 3) -> None:
    """Every Jacobian of the problem (markers; coupling and task rows) against central differences
    through ``pin.integrate`` (poses), θ (scales) and the offsets."""
    scalable = ScalableModel(skeleton, marker_map)
    rng = np.random.default_rng(5)
    M, nv = len(marker_map.markers), skeleton.model.nv
    lo, hi = -np.ones(skeleton.model.nq), np.ones(skeleton.model.nq)
    Q = np.array([pin.randomConfiguration(skeleton.model, lo, hi) for _ in range(F)])
    Z = rng.normal(size=(F, M, 3))
    Z[0, 2] = np.nan
    problem = CalibrationProblem(scalable, Z, np.zeros(F, dtype=int))
    state = State(Q, rng.uniform(0.8, 1.2, problem.n_theta), rng.normal(scale=0.02, size=(M, 3)))
    state.offsets[0] = [0.12, -0.05, 0.02]
    lin = problem.linearize(state)
    w = problem.row_weights()[..., None]

    def residuals(s: State) -> tuple[np.ndarray, np.ndarray]:
        kin, scales = problem.kinematics(s), problem.scales(s)
        rows = [problem._frame_rows(kin, q, scales)[0] for q in s.Q] if problem.has_rows else []
        return np.nan_to_num(problem.residuals(s)[0]) * w, np.array(rows).reshape(F, -1)

    e0, rows0 = residuals(state)
    np.testing.assert_allclose(e0, lin.e, atol=1e-12)
    np.testing.assert_allclose(rows0, lin.rows, atol=1e-9)
    h = 1e-6

    def central(move) -> tuple[np.ndarray, np.ndarray]:
        plus, minus = state.copy(), state.copy()
        move(plus, h)
        move(minus, -h)
        (ep, rp), (em, rm) = residuals(plus), residuals(minus)
        return (ep - em) / (2 * h), (rp - rm) / (2 * h)

    scale = np.abs(lin.J).max()
    row_scale = max(np.abs(lin.rows_jacobian).max(initial=0.0), 1.0)
    for f in range(F):
        for v in range(nv):
            def pose(s: State, step: float, f=f, v=v) -> None:
                s.Q[f] = pin.integrate(skeleton.model, state.Q[f], step * np.eye(nv)[v])
            fd, fd_rows = central(pose)
            np.testing.assert_allclose(fd[f], lin.J[f, :, :, v], atol=1e-6 * scale)
            np.testing.assert_allclose(fd_rows[f], lin.rows_jacobian[f, :, v], atol=1e-6 * row_scale)
    for k in range(problem.n_theta):
        def factor(s: State, step: float, k=k) -> None:
            s.theta[k] += step
        fd, fd_rows = central(factor)
        np.testing.assert_allclose(fd, lin.Gs[..., k], atol=1e-6 * scale)
        np.testing.assert_allclose(fd_rows, lin.rows_globals[..., k], atol=1e-6 * row_scale)
    for m in range(M):
        for c in range(3):
            def offset(s: State, step: float, m=m, c=c) -> None:
                s.offsets[m, c] += step
            fd, _ = central(offset)
            np.testing.assert_allclose(fd[:, m], lin.Gd[:, m, :, c], atol=1e-6 * scale)
            assert np.abs(np.delete(fd, m, axis=1)).max() < 1e-6 * scale
    # The global priors (the offsets' Cauchy tails: marker 0 is far out in them).
    x0 = np.concatenate([state.theta, state.offsets.ravel()])
    fd_prior = np.empty_like(lin.prior_jacobian)
    for i in range(len(x0)):
        plus, minus = state.copy(), state.copy()
        for s, sign in ((plus, 1), (minus, -1)):
            x = x0.copy()
            x[i] += sign * h
            s.theta, s.offsets = x[: problem.n_theta], x[problem.n_theta:].reshape(M, 3)
        fd_prior[:, i] = (problem._prior_residual(plus) - problem._prior_residual(minus)) / (2 * h)
    np.testing.assert_allclose(fd_prior, lin.prior_jacobian,
                               atol=1e-6 * np.abs(lin.prior_jacobian).max())


def test_derivatives_match_finite_differences(leg) -> None:
    """∂e/∂δ (poses), ∂e/∂θ (scales) and ∂e/∂d (offsets) against central differences."""
    _check_derivatives(*leg[:2])


def test_derivatives_with_couplings_of_an_imported_opensim_model(tmp_path: Path) -> None:
    """The same on an imported OpenSim leg: couplings (a knee whose translations follow its angle,
    scaled with the thigh) and coordinate tasks, besides the markers."""
    import osim_models as om

    from recon3d.osim import import_osim

    (tmp_path / "leg.osim").write_text(om.leg_model())
    import_osim(tmp_path / "leg.osim", tmp_path / "out")
    skeleton = load_skeleton(tmp_path / "out" / "leg.urdf")
    marker_map = load_marker_map(tmp_path / "out" / "leg.yaml")
    assert marker_map.couplings
    problem = CalibrationProblem(ScalableModel(skeleton, marker_map),
                                 np.zeros((1, len(marker_map.markers), 3)), np.zeros(1, dtype=int))
    assert len(problem._translation_couplings())
    _check_derivatives(skeleton, marker_map, F=2)


def test_imported_model_calibrated_result_keeps_its_couplings(tmp_path: Path) -> None:
    """An imported OpenSim leg seen 10 % larger (every length, the knee's coupled translations
    too): the factor is found, and the result's map (in memory and written) carries the scaled
    couplings, so its kinematics meet Φ = 0 at the calibrated poses and fit the trial."""
    import osim_models as om

    from recon3d.osim import import_osim

    (tmp_path / "leg.osim").write_text(om.leg_model())
    import_osim(tmp_path / "leg.osim", tmp_path / "out")
    skeleton = load_skeleton(tmp_path / "out" / "leg.urdf")
    marker_map = load_marker_map(tmp_path / "out" / "leg.yaml")
    model, kin = skeleton.model, Kinematics(skeleton, marker_map)
    rng = np.random.default_rng(4)
    Q = np.array([pin.neutral(model) for _ in range(40)])
    Q[:, 7:] = rng.uniform(-0.5, 0.1, (40, model.nq - 7))
    Q[:, :3] = rng.uniform(-0.2, 0.2, (40, 3)) + [0.0, 0.0, 1.0]
    for _ in range(2):  # the coupled joints follow their leaders (a leader may be coupled too)
        for c in marker_map.couplings:
            j, of = (model.joints[model.getJointId(n)].idx_q for n in (c.joint, c.of))
            Q[:, j] = [c.function.value(x) for x in Q[:, of]]
    assert max(np.abs(kin.constraint_residual(q)).max() for q in Q) < 1e-12
    sim = simulate(kin, Q, RATE, noise_m=0.001, seed=6)
    trial = Trial(sim.trial.labels, sim.trial.time, 1.1 * sim.trial.positions, "big")
    result = calibrate(skeleton, marker_map, [trial], static=None,
                       options=CalibrationOptions(scale="uniform"))
    assert all(abs(s - 1.1) < 0.01 for s in result.scales.values())
    phi = [np.abs(result.kinematics().constraint_residual(q)).max() for q in result.state.Q]
    assert max(phi) < 1e-4  # the generic couplings would leave 10 % of each coupled translation
    paths = write_calibration(result, tmp_path / "out", "me", map_source=tmp_path / "out" / "leg.yaml")
    written = load_marker_map(paths[1])
    # The subject keeps the import report beside its URDF (``fit --mot`` writes OpenSim's
    # coordinates), the root joint's child offset scaled with the root segment.
    assert tmp_path / "out" / "me.import.json" in paths
    generic, subject = (import_info(tmp_path / "out" / f"{n}.urdf") for n in ("leg", "me"))
    assert [c["name"] for c in subject["coordinates"]] == [c["name"] for c in generic["coordinates"]]
    generic["root_joint"]["child_offset"][0][3] = 0.1
    scaled = scaled_import_info(generic, {generic["root_link"]: 1.1})
    assert scaled["root_joint"]["child_offset"][0][3] == pytest.approx(0.11)
    assert generic["root_joint"]["child_offset"][0][3] == 0.1  # a copy, the input untouched
    x = rng.uniform(-1.0, 0.1, 5)
    for mine, theirs in zip(result.marker_map.couplings, written.couplings, strict=True):
        np.testing.assert_allclose([mine.function.value(v) for v in x],
                                   [theirs.function.value(v) for v in x], atol=1e-8)
    fit = run_fit(result.skeleton(), result.marker_map, trial)
    assert len(fit.failed) == 0
    assert np.sqrt(np.nanmean(fit.residuals**2)) < 1.2 * np.sqrt(3) * 0.0011
    # Markers only (no factor column) with the coupling rows: factors 1, couplings held.
    none = calibrate(skeleton, marker_map, [trial], static=None, options=CalibrationOptions(scale="none"))
    assert set(none.scales.values()) == {1.0}
    assert max(np.abs(none.kinematics().constraint_residual(q)).max() for q in none.state.Q) < 1e-4


def test_only_the_ratios_of_the_marker_weights_count(leg) -> None:
    """All weights × 10 (an OpenSim IK setup's 10 and 1) leave the calibration unchanged: the
    priors are not weakened."""
    subject = Subject(leg, seed=7, offset_m=0.010)
    train = subject.trial(1.0, seed=8)
    skeleton, marker_map = subject.generic
    heavy = MarkerMap(tuple(MarkerSpec(m.name, m.frame, m.position, 10.0 * m.weight)
                            for m in marker_map.markers))
    options = CalibrationOptions(stage_frames=40)
    one = calibrate(skeleton, marker_map, [train.trial], static=None, options=options)
    ten = calibrate(skeleton, heavy, [train.trial], static=None, options=options)
    np.testing.assert_allclose(list(ten.scales.values()), list(one.scales.values()), atol=1e-6)
    np.testing.assert_allclose(ten.moved, one.moved, atol=1e-7)


def test_schur_step_is_the_dense_gauss_newton_step(leg) -> None:
    """The Schur-complement step solves the full (poses + globals) damped normal equations."""
    subject = Subject(leg, seed=1, offset_m=0.01)
    sim = subject.trial(0.1, seed=4)
    skeleton, marker_map = subject.generic
    problem = CalibrationProblem(ScalableModel(skeleton, marker_map), sim.trial.positions,
                                 np.zeros(len(sim.truth), dtype=int))
    state = problem.initial_state(sim.truth)
    ne = normal_equations(problem, problem.linearize(state))
    F, nv, n_g = ne.B.shape
    dense = np.zeros((F * nv + n_g, F * nv + n_g))
    for f in range(F):
        dense[f * nv:(f + 1) * nv, f * nv:(f + 1) * nv] = ne.H[f]
        dense[f * nv:(f + 1) * nv, F * nv:] = ne.B[f]
        dense[F * nv:, f * nv:(f + 1) * nv] = ne.B[f].T
    dense[F * nv:, F * nv:] = ne.Hgg
    g = np.concatenate([ne.gf.ravel(), ne.gg])
    lam = 1e-3
    d = np.diag(dense).copy()
    d[: F * nv] = d[: F * nv] * (1 + lam) + 1e-9 * (1 + lam)
    d[F * nv:] = d[F * nv:] * (1 + lam) + 1e-12
    np.fill_diagonal(dense, d)
    step = -np.linalg.solve(dense, g)
    own, follow, dg = schur_solve(ne, lam)
    np.testing.assert_allclose(np.concatenate([(own + follow).ravel(), dg]), step, rtol=1e-6,
                               atol=1e-9 * np.abs(step).max())


def test_scale_only_subject_recovers_factors_and_joint_accuracy(leg) -> None:
    """(i) Markers at their scaled generic positions, the map saying so (``fixed: true``: nothing
    to register but the scale): every factor within 1 %, joint RMS on a held-out trial within
    1.1× of the fit with the true model."""
    subject = Subject(leg, seed=7, offset_m=0.0)
    train, test = subject.trial(4.0, seed=1), subject.trial(2.0, seed=2)
    skeleton, marker_map = subject.generic
    fixed = MarkerMap(tuple(MarkerSpec(m.name, m.frame, m.position, m.weight, True)
                            for m in marker_map.markers))
    result = calibrate(skeleton, fixed, [train.trial], static=None)
    for k, name in enumerate(subject.scalable.segments.names):
        assert result.scales[name] == pytest.approx(subject.s[k], rel=0.01), name
    assert not [h for h in result.held_by_prior if h.startswith("marker")]
    truth_rms, _ = held_out(subject.skeleton, subject.map, test)
    calibrated_rms, _ = held_out(result.skeleton(), result.marker_map, test)
    assert calibrated_rms < 1.1 * truth_rms
    assert result.trials[0].after_mm < 1.05 * np.sqrt(3) * NOISE * 1000


def test_registered_markers_follow_the_true_ones(registered_subject) -> None:
    """(ii) Markers moved 10 mm: the model markers on a held-out trial within 1.5× the noise of
    the true trajectories, long-bone factors within 2 %."""
    subject, result, test = registered_subject
    _, markers = held_out(result.skeleton(), result.marker_map, test)
    true_markers = subject.kin.marker_trajectory(test.truth)
    rms = np.sqrt(np.mean(np.sum((markers - true_markers) ** 2, axis=2)))
    assert rms < 1.5 * np.sqrt(3) * NOISE
    for k, name in enumerate(subject.scalable.segments.names):
        if name in ("femur_r", "tibia_r"):
            assert result.scales[name] == pytest.approx(subject.s[k], rel=0.02), name


def test_registered_joint_error_near_the_best_any_calibration_reaches(registered_subject,
                                                                       tmp_path: Path) -> None:
    """(ii) Joint RMS within 1.2× of a calibration that knows the true segment frames (the true
    scaled model, only the markers registered)."""
    subject, result, test = registered_subject
    true_model = tmp_path / "true.urdf"
    from recon3d.calibrate.urdf_writer import write_urdf

    write_urdf(true_model, subject.scalable.urdf(subject.s))
    skeleton = load_skeleton(true_model)
    generic = subject.scalable.marker_positions(subject.s, np.zeros_like(subject.offsets))
    known = MarkerMap(tuple(MarkerSpec(m.name, m.frame, p)
                            for m, p in zip(subject.map.markers, generic, strict=True)))
    train = subject.trial(4.0, seed=1)
    best = calibrate(skeleton, known, [train.trial], static=None,
                     options=CalibrationOptions(scale="none"))
    best_rms, _ = held_out(best.skeleton(), best.marker_map, test)
    calibrated_rms, _ = held_out(result.skeleton(), result.marker_map, test)
    assert calibrated_rms < 1.2 * best_rms


def test_static_and_dynamic_trials_together(leg) -> None:
    """Static + dynamic: the static trial's residual falls to the noise, factors as (i)."""
    subject = Subject(leg, seed=7, offset_m=0.0)
    static, walk = subject.trial(1.0, seed=5, static=True), subject.trial(2.0, seed=6)
    result = calibrate(*subject.generic, [static.trial, walk.trial], static=0)
    assert result.trials[0].static and len(result.trials) == 2
    for t in result.trials:
        assert t.after_mm < 1.1 * np.sqrt(3) * NOISE * 1000 < t.before_mm
    for k, name in enumerate(subject.scalable.segments.names):
        if name in ("femur_r", "tibia_r"):
            assert result.scales[name] == pytest.approx(subject.s[k], rel=0.01), name


def test_static_only_with_the_pose_prior(leg) -> None:
    """A static trial alone, its pose given (--static-pose zero): it fits to the noise and the
    factors stay plausible; the joint angles of the static frames stay near zero."""
    subject = Subject(leg, seed=7, offset_m=0.0)
    static = subject.trial(1.0, seed=5, static=True)
    result = calibrate(*subject.generic, [static.trial], static=0,
                       options=CalibrationOptions(static_pose={}))
    assert result.trials[0].after_mm < 1.1 * np.sqrt(3) * NOISE * 1000
    angles = result.state.Q[:, 7:]
    assert np.abs(angles).max() < np.radians(10)
    assert all(0.8 < v < 1.2 for v in result.scales.values())


def test_y_up_data_and_fixed_markers(leg) -> None:
    """Y-up laboratory data give the same factors; a fixed marker keeps its (scaled) position."""
    subject = Subject(leg, seed=7, offset_m=0.0)
    walk = subject.trial(2.0, seed=6)
    R = pin.rpy.rpyToMatrix(-np.pi / 2, 0.0, 2.0)  # Z-up → Y-up, turned
    y_up = Trial(walk.trial.labels, walk.trial.time, walk.trial.positions @ R.T, "y-up")
    skeleton, marker_map = subject.generic
    fixed = MarkerMap(tuple(MarkerSpec(m.name, m.frame, m.position, m.weight, m.name == "RKNE")
                            for m in marker_map.markers))
    a = calibrate(skeleton, fixed, [walk.trial], static=None)
    b = calibrate(skeleton, fixed, [y_up], static=None)
    for name in ("femur_r", "tibia_r"):
        assert a.scales[name] == pytest.approx(b.scales[name], abs=2e-3)
    k = marker_map.names.index("RKNE")
    np.testing.assert_allclose(b.marker_map.markers[k].position,
                               b.scales["femur_r"] * marker_map.markers[k].position, atol=1e-12)


def test_outputs_and_fit_with_the_subject(registered_subject, tmp_path: Path) -> None:
    """The written URDF + map fit a trial of the subject to the noise; the JSON has the keys."""
    subject, result, test = registered_subject
    paths = write_calibration(result, tmp_path, "me", mass=70.0,
                              map_source=models_dir() / "leg.yaml")
    report = json.loads(paths[2].read_text())
    assert set(report) >= {"scales", "markers", "static_marker_rms_mm", "trials", "frames_used",
                           "held_by_prior", "seconds"}
    assert set(report["markers"]["RKNE"]) == {"moved_mm", "rms_mm", "max_mm"}
    assert abs(report["markers"]["RKNE"]["moved_mm"] - 10.0) < 5.0
    trial = tmp_path / "walk.c3d"
    write_c3d(trial, test.trial.labels, test.trial.time, test.trial.positions)
    assert main(["fit", "--urdf", str(paths[0]), "--markers", str(trial), "--quiet",
                 "--report", str(tmp_path / "r.json")]) == 0
    fitted = json.loads((tmp_path / "r.json").read_text())
    assert fitted["failed_frames"] == 0
    assert fitted["marker_rms_mm"] < 1.1 * np.sqrt(3) * NOISE * 1000


def test_cli_dynamic_only_uses_every_frame(leg, tmp_path: Path, capsys) -> None:
    """A moving trial given as --markers is calibrated as a dynamic trial (every frame), a
    standing one as a static trial (ten frames); the summary says which."""
    subject = Subject(leg, seed=7, offset_m=0.0)
    for sim, frames in ((subject.trial(1.0, seed=6), 100), (subject.trial(1.0, seed=5, static=True), 10)):
        path = tmp_path / "trial.c3d"
        write_c3d(path, sim.trial.labels, sim.trial.time, sim.trial.positions)
        out = tmp_path / "me"
        assert main(["calibrate", "--urdf", str(models_dir() / "leg.urdf"), "--markers", str(path),
                     "--out-dir", str(out)]) == 0
        report = json.loads((out / "subject.calibration.json").read_text())
        assert report["frames_used"] == frames
        assert ("(static)" in capsys.readouterr().out) == (frames == 10)


def _bad(tmp_path: Path, capsys, *args: str) -> str:
    out = tmp_path / "subject"
    code = main(["calibrate", "--out-dir", str(out), "--quiet", *args])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("error: ")
    assert not out.exists() or not any(out.iterdir())
    return err[0]


def test_bad_inputs_exit_2_and_leave_no_file(leg, tmp_path: Path, capsys) -> None:
    """No common marker, a static trial with every marker missing, a segment without markers,
    an unknown --scale: one error line, exit 2, no file."""
    subject = Subject(leg, seed=7, offset_m=0.0)
    sim = subject.trial(0.3, seed=1)
    urdf = str(models_dir() / "leg.urdf")
    good = tmp_path / "walk.c3d"
    write_c3d(good, sim.trial.labels, sim.trial.time, sim.trial.positions)
    other = tmp_path / "other.c3d"
    write_c3d(other, tuple(f"X{k}" for k in range(len(sim.trial.labels))), sim.trial.time,
              sim.trial.positions)
    assert "no marker in common" in _bad(tmp_path, capsys, "--urdf", urdf, "--markers", str(other))
    empty = tmp_path / "empty.c3d"
    write_c3d(empty, sim.trial.labels, sim.trial.time, np.full_like(sim.trial.positions, np.nan))
    _bad(tmp_path, capsys, "--urdf", urdf, "--markers", str(empty))
    no_foot = tmp_path / "no_foot.yaml"
    text = (models_dir() / "leg.yaml").read_text().splitlines()
    no_foot.write_text("\n".join(line for line in text if "calcn_r" not in line) + "\n")
    assert "ankle_angle_r" in _bad(tmp_path, capsys, "--urdf", urdf, "--map", str(no_foot), "--markers",
                             str(good))
    assert "--scale" in _bad(tmp_path, capsys, "--urdf", urdf, "--markers", str(good),
                             "--scale", "bones")


def test_start_reaches_the_basin_from_any_first_frame(leg) -> None:
    """The start (root rigid fit, restarts) fits single frames in random poses and orientations
    (a scaled subject, generic model) as well as a fit started at the truth does."""
    subject = Subject(leg, seed=7, offset_m=0.01)
    skeleton, marker_map = subject.generic
    kin = Kinematics(skeleton, marker_map)
    from recon3d.calibrate.start import PoseTracker
    from recon3d.limits import JointLimits

    limits = JointLimits.from_model(skeleton.model)
    rng = np.random.default_rng(11)
    tracker = PoseTracker(kin, marker_map.weights)
    for _ in range(8):
        q = pin.neutral(skeleton.model)
        q[:3] = rng.uniform(-2, 2, 3)
        q[3:7] = pin.Quaternion(pin.exp3(rng.normal(size=3) * 2.0)).coeffs()
        u = rng.uniform(0.1, 0.9, len(limits.lower))
        q[limits.q_index] = limits.lower + u * (limits.upper - limits.lower)
        z = subject.kin.marker_positions(q)[None]
        _, rms = tracker.track(z)
        from_truth, best = tracker.solve_from([q], z[0], np.ones(len(z[0]), dtype=bool))
        assert rms[0] < best + 1e-3, (rms[0], best)


def test_absurd_factor_is_an_error_naming_the_segment(leg) -> None:
    """A subject three times the model's size (a wrong unit, say) is refused, not scaled by 3."""
    from recon3d.calibrate.run import ScaleOutOfRange

    subject = Subject(leg, seed=7, offset_m=0.0)
    sim = subject.trial(1.0, seed=6)
    big = Trial(sim.trial.labels, sim.trial.time, 3.0 * sim.trial.positions, "big")
    with pytest.raises(ScaleOutOfRange) as info:
        calibrate(*subject.generic, [big], static=None)
    assert info.value.segment in subject.scalable.segments.names and info.value.factor > 2.0


def test_rrd_has_the_generic_and_the_calibrated_model(leg, tmp_path: Path) -> None:
    """--rrd: the static trial under generic/ and calibrated/, every frame, read back."""
    from rerun.chunk import RrdReader

    subject = Subject(leg, seed=7, offset_m=0.01)
    sim = subject.trial(0.2, seed=5, static=True)
    trial = tmp_path / "static.c3d"
    write_c3d(trial, sim.trial.labels, sim.trial.time, sim.trial.positions)
    rrd = tmp_path / "me" / "cal.rrd"
    assert main(["calibrate", "--urdf", str(models_dir() / "leg.urdf"), "--markers", str(trial),
                 "--out-dir", str(tmp_path / "me"), "--rrd", str(rrd), "--quiet"]) == 0
    reader = RrdReader(rrd)
    entities = {c.entity_path.lstrip("/") for c in
                reader.stream(store=reader.recordings()[0]).to_chunks()}
    for prefix in ("generic", "calibrated"):
        assert f"{prefix}/world/markers/measured" in entities
        assert any(e.startswith(f"{prefix}/world/model/femur_r") for e in entities)
