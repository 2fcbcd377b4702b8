"""Synthetic trials with known truth: a model and a joint motion → markers + noise + gaps.

Used by the tests, the benchmarks, the demos and ``recon3d simulate``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, replace

import numpy as np
import pinocchio as pin

from .exceptions import Recon3dError
from .kinematics import Kinematics
from .limits import JointLimits
from .model import Skeleton, frame_id
from .trial import Trial


@dataclass(frozen=True)
class SyntheticTrial:
    """A simulated trial and the configurations that made it (``truth`` (n, nq))."""

    trial: Trial
    truth: np.ndarray
    noise_m: float


def walking_motion(
    skeleton: Skeleton,
    seconds: float,
    rate: float,
    *,
    speed: float = 1.2,
    turn_radius: float = 2.0,
    cadence_hz: float = 0.9,
    seed: int = 0,
) -> np.ndarray:
    """A walking-like trajectory (n, nq): the root walks a circle (so its yaw passes through ±π many
    times), bobs and sways; the joints oscillate at the gait frequency. Joints named like those of a
    gait model (hip, knee, ankle, shoulder, elbow, spine…, see ``_GAIT``) follow typical walking
    ranges, left and right half a cycle apart and the arms against the legs; any other limited
    1-dof joint swings around the middle of its range with a seeded phase. Every joint stays inside
    its limits. Returns configurations on the model's manifold."""
    model = skeleton.model
    n = max(int(round(seconds * rate)), 1)
    t = np.arange(n) / rate
    w = 2 * np.pi * cadence_hz
    rng = np.random.default_rng(seed)
    Q = np.tile(pin.neutral(model), (n, 1))
    limits = JointLimits.from_model(model)
    q_index = np.arange(model.nq)[limits.q_index]
    for name, i, lo, hi in zip(limits.names, q_index, limits.lower, limits.upper, strict=True):
        mean, amplitude, phase = _gait_swing(name, lo, hi, rng)
        harmonic = rng.uniform(0.0, 0.3)
        wave = (np.sin(w * t + phase) + harmonic * np.sin(2 * w * t + 2 * phase)) / (1 + harmonic)
        Q[:, i] = mean + amplitude * wave
    if skeleton.root == "free":
        upright, height = _standing(skeleton)
        heading = speed * t / turn_radius
        yaw = heading + np.pi / 2
        Q[:, 0] = turn_radius * np.cos(heading)
        Q[:, 1] = turn_radius * np.sin(heading)
        Q[:, 2] = height + 0.02 * np.sin(2 * w * t)
        roll = 0.05 * np.sin(w * t)
        pitch = 0.04 * np.sin(2 * w * t + 0.5)
        for k in range(n):
            R = pin.rpy.rpyToMatrix(roll[k], pitch[k], yaw[k]) @ upright
            Q[k, 3:7] = pin.Quaternion(R).coeffs()
    return Q


# Walking ranges by joint-name pattern (lower case): mean [deg], amplitude [deg], phase [cycles].
_GAIT = (
    (r"hip.*(flex|_z$)", 10.0, 20.0, 0.0),
    (r"hip.*(add|_x$)", 0.0, 5.0, 0.25),
    (r"hip.*(rot|_y$)", 0.0, 5.0, 0.0),
    (r"knee", 30.0, 27.0, -0.3),
    (r"ankle.*(_z$|angle)", 0.0, 12.0, 0.1),
    (r"ankle.*_x$|subtalar", 0.0, 5.0, 0.0),
    (r"shoulder.*_z$", 0.0, 15.0, 0.5),
    (r"shoulder", 5.0, 3.0, 0.0),
    (r"elbow.*_z$", 30.0, 10.0, 0.5),
    (r"elbow", 20.0, 3.0, 0.0),
    (r"lumbar|thoracic|cervical|clavicle|wrist|neck|back", 0.0, 3.0, 0.0),
)


def close_loops(kin: Kinematics, Q: np.ndarray) -> np.ndarray:
    """The configurations ``Q`` (n, nq) moved onto the model's loop closures and couplings Φ = 0
    (Newton steps with the minimum-norm update from each, ``LoopManifold.project``); ``Q`` itself
    without constraints.

    Raises:
        Recon3dError: a frame where the constraints do not close.
    """
    if kin.n_phi == 0:
        return Q
    from .manifold import LoopManifold, loop_dimension

    space = LoopManifold(kin, loop_dimension(kin, Q[0]))
    out = np.empty_like(Q)
    for k, q in enumerate(Q):
        out[k], ev = space.project(q)
        if not space.closes(ev):
            raise Recon3dError(f"the motion cannot be closed onto the model's loops at frame {k} "
                               f"(|Φ| {np.max(np.abs(ev.phi)):.2g}); build one in Python that "
                               "moves along them (as synthetic.crank_slider_motion does)")
    return out


