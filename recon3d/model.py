"""Skeletons: a Pinocchio model loaded from a URDF, with the root choice and the q/v column names."""

from __future__ import annotations

import contextlib
import importlib.metadata
import os
import tempfile
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from .exceptions import ModelError, suggest

ROOT_JOINT = "root_joint"
BUNDLED_URDFS = {"human": "human_description/robots/human.urdf"}

_Q_COMPONENTS = {
    "JointModelFreeFlyer": ("x", "y", "z", "qx", "qy", "qz", "qw"),
    "JointModelSpherical": ("qx", "qy", "qz", "qw"),
    "JointModelPlanar": ("x", "y", "cos", "sin"),
    "JointModelTranslation": ("x", "y", "z"),
}
_V_COMPONENTS = {
    "JointModelFreeFlyer": ("x", "y", "z", "rx", "ry", "rz"),
    "JointModelSpherical": ("rx", "ry", "rz"),
    "JointModelPlanar": ("x", "y", "angle"),
    "JointModelTranslation": ("x", "y", "z"),
}


def frame_id(model: pin.Model, name: str) -> int:
    """Id of the frame ``name``: the URDF link (BODY frame) when a joint has the same name (common
    in real URDFs), else the one frame of that name."""
    if model.existFrame(name, pin.FrameType.BODY):
        return int(model.getFrameId(name, pin.FrameType.BODY))
    if not model.existFrame(name):
        raise ModelError(f"unknown frame {name!r}")
    try:
        return int(model.getFrameId(name))
    except ValueError:  # several non-body frames of that name: prefer the joint's
        return int(model.getFrameId(name, pin.FrameType.JOINT))


def models_dir() -> Path:
    """The folder of the bundled models (``recon3d.models`` when installed, ``models/`` in a checkout)."""
    here = Path(__file__).resolve().parent
    for candidate in (here / "models", here.parent / "models"):
        if (candidate / "leg.urdf").is_file():
            return candidate
    raise ModelError("the bundled models folder was not found (is recon3d installed?)")


def share_dir() -> Path:
    """The ``share`` folder that holds example-robot-data (the root of its ``package://`` URIs)."""
    suffix = BUNDLED_URDFS["human"]
    try:
        files = importlib.metadata.files("example-robot-data") or []
    except importlib.metadata.PackageNotFoundError as exc:
        raise ModelError(
            "example-robot-data is not installed (pip install example-robot-data)"
        ) from exc
    for f in files:
        if str(f).endswith(suffix):
            return Path(str(f.locate())).resolve().parents[4]
    raise ModelError("example-robot-data is installed but human.urdf was not found in it")


def resolve_urdf(name: str | Path) -> Path:
    """Path of a URDF given as a file path or as a bundled name (``human``, ``leg``, ``crank_slider``)."""
    text = str(name)
    if text in BUNDLED_URDFS:
        return share_dir() / "example-robot-data/robots" / BUNDLED_URDFS[text]
    path = Path(text)
    if not path.exists() and not path.suffix and (models_dir() / f"{text}.urdf").is_file():
        return models_dir() / f"{text}.urdf"
    if not path.is_file():
        bundled = sorted({*BUNDLED_URDFS, *(p.stem for p in models_dir().glob("*.urdf"))})
        hint = "" if path.suffix else f"; bundled models: {', '.join(bundled)}{suggest(text, bundled)}"
        raise ModelError(f"URDF file {path} not found{hint}", text)
    return path


def default_map_path(urdf: Path, given: str | Path) -> Path:
    """The marker map of a model: the bundled one for a bundled name, else the YAML beside the URDF
    with the same stem (``leg.urdf`` → ``leg.yaml``)."""
    if str(given) in BUNDLED_URDFS:
        return models_dir() / f"{given}.yaml"
    return urdf.with_suffix(".yaml")


@contextlib.contextmanager
def _captured_stderr() -> Iterator[list[str]]:
    """Capture what C++ code writes to file descriptor 2 (urdfdom prints its parse errors there)."""
    lines: list[str] = []
    with tempfile.TemporaryFile(mode="w+b") as tmp:
        saved = os.dup(2)
        os.dup2(tmp.fileno(), 2)
        try:
            yield lines
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            lines.extend(tmp.read().decode(errors="replace").splitlines())


