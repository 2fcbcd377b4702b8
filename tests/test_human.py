"""The bundled full-body model: example-robot-data's human.urdf with the ``human.yaml`` map."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
import trimesh
import yourdfpy
from conftest import crlb_std, tangent_errors

from recon3d.cli import main
from recon3d.io import read_result_csv
from recon3d.kinematics import Kinematics
from recon3d.markers import MarkerMap, load_marker_map
from recon3d.model import default_map_path, load_skeleton, models_dir, resolve_urdf, share_dir
from recon3d.solvers.gauss_newton import fit_trajectory
from recon3d.synthetic import simulate, walking_motion

RATE = 100.0
SIGMA = 0.005  # marker noise [m]
ADDED = ("LMEL", "RMEL", "LMC5", "RMC5", "LMT5", "RMT5", "LMT1", "RMT1")


@pytest.fixture(scope="module")
def human():
    """(skeleton, marker map, kinematics) of the full body with a free-flyer root."""
    skeleton = load_skeleton("human")
    marker_map = load_marker_map(models_dir() / "human.yaml")
    return skeleton, marker_map, Kinematics(skeleton, marker_map)


def _crb_joint_std(kin: Kinematics, configurations: np.ndarray) -> np.ndarray:
    """Per configuration, the Cramér–Rao standard deviations σ·sqrt(diag (JᵀJ)⁻¹), (n, nv)."""
    out = []
    for q in configurations:
        J = kin.evaluate(q).marker_jacobian.reshape(-1, kin.nv)
        out.append(SIGMA * np.sqrt(np.diag(np.linalg.inv(J.T @ J))))
    return np.array(out)


def test_bundled_name_resolves_to_example_robot_data_with_meshes(human) -> None:
    """``human`` is example-robot-data's URDF (36 revolute joints + free flyer), its meshes resolve
    under the share folder, and its default map is the bundled ``human.yaml``."""
    skeleton, marker_map, _ = human
    urdf = resolve_urdf("human")
    assert urdf == skeleton.urdf and urdf.is_relative_to(share_dir() / "example-robot-data")
    assert (skeleton.model.nq, skeleton.model.nv, skeleton.model.njoints) == (43, 42, 38)
    _, _, visual = pin.buildModelsFromUrdf(str(urdf), package_dirs=[str(share_dir())])
    assert visual.ngeoms == 23
    assert all(Path(g.meshPath).is_file() for g in visual.geometryObjects)
    assert default_map_path(urdf, "human") == models_dir() / "human.yaml"
    assert Path(marker_map.source) == models_dir() / "human.yaml"


def test_every_marker_sits_on_a_link_of_the_model(human) -> None:
    """47 uniquely named markers, each on an existing link (BODY frame), weight 1; it validates."""
    skeleton, marker_map, _ = human
    model = skeleton.model
    marker_map.validate(model)
    assert len(marker_map.names) == len(set(marker_map.names)) == 47
    for spec in marker_map.markers:
        assert model.existFrame(spec.frame, pin.FrameType.BODY), spec
    assert np.all(marker_map.weights == 1.0)


def test_markers_lie_on_the_skin_of_the_meshes(human) -> None:
    """At the neutral pose every marker is outside every visual mesh, 4–12 mm from the nearest
    surface (a 14 mm marker on the skin); meshes posed by yourdfpy, markers by Pinocchio."""
    skeleton, marker_map, _ = human
    fixed = load_skeleton("human", root="fixed")  # the root link at the world origin, as yourdfpy
    points = Kinematics(fixed, marker_map).marker_positions(pin.neutral(fixed.model))

    def handler(fname: str) -> str:
        return str(share_dir() / fname.removeprefix("package://"))

    meshes = yourdfpy.URDF.load(str(skeleton.urdf), filename_handler=handler).scene.dump()
    assert len(meshes) == 23
    signed = np.array([trimesh.proximity.signed_distance(m, points) for m in meshes])  # > 0 inside
    assert np.all(signed < 0), [marker_map.names[i] for i in np.flatnonzero((signed >= 0).any(0))]
    gap = np.min(-signed, axis=0)
    off = (gap < 0.004) | (gap > 0.012)
    assert not off.any(), {marker_map.names[i]: gap[i].round(4) for i in np.flatnonzero(off)}


def test_every_dof_is_observed(human) -> None:
    """The marker Jacobian has full rank nv at the neutral pose and along a walk, and at σ = 5 mm
    the Cramér–Rao standard deviation of every joint stays below 4.5° (root below 3 mm and 2°).
    The added markers matter: without them the ankle inversion bound exceeds 10°."""
    skeleton, marker_map, kin = human
    poses = np.vstack([pin.neutral(skeleton.model), walking_motion(skeleton, 5.0, 10.0, seed=3)])
    for q in poses[::10]:
        J = kin.evaluate(q).marker_jacobian.reshape(-1, kin.nv)
        assert np.linalg.matrix_rank(J) == kin.nv
    std = _crb_joint_std(kin, poses).max(axis=0)
    assert np.all(std[:3] < 0.003) and np.all(std[3:6] < np.radians(2.0)), std[:6]
    assert np.degrees(std[6:].max()) < 4.5, skeleton.v_names[6 + int(np.argmax(std[6:]))]

    plug_in_gait = MarkerMap(tuple(m for m in marker_map.markers if m.name not in ADDED))
    reduced = _crb_joint_std(Kinematics(skeleton, plug_in_gait), poses).max(axis=0)
    ankle = [skeleton.v_names.index(f"{side}_ankle_X") for side in ("left", "right")]
    assert np.degrees(reduced[ankle]).min() > 10.0 and np.degrees(std[ankle]).max() < 3.5


def test_gauss_newton_is_within_5_percent_of_the_cramer_rao_bound(human) -> None:
    """50 s of full-body walking, σ = 5 mm and a 0.6 s occlusion: no frame fails and the RMS error
    of every one of the 42 coordinates is within 5 % of its per-frame Cramér–Rao bound (5000
    frames: the relative standard error of each RMS is 1 %)."""
    skeleton, marker_map, kin = human
    truth = walking_motion(skeleton, 50.0, RATE, seed=1)
    sim = simulate(kin, truth, RATE, noise_m=SIGMA, gaps=True, seed=2)
    fit = fit_trajectory(kin, sim.trial.positions, marker_map.weights)
    assert len(fit.failed) == 0
    rms = np.sqrt(np.mean(tangent_errors(skeleton.model, truth, fit.q) ** 2, axis=0))
    ratio = rms / crlb_std(kin, truth, sim.trial.positions, SIGMA)
    off = np.abs(ratio - 1.0) >= 0.05
    assert not off.any(), {skeleton.v_names[i]: ratio[i].round(3) for i in np.flatnonzero(off)}


@pytest.fixture(scope="module")
def placement(human):
    """A 6 s walk whose markers are displaced by 5 mm in their segments (no noise), the displacement
    of every marker in the world [m] (n, m, 3), and its first-order effect on q: (JᵀJ)⁻¹Jᵀb."""
    skeleton, _, kin = human
    truth = walking_motion(skeleton, 6.0, RATE, seed=5)
    displaced = simulate(kin, truth, RATE, placement_error_m=0.005, seed=6).trial.positions
    offsets = displaced - kin.marker_trajectory(truth)
    jacobians = [kin.evaluate(q).marker_jacobian.reshape(-1, kin.nv) for q in truth]
    first_order = np.array([np.linalg.lstsq(J, b.ravel(), rcond=None)[0]
                            for J, b in zip(jacobians, offsets, strict=True)])
    return truth, displaced, offsets, first_order


def test_placement_error_alone_matches_its_first_order_effect(human, placement) -> None:
    """Without noise, 5 mm placement errors move the solution by (JᵀJ)⁻¹Jᵀb to within 10 %."""
    skeleton, marker_map, kin = human
    truth, displaced, offsets, first_order = placement
    assert np.allclose(np.linalg.norm(offsets, axis=2), 0.005)
    fit = fit_trajectory(kin, displaced, marker_map.weights)
    assert len(fit.failed) == 0
    err = tangent_errors(skeleton.model, truth, fit.q)
    assert np.linalg.norm(err - first_order) < 0.1 * np.linalg.norm(first_order)


def test_placement_error_degrades_accuracy_gracefully(human, placement) -> None:
    """σ = 5 mm noise on top of 5 mm placement errors: no frame fails, and the mean squared error is
    the noise bound plus the squared first-order placement bias (within 5 % in RMS, for all
    coordinates and for the joint angles alone), which makes the joint angles less than 30 % worse
    than the noise bound."""
    skeleton, marker_map, kin = human
    truth, displaced, _, first_order = placement
    rng = np.random.default_rng(8)
    measured = displaced + SIGMA * rng.standard_normal(displaced.shape)
    fit = fit_trajectory(kin, measured, marker_map.weights)
    assert len(fit.failed) == 0
    err = tangent_errors(skeleton.model, truth, fit.q)
    noise_var = _crb_joint_std(kin, truth) ** 2
    for part in (slice(None), slice(6, None)):
        predicted = np.sum(noise_var[:, part] + first_order[:, part] ** 2)
        assert abs(np.sqrt(np.sum(err[:, part] ** 2) / predicted) - 1.0) < 0.05
    joints = slice(6, None)
    growth = np.sqrt(np.sum(err[:, joints] ** 2) / np.sum(noise_var[:, joints]))
    assert 1.0 < growth < 1.3


def test_simulate_then_fit_round_trip_through_the_cli(human, tmp_path: Path) -> None:
    """``recon3d simulate --urdf human`` → C3D → ``recon3d fit --urdf human`` (default map): every
    frame solved, marker RMS and joint errors at their statistical values for σ = 5 mm."""
    skeleton, _, kin = human
    trial, truth_csv = tmp_path / "walk.c3d", tmp_path / "truth.csv"
    out, report = tmp_path / "r.csv", tmp_path / "r.json"
    assert main(["simulate", "--urdf", "human", "--out", str(trial), "--seconds", "2",
                 "--noise-mm", "5", "--seed", "3", "--truth", str(truth_csv), "--quiet"]) == 0
    assert main(["fit", "--urdf", "human", "--markers", str(trial), "--out", str(out),
                 "--report", str(report), "--quiet"]) == 0
    time, names, q = read_result_csv(out)
    _, truth_names, truth = read_result_csv(truth_csv)
    assert names == truth_names == skeleton.q_names and len(time) == 200
    summary = json.loads(report.read_text())
    assert summary["failed_frames"] == 0 and summary["frames"] == 200
    expected_rms = 1000 * SIGMA * np.sqrt((3 * kin.n_markers - kin.nv) / kin.n_markers)  # [mm]
    assert abs(summary["marker_rms_mm"] / expected_rms - 1.0) < 0.03
    err = tangent_errors(skeleton.model, truth, q)
    bound = _crb_joint_std(kin, truth)
    ratio = np.sqrt(np.sum(err**2) / np.sum(bound**2))
    assert abs(ratio - 1.0) < 0.1
