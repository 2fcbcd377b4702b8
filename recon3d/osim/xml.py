"""Read an OpenSim model (.osim, 4.x and 3.x formats), a MarkerSet file and an IK setup, as XML.

Lengths are metres, angles radians. Frames: a joint's ``parent_offset`` is its parent frame F
expressed in the parent body, ``child_offset`` its child frame M expressed in the child body.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pinocchio as pin

from ..exceptions import Recon3dError
from . import functions as fn

GROUND = "ground"
_FUNCTION_TAGS = {
    "Constant": "constant",
    "LinearFunction": "linear",
    "PolynomialFunction": "polynomial",
    "SimmSpline": "spline",
    "NaturalCubicSpline": "natural_cubic_spline",
    "PiecewiseLinearFunction": "piecewise_linear",
    "Sine": "sine",
    "MultiplierFunction": "multiplier",
}
# Joint types other than CustomJoint as (kind, unit axis, index of the coordinate) in the order
# OpenSim's mobilizers apply them: translations in F, then body-fixed rotations.
_X, _Y, _Z = (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)
_STANDARD_JOINTS: dict[str, tuple[tuple[str, tuple[float, float, float], int], ...]] = {
    "WeldJoint": (),
    "PinJoint": (("rotation", _Z, 0),),
    "SliderJoint": (("translation", _X, 0),),
    "UniversalJoint": (("rotation", _X, 0), ("rotation", _Y, 1)),
    "GimbalJoint": (("rotation", _X, 0), ("rotation", _Y, 1), ("rotation", _Z, 2)),
    "BallJoint": (("rotation", _X, 0), ("rotation", _Y, 1), ("rotation", _Z, 2)),
    "FreeJoint": (
        ("translation", _X, 3),
        ("translation", _Y, 4),
        ("translation", _Z, 5),
        ("rotation", _X, 0),
        ("rotation", _Y, 1),
        ("rotation", _Z, 2),
    ),
    "PlanarJoint": (("translation", _X, 1), ("translation", _Y, 2), ("rotation", _Z, 0)),
}
JOINT_TYPES = ("CustomJoint", *_STANDARD_JOINTS)


class OsimError(Recon3dError):
    """A model, marker set or IK setup that cannot be read or converted."""


@dataclass(frozen=True)
class Coordinate:
    """An OpenSim coordinate: default value and range [rad or m], locked, clamped."""

    name: str
    default: float
    range: tuple[float, float]
    locked: bool
    clamped: bool


@dataclass(frozen=True)
class Axis:
    """One transform axis: ``kind`` rotation/translation about/along unit ``axis`` (in F, rotations
    body-fixed in order), its value ``function`` of the coordinates ``coordinates``."""

    name: str
    kind: str
    axis: np.ndarray
    coordinates: tuple[str, ...]
    function: fn.Function


@dataclass(frozen=True)
class Joint:
    name: str
    type: str
    parent: str
    child: str
    parent_offset: pin.SE3
    child_offset: pin.SE3
    coordinates: tuple[Coordinate, ...]
    axes: tuple[Axis, ...]


@dataclass(frozen=True)
class Body:
    name: str
    mass: float
    com: np.ndarray
    inertia: np.ndarray  # Ixx Iyy Izz Ixy Ixz Iyz about the mass centre [kg m²]
    meshes: tuple[tuple[str, np.ndarray], ...] = ()  # (file, scale factors)


@dataclass(frozen=True)
class Marker:
    name: str
    body: str
    location: np.ndarray
    fixed: bool = False


@dataclass(frozen=True)
class Coupler:
    """CoordinateCouplerConstraint: ``dependent`` = function(``independent``)."""

    name: str
    dependent: str
    independent: tuple[str, ...]
    function: fn.Function


@dataclass
class OsimModel:
    name: str
    version: int
    bodies: dict[str, Body]
    joints: list[Joint]
    markers: list[Marker] = field(default_factory=list)
    couplers: list[Coupler] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)  # components read but not converted


@dataclass(frozen=True)
class IKSetup:
    marker_weights: dict[str, float]  # applied marker tasks only
    coordinate_tasks: dict[str, tuple[float | None, float]]  # name → (manual value or None, weight)
    left_out: tuple[str, ...]  # tasks with apply = false


def _parse(path: Path) -> ET.Element:
    if not path.is_file():
        raise OsimError(f"{path} not found")
    try:
        return ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise OsimError(f"{path}: not valid XML ({exc})") from None


def _text(el: ET.Element | None, tag: str, default: str | None = None) -> str | None:
    child = el.find(tag) if el is not None else None
    return child.text.strip() if child is not None and child.text is not None else default


def _floats(text: str | None, n: int | None, where: str) -> np.ndarray:
    """The finite numbers of ``text`` (``n`` of them when given), else an ``OsimError`` at ``where``."""
    try:
        values = np.array([float(v) for v in (text or "").split()])
    except ValueError:
        raise OsimError(f"{where}: expected numbers, got {text!r}") from None
    if n is not None and values.shape != (n,):
        raise OsimError(f"{where}: expected {n} numbers, got {text!r}")
    if not np.isfinite(values).all():
        raise OsimError(f"{where}: expected finite numbers, got {text!r}")
    return values


def _coefficients(text: str | None, n: int | None, where: str) -> np.ndarray:
    """A function's numbers: ``_floats``, also finite and within ``functions.NUMBER_LIMIT``."""
    values = _floats(text, n, where)
    fn.numbers(values.tolist(), where, least=0)
    return values


