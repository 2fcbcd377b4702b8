"""Rerun recordings, read back with rerun's own reader, checked against Pinocchio and the trial."""

from __future__ import annotations

import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
import trimesh
from rerun.chunk import RrdReader

import recon3d
from recon3d.cli import main
from recon3d.exceptions import Recon3dError
from recon3d.io import read_result_csv
from recon3d.kinematics import Kinematics
from recon3d.markers import load_marker_map
from recon3d.model import load_skeleton, models_dir, resolve_urdf, share_dir
from recon3d.pipeline import marker_residuals, run_fit
from recon3d.synthetic import crank_slider_motion, simulate, walking_motion
from recon3d.viz import load_geometry, record, record_fit
from recon3d.viz_layout import chain_names, limb_chains

RATE = 100.0
LEG_KNEE = "plots/coordinates/calcn_r/deg/knee_angle_r"  # the leg's one chain ends at calcn_r
F32 = 2e-6  # float32 rounding of positions of a few metres [m]


class Recording:
    """The chunks of a .rrd's recording store, grouped by entity path (without the leading '/')."""

    def __init__(self, path: Path) -> None:
        self.path = path
        reader = RrdReader(path)
        self.chunks = defaultdict(list)
        for chunk in reader.stream(store=reader.recordings()[0]).to_chunks():
            self.chunks[chunk.entity_path.lstrip("/")].append(chunk)

    def static(self, entity: str, component: str) -> list:
        """The static value of ``component`` (one row) of ``entity``."""
        rows = [c.to_record_batch() for c in self.chunks[entity] if c.is_static]
        values = [rb.column(component).to_pylist()[0] for rb in rows
                  if component in rb.schema.names]
        assert len(values) == 1, f"{entity} {component}: {len(values)} static rows"
        return values[0]

    def temporal(self, entity: str, component: str) -> tuple[np.ndarray, np.ndarray, list]:
        """Frames, times [s] and values of ``component`` over the timeline, in frame order."""
        frames, times, values = [], [], []
        for chunk in self.chunks[entity]:
            rb = chunk.to_record_batch()
            if chunk.is_static or component not in rb.schema.names:
                continue
            frames += rb.column("frame").to_pylist()
            times += [t.total_seconds() for t in rb.column("time").to_pylist()]
            values += rb.column(component).to_pylist()
        order = np.argsort(frames, kind="stable")
        return np.array(frames)[order], np.array(times)[order], [values[k] for k in order]


def residual_entity(kin: Kinematics, marker: str) -> str:
    """The residual plot of a marker: below the chain of the segment it sits on."""
    chain = chain_names(kin.model, limb_chains(kin.model))[kin.marker_joints[
        kin.marker_map.names.index(marker)]]
    return f"plots/markers/residual_mm/{chain}/{marker}"


def frame_poses(model: pin.Model, q: np.ndarray, frames: list[str]) -> np.ndarray:
    """World poses (4, 4) of named frames at q, straight from Pinocchio."""
    data = model.createData()
    pin.framesForwardKinematics(model, data, q)
    return np.array([data.oMf[model.getFrameId(f)].homogeneous for f in frames])


def logged_pose(translation: list, quaternion: list) -> np.ndarray:
    """A (4, 4) pose from a logged Transform3D row (translation and xyzw quaternion)."""
    x, y, z, w = quaternion[0]
    T = np.eye(4)
    T[:3, :3] = pin.Quaternion(w, x, y, z).matrix()
    T[:3, 3] = translation[0]
    return T


@pytest.fixture(scope="module")
def leg_fit(leg):
    """A real Gauss–Newton fit of 2 s of walking with 2 mm noise, an occlusion and drop-outs."""
    skeleton, marker_map, kin = leg
    truth = walking_motion(skeleton, 2.0, RATE, seed=2)
    sim = simulate(kin, truth, RATE, noise_m=0.002, gaps=True, dropout=0.03, seed=3)
    return run_fit(skeleton, marker_map, sim.trial)