def _gait_swing(name: str, lo: float, hi: float, rng: np.random.Generator) -> tuple[float, float, float]:
    """Mean [rad], amplitude [rad] and phase [rad] of one joint's swing, kept inside [lo, hi]."""
    low = name.lower()
    side = np.pi if "left" in low or low.endswith("_l") else 0.0
    for pattern, mean, amplitude, cycles in _GAIT:
        if re.search(pattern, low):
            mean, amplitude, phase = np.radians(mean), np.radians(amplitude), 2 * np.pi * cycles + side
            break
    else:
        mean, amplitude, phase = 0.0, 0.45, rng.uniform(0, 2 * np.pi)
    amplitude = min(amplitude, 0.25 * (hi - lo))
    margin = amplitude + 0.05 * (hi - lo)
    return float(np.clip(mean, lo + margin, hi - margin)), amplitude, phase


def _standing(skeleton: Skeleton) -> tuple[np.ndarray, float]:
    """Rotation that turns the model's long axis (y or z, from the frames' extent at the neutral
    pose) to the world's z (up), and the root height [m] that puts the lowest frame 5 cm above
    the floor."""
    model = skeleton.model
    data = model.createData()
    pin.framesForwardKinematics(model, data, pin.neutral(model))
    points = np.array([f.translation for f in data.oMf])
    axis = int(np.argmax(np.ptp(points, axis=0)))
    upright = pin.rpy.rpyToMatrix(np.pi / 2, 0.0, 0.0) if axis == 1 else np.eye(3)
    return upright, float(0.05 - (points @ upright.T)[:, 2].min())