def _bool(text: str | None) -> bool:
    return (text or "").strip().lower() == "true"


def body_fixed_xyz(angles: np.ndarray) -> np.ndarray:
    """OpenSim's frame orientation: body-fixed X-Y-Z rotations [rad], R = Rx Ry Rz."""
    ax, ay, az = angles
    return (
        pin.AngleAxis(ax, np.array(_X)).matrix()
        @ pin.AngleAxis(ay, np.array(_Y)).matrix()
        @ pin.AngleAxis(az, np.array(_Z)).matrix()
    )


def _frame(translation: str | None, orientation: str | None, where: str) -> pin.SE3:
    p = _floats(translation or "0 0 0", 3, f"{where} translation")
    return pin.SE3(body_fixed_xyz(_floats(orientation or "0 0 0", 3, f"{where} orientation")), p)


def _function_element(el: ET.Element) -> ET.Element | None:
    """The function element inside ``el`` (4.x: ``<SimmSpline name="function">``; 3.x and nested
    functions: wrapped in ``<function>``)."""
    for child in el:
        if child.tag == "function":
            inner = [c for c in child if isinstance(c.tag, str)]
            return inner[0] if inner else None
        if (
            child.tag in _FUNCTION_TAGS
            or child.tag.endswith(("Function", "Spline"))
            or child.tag in ("Constant", "Sine")
        ):
            return child
    return None


def read_function(el: ET.Element | None, where: str) -> fn.Function:
    """An OpenSim function element as a :class:`functions.Function`."""
    if el is None:
        raise OsimError(f"{where}: no function")
    kind = _FUNCTION_TAGS.get(el.tag)
    if kind is None:
        raise OsimError(
            f"{where}: unsupported function type {el.tag} (supported: {', '.join(_FUNCTION_TAGS)})"
        )
    if kind == "constant":
        return fn.Constant(float(_coefficients(_text(el, "value", "0"), 1, where)[0]))
    if kind in ("linear", "polynomial"):
        c = _coefficients(_text(el, "coefficients"), None, f"{where} coefficients")
        if kind == "linear":
            if len(c) != 2:
                raise OsimError(f"{where}: a LinearFunction has 2 coefficients, got {len(c)}")
            return fn.Linear(float(c[0]), float(c[1]))
        return fn.Polynomial(tuple(float(v) for v in c))
    if kind == "sine":
        values = [float(_coefficients(_text(el, k, "0"), 1, where)[0])
                  for k in ("amplitude", "omega", "phase", "offset")]
        return fn.Sine(*values)
    if kind == "multiplier":
        scale = float(_coefficients(_text(el, "scale", "1"), 1, where)[0])
        return fn.Multiplier(scale, read_function(_function_element(el), where))
    x = _coefficients(_text(el, "x"), None, f"{where} x")
    y = _coefficients(_text(el, "y"), None, f"{where} y")
    if kind == "natural_cubic_spline" and len(x) < 3:
        kind = "piecewise_linear"
    return fn.make_spline(kind, x.tolist(), y.tolist(), where)


