"""Marker maps: which model frame each marker is fixed to, where [m], with what weight; loop closures."""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin
import yaml

from .exceptions import MapError, UnknownFrame, UnknownJoint, suggest
from .osim.functions import Function
from .osim.functions import from_data as function_from_data

CONSTRAINT_TYPES = ("point", "coupling")
_TOP_LEVEL = ["markers", "constraints", "coordinates"]


class MapLoader(yaml.SafeLoader):
    """PyYAML's safe loader with two fixes for marker maps: a key repeated in one mapping is an
    error (not "the last one wins"), and numbers are read as YAML 1.2 does (``1e12`` is a float,
    not the string YAML 1.1 makes of it)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict:
        seen: dict[object, yaml.Node] = {}
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                continue
            key = self.construct_object(key_node, deep=True)
            try:
                first = seen.get(key)
            except TypeError:  # an unhashable key: let PyYAML report it
                continue
            if first is not None:
                raise yaml.constructor.ConstructorError(
                    f"in the mapping starting at line {node.start_mark.line + 1}",
                    node.start_mark,
                    f"duplicate key {key!r} (first at line {first.start_mark.line + 1})",
                    key_node.start_mark,
                )
            seen[key] = key_node
        return super().construct_mapping(node, deep=deep)


MapLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$"),
    list("-+0123456789."),
)


@dataclass(frozen=True)
class MarkerSpec:
    """One marker: ``position`` [m] expressed in the Pinocchio frame ``frame``; ``weight`` ≥ 0.

    ``fixed``: calibration keeps the position (a trusted anatomical landmark). A map read with
    ``positions_required=False`` (calibration) may leave ``position`` out: it is then NaN.
    """

    name: str
    frame: str
    position: np.ndarray
    weight: float = 1.0
    fixed: bool = False


@dataclass(frozen=True)
class PointConstraint:
    """Loop closure Φ = p_a − p_b = 0 (world frame) between point ``point_a`` [m] of ``frame_a``
    and point ``point_b`` [m] of ``frame_b`` (a revolute-like joint of a closed chain)."""

    frame_a: str
    point_a: np.ndarray
    frame_b: str
    point_b: np.ndarray


@dataclass(frozen=True)
class CouplingConstraint:
    """Φ = q[joint] − f(q[of]) = 0 [rad or m]: the 1-dof joint ``joint`` follows ``function`` of the
    1-dof joint ``of`` (OpenSim's CustomJoint functions and CoordinateCouplerConstraint)."""

    joint: str
    of: str
    function: Function


@dataclass(frozen=True)
class CoordinateTask:
    """A soft prior √weight · (q[joint] − value) on a 1-dof joint [rad or m] (an IK coordinate task)."""

    joint: str
    value: float
    weight: float


@dataclass(frozen=True)
class MarkerMap:
    """What a YAML map (or a dict of its structure) says about one model.

    Attributes:
        markers: each marker's name, frame, position [m] in that frame, weight and fixed flag, in
            map order (the order of an array's marker axis).
        constraints: loop closures: two points [m] in two frames that coincide.
        source: where the map came from (a path or "marker map (dict)"), for messages.
        couplings: joints whose coordinate is a function of another's.
        coordinates: coordinate tasks: a 1-dof joint's value [rad or m] measured with a weight.
    """

    markers: tuple[MarkerSpec, ...]
    constraints: tuple[PointConstraint, ...] = ()
    source: str = ""
    couplings: tuple[CouplingConstraint, ...] = ()
    coordinates: tuple[CoordinateTask, ...] = ()

    def __post_init__(self) -> None:
        """The weights mean something (``check_weights``), for a map from a file or built in Python."""
        check_weights(self.names, self.weights, self.source)

    @property
    def names(self) -> list[str]:
        """Marker names in map order."""
        return [m.name for m in self.markers]

    @property
    def weights(self) -> np.ndarray:
        """Marker weights, shape (m,)."""
        return np.array([m.weight for m in self.markers], dtype=float)

    def validate(self, model: pin.Model) -> None:
        """Check every frame exists in ``model``; the error names the marker and close frame names."""
        frames = [f.name for f in model.frames]
        known = set(frames)
        for m in self.markers:
            if m.frame not in known:
                raise UnknownFrame(
                    f"{self.source}: marker {m.name}: unknown frame {m.frame!r}"
                    f"{suggest(m.frame, frames) or ' (frames: ' + ', '.join(frames[1:8]) + ', …)'}",
                    m.name, m.frame,
                )
        for k, c in enumerate(self.constraints):
            for frame in (c.frame_a, c.frame_b):
                if frame not in known:
                    raise UnknownFrame(
                        f"{self.source}: constraint {k + 1}: unknown frame {frame!r}"
                        f"{suggest(frame, frames)}",
                        f"constraint {k + 1}", frame,
                    )
        for c in self.couplings:
            for joint in (c.joint, c.of):
                _require_1dof(model, joint, f"{self.source}: coupling {c.joint}")
        for t in self.coordinates:
            _require_1dof(model, t.joint, f"{self.source}: coordinates: {t.joint}")


def _require_1dof(model: pin.Model, joint: str, where: str) -> None:
    """Raise unless ``joint`` is a 1-dof joint of ``model`` with one configuration entry."""
    names = list(model.names)
    if joint not in names:
        raise UnknownJoint(f"{where}: unknown joint {joint!r}{suggest(joint, names)}", joint)
    jm = model.joints[names.index(joint)]
    if jm.nq != 1 or jm.nv != 1:
        raise UnknownJoint(f"{where}: joint {joint!r} is not a 1-dof joint", joint)


# Largest distance [m] of a marker or constraint point from its frame: beyond it a map entry is
# a mistake (a unit, a typo), and its squares would overflow the solver.
OFFSET_LIMIT_M = 100.0
# Largest coordinate-task value [rad or m]: beyond it a task is a mistake that would overflow too.
COORDINATE_LIMIT = 100.0
# Largest ratio of two positive marker weights that still means something in double precision.
MAX_WEIGHT_RATIO = 1e8


def check_weights(names: list[str], weights: np.ndarray, source: str) -> None:
    """Raise ``MapError`` when every marker weight is 0 (nothing to fit) or the positive ones span
    more than ``MAX_WEIGHT_RATIO``: the lighter markers would count for nothing (their information
    lost below the solver's precision) while still being required to be visible."""
    w = np.asarray(weights, dtype=float)
    positive = np.flatnonzero(w > 0)
    if not len(positive):
        raise MapError(f"{source}: every marker has weight 0: nothing to fit")
    if len(positive) < 2:
        return
    hi, lo = positive[np.argmax(w[positive])], positive[np.argmin(w[positive])]
    if w[hi] > MAX_WEIGHT_RATIO * w[lo]:
        raise MapError(
            f"{source}: marker weights span {w[hi] / w[lo]:.1e} ({names[hi]} {w[hi]:g}, {names[lo]} "
            f"{w[lo]:g}); beyond {MAX_WEIGHT_RATIO:.0e} the lighter markers count for nothing "
            "(use weight 0 to leave a marker out)", names[hi], names[lo]
        )


def _vector3(value: object, where: str, *names: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        arr = np.empty(0)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise MapError(f"{where} must be three numbers [x, y, z] in metres, got {value!r}", *names)
    if np.abs(arr).max() > OFFSET_LIMIT_M:
        raise MapError(f"{where} {value!r} is more than {OFFSET_LIMIT_M:g} m from its frame "
                       "(positions are in metres)", *names)
    return arr


_MARKER_KEYS = ("frame", "position", "weight", "fixed")


def _marker(source: str, name: object, entry: object, positions_required: bool) -> MarkerSpec:
    where = f"{source}: marker {name}"
    if not isinstance(entry, dict):
        raise MapError(f"{where}: expected a mapping with frame and position, got {entry!r}", str(name))
    unknown = set(entry) - set(_MARKER_KEYS)
    if unknown:
        key = sorted(unknown)[0]
        raise MapError(f"{where}: unknown key {key!r}{suggest(key, _MARKER_KEYS)}", str(name))
    for key in ("frame", "position") if positions_required else ("frame",):
        if key not in entry:
            raise MapError(f"{where}: missing {key!r}", str(name))
    fixed = entry.get("fixed", False)
    if not isinstance(fixed, bool):
        raise MapError(f"{where}: fixed must be true or false, got {fixed!r}", str(name))
    if fixed and "position" not in entry:
        raise MapError(f"{where}: a fixed marker needs a position", str(name))
    weight = entry.get("weight", 1.0)
    if isinstance(weight, bool) or not isinstance(weight, int | float) or not np.isfinite(weight):
        raise MapError(f"{where}: weight must be a number, got {weight!r}", str(name))
    if weight < 0:
        raise MapError(f"{where}: negative weight {weight}", str(name))
    position = (_vector3(entry["position"], f"{where}: position", str(name)) if "position" in entry
                else np.full(3, np.nan))
    return MarkerSpec(str(name), str(entry["frame"]), position, float(weight), fixed)


def _coupling(where: str, entry: dict) -> CouplingConstraint:
    for key in ("joint", "of", "function"):
        if key not in entry:
            raise MapError(f"{where}: missing {key!r}")
    unknown = set(entry) - {"type", "joint", "of", "function"}
    if unknown:
        raise MapError(f"{where}: unknown key {sorted(unknown)[0]!r}")
    return CouplingConstraint(str(entry["joint"]), str(entry["of"]),
                              function_from_data(entry["function"], f"{where}: function"))


def _coordinate_task(source: str, name: object, entry: object) -> CoordinateTask:
    where = f"{source}: coordinates: {name}"
    if not isinstance(entry, dict) or set(entry) - {"value", "weight"} or "weight" not in entry:
        raise MapError(f"{where}: expected {{value: number, weight: number}}, got {entry!r}", str(name))
    numbers = []
    for key, default in (("value", 0.0), ("weight", None)):
        v = entry.get(key, default)
        if isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(v):
            raise MapError(f"{where}: {key} must be a number, got {v!r}", str(name))
        numbers.append(float(v))
    if numbers[1] < 0:
        raise MapError(f"{where}: negative weight {numbers[1]}", str(name))
    if abs(numbers[0]) > COORDINATE_LIMIT:
        raise MapError(f"{where}: value {numbers[0]:g} is beyond ±{COORDINATE_LIMIT:g} (rad or m)",
                       str(name))
    return CoordinateTask(str(name), numbers[0], numbers[1])


def _constraint(source: str, k: int, entry: object) -> PointConstraint | CouplingConstraint:
    where = f"{source}: constraint {k + 1}"
    if not isinstance(entry, dict):
        raise MapError(f"{where}: expected a mapping, got {entry!r}")
    kind = entry.get("type")
    if kind not in CONSTRAINT_TYPES:
        raise MapError(
            f"{where}: unknown constraint type {kind!r} (supported: {', '.join(CONSTRAINT_TYPES)})"
        )
    if kind == "coupling":
        return _coupling(where, entry)
    keys = ("frame_a", "point_a", "frame_b", "point_b")
    for key in keys:
        if key not in entry:
            raise MapError(f"{where}: missing {key!r}")
    unknown = set(entry) - {"type", *keys}
    if unknown:
        raise MapError(f"{where}: unknown key {sorted(unknown)[0]!r}")
    return PointConstraint(
        str(entry["frame_a"]),
        _vector3(entry["point_a"], f"{where}: point_a"),
        str(entry["frame_b"]),
        _vector3(entry["point_b"], f"{where}: point_b"),
    )


def yaml_problem(exc: Exception) -> str:
    """A YAML parse error in one line: ``malformed YAML at line N: what``."""
    mark = getattr(exc, "problem_mark", None)
    line = f" at line {mark.line + 1}" if mark is not None else ""
    return f"malformed YAML{line}: {getattr(exc, 'problem', None) or str(exc).splitlines()[0]}"


def load_marker_map(path: str | Path, positions_required: bool = True) -> MarkerMap:
    """Read a YAML marker map (see DESIGN.md); every syntax problem is a one-line Recon3dError.

    ``positions_required=False`` (calibration only) lets markers leave ``position`` out (NaN).
    """
    path = Path(path)
    if not path.is_file():
        raise MapError(f"marker map {path} not found")
    try:
        doc = yaml.load(path.read_text(encoding="utf-8-sig"), Loader=MapLoader)  # noqa: S506
    except yaml.YAMLError as exc:
        raise MapError(f"{path}: {yaml_problem(exc)}") from None
    except UnicodeDecodeError:
        raise MapError(f"{path}: not a text file") from None
    return marker_map_from_dict(doc, path, positions_required)


def marker_map_from_dict(doc: object, source: str | Path = "marker map",
                         positions_required: bool = True) -> MarkerMap:
    """A marker map from the structure a YAML map parses to (``{"markers": {…}, "constraints": […],
    "coordinates": {…}}``), validated exactly like a YAML file; ``source`` names it in messages."""
    path = source
    if not isinstance(doc, dict) or "markers" not in doc:
        raise MapError(f"{path}: expected a top-level 'markers:' mapping")
    unknown = set(doc) - set(_TOP_LEVEL)
    if unknown:
        key = sorted(map(str, unknown))[0]
        raise MapError(f"{path}: unknown top-level key {key!r}{suggest(key, _TOP_LEVEL)}")
    entries = doc["markers"]
    if not isinstance(entries, dict) or not entries:
        raise MapError(
            f"{path}: 'markers' must be a non-empty mapping of name → {{frame, position}}"
        )
    markers = tuple(
        _marker(str(path), name, entry, positions_required) for name, entry in entries.items()
    )
    raw = doc.get("constraints") or []
    if not isinstance(raw, list):
        raise MapError(f"{path}: 'constraints' must be a list")
    parsed = [_constraint(str(path), k, c) for k, c in enumerate(raw)]
    tasks = doc.get("coordinates") or {}
    if not isinstance(tasks, dict):
        raise MapError(f"{path}: 'coordinates' must be a mapping of joint → {{value, weight}}")
    return MarkerMap(
        markers,
        tuple(c for c in parsed if isinstance(c, PointConstraint)),
        str(path),
        couplings=tuple(c for c in parsed if isinstance(c, CouplingConstraint)),
        coordinates=tuple(_coordinate_task(str(path), n, e) for n, e in tasks.items()),
    )
