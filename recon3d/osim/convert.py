"""An OpenSim model as a tree of 1-dof URDF joints, coupling constraints and a coordinate table.

Each OpenSim joint X_FM = (R(a1, θ1) R(a2, θ2) R(a3, θ3), Σ tᵢ bᵢ) (body-fixed rotations about the
axes aᵢ, translations along bᵢ in the parent frame F) becomes, from the parent body: a fixed
placement (the parent offset frame), the translation joints, the rotation joints in order, then the
child body placed by the inverse of its offset frame. An axis whose function is the identity of an
unlocked coordinate is that coordinate's own joint (named like it); any other axis driven by a
coordinate is its own joint ``<joint>_<axis>`` tied to the coordinate by a ``coupling``
constraint; an axis without coordinate (or of a locked one) is a fixed placement. A 6-dof
ground–pelvis joint becomes the free-flyer root.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from .xml import GROUND, Axis, Joint, OsimError, OsimModel

UNLIMITED = 1e11  # limits of coupled joints: wider than any range recon3d treats as a limit


@dataclass
class UrdfJoint:
    name: str
    type: str  # revolute, prismatic, fixed
    parent: str
    child: str
    origin: pin.SE3
    axis: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    limits: tuple[float, float] = (-UNLIMITED, UNLIMITED)


@dataclass
class UrdfLink:
    name: str
    mass: float = 0.0
    com: np.ndarray = field(default_factory=lambda: np.zeros(3))
    inertia: np.ndarray = field(default_factory=lambda: np.zeros(6))
    meshes: list[tuple[str, np.ndarray]] = field(default_factory=list)


@dataclass
class Converted:
    """The conversion: URDF links and joints in tree order, couplings, and the coordinate table."""

    root: str  # "free" or "fixed"
    root_link: str
    links: list[UrdfLink]
    joints: list[UrdfJoint]
    couplings: list[dict]
    coordinates: list[dict]
    joint_report: dict[str, dict]
    root_joint: dict | None
    notes: list[str]


def _axis_transform(axis: Axis, value: float) -> pin.SE3:
    if axis.kind == "rotation":
        return pin.SE3(pin.AngleAxis(value, axis.axis).matrix(), np.zeros(3))
    return pin.SE3(np.eye(3), axis.axis * value)


def _is_free(joint: Joint) -> bool:
    """A joint with three identity translations and three identity orthonormal rotations."""
    coords = {c.name: c for c in joint.coordinates}
    used = []
    for axis in joint.axes:
        if len(axis.coordinates) != 1 or not axis.function.is_identity():
            return False
        c = coords.get(axis.coordinates[0])
        if c is None or c.locked:
            return False
        used.append(c.name)
    rot = np.array([a.axis for a in joint.axes if a.kind == "rotation"])
    trans = np.array([a.axis for a in joint.axes if a.kind == "translation"])
    return (
        len(set(used)) == 6
        and rot.shape == (3, 3)
        and trans.shape == (3, 3)
        and np.allclose(rot @ rot.T, np.eye(3), atol=1e-12)
        and abs(np.linalg.det(trans)) > 1e-9
    )


def _motion(joint: Joint, coordinate: str) -> str:
    """OpenSim's motion type of a coordinate: that of the first axis (rotation1 … translation3)
    it drives."""
    driven = [a.kind for a in joint.axes if coordinate in a.coordinates]
    return "translational" if driven and "rotation" not in driven else "rotational"


def _se3_list(M: pin.SE3) -> list[list[float]]:
    return M.homogeneous.tolist()


def convert(model: OsimModel) -> Converted:
    """Convert ``model``'s joints (see the module docstring); default values clipped to range."""
    coords = {c.name: (c, j) for j in model.joints for c in j.coordinates}
    default = {n: float(np.clip(c.default, *c.range)) for n, (c, _) in coords.items()}
    locked = {n for n, (c, _) in coords.items() if c.locked}
    children: dict[str, list[Joint]] = {}
    for j in model.joints:
        children.setdefault(j.parent, []).append(j)
    seen_child = [j.child for j in model.joints]
    duplicates = sorted({b for b in seen_child if seen_child.count(b) > 1})
    if duplicates:
        raise OsimError(
            f"body {duplicates[0]} is the child of more than one joint (closed loops "
            "of joints are not supported; use a constraint)"
        )
    ground_joints = children.get(GROUND, [])
    if not ground_joints:
        raise OsimError("no joint connects the model to the ground")
    notes: list[str] = []
    root_joint = None
    if len(ground_joints) == 1 and _is_free(ground_joints[0]):
        gj = ground_joints[0]
        root, root_link = "free", gj.child
        rot = [a for a in gj.axes if a.kind == "rotation"]
        trans = [a for a in gj.axes if a.kind == "translation"]
        root_joint = {
            "name": gj.name,
            "parent_offset": _se3_list(gj.parent_offset),
            "child_offset": _se3_list(gj.child_offset),
            "rotations": [{"coordinate": a.coordinates[0], "axis": a.axis.tolist()} for a in rot],
            "translations": [{"coordinate": a.coordinates[0], "axis": a.axis.tolist()} for a in trans],
        }
    else:
        root, root_link = "fixed", GROUND
    links: dict[str, UrdfLink] = {}
    order: list[str] = []

    def add_link(link: UrdfLink) -> None:
        links[link.name] = link
        order.append(link.name)

    for name, body in model.bodies.items():
        links[name] = UrdfLink(name, body.mass, body.com, body.inertia, list(body.meshes))
    if root == "fixed":
        add_link(UrdfLink(GROUND))
    else:
        order.append(root_link)
    joints: list[UrdfJoint] = []
    couplings: list[dict] = []
    report: dict[str, dict] = {}
    owner: dict[str, str] = {}  # coordinate → its URDF joint

    def convert_joint(j: Joint) -> None:
        parent_link = j.parent
        # Identity axes of unlocked coordinates, first come first served, own their coordinate.
        own = {}
        for axis in j.axes:
            if (
                len(axis.coordinates) == 1
                and axis.function.is_identity()
                and axis.coordinates[0] not in locked
                and axis.coordinates[0] not in owner
                and axis.coordinates[0] not in own.values()
            ):
                own[axis.name] = axis.coordinates[0]
        pending = j.parent_offset
        made: list[str] = []
        joint_couplings = []
        for axis in j.axes:
            if len(axis.coordinates) > 1:
                raise OsimError(
                    f"joint {j.name} {axis.name}: functions of several coordinates "
                    f"({', '.join(axis.coordinates)}) are not supported"
                )
            coordinate = axis.coordinates[0] if axis.coordinates else None
            if coordinate is not None and coordinate not in coords:
                raise OsimError(f"joint {j.name} {axis.name}: unknown coordinate {coordinate!r}")
            if coordinate is None or coordinate in locked:
                x = default[coordinate] if coordinate is not None else 0.0
                value = axis.function.value(x)
                if value != 0.0:
                    pending = pending * _axis_transform(axis, value)
                continue
            if axis.name in own:
                name = coordinate
                c = coords[coordinate][0]
                limits = c.range
            else:
                name = f"{j.name}_{axis.name}"
                limits = (-UNLIMITED, UNLIMITED)
                joint_couplings.append(
                    {"type": "coupling", "joint": name, "of": coordinate, "function": axis.function.data()}
                )
            link = f"{name}_link"
            add_link(UrdfLink(link))
            kind = "revolute" if axis.kind == "rotation" else "prismatic"
            joints.append(UrdfJoint(name, kind, parent_link, link, pending, axis.axis.copy(), limits))
            if axis.name in own:
                owner[coordinate] = name
            made.append(name)
            parent_link, pending = link, pin.SE3.Identity()
        joints.append(
            UrdfJoint(
                f"{j.name}_offset" if made else j.name,
                "fixed",
                parent_link,
                j.child,
                pending * j.child_offset.inverse(),
            )
        )
        order.append(j.child)
        couplings.extend(joint_couplings)
        report[j.name] = {
            "type": j.type,
            "parent": j.parent,
            "child": j.child,
            "urdf_joints": made,
            "couplings": [c["joint"] for c in joint_couplings],
            "locked": [c.name for c in j.coordinates if c.locked],
            "approximation_error_mm": 0.0,
        }

    stack = [root_link]
    while stack:
        body = stack.pop(0)
        for j in children.get(body, []):
            convert_joint(j)
            stack.append(j.child)
    if root == "free":
        gj = ground_joints[0]
        for c in gj.coordinates:
            owner[c.name] = "root_joint"
        report[gj.name] = {
            "type": gj.type,
            "parent": GROUND,
            "child": gj.child,
            "urdf_joints": ["root_joint"],
            "couplings": [],
            "locked": [],
            "approximation_error_mm": 0.0,
        }
    unreached = [b for b in model.bodies if b not in order]
    if unreached:
        notes.append(f"bodies not connected to the ground, left out: {', '.join(unreached)}")
    # Coordinates that no identity axis moves still need a value: a leaf joint holds it.
    for n, (c, j) in coords.items():
        if n in owner or n in locked:
            continue
        kind = "revolute" if _motion(j, n) == "rotational" else "prismatic"
        link = f"{n}_coordinate"
        add_link(UrdfLink(link))
        parent = j.parent if j.parent in order else root_link
        joints.append(
            UrdfJoint(n, kind, parent, link, pin.SE3.Identity(), np.array([0.0, 0.0, 1.0]), c.range)
        )
        owner[n] = n
        notes.append(f"coordinate {n} moves no axis directly: a leaf joint {n} holds its value")
    for cc in model.couplers:
        if len(cc.independent) != 1:
            raise OsimError(f"constraint {cc.name}: couplers of several coordinates are not supported")
        dep, ind = cc.dependent, cc.independent[0]
        for n in (dep, ind):
            if n not in coords:
                raise OsimError(f"constraint {cc.name}: unknown coordinate {n!r}")
        if dep in locked or ind in locked or owner.get(dep) == "root_joint":
            notes.append(f"constraint {cc.name} left out (a locked or root coordinate)")
            continue
        couplings.append(
            {"type": "coupling", "joint": owner[dep], "of": owner[ind], "function": cc.function.data()}
        )
    for cp in couplings:
        if owner.get(cp["of"], cp["of"]) == "root_joint":
            raise OsimError(f"{cp['joint']}: couplings to a free-flyer coordinate are not supported")
        cp["of"] = owner.get(cp["of"], cp["of"])
    coordinate_table = []
    for j in model.joints:
        for c in j.coordinates:
            motion = _motion(j, c.name)
            coordinate_table.append(
                {
                    "name": c.name,
                    "joint": j.name,
                    "urdf_joint": None if c.locked else owner.get(c.name),
                    "motion": motion,
                    "default": default[c.name],
                    "range": list(c.range),
                    "locked": c.locked,
                    "clamped": c.clamped,
                }
            )
    ordered_links = [links[n] for n in order]
    return Converted(
        root, root_link, ordered_links, joints, couplings, coordinate_table, report, root_joint, notes
    )
