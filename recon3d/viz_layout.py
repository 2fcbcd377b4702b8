"""What the rerun viewer shows of a reconstruction: the world's up axis, the camera, the grouping of
coordinates and markers by limb, and the blueprint (views, tabs, panels).

A *chain* is a run of joints of the kinematic tree without a branch: it starts below the world, a
free flyer or a joint with several children, and it is named after the link at its tip (``left_foot``
for the hip, knee and ankle joints of the full body). A free flyer is a chain of its own, named after
the link it carries. Each chain gets one plot per unit (angles [deg], translations [m], quaternion
components, other), and its markers get one residual plot.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
import rerun as rr
import rerun.blueprint as rrb

WORLD_CHAIN = "world"
UNITS = {"deg": "angles [deg]", "m": "translations [m]", "quaternion": "orientation (quaternion)",
         "other": "coordinates"}
_ELEVATION_DEG, _FLAT_ELEVATION_DEG = 15.0, 55.0
_TALL = 1.3  # an upright subject: one axis's marker extent at least this times the others'
_AXIS_COORDINATES = {
    (0, 1): rr.ViewCoordinates.RIGHT_HAND_X_UP, (0, -1): rr.ViewCoordinates.RIGHT_HAND_X_DOWN,
    (1, 1): rr.ViewCoordinates.RIGHT_HAND_Y_UP, (1, -1): rr.ViewCoordinates.RIGHT_HAND_Y_DOWN,
    (2, 1): rr.ViewCoordinates.RIGHT_HAND_Z_UP, (2, -1): rr.ViewCoordinates.RIGHT_HAND_Z_DOWN,
}


@dataclass(frozen=True)
class Chain:
    """Joints (Pinocchio ids, root to tip) of one unbranched run of the tree, named after its tip link."""

    name: str
    joints: tuple[int, ...]


def _body_of(model: pin.Model, joint: int) -> str:
    """The first BODY frame a joint carries: its URDF child link."""
    bodies = [f.name for f in model.frames if f.parentJoint == joint and f.type == pin.FrameType.BODY]
    return bodies[0] if bodies else model.names[joint]


def limb_chains(model: pin.Model) -> list[Chain]:
    """The model's joints grouped into chains (module doc), in model order of their first joint."""
    children = np.bincount(np.asarray(model.parents[1:], dtype=int), minlength=model.njoints)
    free = [j.shortname() == "JointModelFreeFlyer" for j in model.joints]
    chains: list[list[int]] = []
    index: dict[int, int] = {}
    for j in range(1, model.njoints):
        parent = int(model.parents[j])  # parents come before their children
        if parent == 0 or children[parent] != 1 or free[parent] or free[j]:
            index[j] = len(chains)
            chains.append([j])
        else:
            index[j] = index[parent]
            chains[index[j]].append(j)
    return [Chain(_body_of(model, c[-1]), tuple(c)) for c in chains]


def chain_names(model: pin.Model, chains: Sequence[Chain]) -> list[str]:
    """The chain name of every joint id (``WORLD_CHAIN`` for the universe, id 0)."""
    names = [WORLD_CHAIN] * model.njoints
    for chain in chains:
        for j in chain.joints:
            names[j] = chain.name
    return names


def long_axis(points: np.ndarray) -> int | None:
    """The axis (0/1/2) along which points [m] (k, 3) spread the most, when that spread is at
    least 1.3 times every other axis's; else None."""
    extent = np.ptp(points, axis=0)
    axis = int(np.argmax(extent))
    return axis if extent[axis] >= _TALL * np.delete(extent, axis).max() else None