@pytest.fixture(scope="module")
def leg_recording(leg_fit, tmp_path_factory) -> Recording:
    path = tmp_path_factory.mktemp("rrd") / "leg.rrd"
    record_fit(leg_fit, rrd=path)
    return Recording(path)


def test_entities_and_one_row_per_frame(leg_fit, leg_recording) -> None:
    """Model, markers, residuals and plots are there, on the trial's own time axis."""
    rec = leg_recording
    names = leg_fit.kin.marker_map.names
    for entity in ["world/model/pelvis", "world/model/pelvis/visual_0", "world/markers/measured",
                   "world/markers/model", "world/markers/residuals", "plots/markers/rms_mm",
                   LEG_KNEE, "plots/coordinates/pelvis/quaternion/root_joint/qw",
                   *[residual_entity(leg_fit.kin, n) for n in names]]:
        assert rec.chunks[entity], entity
    assert not rec.chunks["world/model/bones"]  # every bone of leg.urdf has zero length
    n = leg_fit.trial.n_frames
    for entity, component in [("world/markers/measured", "Points3D:positions"),
                              ("world/markers/model", "Points3D:positions"),
                              ("world/model/femur_r", "Transform3D:translation")]:
        frames, times, _ = rec.temporal(entity, component)
        assert frames.tolist() == list(range(n)), entity
        np.testing.assert_allclose(times, leg_fit.trial.time, atol=1e-9)