def _coordinate(el: ET.Element, where: str) -> Coordinate:
    name = el.get("name", "")
    rng = _floats(_text(el, "range", "-1e9 1e9"), 2, f"{where}: coordinate {name} range")
    lo, hi = float(min(rng)), float(max(rng))
    default = float(_floats(_text(el, "default_value", "0"), 1, f"{where}: {name} default")[0])
    return Coordinate(name, default, (lo, hi), _bool(_text(el, "locked")), _bool(_text(el, "clamped")))


def _axes(joint_el: ET.Element, kind: str, coords: list[Coordinate], where: str) -> tuple[Axis, ...]:
    if kind != "CustomJoint":
        out = []
        for k, (motion, axis, index) in enumerate(_STANDARD_JOINTS[kind]):
            if index >= len(coords):
                raise OsimError(f"{where}: a {kind} needs {index + 1} coordinates, has {len(coords)}")
            out.append(
                Axis(f"{motion}{k + 1}", motion, np.array(axis), (coords[index].name,), fn.Linear(1.0, 0.0))
            )
        return tuple(out)
    st = joint_el.find("SpatialTransform")
    if st is None:
        raise OsimError(f"{where}: a CustomJoint without SpatialTransform")
    out = []
    for ta in st.findall("TransformAxis"):
        name = ta.get("name", "")
        if not name.startswith(("rotation", "translation")):
            raise OsimError(f"{where}: unknown TransformAxis {name!r}")
        names = tuple((_text(ta, "coordinates") or "").split())
        axis = _floats(_text(ta, "axis"), 3, f"{where} {name} axis")
        norm = np.linalg.norm(axis)
        if norm == 0:
            raise OsimError(f"{where} {name}: zero axis")
        f_el = _function_element(ta)
        if f_el is None:
            f = fn.Linear(1.0, 0.0) if len(names) == 1 else fn.Constant(0.0)
        else:
            f = read_function(f_el, f"{where} {name}")
        out.append(
            Axis(name, "rotation" if name.startswith("rotation") else "translation", axis / norm, names, f)
        )
    order = {
        f"{m}{i}": k
        for k, (m, i) in enumerate((m, i) for m in ("rotation", "translation") for i in (1, 2, 3))
    }
    # OpenSim applies the translations (in F) and then rotation1, 2, 3; keep that order.
    out.sort(key=lambda a: (a.kind == "rotation", order.get(a.name, 9)))
    return tuple(out)


def _joint_frames_4(joint_el: ET.Element, where: str) -> dict[str, tuple[str, pin.SE3]]:
    """Offset frames of a 4.x joint: name → (body, placement in that body)."""
    raw = {}
    frames = joint_el.find("frames")
    for el in frames if frames is not None else []:
        parent = (_text(el, "socket_parent") or "").rstrip("/").split("/")[-1]
        raw[el.get("name", "")] = (
            parent,
            _frame(_text(el, "translation"), _text(el, "orientation"), f"{where} frame {el.get('name')}"),
        )
    resolved: dict[str, tuple[str, pin.SE3]] = {}

    def resolve(name: str, depth: int = 0) -> tuple[str, pin.SE3]:
        if name in resolved:
            return resolved[name]
        if name not in raw or depth > 10:
            return name, pin.SE3.Identity()
        parent, placement = raw[name]
        body, outer = resolve(parent, depth + 1) if parent in raw else (parent, pin.SE3.Identity())
        resolved[name] = (body, outer * placement)
        return resolved[name]

    return {name: resolve(name) for name in raw}


def _socket_body(text: str | None, frames: dict[str, tuple[str, pin.SE3]]) -> tuple[str, pin.SE3]:
    name = (text or "").rstrip("/").split("/")[-1]
    if name in frames:
        return frames[name]
    return name, pin.SE3.Identity()


