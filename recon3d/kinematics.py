"""Marker positions, their Jacobian and the constraint residual Φ(q), Φ_q in one Pinocchio pass.

Φ stacks the point loop closures (3 rows each, metres) and the couplings q_joint − f(q_of)
(1 row each, radians or metres); ``n_phi`` is its length. Coordinate tasks are soft residual rows
√w (q − value), given by ``task_rows``.

All points (markers and constraint anchors) are expressed in their parent *joint* frame once, so a
single ``computeJointJacobians`` call gives everything: world positions ``r = R_j s + p_j`` and the
world-frame point Jacobian ``J = S_j ⊙ (J_lin − [r]_× J_ang)`` with respect to the tangent
increment δ of ``pin.integrate(q, δ)`` (``S_j`` masks the columns that do not move joint j).
"""

from __future__ import annotations

import ctypes
from typing import NamedTuple

import numpy as np
import pinocchio as pin

from .markers import MarkerMap
from .model import Skeleton, frame_id

_TRAJECTORY_BLOCK = 1024  # frames per block of marker_trajectory (its transforms: ~3 MB on the full body)

# Joints whose configuration is their tangent coordinate (pin.integrate(q, v) = q + v): the motion
# moves them linearly (the filter's prediction needs no sigma points along them).
VECTOR_JOINTS = frozenset({
    "JointModelRX", "JointModelRY", "JointModelRZ", "JointModelRevoluteUnaligned",
    "JointModelPX", "JointModelPY", "JointModelPZ", "JointModelPrismaticUnaligned",
    "JointModelTranslation",
})


def span(index: np.ndarray, offset: int = 0) -> slice | np.ndarray:
    """``index`` + ``offset`` as a slice when the indices are consecutive (views instead of
    copies), else as an index array."""
    index = np.asarray(index, dtype=int)
    if len(index) and np.array_equal(index, np.arange(index[0], index[0] + len(index))):
        return slice(int(index[0]) + offset, int(index[0]) + offset + len(index))
    return index + offset


def curved_joints(model: pin.Model) -> list[int]:
    """Indices of the joints that ``pin.integrate`` moves nonlinearly (free flyers, spherical and
    unbounded joints, …)."""
    return [j for j, joint in enumerate(model.joints) if j and joint.shortname() not in VECTOR_JOINTS]


def curved_coordinates(model: pin.Model) -> np.ndarray:
    """Tangent indices of the ``curved_joints``: the only coordinates whose prediction needs sigma
    points."""
    return np.array([i for j in curved_joints(model)
                     for i in range(model.joints[j].idx_v, model.joints[j].idx_v + model.joints[j].nv)],
                    dtype=int)


def joint_copies(model: pin.Model, joints: list[int], copies: int) -> pin.Model:
    """A model of ``copies`` copies of the ``joints`` of ``model``, side by side on the universe: its
    configuration is the copies' q of those joints end to end (and its tangent their v), so one
    ``pin.integrate`` / ``pin.difference`` on it applies the joint-wise Lie-group operation to all of
    them at once, with the same arithmetic as on ``model``. For that alone (it has no bodies; its
    ``pin.Data`` is never made)."""
    out = pin.Model()
    for k in range(copies):
        for j in joints:
            out.addJoint(0, model.joints[j], pin.SE3.Identity(), f"{k}:{model.names[j]}")
    return out


class Evaluation(NamedTuple):
    """Kinematics at one configuration.

    Attributes:
        markers: model marker positions [m], world frame, shape (m, 3).
        marker_jacobian: d markers / dδ, shape (m, 3, nv) [m per tangent unit].
        phi: constraint residual Φ(q), shape (n_phi,): loop closures [m] then couplings.
        phi_jacobian: Φ_q, shape (n_phi, nv).
    """

    markers: np.ndarray
    marker_jacobian: np.ndarray
    phi: np.ndarray
    phi_jacobian: np.ndarray