def up_axis(measured: np.ndarray, body_axes: np.ndarray | None, fixed_root: bool) -> tuple[int, int]:
    """The world's vertical as (axis 0/1/2, sign ±1), from the data.

    A model welded to the world (``fixed_root``) lives in its URDF's frame: z up. Otherwise the
    vertical is the world axis closest to the model's own long axis (its markers' in the neutral
    configuration, pelvis to head for a body) as the fitted root carries it, ``body_axes`` (k, 3)
    in the solved frames, when their mean lies within 45° of one axis; failing that, the axis along
    which the measured markers [m] (n, m, 3) of a frame spread the most (median over frames), if
    1.3 times the others. Z-up labs and Y-up trials both come out upright. It points to the side of
    the world origin where the markers are (the floor at 0). Anything else is z up.
    """
    visible = np.all(np.isfinite(measured), axis=2)
    rows = visible.sum(axis=1) >= 3
    if fixed_root or not rows.any():
        return 2, 1
    points = np.where(visible[rows, :, None], measured[rows], np.nan)
    axis = None
    if body_axes is not None and len(body_axes):
        mean = np.mean(body_axes, axis=0)
        if np.abs(mean).max() >= np.cos(np.radians(45)) * np.linalg.norm(mean) > 0:
            axis = int(np.argmax(np.abs(mean)))
    if axis is None:
        extent = np.median(np.nanmax(points, axis=1) - np.nanmin(points, axis=1), axis=0)
        axis = int(np.argmax(extent))
        if extent[axis] < _TALL * np.delete(extent, axis).max():
            return 2, 1
    return axis, 1 if np.nanmedian(points[:, :, axis]) >= 0 else -1


def view_coordinates(up: tuple[int, int]) -> rr.ViewCoordinates:
    """Right-handed view coordinates with ``up`` (axis, sign) as the vertical."""
    return _AXIS_COORDINATES[up]


def eye(measured: np.ndarray, up: tuple[int, int]) -> rrb.EyeControls3D | None:
    """An orbital camera framed on the subject: looking at the middle of the volume the markers
    [m] (n, m, 3) sweep, from the side of its main horizontal direction (a walk crosses the view),
    15° above (55° for a flat sweep such as a mechanism moving in a horizontal plane), far enough
    for the whole sweep. None when no marker was seen."""
    points = measured[np.all(np.isfinite(measured), axis=2)]
    if len(points) < 3:
        return None
    lo, hi = np.percentile(points, [1, 99], axis=0)
    target = (lo + hi) / 2
    axis, sign = up
    vertical = np.zeros(3)
    vertical[axis] = sign
    flat = points - target
    flat -= np.outer(flat @ vertical, vertical)
    _, _, vt = np.linalg.svd(flat[:: max(1, len(flat) // 5000)], full_matrices=False)
    side = np.cross(vertical, vt[0])  # horizontal, across the main direction
    size = float(np.linalg.norm(hi - lo))
    height = (hi - lo)[axis]
    flat_object = height < 0.5 * np.delete(hi - lo, axis).max()
    elevation = np.radians(_FLAT_ELEVATION_DEG if flat_object else _ELEVATION_DEG)
    distance = max(1.2 * size, 2.0 if not flat_object else 1.5 * size)
    direction = np.cos(elevation) * side + np.sin(elevation) * vertical
    return rrb.EyeControls3D(kind=rrb.Eye3DKind.Orbital, position=target + distance * direction,
                             look_target=target, eye_up=vertical)


@dataclass(frozen=True)
class PlotGroups:
    """Entity-path origins of the plots, each with its view name: coordinates (chain/unit), marker
    residuals (one per chain), and whether there is a loop-closure plot and failed frames."""

    coordinates: tuple[tuple[str, str], ...]
    markers: tuple[tuple[str, str], ...]
    constraints: bool = False
    failures: bool = False


def blueprint(groups: PlotGroups, eye_controls: rrb.EyeControls3D | None) -> rrb.Blueprint:
    """The 3-D view on the left; on the right one tab per coordinate plot above one tab per
    residual plot (marker RMS first, loop closure, failed frames); side panels collapsed."""
    view3d = rrb.Spatial3DView(origin="world", name="reconstruction", eye_controls=eye_controls)
    coordinates = [rrb.TimeSeriesView(origin=origin, name=name) for origin, name in groups.coordinates]
    lower: list[rrb.View] = [rrb.TimeSeriesView(origin="plots/markers/rms_mm",
                                                name="marker RMS [mm]")]
    lower += [rrb.TimeSeriesView(origin=origin, name=name) for origin, name in groups.markers]
    if groups.constraints:
        lower.append(rrb.TimeSeriesView(origin="plots/constraints", name="loop closure [mm]"))
    if groups.failures:
        lower.append(rrb.TextLogView(origin="status", name="failed frames"))
    right = [rrb.Tabs(*coordinates)] if coordinates else []
    return rrb.Blueprint(
        rrb.Horizontal(view3d, rrb.Vertical(*right, rrb.Tabs(*lower)), column_shares=[3, 2]),
        rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="expanded", timeline="time"))