def _body(el: ET.Element, version: int) -> Body:
    name = el.get("name", "")
    where = f"body {name}"
    mass = float(_floats(_text(el, "mass", "0"), 1, f"{where} mass")[0])
    com = _floats(_text(el, "mass_center", "0 0 0"), 3, f"{where} mass_center")
    if el.find("inertia") is not None:
        inertia = _floats(_text(el, "inertia"), 6, f"{where} inertia")
    else:
        inertia = np.array(
            [
                float(_floats(_text(el, f"inertia_{k}", "0"), 1, where)[0])
                for k in ("xx", "yy", "zz", "xy", "xz", "yz")
            ]
        )
    meshes = []
    for tag in ("mesh_file", "geometry_file"):
        for mesh in el.iter(tag):
            parent = next((p for p in el.iter() if mesh in list(p)), None)
            scale = _floats(_text(parent, "scale_factors", "1 1 1"), 3, f"{where} scale_factors")
            if mesh.text and mesh.text.strip():
                meshes.append((mesh.text.strip(), scale))
    return Body(name, mass, com, inertia, tuple(meshes))


def _read_joint_4(el: ET.Element) -> Joint:
    name = el.get("name", "")
    where = f"joint {name}"
    frames = _joint_frames_4(el, where)
    parent, parent_offset = _socket_body(_text(el, "socket_parent_frame"), frames)
    child, child_offset = _socket_body(_text(el, "socket_child_frame"), frames)
    coord_parent = el.find("coordinates")
    coords = [_coordinate(c, where) for c in (coord_parent if coord_parent is not None else [])]
    return Joint(
        name,
        el.tag,
        parent,
        child,
        parent_offset,
        child_offset,
        tuple(coords),
        _axes(el, el.tag, coords, where),
    )


def _read_joint_3(el: ET.Element, child: str) -> Joint:
    name = el.get("name", "")
    where = f"joint {name}"
    if _bool(_text(el, "reverse")):
        raise OsimError(f"{where}: reversed joints are not supported")
    coords = [_coordinate(c, where) for c in el.iter("Coordinate")]
    return Joint(
        name,
        el.tag,
        _text(el, "parent_body", "") or "",
        child,
        _frame(_text(el, "location_in_parent"), _text(el, "orientation_in_parent"), where),
        _frame(_text(el, "location"), _text(el, "orientation"), where),
        tuple(coords),
        _axes(el, el.tag, coords, where),
    )


def _joint_type_check(el: ET.Element, where: str) -> None:
    if el.tag not in JOINT_TYPES:
        raise OsimError(
            f"{where}: joint {el.get('name')!r} has unsupported type {el.tag} "
            f"(supported: {', '.join(JOINT_TYPES)})"
        )


def read_markers(root: ET.Element, source: str) -> list[Marker]:
    """The MarkerSet under ``root`` (4.x ``socket_parent_frame`` or 3.x ``body``)."""
    from ..markers import OFFSET_LIMIT_M  # (markers imports osim.functions: not at module level)

    out = []
    for el in root.iter("Marker"):
        name = el.get("name", "")
        frame = _text(el, "socket_parent_frame") or _text(el, "body") or ""
        body = frame.rstrip("/").split("/")[-1]
        if any(m.name == name for m in out):
            raise OsimError(f"{source}: marker {name} is defined twice")
        location = _floats(_text(el, "location"), 3, f"{source}: marker {name} location")
        if not np.abs(location).max() <= OFFSET_LIMIT_M:
            raise OsimError(f"{source}: marker {name}: location {_text(el, 'location')!r} is not "
                            f"within {OFFSET_LIMIT_M:g} m of its frame")
        out.append(Marker(name, body, location, _bool(_text(el, "fixed"))))
    return out