class Kinematics:
    """Point kinematics of a skeleton with a marker map (markers and loop-closure anchors)."""

    def __init__(self, skeleton: Skeleton, marker_map: MarkerMap) -> None:
        marker_map.validate(skeleton.model)
        self.skeleton = skeleton
        self.model = skeleton.model
        self.data = self.model.createData()
        self.marker_map = marker_map
        frames = [m.frame for m in marker_map.markers]
        points = [m.position for m in marker_map.markers]
        for c in marker_map.constraints:
            frames += [c.frame_a, c.frame_b]
            points += [c.point_a, c.point_b]
        joints, local = [], []
        for frame, point in zip(frames, points, strict=True):
            f = self.model.frames[frame_id(self.model, frame)]
            joints.append(int(f.parentJoint))
            local.append(f.placement.act(np.asarray(point, dtype=float)))
        self.n_markers = len(marker_map.markers)
        self.n_constraints = len(marker_map.constraints)
        # every joint from the first to the last that carries a point: their rows of the placement
        # table are then a slice (a view, no copy); joints without points get zero columns below
        self._joints = list(range(min(joints), max(joints) + 1)) if joints else []
        self._slot = np.array([self._joints.index(j) for j in joints], dtype=int)
        self._local = np.array(local).reshape(-1, 3)
        self._support = np.zeros((len(joints), self.model.nv))
        for k, j in enumerate(joints):
            while j > 0:
                jm = self.model.joints[j]
                self._support[k, jm.idx_v : jm.idx_v + jm.nv] = 1.0
                j = self.model.parents[j]
        self._support3 = self._support[:, None, :]
        # References into data.oMi: they stay valid and current after each kinematics update.
        self._placements = [self.data.oMi[j] for j in self._joints]
        self._placement_rows = _placement_table(self.model, self.data)
        self._joint_index = slice(self._joints[0], self._joints[-1] + 1) if joints else slice(0, 0)
        # Row k holds [s_k, 1] in the four columns of its joint's slot: the points are
        # _homogeneous_local @ [M_1 M_2 …][:3].T, one product for all of them.
        self._homogeneous_local = np.zeros((len(joints), 4 * len(self._joints)))
        for k, (slot, s) in enumerate(zip(self._slot, self._local, strict=True)):
            self._homogeneous_local[k, 4 * slot : 4 * slot + 4] = (*s, 1.0)
        # Point Jacobian = [I | −[r]_×] · J (world-frame spatial Jacobian J, 6 × nv): the left
        # factor of every point, stacked (3p, 6); its right half is rewritten at each evaluation.
        self._lever = np.zeros((len(joints), 3, 6))
        self._lever[:, :, :3] = np.eye(3)
        # −[r]_× as a linear map of r: (r @ _NEG_SKEW).reshape(3, 3) == −skew(r).
        self._neg_skew = -np.stack([pin.skew(e).ravel() for e in np.eye(3)])
        self._no_phi, self._no_phi_jacobian = np.zeros(0), np.zeros((0, self.model.nv))
        self.marker_joints = np.array(joints[: self.n_markers], dtype=int)
        self.marker_local = self._local[: self.n_markers]
        # The markers' rows of it, transposed and contiguous (the right operand of a product
        # with many configurations' placements, ``marker_positions_many``).
        self._marker_local_columns = np.ascontiguousarray(self._homogeneous_local[: self.n_markers].T)
        # tangent indices of the curved joints; tangent and configuration indices of the others
        self.curved_v = curved_coordinates(self.model)
        self.curved_q = np.array([self.model.joints[j].idx_q + i for j in curved_joints(self.model)
                                  for i in range(self.model.joints[j].nq)], dtype=int)
        self._copies: dict[tuple[int, bool], pin.Model] = {}  # ``copies``, made once each
        self._init_couplings_and_tasks(marker_map)

    def _init_couplings_and_tasks(self, marker_map: MarkerMap) -> None:
        names = list(self.model.names)

        def index(joint: str) -> tuple[int, int]:
            jm = self.model.joints[names.index(joint)]
            return int(jm.idx_q), int(jm.idx_v)

        self.n_couplings = len(marker_map.couplings)
        self._couplings = [(*index(c.joint), *index(c.of), c.function) for c in marker_map.couplings]
        self.n_phi = 3 * self.n_constraints + self.n_couplings
        tasks = [t for t in marker_map.coordinates if t.weight > 0]
        self.n_tasks = len(tasks)
        self._task_q = np.array([index(t.joint)[0] for t in tasks], dtype=int)
        self.task_v = np.array([index(t.joint)[1] for t in tasks], dtype=int)
        self._task_value = np.array([t.value for t in tasks], dtype=float)
        self._task_sqrt_w = np.sqrt(np.array([t.weight for t in tasks], dtype=float))
        self._task_jacobian = np.zeros((self.n_tasks, self.model.nv))
        for k, t in enumerate(tasks):
            self._task_jacobian[k, index(t.joint)[1]] = self._task_sqrt_w[k]

    @property
    def nq(self) -> int:
        """Size of the configuration vector."""
        return self.model.nq

    @property
    def nv(self) -> int:
        """Size of the tangent vector."""
        return self.model.nv

    def _points(self) -> np.ndarray:
        if self._placement_rows is not None:
            # Rows 4i … 4i+3: the rotation's columns, then the translation, of joint slot i.
            T = self._placement_rows[self._joint_index].reshape(-1, 3)
            return self._homogeneous_local @ T
        T = np.concatenate([M.homogeneous for M in self._placements], axis=1)
        return self._homogeneous_local @ T[:3].T

    def points(self, q: np.ndarray) -> np.ndarray:
        """World positions [m] of markers then constraint anchors at ``q``, shape (m + 2c, 3)."""
        pin.forwardKinematics(self.model, self.data, q)
        return self._points()

    def marker_positions(self, q: np.ndarray) -> np.ndarray:
        """Model marker positions [m], world frame, shape (m, 3)."""
        return self.points(q)[: self.n_markers]

    def marker_positions_many(self, Q: np.ndarray) -> np.ndarray:
        """Model marker positions [m] at each configuration of ``Q`` (k, nq), shape (k, m, 3) (a
        view of a (k, 3, m) array): one forward-kinematics call per configuration, the point
        transforms batched."""
        m, model, data, fk = self.n_markers, self.model, self.data, pin.forwardKinematics
        if self._placement_rows is not None:
            placements = self._placement_rows[self._joint_index]
            T = np.empty((len(Q),) + placements.shape)  # every configuration's placements
            for k, q in enumerate(Q):
                fk(model, data, q)
                T[k] = placements
            # rows (configuration, coordinate c), columns (joint slot, rotation column or
            # translation a): one matrix product for all configurations, (k · 3, m) seen as (k, m, 3)
            X = T.reshape(len(Q), -1, 3).transpose(0, 2, 1).reshape(3 * len(Q), -1)
            return (X @ self._marker_local_columns).reshape(len(Q), 3, m).transpose(0, 2, 1)
        T = np.empty((len(Q), len(self._joints), 4, 4))
        for k, q in enumerate(Q):
            pin.forwardKinematics(self.model, self.data, q)
            T[k] = [M.homogeneous for M in self._placements]
        T = T[:, self._slot[:m]]
        return (T[..., :3, :3] @ self.marker_local[:, :, None])[..., 0] + T[..., :3, 3]

    def marker_trajectory(self, Q: np.ndarray) -> np.ndarray:
        """Model marker positions [m] along a trajectory ``Q`` (n, nq); NaN rows give NaN, (n, m, 3).
        Computed in blocks of ``_TRAJECTORY_BLOCK`` frames, so the transforms of a long trial never
        all sit in memory at once."""
        out = np.full((len(Q), self.n_markers, 3), np.nan)
        solved = np.flatnonzero(np.isfinite(Q).all(axis=1))
        for start in range(0, len(solved), _TRAJECTORY_BLOCK):
            rows = solved[start : start + _TRAJECTORY_BLOCK]
            out[rows] = self.marker_positions_many(Q[rows])
        return out

    def constraint_residual(self, q: np.ndarray) -> np.ndarray:
        """Φ(q): p_a − p_b [m] for every loop closure, then q_joint − f(q_of) per coupling, (n_phi,)."""
        anchors = self.points(q)[self.n_markers :]
        return np.concatenate([(anchors[0::2] - anchors[1::2]).ravel(), self._coupling_rows(q)[0]])

    def _coupling_rows(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Coupling residuals q_joint − f(q_of) and their Jacobian rows (c, nv)."""
        phi = np.empty(self.n_couplings)
        jac = np.zeros((self.n_couplings, self.nv))
        for k, (iq, iv, oq, ov, f) in enumerate(self._couplings):
            phi[k] = q[iq] - f.value(q[oq])
            jac[k, iv] = 1.0
            jac[k, ov] -= f.derivative(q[oq])
        return phi, jac

    @property
    def task_targets(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Coordinate tasks as measurements: q indices, values [rad or m] and weights (t,)."""
        return self._task_q, self._task_value, self._task_sqrt_w**2

    def task_rows(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Coordinate-task residuals √w (q − value) (t,) and their constant Jacobian (t, nv)."""
        return self._task_sqrt_w * (q[self._task_q] - self._task_value), self._task_jacobian

    def evaluate(self, q: np.ndarray) -> Evaluation:
        """Positions, Jacobians and Φ, Φ_q at ``q`` (one ``computeJointJacobians`` call)."""
        pin.computeJointJacobians(self.model, self.data, q)
        r = self._points()
        self._lever[:, :, 3:] = (r @ self._neg_skew).reshape(-1, 3, 3)
        jac = (self._lever.reshape(-1, 6) @ self.data.J).reshape(-1, 3, self.nv)
        jac *= self._support3
        m = self.n_markers
        if not self.n_phi:
            return Evaluation(r, jac, self._no_phi, self._no_phi_jacobian)
        phi = (r[m::2] - r[m + 1 :: 2]).ravel()
        phi_jac = (jac[m::2] - jac[m + 1 :: 2]).reshape(-1, self.nv)
        if self.n_couplings:
            c_phi, c_jac = self._coupling_rows(q)
            phi, phi_jac = np.concatenate([phi, c_phi]), np.vstack([phi_jac, c_jac])
        return Evaluation(r[:m], jac[:m], phi, phi_jac)

    def marker_positions_at(self, q: np.ndarray, steps: np.ndarray) -> np.ndarray:
        """Model marker positions [m] at ``pin.integrate(q, δ)`` for every row δ of ``steps``
        (p, nv), shape (p, m, 3): one ``pin.integrate`` for all of them (on ``joint_copies`` of the
        model), one forward-kinematics call per configuration (``marker_positions_many``)."""
        p = len(steps)
        start = np.empty((p, self.model.nq))
        start[:] = q
        return self.marker_positions_many(
            pin.integrate(self.copies(p), start.ravel(), steps.ravel()).reshape(p, -1))

    def copies(self, count: int, curved: bool = False) -> pin.Model:
        """``joint_copies`` of the model's joints (``curved``: of its ``curved_joints`` alone, whose
        configuration indices are ``curved_q``), ``count`` times; made once per count."""
        key = (count, curved)
        if key not in self._copies:
            joints = curved_joints(self.model) if curved else list(range(1, self.model.njoints))
            self._copies[key] = joint_copies(self.model, joints, count)
        return self._copies[key]


def _placement_table(model: pin.Model, data: pin.Data) -> np.ndarray | None:
    """A (njoints, 12) array viewing the memory of ``data.oMi``: per joint, its rotation (column
    major) then its translation, current after every kinematics update without a Python call per
    joint. Pinocchio stores the placements contiguously (96 bytes each); the view is used only
    when that layout is verified here, else None (the placements are then read one by one)."""
    oMi = data.oMi
    first = oMi[0].rotation.__array_interface__["data"][0]
    n = model.njoints
    for j in range(n):
        rotation, translation = oMi[j].rotation, oMi[j].translation
        if (
            rotation.__array_interface__["data"][0] != first + 96 * j
            or translation.__array_interface__["data"][0] != first + 96 * j + 72
            or rotation.strides != (8, 24)
            or translation.strides != (8,)
        ):
            return None
    table = np.ctypeslib.as_array((ctypes.c_double * (12 * n)).from_address(first)).reshape(n, 12)
    q = pin.randomConfiguration(model, -np.ones(model.nq), np.ones(model.nq))
    pin.forwardKinematics(model, data, q)
    expected = np.array([np.r_[M.rotation.ravel(order="F"), M.translation] for M in oMi])
    return table if np.array_equal(table, expected) else None