@dataclass(frozen=True)
class Skeleton:
    """A rigid-segment model.

    Attributes:
        model: the Pinocchio model (lengths in metres, angles in radians).
        urdf: the URDF it was loaded from (None for a model built in memory).
        root: ``"free"`` (a free flyer named ``root_joint`` above the URDF root link) or ``"fixed"``.
    """

    model: pin.Model
    urdf: Path | None
    root: str

    @property
    def q_names(self) -> list[str]:
        """Column names of the configuration vector q, in model order (the result CSV's columns)."""
        return _component_names(self.model, _Q_COMPONENTS, "nq")

    @property
    def v_names(self) -> list[str]:
        """Column names of the tangent vector v (the standard-deviation CSV's columns)."""
        return _component_names(self.model, _V_COMPONENTS, "nv")

    @property
    def rotation_q_mask(self) -> np.ndarray:
        """True for the q entries that are angles of 1-dof revolute joints [rad] (degrees in .mot)."""
        mask = np.zeros(self.model.nq, dtype=bool)
        for joint in list(self.model.joints)[1:]:
            if (
                joint.nq == 1
                and "JointModelR" in joint.shortname()
                and "P" not in joint.shortname()
            ):
                mask[joint.idx_q] = True
        return mask


def _component_names(model: pin.Model, table: dict[str, tuple[str, ...]], size: str) -> list[str]:
    names: list[str] = []
    for joint, name in zip(list(model.joints)[1:], list(model.names)[1:], strict=True):
        n = getattr(joint, size)
        kind = joint.shortname()
        if n == 1:
            names.append(name)
        elif kind in table:
            names.extend(f"{name}:{c}" for c in table[kind])
        elif kind.startswith("JointModelRUB") and n == 2:
            names.extend((f"{name}:cos", f"{name}:sin"))
        else:
            names.extend(f"{name}:{i}" for i in range(n))
    return names


def _check_joints(robot: ET.Element, path: Path) -> None:
    """Refuse what Pinocchio's URDF parser would silently get wrong: a ``<mimic>`` joint (it would
    move freely) and a limit with lower > upper (it would be ignored)."""
    for joint in robot.iter("joint"):
        name = joint.get("name", "?")
        mimic = joint.find("mimic")
        if mimic is not None:
            raise ModelError(
                f"{path}: joint {name} mimics joint {mimic.get('joint', '?')}: mimic joints are not "
                "supported (it would move independently); remove the <mimic> or make it a fixed ratio "
                "in the model"
            )
        limit = joint.find("limit")
        if limit is None or joint.get("type") not in ("revolute", "prismatic"):
            continue
        try:
            lower, upper = float(limit.get("lower", 0)), float(limit.get("upper", 0))
        except ValueError:
            raise ModelError(f"{path}: joint {name}: limit lower/upper is not a number") from None
        if lower > upper:
            raise ModelError(
                f"{path}: joint {name}: lower limit {lower:g} is above upper limit {upper:g}"
            )


def load_skeleton(urdf: str | Path, root: str = "free") -> Skeleton:
    """Load a URDF (a path or a bundled name) into Pinocchio.

    Args:
        urdf: URDF path, or ``human`` for example-robot-data's full-body model.
        root: ``"free"`` adds a free-flyer ``root_joint``; ``"fixed"`` welds the root link to the world.

    Raises:
        ModelError: the file is missing or is not a valid URDF, or ``root`` is unknown.
    """
    if root not in ("free", "fixed"):
        raise ModelError(f"unknown root {root!r} (use free or fixed)")
    path = resolve_urdf(urdf)
    try:
        tree = ET.parse(path)
    except ET.ParseError as exc:
        raise ModelError(f"{path}: not valid XML ({exc})") from None
    _check_joints(tree.getroot(), path)
    with _captured_stderr() as messages:
        try:
            if root == "free":
                model = pin.buildModelFromUrdf(str(path), pin.JointModelFreeFlyer(), ROOT_JOINT)
            else:
                model = pin.buildModelFromUrdf(str(path))
        except (ValueError, RuntimeError) as exc:
            model, failure = None, str(exc)
    if model is None:
        detail = next((m.strip() for m in messages if "Error" in m and "line" not in m), failure)
        raise ModelError(f"{path}: not a valid URDF model ({detail.splitlines()[0]})")
    check_model(model, str(path), " (use --root free?)")
    return Skeleton(model=model, urdf=path, root=root)


def check_model(model: pin.Model, where: str, hint: str = "") -> None:
    """Raise ``ModelError`` (its text begins with ``where``) for a model without degrees of freedom
    (``hint`` appended) or with a joint whose coordinate moves nothing (a zero axis): the columns
    of its motion subspace at the neutral pose are zero."""
    if model.nv == 0:
        raise ModelError(f"{where}: the model has no degree of freedom{hint}")
    data = model.createData()
    pin.computeJointJacobians(model, data, pin.neutral(model))
    still = np.flatnonzero(np.abs(data.J).max(axis=0) == 0)
    if len(still):
        joint = model.names[int(np.searchsorted(model.idx_vs, still[0], side="right")) - 1]
        raise ModelError(f"{where}: joint {joint} moves nothing (a zero axis?)", joint)