def read_osim(path: str | Path) -> OsimModel:
    """Read a .osim file (OpenSim 4.x, or 3.x with the joints inside the bodies)."""
    path = Path(path)
    root = _parse(path)
    model_el = root.find("Model") if root.tag == "OpenSimDocument" else None
    if model_el is None:
        raise OsimError(f"{path}: not an OpenSim model (no <OpenSimDocument><Model>)")
    try:
        version = int(root.get("Version", "40000"))
    except ValueError:
        version = 40000
    body_set = model_el.find("BodySet")
    body_els = [b for b in (body_set.iter("Body") if body_set is not None else [])]
    bodies = {b.get("name", ""): _body(b, version) for b in body_els if b.get("name") != GROUND}
    if not bodies:
        raise OsimError(f"{path}: the model has no bodies")
    joints: list[Joint] = []
    joint_set = model_el.find("JointSet/objects")
    if joint_set is not None and len(joint_set):
        for el in joint_set:
            if not isinstance(el.tag, str):
                continue
            _joint_type_check(el, str(path))
            joints.append(_read_joint_4(el))
    else:
        for b in body_els:
            holder = b.find("Joint")
            for el in holder if holder is not None else []:
                _joint_type_check(el, str(path))
                joints.append(_read_joint_3(el, b.get("name", "")))
    known = set(bodies) | {GROUND}
    for j in joints:
        for body in (j.parent, j.child):
            if body not in known:
                raise OsimError(f"{path}: joint {j.name} references unknown body {body!r}")
    couplers, skipped = [], []
    constraint_set = model_el.find("ConstraintSet")
    for el in constraint_set.iter() if constraint_set is not None else []:
        if el.tag == "CoordinateCouplerConstraint":
            name = el.get("name", "")
            if _bool(_text(el, "isDisabled")) or _text(el, "isEnforced", "true") == "false":
                skipped.append(f"constraint {name} (disabled)")
                continue
            dep = _text(el, "dependent_coordinate_name", "") or ""
            ind = tuple((_text(el, "independent_coordinate_names") or "").split())
            f_el = el.find("coupled_coordinates_function")
            function = read_function(
                _function_element(f_el) if f_el is not None else None, f"constraint {name}"
            )
            couplers.append(Coupler(name, dep, ind, function))
        elif el.tag.endswith("Constraint") and el.tag != "ConstraintSet":
            skipped.append(f"constraint {el.get('name')} ({el.tag})")
    marker_set = model_el.find("MarkerSet")
    markers = read_markers(marker_set, str(path)) if marker_set is not None else []
    return OsimModel(model_el.get("name", path.stem), version, bodies, joints, markers, couplers, skipped)


def read_marker_set(path: str | Path) -> list[Marker]:
    """A separate MarkerSet file (as the Scale tool takes it)."""
    path = Path(path)
    root = _parse(path)
    markers = read_markers(root, str(path))
    if not markers:
        raise OsimError(f"{path}: no <Marker> found")
    return markers


def read_ik_setup(path: str | Path) -> IKSetup:
    """Marker and coordinate tasks of an IK setup (its IKTaskSet, inline or ``file=``)."""
    path = Path(path)
    root = _parse(path)
    task_set = next(root.iter("IKTaskSet"), None)
    if task_set is None:
        raise OsimError(f"{path}: no IKTaskSet")
    if task_set.get("file"):
        task_set = _parse(path.parent / task_set.get("file", "").strip())
    weights: dict[str, float] = {}
    coordinates: dict[str, tuple[float | None, float]] = {}
    left_out = []
    for el in task_set.iter():
        if el.tag not in ("IKMarkerTask", "IKCoordinateTask"):
            continue
        name = el.get("name", "")
        if not _bool(_text(el, "apply", "true")):
            left_out.append(name)
            continue
        weight = float(_floats(_text(el, "weight", "1"), 1, f"{path}: task {name} weight")[0])
        if not weight >= 0:
            raise OsimError(f"{path}: task {name}: weight {weight:g} is not a number ≥ 0")
        if el.tag == "IKMarkerTask":
            weights[name] = weight
            continue
        value_type = _text(el, "value_type", "default_value")
        if value_type == "from_file":
            raise OsimError(f"{path}: coordinate task {name}: value_type from_file is not supported")
        value = (
            float(_floats(_text(el, "value", "0"), 1, f"{path}: task {name} value")[0])
            if value_type == "manual_value"
            else None
        )
        coordinates[name] = (value, weight)
    return IKSetup(weights, coordinates, tuple(left_out))