def simulate(
    kin: Kinematics,
    truth: np.ndarray,
    rate: float,
    *,
    noise_m: float = 0.0,
    gaps: bool = False,
    dropout: float = 0.0,
    placement_error_m: float = 0.0,
    seed: int = 0,
) -> SyntheticTrial:
    """Markers of ``kin`` along ``truth`` plus isotropic Gaussian noise ``noise_m`` [m].

    Args:
        kin: kinematics with the marker map to simulate.
        truth: configurations (n, nq).
        rate: sampling rate [Hz].
        noise_m: standard deviation of the noise on every coordinate [m].
        gaps: remove marker 1 for 0.6 s in the middle of the trial (an occlusion).
        dropout: probability that a marker is missing in a frame (random drop-outs).
        placement_error_m: each marker is displaced once, in its segment, by a random vector of this
            norm [m] (skin-placement error): the model's map no longer matches the data exactly.
        seed: random seed.
    """
    rng = np.random.default_rng(seed)
    n = len(truth)
    local = kin.marker_local.copy()
    if placement_error_m > 0:
        d = rng.standard_normal(local.shape)
        d *= placement_error_m / np.linalg.norm(d, axis=1, keepdims=True)
        kin = _displaced(kin, d)
    pos = kin.marker_trajectory(truth)
    pos += noise_m * rng.standard_normal(pos.shape)
    if gaps and n > 2:
        length = min(int(round(0.6 * rate)), n // 2)
        start = n // 2 - length // 2
        pos[start : start + length, min(1, kin.n_markers - 1)] = np.nan
    if dropout > 0:
        drop = rng.random(pos.shape[:2]) < dropout
        pos[drop] = np.nan
    trial = Trial(tuple(kin.marker_map.names), np.arange(n) / rate, pos, source="synthetic")
    return SyntheticTrial(trial, truth, noise_m)


def _displaced(kin: Kinematics, offsets_joint_frame: np.ndarray) -> Kinematics:
    """A copy of ``kin`` whose markers sit ``offsets`` [m] (parent-joint frame) away from the map."""
    from .markers import MarkerSpec

    specs = []
    for spec, d in zip(kin.marker_map.markers, offsets_joint_frame, strict=True):
        frame = kin.model.frames[frame_id(kin.model, spec.frame)]
        specs.append(
            MarkerSpec(spec.name, spec.frame, spec.position + frame.placement.rotation.T @ d, spec.weight)
        )
    return Kinematics(kin.skeleton, replace(kin.marker_map, markers=tuple(specs), source="displaced"))


def crank_slider_motion(
    kin: Kinematics,
    seconds: float,
    rate: float,
    *,
    turns_per_second: float = 1.0,
    phase: float = 0.0,
) -> np.ndarray:
    """The crank-slider of ``models/crank_slider.urdf`` driven by its crank angle
    φ₂(t) = ``phase`` + 2π ``turns_per_second`` t [rad], configurations (n, nq).

    The coupler angle and the slider position solve the map's first loop closure Φ(q) = 0 in closed
    form, on the branch where the coupler end lies right of the crank tip. The lengths come from the
    model and the map (all in the x-y plane, joint placements unrotated): crank tip = origin of
    ``coupler_angle`` in the crank frame, coupler end = the constraint's ``point_a``, slider pin =
    ``point_b`` on the ``slider_position`` axis (world x) [m].

    Raises:
        Recon3dError: the coupler cannot reach the slider line at some crank angle.
    """
    model = kin.model
    crank, coupler, slider = (
        model.getJointId(name) for name in ("crank_angle", "coupler_angle", "slider_position")
    )
    closure = kin.marker_map.constraints[0]

    def in_joint_frame(frame: str, point: np.ndarray) -> np.ndarray:
        return model.frames[frame_id(model, frame)].placement.act(point)

    pivot = model.jointPlacements[crank].translation
    tip = model.jointPlacements[coupler].translation
    end = in_joint_frame(closure.frame_a, closure.point_a)
    pin_at_zero = model.jointPlacements[slider].translation + in_joint_frame(closure.frame_b, closure.point_b)
    t = np.arange(max(int(round(seconds * rate)), 1)) / rate
    phi2 = phase + 2 * np.pi * turns_per_second * t
    tip_x = pivot[0] + tip[0] * np.cos(phi2) - tip[1] * np.sin(phi2)
    tip_y = pivot[1] + tip[0] * np.sin(phi2) + tip[1] * np.cos(phi2)
    length, offset = np.hypot(end[0], end[1]), np.arctan2(end[1], end[0])
    reach = (pin_at_zero[1] - tip_y) / length
    if np.any(np.abs(reach) > 1):
        raise Recon3dError(
            f"{kin.marker_map.source}: the coupler ({length:g} m) cannot reach the "
            "slider line at every crank angle"
        )
    phi3 = np.arcsin(reach) - offset
    Q = np.tile(pin.neutral(model), (len(t), 1))
    Q[:, model.idx_qs[crank] : model.idx_qs[crank] + 2] = np.c_[np.cos(phi2), np.sin(phi2)]
    Q[:, model.idx_qs[coupler] : model.idx_qs[coupler] + 2] = np.c_[np.cos(phi3 - phi2), np.sin(phi3 - phi2)]
    Q[:, model.idx_qs[slider]] = tip_x + length * np.cos(phi3 + offset) - pin_at_zero[0]
    return Q


def closest_markers(kin: Kinematics, q: np.ndarray, different_segments: bool = False) -> tuple[int, int]:
    """The two markers (map indices) closest to each other at ``q``: the likeliest label swap
    (with ``different_segments``, among pairs on different links)."""
    x = kin.marker_positions(q)
    d = np.linalg.norm(x[:, None] - x[None], axis=2)
    d[np.diag_indices_from(d)] = np.inf
    if different_segments:
        d[kin.marker_joints[:, None] == kin.marker_joints[None]] = np.inf
    i, j = np.unravel_index(int(np.argmin(d)), d.shape)
    return int(min(i, j)), int(max(i, j))


def swap_labels(positions: np.ndarray, i: int, j: int, frames: slice) -> np.ndarray:
    """Exchange markers i and j over ``frames`` in place; returns the faulty samples (n, m) bool."""
    positions[frames, [i, j]] = positions[frames, [j, i]]
    faulty = np.zeros(positions.shape[:2], dtype=bool)
    faulty[frames, [i, j]] = True
    return faulty & np.isfinite(positions).all(axis=2)


def add_spikes(
    positions: np.ndarray, fraction: float, low: float, high: float, rng: np.random.Generator
) -> np.ndarray:
    """Move a ``fraction`` of the samples, each for one frame, by a random direction times a length
    uniform in [``low``, ``high``] [m], in place; returns the faulty samples (n, m) bool."""
    faulty = (rng.random(positions.shape[:2]) < fraction) & np.isfinite(positions).all(axis=2)
    k = int(faulty.sum())
    direction = rng.standard_normal((k, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    positions[faulty] += direction * rng.uniform(low, high, (k, 1))
    return faulty


def add_ghost(positions: np.ndarray, marker: int, frames: slice, distance: float,
              rng: np.random.Generator) -> np.ndarray:
    """Replace a marker over ``frames`` by a point ``distance`` [m] away in a fixed random direction
    (a reflection taking its label), in place; returns the faulty samples (n, m) bool."""
    direction = rng.standard_normal(3)
    positions[frames, marker] += distance * direction / np.linalg.norm(direction)
    faulty = np.zeros(positions.shape[:2], dtype=bool)
    faulty[frames, marker] = True
    return faulty & np.isfinite(positions).all(axis=2)
