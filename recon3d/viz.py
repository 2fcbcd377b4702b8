"""Rerun recordings of a reconstruction: posed model, measured and model markers, residuals, plots.

Entity layout (world frame, metres, its up axis from the data (``viz_layout.up_axis``) as the view
coordinates of ``world``; timelines ``time`` [s] from the trial and ``frame``):

- ``world/model/<link>``: the link's pose from Pinocchio (``data.oMf`` of its BODY frame), with its
  URDF visuals as static meshes ``world/model/<link>/visual_<i>`` in the link frame; links that do
  not move with q are logged once, statically;
- ``world/model/bones``: segments between the joint centres of the links that show no visual;
- ``world/markers/measured`` (labelled; only the markers visible in that frame),
  ``world/markers/model`` and ``world/markers/residuals`` (measured → model segment coloured by its
  length, green at 0 mm to red at ``RESIDUAL_RED_M`` and beyond);
- ``world/markers/rejected`` (``fit --rrd``): the measured samples left out of the fit, in red, and
  ``world/markers/relabelled``: the unlabelled points (C3D ``*NN``) the fit used in place of some
  of them, in orange (each only when there are any);
- ``plots/coordinates/<chain>/<unit>/<joint>[/<component>]``, ``<chain>`` a limb
  (``viz_layout.limb_chains``) and ``<unit>`` ``deg`` (revolute joints), ``m`` (prismatic joints,
  free-flyer positions), ``quaternion`` or ``other``; value, −2σ, +2σ when standard deviations are
  given;
- ``plots/markers/rms_mm``, ``plots/markers/residual_mm/<chain>/<marker>`` (markers seen at least
  once) and, for a closed-loop model, ``plots/constraints/residual_mm``;
- ``status``: a warning text log entry at each frame without a solution.

In a frame without a solution the model is hidden (its links shrunk at their last solved pose),
and the model markers, the residual segments and every plot have no value. No entity is ever sent
an empty column (see ``_send``).
"""

from __future__ import annotations

import functools
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pinocchio as pin
import rerun as rr
import trimesh
import yourdfpy

from .exceptions import Recon3dError
from .io.atomic import atomic_path
from .kinematics import Kinematics
from .markers import MarkerMap
from .model import Skeleton, share_dir
from .trial import Trial
from .viz_layout import (
    UNITS,
    PlotGroups,
    blueprint,
    chain_names,
    eye,
    limb_chains,
    long_axis,
    up_axis,
    view_coordinates,
)

if TYPE_CHECKING:
    from .pipeline import FitResult

APPLICATION_ID = "recon3d"
RESIDUAL_RED_M = 0.02
_MEASURED_STYLE = {"colors": [255, 200, 0], "radii": 0.009}
_MODEL_STYLE = {"colors": [40, 140, 255], "radii": 0.007}
_REJECTED_STYLE = {"colors": [230, 30, 30], "radii": 0.012}  # samples left out of the fit
_RELABELLED_STYLE = {"colors": [255, 160, 0], "radii": 0.012}  # unlabelled points used instead
_RESIDUAL_RADIUS = 0.002
_BONE_STYLE = {"colors": [225, 225, 225], "radii": 0.012}
_MESH_RGBA = (190, 190, 200, 255)
_BAND_RGBA = (150, 150, 150, 255)
_HIDDEN_SCALE = 1e-6  # a link's scale in frames without a solution (0 is taken as no scale)
_share_dir = functools.cache(share_dir)


@dataclass(frozen=True)
class LinkMesh:
    """One URDF visual as a triangle mesh in its link's frame: vertices [m] (k, 3), faces (f, 3),
    unit vertex normals (k, 3), RGBA colour (4,) uint8."""

    link: str
    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    color: np.ndarray


@dataclass(frozen=True)
class ModelGeometry:
    """What a URDF shows.

    Attributes:
        meshes: the visuals that could be built (primitives, mesh files; scale and origin applied).
        joints: (parent link, child link) of every URDF joint.
        missing: mesh files, as written in the URDF, that could not be found or read.
    """

    meshes: tuple[LinkMesh, ...]
    joints: tuple[tuple[str, str], ...]
    missing: tuple[str, ...]

    @property
    def bones(self) -> list[tuple[str, str]]:
        """Joints whose parent link shows no mesh: a segment from parent to child origin."""
        shown = {m.link for m in self.meshes}
        return [(parent, child) for parent, child in self.joints if parent not in shown]