def test_rerun_verifies_the_files(leg_recording, tmp_path) -> None:
    """rerun's own ``rrd verify`` accepts the leg and the bare-URDF recordings (schemas, footer)."""
    bare = tmp_path / "bare"
    bare.mkdir()
    paths = [leg_recording.path, _bare_recording(bare)]
    done = subprocess.run([sys.executable, "-m", "rerun", "rrd", "verify", *map(str, paths)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and "2 files verified without error" in done.stdout + done.stderr


def test_measured_markers_are_the_trial_and_missing_ones_absent(leg_fit, leg_recording) -> None:
    """Each frame holds exactly the visible markers, with their labels, at the trial's positions."""
    _, _, positions = leg_recording.temporal("world/markers/measured", "Points3D:positions")
    _, _, labels = leg_recording.temporal("world/markers/measured", "Points3D:labels")
    names = np.array(leg_fit.kin.marker_map.names)
    visible = np.isfinite(leg_fit.measured).all(axis=2)
    assert 0 < (~visible).sum() < visible.size  # the trial does have gaps
    for k in range(leg_fit.trial.n_frames):
        assert labels[k] == names[visible[k]].tolist()
        np.testing.assert_array_equal(np.array(positions[k], dtype=np.float32),
                                      leg_fit.measured[k, visible[k]].astype(np.float32))


def test_model_markers_and_links_are_pinocchio_at_the_solution(leg_fit, leg_recording) -> None:
    """Model markers equal oMf(frame)·position at the fitted q; link poses equal the links' oMf."""
    model = leg_fit.skeleton.model
    specs = leg_fit.kin.marker_map.markers
    _, _, markers = leg_recording.temporal("world/markers/model", "Points3D:positions")
    links = ["pelvis", "femur_r", "tibia_r", "calcn_r"]
    poses = {link: (leg_recording.temporal(f"world/model/{link}", "Transform3D:translation")[2],
                    leg_recording.temporal(f"world/model/{link}", "Transform3D:quaternion")[2])
             for link in links}
    for k in range(0, leg_fit.trial.n_frames, 7):
        q = leg_fit.q[k]
        frames = frame_poses(model, q, [s.frame for s in specs])
        expected = np.einsum("mij,mj->mi", frames[:, :3, :3], [s.position for s in specs])
        np.testing.assert_allclose(markers[k], expected + frames[:, :3, 3], atol=F32)
        for link, T in zip(links, frame_poses(model, q, links), strict=True):
            translation, quaternion = poses[link]
            np.testing.assert_allclose(logged_pose(translation[k], quaternion[k]), T, atol=1e-6)


def test_plots_are_the_coordinates_and_residuals(leg_fit, leg_recording) -> None:
    """Revolute coordinates in degrees; RMS, per-marker residuals and residual segments equal
    |measured − model marker| at the fitted q."""
    skeleton = leg_fit.skeleton
    residuals = marker_residuals(leg_fit.kin, leg_fit.q, leg_fit.measured)
    knee = skeleton.q_names.index("knee_angle_r")
    _, _, knee_deg = leg_recording.temporal(LEG_KNEE, "Scalars:scalars")
    np.testing.assert_allclose(np.ravel(knee_deg), np.degrees(leg_fit.q[:, knee]), rtol=1e-12)
    assert leg_recording.static(LEG_KNEE, "SeriesLines:names") == [
        "knee_angle_r [deg]"]
    _, _, rms = leg_recording.temporal("plots/markers/rms_mm", "Scalars:scalars")
    expected = 1000 * np.sqrt(np.nanmean(residuals**2, axis=1))
    np.testing.assert_allclose(np.ravel(rms), expected, rtol=1e-9)
    assert 1.0 < np.median(rms) < 4.0  # 2 mm noise per coordinate
    j = 1  # the occluded marker
    frames, _, values = leg_recording.temporal(residual_entity(leg_fit.kin, "LASI"), "Scalars:scalars")
    seen = np.flatnonzero(np.isfinite(residuals[:, j]))
    assert frames.tolist() == seen.tolist() and len(seen) < leg_fit.trial.n_frames - 50
    np.testing.assert_allclose(np.ravel(values), 1000 * residuals[seen, j], rtol=1e-9)
    _, _, strips = leg_recording.temporal("world/markers/residuals", "LineStrips3D:strips")
    length = [np.linalg.norm(np.subtract(*np.array(s).transpose(1, 0, 2)), axis=1) for s in strips]
    np.testing.assert_allclose(np.concatenate(length), residuals[np.isfinite(residuals)],
                               atol=F32)


def test_failed_frames_and_std_bands(leg, tmp_path) -> None:
    """A frame without a solution has no model markers and no plot values; with standard deviations
    each coordinate carries value ∓ 2σ (free-flyer translation: σ rotated to the world frame)."""
    skeleton, _, kin = leg
    truth = walking_motion(skeleton, 0.3, RATE, seed=5)
    sim = simulate(kin, truth, RATE, seed=6)
    q = truth.copy()
    q[10] = np.nan
    std = np.tile(np.linspace(0.001, 0.012, kin.nv), (len(q), 1))
    path = tmp_path / "bands.rrd"
    record(kin, sim.trial.time, sim.trial.positions, q, std=std, rrd=path)
    rec = Recording(path)
    frames, _, markers = rec.temporal("world/markers/model", "Points3D:positions")
    assert len(frames) == len(q) and markers[10] == [] and all(len(p) == 15 for p in
                                                              markers[:10] + markers[11:])
    frames, _, knee = rec.temporal(LEG_KNEE, "Scalars:scalars")
    assert 10 not in frames.tolist()
    iv = skeleton.v_names.index("knee_angle_r")
    value = np.degrees(np.delete(q[:, skeleton.q_names.index("knee_angle_r")], 10))
    np.testing.assert_allclose(np.array(knee), np.c_[value, value - np.degrees(2 * std[0, iv]),
                                                     value + np.degrees(2 * std[0, iv])])
    _, _, x = rec.temporal("plots/coordinates/pelvis/m/root_joint/x", "Scalars:scalars")
    x = np.array(x)
    for k, qk in enumerate(np.delete(q, 10, axis=0)):
        R = pin.Quaternion(qk[6], *qk[3:6]).matrix()
        sigma = np.sqrt(np.diag(R @ np.diag(std[0, :3] ** 2) @ R.T))[0]
        np.testing.assert_allclose(x[k], [qk[0], qk[0] - 2 * sigma, qk[0] + 2 * sigma], rtol=1e-12)


def test_full_body_meshes_sit_where_pinocchio_puts_them(tmp_path, capsys) -> None:
    """human.urdf: all 23 STL visuals (package:// URIs) are logged, and a mesh vertex moved by its
    logged link pose lands where Pinocchio's visual geometry model puts the scaled STL."""
    skeleton = load_skeleton("human")
    (tmp_path / "human.yaml").write_text(
        "markers:\n"
        "  PELV: {frame: middle_pelvis, position: [0.05, 0.0, 0.1]}\n"
        "  LKNE: {frame: left_lowerleg, position: [0.0, 0.0, -0.05]}\n"
        "  RHND: {frame: right_hand, position: [0.0, -0.05, 0.0]}\n")
    kin = Kinematics(skeleton, load_marker_map(tmp_path / "human.yaml"))
    q = walking_motion(skeleton, 0.05, RATE, seed=1)
    positions = kin.marker_trajectory(q)
    path = tmp_path / "human.rrd"
    record(kin, np.arange(len(q)) / RATE, positions, q, rrd=path)
    assert "warning" not in capsys.readouterr().err
    rec = Recording(path)
    meshes = [e for e in rec.chunks if e.startswith("world/model/") and "/visual_" in e]
    assert len(meshes) == resolve_urdf("human").read_text().count("<visual")
    model, _, visual = pin.buildModelsFromUrdf(str(resolve_urdf("human")),
                                               package_dirs=[str(share_dir())],
                                               root_joint=pin.JointModelFreeFlyer())
    data, vdata = model.createData(), visual.createData()
    k = len(q) - 1
    pin.forwardKinematics(model, data, q[k])
    pin.updateGeometryPlacements(model, data, visual, vdata)
    for link in ("left_upperleg", "middle_head", "right_hand"):
        gid = next(i for i, g in enumerate(visual.geometryObjects) if g.name.startswith(link))
        geom = visual.geometryObjects[gid]
        stl = trimesh.load(geom.meshPath, force="mesh").vertices * geom.meshScale
        expected = stl @ vdata.oMg[gid].rotation.T + vdata.oMg[gid].translation
        vertices = np.array(rec.static(f"world/model/{link}/visual_0", "Mesh3D:vertex_positions"))
        translation = rec.temporal(f"world/model/{link}", "Transform3D:translation")[2][k]
        quaternion = rec.temporal(f"world/model/{link}", "Transform3D:quaternion")[2][k]
        T = logged_pose(translation, quaternion)
        np.testing.assert_allclose(vertices @ T[:3, :3].T + T[:3, 3], expected, atol=1e-5)


BARE_URDF = """<?xml version="1.0"?>
<robot name="bare">
  <link name="base"><visual><geometry><mesh filename="package://nowhere/meshes/base.stl"/>
    </geometry></visual></link>
  <link name="upper"><visual><geometry><mesh filename="missing_upper.stl" scale="2 2 2"/>
    </geometry></visual></link>
  <link name="lower"/>
  <joint name="hip" type="revolute"><parent link="base"/><child link="upper"/>
    <origin xyz="0 -0.1 -0.05"/><axis xyz="0 1 0"/>
    <limit lower="-1" upper="1" effort="1" velocity="1"/>
  </joint>
  <joint name="knee" type="revolute"><parent link="upper"/><child link="lower"/>
    <origin xyz="0 0 -0.4"/><axis xyz="0 1 0"/><limit lower="0" upper="2" effort="1" velocity="1"/>
  </joint>
</robot>
"""


def _bare_configurations(skeleton) -> np.ndarray:
    q = np.tile(pin.neutral(skeleton.model), (4, 1))
    q[:, 0] = np.arange(4) * 0.1
    q[:, skeleton.q_names.index("knee")] = np.linspace(0.0, 1.5, 4)
    return q


def _bare_recording(folder: Path) -> Path:
    """bare.urdf (both meshes missing) with a 5-marker map, 4 frames recorded to bare.rrd."""
    urdf = folder / "bare.urdf"
    urdf.write_text(BARE_URDF)
    (folder / "bare.yaml").write_text(
        "markers:\n"
        "  B1: {frame: base, position: [0.1, 0.0, 0.0]}\n"
        "  B2: {frame: base, position: [0.0, 0.1, 0.0]}\n"
        "  B3: {frame: base, position: [0.0, 0.0, 0.1]}\n"
        "  U1: {frame: upper, position: [0.05, 0.0, -0.2]}\n"
        "  L1: {frame: lower, position: [0.05, 0.0, -0.2]}\n")
    skeleton = load_skeleton(urdf)
    kin = Kinematics(skeleton, load_marker_map(folder / "bare.yaml"))
    q = _bare_configurations(skeleton)
    record(kin, np.arange(4) / RATE, kin.marker_trajectory(q), q, rrd=folder / "bare.rrd")
    return folder / "bare.rrd"


def test_missing_meshes_warn_and_fall_back_to_bones(tmp_path, capsys) -> None:
    """Meshes that cannot be found: one warning line naming them; bones between joint centres."""
    path = _bare_recording(tmp_path)
    urdf = tmp_path / "bare.urdf"
    assert load_geometry(urdf).missing == ("package://nowhere/meshes/base.stl",
                                           "missing_upper.stl")
    skeleton = load_skeleton(urdf)
    q = _bare_configurations(skeleton)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("warning: ")
    assert "package://nowhere/meshes/base.stl" in err[0] and "missing_upper.stl" in err[0]
    rec = Recording(path)
    assert not [e for e in rec.chunks if "/visual_" in e]
    _, _, strips = rec.temporal("world/model/bones", "LineStrips3D:strips")
    for qk, bones in zip(q, strips, strict=True):
        origins = frame_poses(skeleton.model, qk, ["base", "upper", "lower"])[:, :3, 3]
        np.testing.assert_allclose(bones, [origins[[0, 1]], origins[[1, 2]]], atol=F32)


def test_crank_slider_constraint_residual_and_unwrapped_crank(tmp_path) -> None:
    """The closed loop gets its constraint-residual plot (= |Φ(q)| of the fit), the ground is
    static, and the continuous crank angle is plotted in unwrapped degrees over more than a turn."""
    skeleton = load_skeleton("crank_slider", root="fixed")
    marker_map = load_marker_map(models_dir() / "crank_slider.yaml")
    kin = Kinematics(skeleton, marker_map)
    truth = crank_slider_motion(kin, 1.2, RATE)
    fit = run_fit(skeleton, marker_map, simulate(kin, truth, RATE, noise_m=0.001, seed=1).trial)
    path = tmp_path / "crank.rrd"
    record_fit(fit, rrd=path)
    rec = Recording(path)
    _, _, phi = rec.temporal("plots/constraints/residual_mm", "Scalars:scalars")
    expected = [1000 * np.linalg.norm(kin.constraint_residual(q)) for q in fit.q]
    np.testing.assert_allclose(np.ravel(phi), expected, rtol=1e-9, atol=1e-12)
    assert rec.static("world/model/ground", "Transform3D:translation") == [[0.0, 0.0, 0.0]]
    _, _, crank = rec.temporal("plots/coordinates/coupler/deg/crank_angle", "Scalars:scalars")
    crank = np.ravel(crank)
    true_deg = np.degrees(2 * np.pi * np.arange(len(truth)) / RATE)
    assert np.ptp(crank) > 400 and np.abs(crank - true_deg).max() < 1.0


@pytest.fixture(scope="module")
def cli_trial(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("cli")
    trial = folder / "walk.c3d"
    assert main(["simulate", "--urdf", "leg", "--out", str(trial), "--seconds", "1", "--gaps",
                 "--quiet"]) == 0
    return trial


def test_view_rebuilds_the_fit_recording(cli_trial, tmp_path) -> None:
    """``fit --rrd`` and ``view RESULT.csv`` give the same markers and the same model poses."""
    result, fitted, viewed = tmp_path / "r.csv", tmp_path / "fit.rrd", tmp_path / "view.rrd"
    assert main(["fit", "--urdf", "leg", "--markers", str(cli_trial), "--out", str(result),
                 "--rrd", str(fitted), "--quiet"]) == 0
    assert main(["view", str(result), "--urdf", "leg", "--markers", str(cli_trial),
                 "--rrd", str(viewed), "--quiet"]) == 0
    a, b = Recording(fitted), Recording(viewed)
    n = len(read_result_csv(result)[0])
    for entity, component in [("world/markers/measured", "Points3D:positions"),
                              ("world/markers/model", "Points3D:positions"),
                              ("world/model/tibia_r", "Transform3D:quaternion"),
                              ("plots/coordinates/calcn_r/deg/hip_flexion_r", "Scalars:scalars")]:
        frames, _, values = a.temporal(entity, component)
        assert len(frames) == n and values == b.temporal(entity, component)[2], entity


def test_bad_input_exits_2_with_one_line(cli_trial, tmp_path, capsys, monkeypatch) -> None:
    """--rrd into a missing folder, a viewer without a display, and a result whose columns are not
    the model's: exit 2, one ``error:`` line, no recording left behind."""
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    result = tmp_path / "r.csv"
    assert main(["fit", "--urdf", "leg", "--markers", str(cli_trial), "--out", str(result),
                 "--quiet"]) == 0
    capsys.readouterr()
    cases = [
        ["fit", "--urdf", "leg", "--markers", str(cli_trial), "--out", str(tmp_path / "x.csv"),
         "--rrd", str(tmp_path / "nowhere" / "x.rrd"), "--quiet"],
        ["view", str(result), "--urdf", "leg", "--markers", str(cli_trial),
         "--rrd", str(tmp_path / "nowhere" / "x.rrd")],
        ["fit", "--urdf", "leg", "--markers", str(cli_trial), "--out", str(tmp_path / "x.csv"),
         "--view", "--quiet"],
        ["view", str(result), "--urdf", "leg", "--markers", str(cli_trial)],
        ["view", str(result), "--urdf", "leg", "--root", "fixed", "--markers", str(cli_trial),
         "--rrd", str(tmp_path / "x.rrd")],
    ]
    messages = []
    for argv in cases:
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: "), err
        messages.append(err[0])
    assert all("nowhere" in m and "does not exist" in m for m in messages[:2])
    assert all("no display" in m for m in messages[2:4])
    assert "root_joint:x" in messages[4] and "(use --root free?)" in messages[4]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.csv"]


def test_record_needs_exactly_one_destination(leg, tmp_path) -> None:
    """Neither a file nor a viewer (or both) is refused before anything is written."""
    _, _, kin = leg
    q = pin.neutral(kin.model)[None]
    for rrd, spawn in [(None, False), (tmp_path / "a.rrd", True)]:
        with pytest.raises(Recon3dError):
            record(kin, np.zeros(1), kin.marker_trajectory(q), q, rrd=rrd, spawn=spawn)
    assert not list(tmp_path.iterdir())


def _rotated(kin: Kinematics, q: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The same motion in a world turned by R: free-flyer poses R·M, markers R·p [m]."""
    turned = q.copy()
    for k, qk in enumerate(q):
        turned[k, :7] = pin.SE3ToXYZQUAT(pin.SE3(R, np.zeros(3)) * pin.XYZQUATToSE3(qk[:7]))
    return turned, kin.marker_trajectory(turned)


@pytest.mark.parametrize("model", ["leg", "human"])
def test_the_up_axis_comes_from_the_data(model, tmp_path) -> None:
    """A walk in a Z-up lab is logged Z up, the same walk turned into a Y-up world Y up (ViewDir
    1 = Up in ``ViewCoordinates:xyz``): for the leg (URDF z up) and the full body (pelvis y up)."""
    bundled = recon3d.load_model(model)  # the bundled model with its default map
    skeleton, kin = bundled.skeleton, bundled.kinematics
    q = walking_motion(skeleton, 0.05, RATE, seed=1)
    y_up = pin.rpy.rpyToMatrix(-np.pi / 2, 0.0, 0.0)  # world z goes to +y
    for name, (qq, positions) in {"z": (q, kin.marker_trajectory(q)),
                                  "y": _rotated(kin, q, y_up)}.items():
        path = tmp_path / f"{name}.rrd"
        record(kin, np.arange(len(q)) / RATE, positions, qq, rrd=path)
        xyz = Recording(path).static("world", "ViewCoordinates:xyz")[0]
        assert xyz.index(1) == "xyz".index(name), (model, name, xyz)


def test_full_body_plots_are_grouped_by_limb_and_unit(tmp_path) -> None:
    """Full body: coordinates under plots/coordinates/<chain>/<unit>, at most 8 series a plot, only
    revolute angles (labels ending in [deg]) in degree plots, the root quaternion on its own;
    each marker's residual below the chain of its segment; a failed frame in the text log."""
    skeleton = load_skeleton("human")
    kin = Kinematics(skeleton, load_marker_map(models_dir() / "human.yaml"))
    q = walking_motion(skeleton, 0.05, RATE, seed=1)
    q[2] = np.nan
    path = tmp_path / "human.rrd"
    record(kin, 3.0 + np.arange(len(q)) / RATE, kin.marker_trajectory(q), q,
           status=["converged", "converged", "too few visible markers", "converged", "converged"],
           rrd=path)
    rec = Recording(path)
    plots = defaultdict(list)
    for entity in rec.chunks:
        if entity.startswith("plots/coordinates/"):
            chain, unit, series = entity.split("/", 4)[2:]
            plots[chain, unit].append(series)
    assert sum(map(len, plots.values())) == skeleton.model.nq  # every coordinate exactly once
    assert max(map(len, plots.values())) == 8  # an arm: clavicle, shoulder ×3, elbow ×2, wrist ×2
    assert sorted(plots["middle_pelvis", "quaternion"]) == [f"root_joint/q{c}" for c in "wxyz"]
    assert sorted(plots["middle_pelvis", "m"]) == [f"root_joint/{c}" for c in "xyz"]
    assert sorted(plots["left_foot", "deg"]) == sorted(
        ["left_hip_Z", "left_hip_X", "left_hip_Y", "left_knee_Z", "left_ankle_Z", "left_ankle_X"])
    for (chain, unit), series in plots.items():
        for s in series:
            names = rec.static(f"plots/coordinates/{chain}/{unit}/{s}", "SeriesLines:names")
            assert names[0].endswith(" [deg]") == (unit == "deg"), (chain, unit, s)
    chains = chain_names(kin.model, limb_chains(kin.model))
    for name, joint in zip(kin.marker_map.names, kin.marker_joints, strict=True):
        assert rec.chunks[f"plots/markers/residual_mm/{chains[joint]}/{name}"], name
    frames, times, text = rec.temporal("status", "TextLog:text")
    assert frames.tolist() == [2] and text == [["frame 2 (3.020 s): too few visible markers"]]
    np.testing.assert_allclose(times, [3.02])
    _, _, scale = rec.temporal("world/model/left_upperleg", "Transform3D:scale")
    assert np.allclose(scale[2], 1e-6) and np.allclose(np.delete(np.array(scale), 2, axis=0), 1)
