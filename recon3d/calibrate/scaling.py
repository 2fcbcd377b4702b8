"""Segments and scaled copies of a model: every placement translation is linear in the scale factors.

A segment is a URDF link that carries something (a visual, a collision, an inertia, a marker); a
link that carries nothing (the intermediate link of a multi-dof joint) belongs to its parent link's
segment. Scaling a segment by ``s`` multiplies the origins of its links' child joints and its
markers' positions by ``s`` (``urdf_writer.scaled_urdf``). So each translation of the Pinocchio
model (joint placements, frame placements) is ``Σ_k s_k c_k``; the vectors ``c_k`` come from models
built with one segment at factor 1 and every other at 0, the exact linear basis.
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from ..exceptions import Recon3dError
from ..markers import MarkerMap
from ..model import ROOT_JOINT, Skeleton, frame_id
from .urdf_writer import read_urdf_xml, scaled_urdf


@dataclass(frozen=True)
class Segments:
    """The scaled segments of a URDF.

    Attributes:
        names: segment names (the URDF link that carries the segment), in URDF order.
        of_link: segment index of every URDF link.
    """

    names: tuple[str, ...]
    of_link: dict[str, int]

    def link_factors(self, s: np.ndarray) -> dict[str, float]:
        """Scale factor of every URDF link for segment factors ``s`` (K,)."""
        return {link: float(s[k]) for link, k in self.of_link.items()}

    def pairs(self) -> list[tuple[int, int]]:
        """Left/right segment pairs, matched by name (left_/right_, _l/_r, L/R prefixes)."""
        index = {name: k for k, name in enumerate(self.names)}
        out = []
        for k, name in enumerate(self.names):
            other = mirror_name(name)
            if other is not None and other in index and k < index[other]:
                out.append((k, index[other]))
        return out


def mirror_name(name: str) -> str | None:
    """The name of the other side (``left_foot`` → ``right_foot``, ``femur_l`` → ``femur_r``,
    ``LThigh`` → ``RThigh``), or None when the name says no side. Works both ways."""
    swap = {"left": "right", "Left": "Right", "LEFT": "RIGHT", "l": "r", "L": "R"}
    swap |= {v: k for k, v in swap.items()}
    m = re.match(r"^(left|right|Left|Right|LEFT|RIGHT)(.*)$", name)
    if m:
        return swap[m.group(1)] + m.group(2)
    m = re.match(r"^(.*[_ ])(l|r|L|R)$", name)
    if m:
        return m.group(1) + swap[m.group(2)]
    m = re.match(r"^(l|r|L|R)([A-Z_].*)$", name)
    if m:
        return swap[m.group(1)] + m.group(2)
    return None


def find_segments(root: ET.Element, marker_links: set[str]) -> Segments:
    """The segments of a URDF: links with a visual, collision, inertia or marker; the others join
    their parent link's segment (the root link is always a segment)."""
    links = [link.get("name", "") for link in root.iter("link")]
    parent = {}
    for joint in root.iter("joint"):
        child, par = joint.find("child"), joint.find("parent")
        if child is not None and par is not None:
            parent[child.get("link", "")] = par.get("link", "")

    def carries(link: ET.Element) -> bool:
        mass = link.find("inertial/mass")
        heavy = mass is not None and float(mass.get("value", "0")) > 0
        return (link.get("name", "") in marker_links or heavy
                or link.find("visual") is not None or link.find("collision") is not None)

    own = {link.get("name", ""): carries(link) or link.get("name", "") not in parent
           for link in root.iter("link")}
    names = tuple(name for name in links if own[name])
    index = {name: k for k, name in enumerate(names)}
    of_link = {}
    for name in links:
        up = name
        while not own[up]:
            up = parent[up]
        of_link[name] = index[up]
    return Segments(names, of_link)


def _build(root: ET.Element, free: bool) -> pin.Model:
    xml = ET.tostring(root, encoding="unicode")
    if free:
        return pin.buildModelFromXML(xml, pin.JointModelFreeFlyer(), ROOT_JOINT)
    return pin.buildModelFromXML(xml)


def frame_link(model: pin.Model, frame_id: int) -> str:
    """The URDF link a frame moves with: the frame itself for a link (BODY) frame, else the first
    link frame attached to the same joint (a joint frame's child link)."""
    frame = model.frames[frame_id]
    if frame.type == pin.FrameType.BODY:
        return frame.name
    for f in model.frames:
        if f.type == pin.FrameType.BODY and f.parentJoint == frame.parentJoint:
            return f.name
    return model.frames[1].name