def resolve_mesh_path(filename: str, urdf: Path) -> Path:
    """Where a URDF mesh URI points.

    ``package://<pkg>/<rest>`` is looked up in example-robot-data's share folder, then in any folder
    named ``<pkg>`` above the URDF; ``file://`` and absolute paths are taken as they are; relative
    paths are relative to the URDF's folder.
    """
    if filename.startswith("package://"):
        rest = filename[len("package://"):]
        package, _, inside = rest.partition("/")
        candidates = [_share_dir() / rest] + [p / inside for p in urdf.resolve().parents
                                              if p.name == package]
        return next((c for c in candidates if c.is_file()), candidates[0])
    if filename.startswith("file://"):
        return Path(filename[len("file://"):])
    return urdf.parent / filename


def _primitive(geometry: yourdfpy.Geometry) -> trimesh.Trimesh | None:
    """A URDF box, cylinder (along z) or sphere centred on its origin, with sharp edges kept."""
    if geometry.box is not None:
        mesh = trimesh.creation.box(extents=geometry.box.size)
    elif geometry.cylinder is not None:
        mesh = trimesh.creation.cylinder(radius=geometry.cylinder.radius,
                                         height=geometry.cylinder.length)
    elif geometry.sphere is not None:
        mesh = trimesh.creation.icosphere(subdivisions=2, radius=geometry.sphere.radius)
    else:
        return None
    return mesh.smooth_shaded


def _color(visual: yourdfpy.Visual, materials: dict[str, np.ndarray]) -> np.ndarray:
    material = visual.material
    rgba = None
    if material is not None:
        rgba = material.color.rgba if material.color is not None else materials.get(material.name)
    if rgba is None:
        return np.array(_MESH_RGBA, dtype=np.uint8)
    return np.clip(np.round(255 * np.asarray(rgba, dtype=float)), 0, 255).astype(np.uint8)


def load_geometry(urdf: Path) -> ModelGeometry:
    """The visuals of a URDF as meshes in their link frames, through yourdfpy and trimesh.

    Boxes, cylinders and spheres are built; mesh files are loaded with their ``scale``; each
    visual's ``origin`` is applied. Mesh files that cannot be found or read go to ``missing``.

    Raises:
        Recon3dError: the URDF cannot be parsed.
    """
    try:
        robot = yourdfpy.URDF.load(str(urdf), load_meshes=False, build_scene_graph=False,
                                   load_collision_meshes=False,
                                   build_collision_scene_graph=False).robot
    except Exception as exc:  # yourdfpy raises many types on malformed files
        raise Recon3dError(f"{urdf}: cannot read its visuals ({exc})") from None
    materials = {m.name: m.color.rgba for m in robot.materials if m.color is not None}
    loaded: dict[Path, trimesh.Trimesh | None] = {}
    meshes, missing = [], []
    for link in robot.links:
        for visual in link.visuals:
            geometry = visual.geometry
            mesh = _primitive(geometry)
            if mesh is None and geometry.mesh is not None:
                path = resolve_mesh_path(geometry.mesh.filename, urdf)
                if path not in loaded:
                    loaded[path] = _load_mesh_file(path)
                if loaded[path] is None:
                    missing.append(geometry.mesh.filename)
                    continue
                mesh = loaded[path].copy()
                scale = np.ones(3) if geometry.mesh.scale is None else geometry.mesh.scale
                mesh.apply_transform(np.diag(np.append(np.broadcast_to(scale, 3), 1.0)))
            if mesh is None:
                continue
            mesh.apply_transform(np.eye(4) if visual.origin is None else visual.origin)
            meshes.append(LinkMesh(link.name, np.asarray(mesh.vertices), np.asarray(mesh.faces),
                                   np.asarray(mesh.vertex_normals), _color(visual, materials)))
    joints = tuple((j.parent, j.child) for j in robot.joints)
    return ModelGeometry(tuple(meshes), joints, tuple(dict.fromkeys(missing)))


