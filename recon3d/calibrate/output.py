"""The calibrated subject's files: NAME.urdf (scaled model), NAME.yaml (registered map) and
NAME.calibration.json (scales, marker registration, residuals, what the priors held), all or none."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import yaml

from ..exceptions import Recon3dError
from ..io.outputs import OutputSet
from ..osim.motion import import_info
from ..trial import Trial
from .run import CalibrationResult
from .urdf_writer import absolute_mesh_paths, write_urdf


def _mm(values: np.ndarray, how: str) -> float | None:
    finite = values[np.isfinite(values)]
    if not finite.size:
        return None
    return float(1000 * (np.sqrt(np.mean(finite**2)) if how == "rms" else finite.max()))


def _finite(value: object) -> object:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite(v) for v in value]
    return value


def calibration_report(result: CalibrationResult, urdf: Path, yaml_path: Path) -> dict:
    """The content of NAME.calibration.json (see DESIGN.md "Subject calibration")."""
    names = result.marker_map.names
    static = next((t for t in result.trials if t.static), None)
    frames = np.concatenate([t.frames for t in result.trials]) if result.trials else np.empty(0)
    return _finite({
        "model": str(urdf),
        "map": str(yaml_path),
        "scales": result.scales,
        "markers": {
            name: {
                "moved_mm": None if not np.isfinite(result.moved[m]) else 1000 * float(result.moved[m]),
                "rms_mm": _mm(result.residuals[:, m], "rms"),
                "max_mm": _mm(result.residuals[:, m], "max"),
            }
            for m, name in enumerate(names)
        },
        "static_marker_rms_mm": None if static is None else static.after_mm,
        "trials": {
            t.source: {"marker_rms_mm": t.after_mm, "generic_marker_rms_mm": t.before_mm,
                       "frames_used": len(t.frames), "noise_mm": 1000 * float(result.sigma[k])}
            for k, t in enumerate(result.trials)
        },
        "frames_used": int(len(frames)),
        "held_by_prior": result.held_by_prior,
        "iterations": result.iterations,
        "seconds": result.seconds,
    })


def registered_map_text(result: CalibrationResult, source: Path | None) -> str:
    """The registered map as YAML: the input map's document with each marker's position replaced
    (names, frames, weights, ``fixed``, constraints and any other keys kept); the function of a
    coupling that drives a translation is multiplied by its segment's factor."""
    doc: dict = {}
    if source is not None and source.is_file():
        doc = yaml.safe_load(source.read_text()) or {}
    factors = result.problem.coupling_factors(result.state)
    for entry in doc.get("constraints") or []:
        if isinstance(entry, dict) and entry.get("type") == "coupling" and entry.get("joint") in factors:
            entry["function"] = {"multiplier": {"scale": round(factors[entry["joint"]], 9),
                                                "function": entry["function"]}}
    entries = doc.setdefault("markers", {})
    for spec in result.marker_map.markers:
        entry = entries.setdefault(spec.name, {"frame": spec.frame})
        entry["position"] = [round(float(v), 6) for v in spec.position]
    header = (f"# Marker map registered to one subject by recon3d calibrate (from {source}).\n"
              "# Positions in metres, in the named frame of the scaled model beside this file.\n")
    lines = ["markers:"] + [
        f"  {yaml.safe_dump({name: entry}, default_flow_style=True, width=1000).strip()[1:-1]}"
        for name, entry in entries.items()]
    rest = {k: v for k, v in doc.items() if k != "markers"}
    tail = yaml.safe_dump(rest, sort_keys=False, default_flow_style=None, width=100) if rest else ""
    return header + "\n".join(lines) + "\n" + tail


