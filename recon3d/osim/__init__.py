"""OpenSim models in recon3d: ``import_osim`` converts a .osim (read as XML) to a URDF, a marker map
and an import report; ``motion`` turns a fit back into OpenSim coordinates (``--mot``)."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import pinocchio as pin

from .. import __version__
from ..exceptions import Recon3dError
from ..model import _captured_stderr
from .convert import Converted, convert
from .geometry import find_mesh, prepare_mesh
from .writer import map_document, urdf_text, write_outputs
from .xml import GROUND, OsimError, read_ik_setup, read_marker_set, read_osim

__all__ = ["ImportResult", "OsimError", "import_osim"]


@dataclass
class ImportResult:
    """What ``import_osim`` wrote and the report it wrote into ``NAME.import.json``."""

    paths: list[Path]
    info: dict
    conversion: Converted

    def summary(self) -> str:
        """A few lines for the terminal: what was converted, coupled, approximated, left out."""
        i = self.info
        lines = [
            f"imported {i['source']} ({i['bodies']} bodies, {len(i['joints'])} joints, "
            f"{len(i['coordinates'])} coordinates) → root {i['root']}",
            f"  1-dof joints: {i['urdf_dofs']}, couplings (exact): {len(i['couplings'])}, "
            f"locked: {sum(c['locked'] for c in i['coordinates'])}",
            f"  markers: {i['markers']['count']} ({i['markers']['weighted']} weighted)"
            + (f", coordinate tasks: {', '.join(i['coordinate_tasks'])}" if i["coordinate_tasks"] else ""),
            "  approximations: none (every joint function is reproduced exactly)",
        ]
        if i["root"] == "fixed":
            lines.append("  the model is fixed to the ground: fit it with --root fixed")
        if i["geometry"]["missing"]:
            lines.append(
                f"  warning: mesh files not found (bones are drawn instead): "
                f"{', '.join(i['geometry']['missing'])}"
            )
        lines += [f"  not converted: {n}" for n in i["not_converted"]]
        lines += [f"  note: {n}" for n in i["notes"]]
        lines.append(f"wrote {', '.join(map(str, self.paths))}")
        return "\n".join(lines)


def _check_model(urdf: str, root: str) -> pin.Model:
    with _captured_stderr() as messages:
        model = _build(urdf, root)
    if model is None or any("Error" in m for m in messages):
        detail = next((m.strip() for m in messages if "Error" in m), "")
        raise Recon3dError(f"the converted model does not load in Pinocchio {detail}")
    return model


def _build(urdf: str, root: str) -> pin.Model | None:
    try:
        if root == "free":
            return pin.buildModelFromXML(urdf, pin.JointModelFreeFlyer(), "root_joint")
        return pin.buildModelFromXML(urdf)
    except (ValueError, RuntimeError):
        return None


HOLD_WEIGHT = 1e-6  # coordinate task on a coordinate that no marker sees (OpenSim leaves it as is)


def _hold_unseen_coordinates(
    model: pin.Model, conv: Converted, markers: list[dict], coordinates: dict[str, dict]
) -> list[str]:
    """Add a weak task at the default value for each free coordinate that moves no weighted marker
    (directly or through a coupled joint): the markers alone cannot determine it."""
    names = list(model.names)
    parent_joint = {f.name: int(f.parentJoint) for f in model.frames}
    moves: set[int] = set()
    for m in markers:
        if m["weight"] > 0:
            j = parent_joint[m["frame"]]
            while j > 0:
                moves.add(j)
                j = model.parents[j]
    followers = {c["joint"]: c["of"] for c in conv.couplings}
    changed = True
    while changed:
        changed = False
        for follower, leader in followers.items():
            if names.index(follower) in moves and names.index(leader) not in moves:
                moves.add(names.index(leader))
                changed = True
    held = []
    for c in conv.coordinates:
        joint = c["urdf_joint"]
        if (
            joint in names
            and joint not in followers
            and joint not in coordinates
            and names.index(joint) not in moves
        ):
            coordinates[joint] = {"value": float(c["default"]), "weight": HOLD_WEIGHT}
            held.append(c["name"])
    return held


def import_osim(
    model_path: str | Path,
    out_dir: str | Path,
    *,
    ik_setup: str | Path | None = None,
    marker_set: str | Path | None = None,
    name: str | None = None,
    geometry: str | Path | None = None,
) -> ImportResult:
    """Convert an OpenSim model to ``out_dir/NAME.urdf``, ``NAME.yaml`` and ``NAME.import.json``.

    Args:
        model_path: the .osim file (OpenSim 4.x, or 3.x).
        out_dir: output folder (created if missing, its parent must exist).
        ik_setup: an IK setup: its marker tasks give the marker weights (markers without an
            applied task get weight 0), its coordinate tasks become ``coordinates`` entries.
        marker_set: a separate MarkerSet file (replaces the model's markers).
        name: file stem (default: the .osim's stem).
        geometry: another folder to look for mesh files in.

    Raises:
        Recon3dError: unreadable or unsupported input; nothing is written then.
    """
    t0 = time.perf_counter()
    model_path, out_dir = Path(model_path), Path(out_dir)
    if not out_dir.parent.is_dir():
        raise Recon3dError(f"--out-dir {out_dir}: folder {out_dir.parent} does not exist")
    model = read_osim(model_path)
    conv = convert(model)
    name = name or model_path.stem
    markers = read_marker_set(marker_set) if marker_set else model.markers
    setup = read_ik_setup(ik_setup) if ik_setup else None
    urdf_links = {link.name for link in conv.links}
    entries, left_out = [], []
    for m in markers:
        if m.body not in urdf_links or m.body == GROUND:
            left_out.append(f"marker {m.name} (on {m.body!r})")
            continue
        weight = setup.marker_weights.get(m.name, 0.0) if setup else 1.0
        entries.append(
            {
                "name": m.name,
                "frame": m.body,
                "position": [float(v) for v in m.location],
                "weight": float(weight),
            }
        )
    if not entries:
        raise Recon3dError(
            f"{marker_set or model_path}: no marker on a converted body (give the markers with --marker-set)"
        )
    coordinates = {}
    known = {c["name"]: c for c in conv.coordinates}
    for cname, (value, weight) in (setup.coordinate_tasks if setup else {}).items():
        c = known.get(cname)
        if c is None or c["locked"] or c["urdf_joint"] in (None, "root_joint"):
            left_out.append(f"coordinate task {cname} (not a free 1-dof coordinate of the model)")
            continue
        coordinates[c["urdf_joint"]] = {
            "value": float(c["default"] if value is None else value),
            "weight": float(weight),
        }
    urdf_probe = urdf_text(conv, name, {})
    pin_model = _check_model(urdf_probe, conv.root)
    held = _hold_unseen_coordinates(pin_model, conv, entries, coordinates)
    folders = [model_path.parent, model_path.parent / "Geometry"]
    if geometry:
        folders.insert(0, Path(geometry))
    wanted = sorted({mesh for link in conv.links for mesh, _ in link.meshes})
    found = {mesh: find_mesh(mesh, folders) for mesh in wanted}
    missing = [m for m, p in found.items() if p is None]
    try:
        out_dir.mkdir(exist_ok=True)
    except OSError as exc:
        raise Recon3dError(f"--out-dir {out_dir}: cannot create it ({exc.strerror})") from None
    meshes, unreadable = {}, []
    for mesh, path in found.items():
        if path is None:
            continue
        try:
            meshes[mesh] = str(prepare_mesh(path, out_dir / f"{name}_meshes").relative_to(out_dir))
        except (OSError, ValueError, KeyError, AttributeError, ImportError) as exc:
            unreadable.append(f"{mesh} ({type(exc).__name__})")
    info = {
        "recon3d": __version__,
        "source": str(model_path),
        "opensim_version": model.version,
        "name": name,
        "root": conv.root,
        "root_link": conv.root_link,
        "root_joint": conv.root_joint,
        "bodies": len(model.bodies),
        "urdf_dofs": int(pin_model.nv - (6 if conv.root == "free" else 0)),
        "joints": conv.joint_report,
        "coordinates": conv.coordinates,
        "couplings": [c["joint"] for c in conv.couplings],
        "largest_approximation_error_mm": 0.0,
        "markers": {
            "count": len(entries),
            "weighted": sum(e["weight"] > 0 for e in entries),
            "weights_from": str(ik_setup) if ik_setup else None,
            "left_out_tasks": list(setup.left_out) if setup else [],
        },
        "coordinate_tasks": coordinates,
        "geometry": {"converted": sorted(meshes), "missing": missing + unreadable},
        "not_converted": model.skipped + left_out,
        "notes": conv.notes
        + [
            f"coordinate {n} moves no weighted marker: held at its default "
            f"value by a coordinate task of weight {HOLD_WEIGHT:g}"
            for n in held
        ],
        "seconds": 0.0,
    }
    info["seconds"] = time.perf_counter() - t0
    paths = write_outputs(
        out_dir, name, urdf_text(conv, name, meshes), map_document(entries, conv.couplings, coordinates), info
    )
    return ImportResult(paths, info, conv)