def _load_mesh_file(path: Path) -> trimesh.Trimesh | None:
    """The mesh of a file, or None when it does not exist or trimesh cannot read it."""
    if not path.is_file():
        return None
    try:
        mesh = trimesh.load(str(path), force="mesh")
    except Exception:  # trimesh raises many types on unreadable files
        return None
    return mesh if isinstance(mesh, trimesh.Trimesh) and len(mesh.faces) else None


def _times(time: np.ndarray, frames: np.ndarray) -> list[rr.TimeColumn]:
    return [rr.TimeColumn("time", duration=time[frames]), rr.TimeColumn("frame", sequence=frames)]


def _send(rec: rr.RecordingStream, path: str, time: np.ndarray, frames: np.ndarray,
          columns: rr.ComponentColumnList) -> None:
    """``send_columns`` at ``frames`` (indices into ``time`` [s]); nothing when there are none.

    Never an empty column: the viewer (0.41) panics as it opens a recording that holds three or
    more temporal chunks without rows (``AbsoluteTimeRange { min: TimeInt::MIN, max: TimeInt::MAX }``
    in ``re_time_panel/src/time_axis.rs``), as markers missing from a whole trial used to make.
    """
    if len(frames):
        rec.send_columns(path, indexes=_times(time, frames), columns=columns)


def _escape(name: str) -> str:
    return rr.escape_entity_path_part(name)