class ScalableModel:
    """A skeleton and its marker map as functions of the segment scale factors.

    Attributes:
        skeleton: the generic model (all factors 1).
        segments: the scaled segments.
        joint_basis: (njoints, 3, K) — ``jointPlacements[i].translation = joint_basis[i] @ s``.
        frame_basis: (nframes, 3, K) — the same for frame placements.
        marker_joint: (M,) parent joint of each marker; ``marker_segment``: (M,) its segment.
        marker_rotation: (M, 3, 3) rotation of each marker's frame in its parent joint frame.
        ancestors: (M, njoints) 1 where joint i lies on the chain from the root to marker m's joint.
        parents: (njoints,) parent joint of each joint (0 for the root's).
    """

    def __init__(self, skeleton: Skeleton, marker_map: MarkerMap) -> None:
        marker_map.validate(skeleton.model)
        self.skeleton = skeleton
        self.marker_map = marker_map
        model = skeleton.model
        self.xml = read_urdf_xml(Path(skeleton.urdf))
        frame_ids = [frame_id(model, m.frame) for m in marker_map.markers]
        self.marker_link = [frame_link(model, f) for f in frame_ids]
        self.segments = find_segments(self.xml, set(self.marker_link))
        free = skeleton.root == "free"
        K = len(self.segments.names)
        self.joint_basis = np.zeros((model.njoints, 3, K))
        self.frame_basis = np.zeros((model.nframes, 3, K))
        for k in range(K):
            unit = np.zeros(K)
            unit[k] = 1.0
            basis = _build(scaled_urdf(self.xml, self.segments.link_factors(unit)), free)
            if basis.njoints != model.njoints or basis.nframes != model.nframes:
                raise Recon3dError(f"{skeleton.urdf}: the scaled model does not match the model")
            self.joint_basis[:, :, k] = [M.translation for M in basis.jointPlacements]
            self.frame_basis[:, :, k] = [f.placement.translation for f in basis.frames]
        ones = np.ones(K)
        generic = np.array([M.translation for M in model.jointPlacements])
        if not np.allclose(self.joint_basis @ ones, generic, atol=1e-9):
            raise Recon3dError(f"{skeleton.urdf}: the model's placements are not those of its URDF")
        self.frame_ids = frame_ids
        self.marker_joint = np.array([model.frames[f].parentJoint for f in frame_ids], dtype=int)
        self.marker_segment = np.array(
            [self.segments.of_link[link] for link in self.marker_link], dtype=int)
        self.marker_rotation = np.array([model.frames[f].placement.rotation for f in frame_ids])
        self.parents = np.array(model.parents, dtype=int)
        self.ancestors = np.zeros((len(frame_ids), model.njoints))
        for m, j in enumerate(self.marker_joint):
            while j > 0:
                self.ancestors[m, j] = 1.0
                j = self.parents[j]
        self.generic_positions = np.array([m.position for m in marker_map.markers])

    @property
    def n_segments(self) -> int:
        """Number of scaled segments K."""
        return len(self.segments.names)

    def model(self, s: np.ndarray) -> pin.Model:
        """A copy of the Pinocchio model with segment factors ``s`` (K,)."""
        model = self.skeleton.model.copy()
        t_joint = self.joint_basis @ s
        t_frame = self.frame_basis @ s
        for i in range(1, model.njoints):
            M = model.jointPlacements[i]
            model.jointPlacements[i] = pin.SE3(M.rotation, t_joint[i])
        for f in range(model.nframes):
            frame = model.frames[f]
            frame.placement = pin.SE3(frame.placement.rotation, t_frame[f])
            model.frames[f] = frame
        return model

    def marker_positions(self, s: np.ndarray, offsets: np.ndarray) -> np.ndarray:
        """Marker positions [m] in their map frames: scaled generic positions plus ``offsets``, (M, 3)."""
        return s[self.marker_segment, None] * self.generic_positions + offsets

    def local_basis(self) -> np.ndarray:
        """d (marker position in its parent joint frame) / d s, (M, 3, K).

        The position is ``R_F (s_L p + d) + t_F(s)``, linear in s: the basis holds at any s."""
        out = self.frame_basis[self.frame_ids].copy()
        out[np.arange(len(self.frame_ids)), :, self.marker_segment] += np.einsum(
            "mab,mb->ma", self.marker_rotation, self.generic_positions)
        return out

    def urdf(self, s: np.ndarray, mass: float | None = None) -> ET.Element:
        """The scaled URDF's ``<robot>`` element."""
        return scaled_urdf(self.xml, self.segments.link_factors(s), mass)