def calibration_outputs(out_dir: Path, name: str, rrd: Path | None = None,
                        imported: bool = False) -> dict[str, Path | None]:
    """Option → path of every file ``calibrate`` writes (``NAME.import.json`` too for a model
    imported from OpenSim, so ``fit --mot`` of the subject writes OpenSim's coordinates)."""
    suffixes = (".urdf", ".yaml", ".calibration.json") + ((".import.json",) if imported else ())
    return {**{f"--out-dir {name}{s}": out_dir / f"{name}{s}" for s in suffixes}, "--rrd": rrd}


def scaled_import_info(info: dict, scales: dict[str, float]) -> dict:
    """An imported model's ``NAME.import.json`` for its calibrated copy: the ground–pelvis joint's
    child offset [m] lies in the root segment, so its translation scales with that segment."""
    out = json.loads(json.dumps(info))
    joint = out.get("root_joint")
    if joint:
        factor = float(scales.get(out.get("root_link", ""), 1.0))
        for row in joint["child_offset"][:3]:
            row[3] *= factor
    return out


def write_calibration(result: CalibrationResult, out_dir: Path, name: str, *,
                      mass: float | None = None, map_source: Path | None = None,
                      inputs: dict[str, Path | None] | None = None, rrd: Path | None = None,
                      static: Trial | None = None) -> list[Path]:
    """Write OUT_DIR/NAME.urdf, NAME.yaml, NAME.calibration.json (and the ``rrd`` recording of
    the ``static`` trial); on any failure none is left. Returns the paths written."""
    info = import_info(result.scalable.skeleton.urdf)
    outputs = OutputSet(inputs or {}, calibration_outputs(out_dir, name, rrd, info is not None))
    urdf_key, yaml_key, json_key = (f"--out-dir {name}{s}" for s in (".urdf", ".yaml", ".calibration.json"))
    urdf, yaml_path = out_dir / f"{name}.urdf", out_dir / f"{name}.yaml"
    root = result.scalable.urdf(np.array(list(result.scales.values())), mass)
    absolute_mesh_paths(root, Path(result.scalable.skeleton.urdf).resolve().parent)
    text = registered_map_text(result, map_source)
    content = json.dumps(calibration_report(result, urdf, yaml_path), indent=2)
    with outputs.commit() as tmp:
        try:
            write_urdf(tmp[urdf_key], root)
            tmp[yaml_key].write_text(text)
            tmp[json_key].write_text(content + "\n")
            if info is not None:
                tmp[f"--out-dir {name}.import.json"].write_text(
                    json.dumps(scaled_import_info(info, result.scales), indent=2) + "\n")
        except OSError as exc:
            raise Recon3dError(f"{out_dir}: cannot write ({exc.strerror or exc})") from None
        if "--rrd" in tmp:
            from .record import record_calibration

            record_calibration(result, static, tmp[urdf_key], tmp["--rrd"])
    return outputs.paths()


def summary(result: CalibrationResult, most: int = 5) -> str:
    """The closing summary printed by ``recon3d calibrate``."""
    lines = ["marker RMS, generic model → calibrated:"]
    for t in result.trials:
        label = " (static)" if t.static else ""
        lines.append(f"  {Path(t.source).name}{label}: {t.before_mm:.1f} mm → {t.after_mm:.1f} mm "
                     f"({len(t.frames)} frames)")
    if result.scales:
        lines.append("scale factors: " + ", ".join(f"{k} {v:.3f}" for k, v in result.scales.items()))
    order = np.argsort(-np.nan_to_num(result.moved, nan=-1.0))[:most]
    moved = [f"{result.marker_map.names[m]} {1000 * result.moved[m]:.0f} mm" for m in order
             if np.isfinite(result.moved[m])]
    if moved:
        lines.append("markers moved most: " + ", ".join(moved))
    if result.held_by_prior:
        shown = result.held_by_prior[:10]
        more = f", … ({len(result.held_by_prior)} in all)" if len(result.held_by_prior) > 10 else ""
        lines.append("held by their priors (the data do not determine them): "
                     + ", ".join(shown) + more)
    lines.append(f"{result.iterations} iterations, {result.seconds:.1f} s")
    return "\n".join(lines)