def _trajectory(kin: Kinematics, q: np.ndarray, solved: np.ndarray,
                frame_ids: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """One kinematics pass per solved frame: marker and constraint-anchor positions [m] (n, m+2c, 3)
    and world poses of ``frame_ids`` as (x, y, z [m], qx, qy, qz, qw) (n, L, 7); NaN elsewhere."""
    n = len(q)
    points = np.full((n, kin.n_markers + 2 * kin.n_constraints, 3), np.nan)
    poses = np.full((n, len(frame_ids), 7), np.nan)
    oMf = kin.data.oMf
    for k in np.flatnonzero(solved):
        points[k] = kin.points(q[k])
        pin.updateFramePlacements(kin.model, kin.data)
        poses[k] = [pin.SE3ToXYZQUAT(oMf[f]) for f in frame_ids]
    return points, poses


def _nearest_solved(solved: np.ndarray) -> np.ndarray:
    """For each frame, the index of the last solved frame at or before it (the first solved frame
    before that); (n,) ints. ``solved`` must hold at least one True."""
    index = np.flatnonzero(solved)
    return index[np.maximum(np.searchsorted(index, np.arange(len(solved)), side="right") - 1, 0)]


def _residual_colors(length: np.ndarray) -> np.ndarray:
    """RGB uint8 (k, 3): green at 0, yellow at half of RESIDUAL_RED_M, red at it and beyond."""
    t = np.clip(length / RESIDUAL_RED_M, 0.0, 1.0)
    rgb = np.stack([np.minimum(1.0, 2 * t), np.minimum(1.0, 2 * (1 - t)), np.full_like(t, 0.1)], 1)
    return np.round(255 * rgb).astype(np.uint8)


def _rotation_matrices(quaternions: np.ndarray) -> np.ndarray:
    """Rotation matrices (n, 3, 3) of unit quaternions (n, 4) stored (x, y, z, w)."""
    x, y, z, w = quaternions.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


@dataclass(frozen=True)
class _Series:
    """One coordinate plot: its chain, unit (a key of ``viz_layout.UNITS``), entity path below
    ``plots/coordinates/<chain>/<unit>``, legend, values (n, 1 or 3)."""

    chain: str
    unit: str
    path: str
    label: str
    values: np.ndarray

    @property
    def entity(self) -> str:
        return f"plots/coordinates/{_escape(self.chain)}/{self.unit}/{self.path}"


def _series(chain: str, unit: str, path: str, label: str, value: np.ndarray,
            sigma: np.ndarray | None) -> _Series:
    if sigma is None:
        return _Series(chain, unit, path, label, value[:, None])
    return _Series(chain, unit, path, label, np.stack([value, value - 2 * sigma, value + 2 * sigma], 1))


def _component_unit(component: str) -> str:
    """Unit of one component of a multi-dof joint: ``m`` for positions, ``quaternion``, ``other``."""
    if component in ("x", "y", "z"):
        return "m"
    if component in ("qx", "qy", "qz", "qw"):
        return "quaternion"
    return "other"


def _coordinate_series(skeleton: Skeleton, q: np.ndarray, std: np.ndarray | None) -> list[_Series]:
    """Every coordinate as a plot, in chains (``viz_layout.limb_chains``): 1-dof joints as an angle
    [deg] (continuous joints unwrapped) or a length [m], multi-dof joints component by component
    (positions [m], quaternion components, others as they are).

    With tangent-space standard deviations ``std`` (n, nv), a 1-dof coordinate gets its ±2σ band and
    the free-flyer translation the world-frame band ``sqrt(R² σ²)`` of its local-frame σ.
    """
    model, names = skeleton.model, skeleton.q_names
    chain = chain_names(model, limb_chains(model))
    out = []
    for j in range(1, model.njoints):
        joint, name = model.joints[j], model.names[j]
        iq, iv = joint.idx_q, joint.idx_v
        if joint.nv == 1:
            if joint.nq == 2:  # continuous joint stored as (cos, sin)
                value = np.arctan2(q[:, iq + 1], q[:, iq])
                ok = np.isfinite(value)
                value[ok] = np.unwrap(value[ok])
                angle = True
            else:
                value, angle = q[:, iq], bool(skeleton.rotation_q_mask[iq])
            scale, unit = (180 / np.pi, "deg") if angle else (1.0, "m")
            sigma = None if std is None else scale * std[:, iv]
            out.append(_series(chain[j], unit, _escape(name), f"{name} [{unit}]", scale * value,
                               sigma))
            continue
        sigma = None
        free_flyer = joint.shortname() == "JointModelFreeFlyer"
        if free_flyer and std is not None:
            R = _rotation_matrices(q[:, iq + 3 : iq + 7])
            sigma = np.sqrt(np.einsum("nij,nj->ni", R**2, std[:, iv : iv + 3] ** 2))
        for a, column in enumerate(names[iq : iq + joint.nq]):
            component = column.rpartition(":")[2]
            unit = _component_unit(component)
            label = f"{column} [m]" if unit == "m" else column
            band = sigma[:, a] if free_flyer and a < 3 and sigma is not None else None
            out.append(_series(chain[j], unit, f"{_escape(name)}/{_escape(component)}", label,
                               q[:, iq + a], band))
    return out


def _up(kin: Kinematics, measured: np.ndarray, q: np.ndarray) -> tuple[int, int]:
    """The world's vertical (``viz_layout.up_axis``), with the model's long axis (its markers at the
    neutral configuration, in the root frame) carried by the free-flyer root of the solved frames."""
    root = kin.model.joints[1] if kin.model.njoints > 1 else None
    body_axes = None
    if root is not None and root.shortname() == "JointModelFreeFlyer":
        axis = long_axis(kin.marker_positions(pin.neutral(kin.model)))
        solved = np.all(np.isfinite(q), axis=1)
        if axis is not None:
            body_axes = _rotation_matrices(q[solved, root.idx_q + 3 : root.idx_q + 7])[:, :, axis]
    return up_axis(measured, body_axes, kin.skeleton.root == "fixed")


def _marker_chains(kin: Kinematics) -> list[str]:
    """The chain (``viz_layout.limb_chains``) of each map marker's segment, in map order."""
    names = chain_names(kin.model, limb_chains(kin.model))
    return [names[j] for j in kin.marker_joints]


def _plot_groups(kin: Kinematics, solved: np.ndarray) -> PlotGroups:
    """The plots ``log_reconstruction`` makes: angle chains first, then the root's, then others;
    one marker-residual plot per chain that holds markers."""
    root = limb_chains(kin.model)[0].name if kin.skeleton.root == "free" else None
    pairs = list(dict.fromkeys((s.chain, s.unit) for s in _coordinate_series(
        kin.skeleton, np.zeros((0, kin.nq)), None)))
    pairs.sort(key=lambda p: (p[0] == root, p[1] != "deg"))
    coordinates = tuple((f"plots/coordinates/{_escape(c)}/{u}", f"{c}: {UNITS[u]}")
                        for c, u in pairs)
    markers = tuple((f"plots/markers/residual_mm/{_escape(c)}", f"{c}: marker residuals [mm]")
                    for c in dict.fromkeys(_marker_chains(kin)))
    return PlotGroups(coordinates, markers, kin.n_constraints > 0, not bool(np.all(solved)))


def log_reconstruction(rec: rr.RecordingStream, kin: Kinematics, geometry: ModelGeometry,
                       time: np.ndarray, measured: np.ndarray, q: np.ndarray,
                       std: np.ndarray | None = None,
                       status: Sequence[str] | None = None) -> None:
    """Log a reconstructed trial into ``rec``, whole trajectories at once (layout: module doc).

    Args:
        rec: the recording.
        kin: kinematics of the model and marker map.
        geometry: the model's visuals (``load_geometry``).
        time: frame times [s] (n,).
        measured: measured markers [m] in map order (n, m, 3), NaN = missing.
        q: configurations (n, nq), NaN rows = frames without a solution.
        std: tangent-space standard deviations (n, nv) for the ±2σ bands, or None.
        status: per frame, ``converged`` or why it failed (the text of the failed-frame log), or
            None ("no solution").
    """
    n, m = len(time), kin.n_markers
    if measured.shape != (n, m, 3) or q.shape != (n, kin.nq) or (
            std is not None and std.shape != (n, kin.nv)) or (
            status is not None and len(status) != n):
        raise ValueError(f"shapes do not match {n} frames, {m} markers, nq {kin.nq}, nv {kin.nv}")
    solved = np.all(np.isfinite(q), axis=1)
    links = list(dict.fromkeys([mesh.link for mesh in geometry.meshes]
                               + [link for joint in geometry.joints for link in joint]))
    frame_ids = [int(kin.model.getFrameId(link, pin.FrameType.BODY)) for link in links]
    points, poses = _trajectory(kin, q, solved, frame_ids)
    at_solved = np.flatnonzero(solved)
    rec.log("world", view_coordinates(_up(kin, measured, q)), static=True)
    if solved.any():
        _log_model(rec, kin.model, geometry, links, frame_ids, poses, solved, time)
    residual = _log_markers(rec, kin.marker_map.names, time, measured, points[:, :m], solved)
    for s in _coordinate_series(kin.skeleton, q, std):
        labels = [s.label] if s.values.shape[1] == 1 else [s.label, "−2σ", "+2σ"]
        colors = None if s.values.shape[1] == 1 else [[60, 160, 255, 255], _BAND_RGBA, _BAND_RGBA]
        rec.log(s.entity, rr.SeriesLines(names=labels, colors=colors), static=True)
        _send(rec, s.entity, time, at_solved, rr.Scalars.columns(scalars=s.values[solved]))
    _log_residual_plots(rec, kin.marker_map.names, _marker_chains(kin), time, residual)
    if kin.n_constraints:
        anchors = points[solved, m:]
        phi_mm = 1000 * np.linalg.norm(anchors[:, 0::2] - anchors[:, 1::2], axis=2)
        labels = [f"loop {k + 1}: {c.frame_a}–{c.frame_b} [mm]"
                  for k, c in enumerate(kin.marker_map.constraints)]
        rec.log("plots/constraints/residual_mm", rr.SeriesLines(names=labels), static=True)
        _send(rec, "plots/constraints/residual_mm", time, at_solved,
              rr.Scalars.columns(scalars=phi_mm))
    _log_failures(rec, time, solved, status)


def _log_failures(rec: rr.RecordingStream, time: np.ndarray, solved: np.ndarray,
                  status: Sequence[str] | None) -> None:
    """One warning in the text log ``status`` at each frame without a solution: a mark on the
    timeline at every failed frame."""
    failed = np.flatnonzero(~solved)
    reasons = ["no solution" if status is None else status[k] for k in failed]
    text = [f"frame {k} ({time[k]:.3f} s): {reason}" for k, reason in zip(failed, reasons,
                                                                            strict=True)]
    _send(rec, "status", time, failed, rr.TextLog.columns(text=text, level=["WARN"] * len(text)))


def _log_model(rec: rr.RecordingStream, model: pin.Model, geometry: ModelGeometry,
               links: list[str], frame_ids: list[int], poses: np.ndarray, solved: np.ndarray,
               time: np.ndarray) -> None:
    """Link poses (n, L, 7; NaN where not solved) with their static meshes, and the bones.

    In a frame without a solution every moving link is scaled to a millionth at its last solved pose
    (the first one before that), so the model disappears instead of showing a pose nobody found;
    the bones have no segment there.
    """
    frames = np.arange(len(time))
    filled = poses[_nearest_solved(solved)]
    scale = np.repeat(np.where(solved, 1.0, _HIDDEN_SCALE)[:, None], 3, axis=1)
    for i, link in enumerate(links):
        path = f"world/model/{_escape(link)}"
        meshes = [mesh for mesh in geometry.meshes if mesh.link == link]
        if not meshes:
            continue
        if model.frames[frame_ids[i]].parentJoint == 0:  # welded to the world
            rec.log(path, rr.Transform3D(translation=filled[0, i, :3],
                                         quaternion=filled[0, i, 3:]), static=True)
        else:
            _send(rec, path, time, frames, rr.Transform3D.columns(
                translation=filled[:, i, :3], quaternion=filled[:, i, 3:], scale=scale))
        for j, mesh in enumerate(meshes):
            rec.log(f"{path}/visual_{j}", rr.Mesh3D(
                vertex_positions=mesh.vertices, triangle_indices=mesh.faces,
                vertex_normals=mesh.normals, albedo_factor=mesh.color), static=True)
    pairs = np.array([[links.index(a), links.index(b)] for a, b in geometry.bones], dtype=int)
    ends = poses[solved][:, :, :3][:, pairs.reshape(-1, 2)]  # (solved frames, bones, 2, 3)
    ends = ends[:, np.linalg.norm(ends[:, :, 1] - ends[:, :, 0], axis=2).max(axis=0) > 1e-6]
    if ends.size:
        rec.log("world/model/bones", rr.LineStrips3D.from_fields(**_BONE_STYLE), static=True)
        _send(rec, "world/model/bones", time, frames, rr.LineStrips3D.columns(
            strips=ends.reshape(-1, 2, 3)).partition(lengths=ends.shape[1] * solved))


def _log_markers(rec: rr.RecordingStream, names: list[str], time: np.ndarray,
                 measured: np.ndarray, model_markers: np.ndarray, solved: np.ndarray) -> np.ndarray:
    """Measured markers (visible ones only), model markers (solved frames only) and the residual
    segments between them; returns the residual lengths [m] (n, m), NaN where not both exist."""
    frames = np.arange(len(time))
    visible = np.all(np.isfinite(measured), axis=2)
    rec.log("world/markers/measured", rr.Points3D.from_fields(**_MEASURED_STYLE), static=True)
    _send(rec, "world/markers/measured", time, frames, rr.Points3D.columns(
        positions=measured[visible], labels=np.array(names)[np.nonzero(visible)[1]]).partition(
        lengths=visible.sum(axis=1)))
    rec.log("world/markers/model", rr.Points3D.from_fields(**_MODEL_STYLE), static=True)
    _send(rec, "world/markers/model", time, frames, rr.Points3D.columns(
        positions=model_markers[solved].reshape(-1, 3)).partition(lengths=len(names) * solved))
    pair = visible & solved[:, None]
    residual = np.where(pair, np.linalg.norm(measured - model_markers, axis=2), np.nan)
    rec.log("world/markers/residuals", rr.LineStrips3D.from_fields(radii=_RESIDUAL_RADIUS),
            static=True)
    _send(rec, "world/markers/residuals", time, frames, rr.LineStrips3D.columns(
        strips=np.stack([measured[pair], model_markers[pair]], axis=1),
        colors=_residual_colors(residual[pair])).partition(lengths=pair.sum(axis=1)))
    return residual


def _log_residual_plots(rec: rr.RecordingStream, names: list[str], chains: list[str],
                        time: np.ndarray, residual: np.ndarray) -> None:
    """Per-frame marker RMS and per-marker residual series [mm] grouped by chain, only where they
    exist (a marker never seen has no series)."""
    frames = np.arange(len(time))
    seen = np.isfinite(residual)
    rows = seen.any(axis=1)
    rms_mm = 1000 * np.sqrt(np.nanmean(residual[rows] ** 2, axis=1))
    rec.log("plots/markers/rms_mm", rr.SeriesLines(names=["marker RMS [mm]"], widths=2.0),
            static=True)
    _send(rec, "plots/markers/rms_mm", time, frames[rows], rr.Scalars.columns(scalars=rms_mm))
    for j in np.flatnonzero(seen.any(axis=0)):
        path = f"plots/markers/residual_mm/{_escape(chains[j])}/{_escape(names[j])}"
        rec.log(path, rr.SeriesPoints(names=[f"{names[j]} [mm]"], marker_sizes=1.5), static=True)
        _send(rec, path, time, frames[seen[:, j]],
              rr.Scalars.columns(scalars=1000 * residual[seen[:, j], j]))


def require_display() -> None:
    """Raise ``Recon3dError`` when the rerun viewer cannot open a window (Linux, no display)."""
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY")
                                                 or os.environ.get("WAYLAND_DISPLAY")):
        raise Recon3dError("no display for the rerun viewer (DISPLAY is not set); save the "
                           "recording with --rrd FILE and open it elsewhere with: rerun FILE")


