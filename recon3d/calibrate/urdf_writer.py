"""The scaled URDF, written by editing the input URDF's XML: names, limits and mesh references kept.

A link scaled by ``s``: the origins of its child joints, its visual, collision and inertial origins
and its geometry (mesh ``scale``, box size, cylinder radius and length, sphere radius) are multiplied
by ``s``; its inertia by (mass ratio) · s². The same function makes the models the solver uses, so
the written file and the estimated model are one and the same.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from ..exceptions import Recon3dError

_INERTIA = ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")


def _numbers(text: str | None, n: int, where: str) -> np.ndarray:
    try:
        values = np.array([float(v) for v in (text or "").split()])
    except ValueError:
        values = np.empty(0)
    if values.size == 1 and n == 3:
        values = np.repeat(values, 3)
    if values.size != n:
        raise Recon3dError(f"{where}: expected {n} numbers, got {text!r}")
    return values


def _text(values: np.ndarray) -> str:
    return " ".join(f"{v:.9g}" for v in values)


def _scale_attribute(element: ET.Element | None, key: str, factor: float, n: int, where: str) -> None:
    if element is not None and element.get(key) is not None:
        element.set(key, _text(_numbers(element.get(key), n, where) * factor))


def _scale_geometry(geometry: ET.Element | None, factor: float, where: str) -> None:
    if geometry is None:
        return
    mesh = geometry.find("mesh")
    if mesh is not None:
        scale = _numbers(mesh.get("scale", "1 1 1"), 3, f"{where} mesh scale")
        mesh.set("scale", _text(scale * factor))
    _scale_attribute(geometry.find("box"), "size", factor, 3, f"{where} box")
    for shape, key in (("cylinder", "radius"), ("cylinder", "length"), ("sphere", "radius")):
        _scale_attribute(geometry.find(shape), key, factor, 1, f"{where} {shape}")


def link_masses(root: ET.Element) -> dict[str, float]:
    """Mass [kg] of every link with an inertial element."""
    masses = {}
    for link in root.iter("link"):
        mass = link.find("inertial/mass")
        if mass is not None:
            masses[link.get("name", "")] = float(mass.get("value", "0"))
    return masses


def scaled_urdf(
    root: ET.Element, factors: Mapping[str, float], mass: float | None = None
) -> ET.Element:
    """A scaled copy of a URDF's ``<robot>`` element.

    Args:
        root: the input URDF's root element (left unchanged).
        factors: scale factor of every link (a link missing from it keeps factor 1).
        mass: total mass [kg] of the subject, distributed over the links as the model's; None keeps
            the model's masses.
    """
    out = ET.fromstring(ET.tostring(root))
    link_factor = {link.get("name", ""): float(factors.get(link.get("name", ""), 1.0))
                   for link in out.iter("link")}
    masses = link_masses(out)
    total = sum(masses.values())
    ratio = mass / total if mass is not None and total > 0 else 1.0
    for joint in out.iter("joint"):
        parent = joint.find("parent")
        factor = link_factor.get(parent.get("link", "") if parent is not None else "", 1.0)
        _scale_attribute(joint.find("origin"), "xyz", factor, 3, f"joint {joint.get('name')} origin")
    for link in out.iter("link"):
        name = link.get("name", "")
        factor = link_factor[name]
        for kind in ("visual", "collision"):
            for k, element in enumerate(link.findall(kind)):
                where = f"link {name} {kind} {k + 1}"
                _scale_attribute(element.find("origin"), "xyz", factor, 3, f"{where} origin")
                _scale_geometry(element.find("geometry"), factor, where)
        inertial = link.find("inertial")
        if inertial is None:
            continue
        _scale_attribute(inertial.find("origin"), "xyz", factor, 3, f"link {name} inertial origin")
        mass_element = inertial.find("mass")
        if mass_element is not None:
            mass_element.set("value", f"{float(mass_element.get('value', '0')) * ratio:.9g}")
        inertia = inertial.find("inertia")
        if inertia is not None:
            for key in _INERTIA:
                if inertia.get(key) is not None:
                    inertia.set(key, f"{float(inertia.get(key)) * ratio * factor**2:.9g}")
    return out


def absolute_mesh_paths(root: ET.Element, urdf_dir: Path) -> None:
    """Make relative mesh file names absolute (resolved from the input URDF's folder), in place, so
    the scaled URDF written elsewhere still finds them; ``package://`` and other URIs are kept."""
    for mesh in root.iter("mesh"):
        name = mesh.get("filename", "")
        if name and "://" not in name and not Path(name).is_absolute():
            mesh.set("filename", str((urdf_dir / name).resolve()))


def read_urdf_xml(path: Path) -> ET.Element:
    """The ``<robot>`` element of a URDF file."""
    try:
        return ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise Recon3dError(f"{path}: not valid XML ({exc})") from None


def write_urdf(path: Path, root: ET.Element) -> None:
    """Write a ``<robot>`` element as a URDF file."""
    tree = ET.ElementTree(root)
    ET.indent(tree)
    tree.write(path, encoding="unicode", xml_declaration=True)
