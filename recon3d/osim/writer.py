"""Write a converted OpenSim model: ``NAME.urdf``, ``NAME.yaml`` (marker map) and ``NAME.import.json``."""

from __future__ import annotations

import json
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np
import pinocchio as pin
import yaml

from .convert import Converted, UrdfJoint, UrdfLink


def _num(values: np.ndarray) -> str:
    return " ".join(repr(float(v)) for v in np.asarray(values, dtype=float).ravel())


def _origin(M: pin.SE3) -> str:
    rpy = pin.rpy.matrixToRpy(M.rotation)
    return f'<origin xyz="{_num(M.translation)}" rpy="{_num(rpy)}"/>'


def _link_xml(link: UrdfLink, meshes: dict[str, str]) -> str:
    parts = [f"  <link name={quoteattr(link.name)}>"]
    if link.mass > 0:
        ixx, iyy, izz, ixy, ixz, iyz = (float(v) for v in link.inertia)
        parts.append(
            f'    <inertial><origin xyz="{_num(link.com)}" rpy="0 0 0"/>'
            f'<mass value="{float(link.mass)!r}"/><inertia ixx="{ixx!r}" ixy="{ixy!r}" ixz="{ixz!r}" '
            f'iyy="{iyy!r}" iyz="{iyz!r}" izz="{izz!r}"/></inertial>'
        )
    for name, scale in link.meshes:
        if name in meshes:
            parts.append(
                f'    <visual><origin xyz="0 0 0" rpy="0 0 0"/><geometry><mesh filename='
                f'{quoteattr(meshes[name])} scale="{_num(scale)}"/></geometry></visual>'
            )
    parts.append("  </link>")
    return "\n".join(parts)


def _joint_xml(joint: UrdfJoint) -> str:
    body = [
        f"  <joint name={quoteattr(joint.name)} type={quoteattr(joint.type)}>",
        f"    <parent link={quoteattr(joint.parent)}/>",
        f"    <child link={quoteattr(joint.child)}/>",
        f"    {_origin(joint.origin)}",
    ]
    if joint.type != "fixed":
        lo, hi = (float(v) for v in joint.limits)
        body.append(f'    <axis xyz="{_num(joint.axis)}"/>')
        body.append(f'    <limit lower="{lo!r}" upper="{hi!r}" effort="1000" velocity="100"/>')
    body.append("  </joint>")
    return "\n".join(body)


def urdf_text(conv: Converted, name: str, meshes: dict[str, str]) -> str:
    """The URDF of a conversion; ``meshes`` maps a model's mesh name to its file (relative)."""
    lines = ['<?xml version="1.0"?>', f"<robot name={quoteattr(name)}>"]
    lines += [_link_xml(link, meshes) for link in conv.links]
    lines += [_joint_xml(joint) for joint in conv.joints]
    lines.append("</robot>")
    return "\n".join(lines) + "\n"


def map_document(markers: list[dict], couplings: list[dict], coordinates: dict[str, dict]) -> str:
    """The YAML marker map: markers, coupling constraints, coordinate tasks."""
    doc: dict = {"markers": {m["name"]: {k: v for k, v in m.items() if k != "name"} for m in markers}}
    if couplings:
        doc["constraints"] = couplings
    if coordinates:
        doc["coordinates"] = coordinates
    return yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=100)


def write_outputs(out_dir: Path, name: str, urdf: str, map_yaml: str, info: dict) -> list[Path]:
    """Write the three files, all or none (each to a temporary name first, then all renamed)."""
    from ..io.outputs import OutputSet

    paths = [out_dir / f"{name}.urdf", out_dir / f"{name}.yaml", out_dir / f"{name}.import.json"]
    texts = [urdf, map_yaml, json.dumps(info, indent=1) + "\n"]
    with OutputSet({}, {str(p): p for p in paths}).commit() as tmp:
        for path, text in zip(paths, texts, strict=True):
            tmp[str(path)].write_text(text, encoding="utf-8")
    return paths