def record(kin: Kinematics, time: np.ndarray, measured: np.ndarray, q: np.ndarray, *,
           std: np.ndarray | None = None, status: Sequence[str] | None = None,
           rrd: Path | None = None, spawn: bool = False, name: str = APPLICATION_ID,
           rejected: np.ndarray | None = None, relabelled: np.ndarray | None = None) -> None:
    """Write a rerun recording of a reconstruction to ``rrd`` (atomically) or stream it to a
    spawned viewer (``spawn``). Arguments as in ``log_reconstruction``; ``name`` names it;
    ``rejected`` (n, m) bool: the samples left out; ``relabelled`` (n, m, 3) [m]: the unlabelled
    points used in place of left-out samples (NaN elsewhere).

    Mesh files of the URDF that cannot be found are named in one ``warning:`` line on stderr, and
    their links are drawn as bones.

    Raises:
        Recon3dError: neither or both of ``rrd`` and ``spawn``, ``rrd``'s folder does not exist or
            cannot be written, or the viewer cannot be reached.
    """
    if (rrd is None) == (not spawn):
        raise Recon3dError("give either a recording file or spawn the viewer, not both or neither")
    if spawn:
        require_display()
    geometry = load_geometry(kin.skeleton.urdf)
    if geometry.missing:
        print(f"warning: {kin.skeleton.urdf}: mesh file(s) not found or unreadable: "
              f"{', '.join(geometry.missing)}; those links are drawn as bones", file=sys.stderr)
    rec = rr.RecordingStream(APPLICATION_ID)
    layout = blueprint(_plot_groups(kin, np.all(np.isfinite(q), axis=1)),
                       eye(measured, _up(kin, measured, q)))
    try:
        if rrd is None:
            rec.spawn(default_blueprint=layout)
            _write(rec, name, kin, geometry, time, measured, q, std, status, rejected=rejected,
                   relabelled=relabelled)
            return
        with atomic_path(rrd) as tmp:
            rec.save(tmp, default_blueprint=layout)
            _write(rec, name, kin, geometry, time, measured, q, std, status, rejected=rejected,
                   relabelled=relabelled)
    except (RuntimeError, OSError) as exc:  # gRPC or file sink failures of the rerun SDK
        raise Recon3dError(f"rerun could not record ({exc})") from None


def _write(rec: rr.RecordingStream, name: str, *args: object,
           rejected: np.ndarray | None = None, relabelled: np.ndarray | None = None) -> None:
    """Log into ``rec`` (``log_reconstruction(rec, *args)``, the ``rejected`` samples and the
    ``relabelled`` points), then flush and close it: a file is only complete, with its footer,
    after ``disconnect``."""
    try:
        rec.send_recording_name(name)
        log_reconstruction(rec, *args)
        time, measured = args[2], args[3]
        if rejected is not None and rejected.any():  # never an empty column (the viewer)
            _log_samples(rec, "world/markers/rejected", _REJECTED_STYLE, time, measured, rejected)
        if relabelled is not None:
            used = np.all(np.isfinite(relabelled), axis=2)
            if used.any():
                _log_samples(rec, "world/markers/relabelled", _RELABELLED_STYLE, time, relabelled,
                             used)
        rec.flush()
    finally:
        rec.disconnect()


def _log_samples(rec: rr.RecordingStream, path: str, style: dict, time: np.ndarray,
                 positions: np.ndarray, shown: np.ndarray) -> None:
    """``path``: the ``shown`` (n, m) bool samples of ``positions`` (n, m, 3) [m] per frame, drawn
    with ``style``."""
    rec.log(path, rr.Points3D.from_fields(**style), static=True)
    rec.send_columns(path, indexes=_times(time, np.arange(len(time))),
                     columns=rr.Points3D.columns(positions=positions[shown]).partition(
                         lengths=shown.sum(axis=1)))


def record_fit(result: FitResult, rrd: Path | None = None, spawn: bool = False) -> None:
    """Record a fit of ``recon3d.pipeline.run_fit`` (with the ±2σ bands of ukf/smooth), the
    measured markers with swaps undone and the left-out samples in red; see ``record``."""
    from .solvers.robust import undo_swaps

    rejected = np.zeros(result.measured.shape[:2], dtype=bool)
    relabelled = np.full(result.measured.shape, np.nan)
    for o in result.outliers:
        rejected[o.frame, o.marker] = True
        if o.point is not None and result.trial.unlabelled is not None:
            relabelled[o.frame, o.marker] = result.trial.unlabelled[o.frame, o.point]
    record(result.kin, result.trial.time, undo_swaps(result.measured, result.swaps), result.q,
           std=result.std, status=result.status, rrd=rrd, spawn=spawn,
           name=Path(result.trial.source).stem or APPLICATION_ID, rejected=rejected,
           relabelled=relabelled)


def record_result(skeleton: Skeleton, marker_map: MarkerMap, trial: Trial, time: np.ndarray,
                  columns: Sequence[str], q: np.ndarray, *, rrd: Path | None = None,
                  spawn: bool = False, source: str = "result") -> None:
    """Record a saved result (time [s], q columns as read by ``read_result_csv``) against its trial,
    without refitting; see ``record``.

    Raises:
        Recon3dError: the columns are not the model's ``q_names``, or the times are not the trial's.
    """
    from .pipeline import measured_in_map_order
    from .preflight import match_markers, require_markers

    expected = skeleton.q_names
    if list(columns) != expected:
        lacking = [c for c in expected if c not in columns]
        extra = [c for c in columns if c not in expected]
        detail = "; ".join(part for part in (
            f"missing {_clip(lacking)}" if lacking else "",
            f"unexpected {_clip(extra)}" if extra else "") if part) or "columns in another order"
        has_root = any(c.startswith("root_joint:") for c in columns)
        hint = ""
        if has_root != (skeleton.root == "free"):
            hint = f" (use --root {'free' if has_root else 'fixed'}?)"
        raise Recon3dError(f"{source}: columns do not match {skeleton.urdf.name} with root "
                           f"{skeleton.root}: {detail}{hint}")
    if len(time) != trial.n_frames or not np.allclose(time, trial.time, rtol=0, atol=1e-6):
        raise Recon3dError(f"{source}: {len(time)} frames ({_span(time)}) do not match the "
                           f"{trial.n_frames} frames ({_span(trial.time)}) of {trial.source}")
    kin = Kinematics(skeleton, marker_map)
    match = require_markers(match_markers(marker_map.names, trial), marker_map.source)
    record(kin, trial.time, measured_in_map_order(trial, match), q, rrd=rrd, spawn=spawn,
           name=Path(source).stem)


def _clip(names: Sequence[str], most: int = 4) -> str:
    shown = ", ".join(names[:most])
    return shown + (f" and {len(names) - most} more" if len(names) > most else "")


def _span(time: np.ndarray) -> str:
    return f"{time[0]:.3f}–{time[-1]:.3f} s" if len(time) else "empty"
