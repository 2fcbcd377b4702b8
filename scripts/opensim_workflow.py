"""OpenSim's whole gait2354 workflow with recon3d: generic model in, subject calibrated, walk fitted.

The generic ``models/gait2354_simbody.osim`` with ``gait2354_Scale_MarkerSet.xml`` is imported
(``recon3d import-osim``, marker weights and coordinate tasks from ``subject01_Setup_IK.xml``),
calibrated with ``recon3d calibrate`` and ``subject01_walk1.trc`` fitted with the calibrated model.
Compared with OpenSim's own Scale + IK pipeline on the same data (its scaled model
``OutputReference/subject01_simbody.osim``, its IK ``OutputReference/subject01_walk1_ik.mot`` and
OpenSim 4.6's per-frame marker errors): the marker RMS, every coordinate, the scale factors.

Trials: (a) static only: calibrated on ``subject01_static.trc``, fitted on the IK range 0.4–1.6 s;
(b) static + the first half of the walk (0–1.24 s), fitted on the second half (1.25–2.5 s), where
OpenSim's IK covers 1.25–1.6 s. Calibrations (``VARIANTS``): the imported map as it is; the markers
that OpenSim's Scale measurements pair up (anatomical landmarks) ``fixed: true``, as its
measurement-based scaling takes them; and that followed by ``recon3d calibrate --scale none``
with every marker free, as OpenSim's MarkerPlacer places every marker on the scaled model.

    python scripts/opensim_workflow.py [--data ../shared/data/opensim_gait] [--json OUT.json]
        [--figure docs/opensim_gait2354_workflow.png]
"""

from __future__ import annotations

import os

for _variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import xml.etree.ElementTree as ET  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import yaml  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from opensim_compare import coordinate_series, marker_rms_per_frame, read_table, time_range  # noqa: E402

import recon3d  # noqa: E402
from recon3d.cli import main as run_cli  # noqa: E402
from recon3d.exceptions import Recon3dError  # noqa: E402
from recon3d.io import read_trial, write_trc  # noqa: E402
from recon3d.osim import import_osim  # noqa: E402
from recon3d.trial import Trial  # noqa: E402

G = "gait2354"
VARIANTS = {
    "imported": "the imported map as it is",
    "landmarks": "landmarks fixed (as OpenSim's Scale measurements)",
    "placed": "landmarks fixed, then every marker placed (OpenSim's Scale)",
}
MASS_KG = 72.6  # subject01_Setup_Scale.xml


def frames_between(trial: Trial, lo: float, hi: float, label: str) -> Trial:
    """The frames of ``trial`` with lo ≤ t ≤ hi [s]."""
    keep = (trial.time >= lo - 1e-6) & (trial.time <= hi + 1e-6)
    return replace(trial, positions=trial.positions[keep], time=trial.time[keep],
                   source=f"{trial.source} [{label}]")


def opensim_scales(path: Path) -> dict[str, float]:
    """Scale factor of every body in OpenSim's ``scaleSet_applied.xml`` (uniform: its x factor)."""
    out = {}
    for scale in ET.parse(path).getroot().iter("Scale"):
        out[scale.findtext("segment").strip()] = float(scale.findtext("scales").split()[0])
    return out


def run(cmd: list[str]) -> None:
    """One ``recon3d`` command; an error stops the script with its message."""
    if run_cli(cmd) != 0:
        raise SystemExit(f"recon3d {' '.join(cmd)} failed")


def fit_case(urdf: Path, map_path: Path, trial: Trial, info: dict, reference: Path) -> dict:
    """Fit ``trial`` with a model; per-frame marker RMS [mm] and every coordinate against the
    reference .mot (over the frames it covers). Plain least squares (``--robust off``), as OpenSim's
    IK: every marker counts in every frame, so the marker RMS compares with OpenSim's."""
    model = recon3d.load_model(urdf, map=map_path)
    skeleton, marker_map = model.skeleton, model.marker_map
    fit = recon3d.fit(model, trial, robust=recon3d.RobustSettings(enabled=False)).result
    rms = marker_rms_per_frame(fit.residuals, marker_map.weights)
    series = coordinate_series(info, skeleton.q_names, fit.q, trial.time, reference)
    return {"time": trial.time, "rms": rms, "failed": int(len(fit.failed)), "series": series,
            "iterations": float(fit.gn.iterations.mean())}


def landmark_map(ik_map: Path, scale_setup: Path, out: Path) -> Path:
    """The imported map for the calibration, as OpenSim's Scale tool treats the markers: those its
    measurements pair up (anatomical landmarks: ASIS, knee, ankle, heel, toe tip, sacrum, head)
    keep their model position (``fixed``) and, when the IK setup leaves them out
    (knee and ankle markers are in the static trial only), get the IK setup's largest weight."""
    doc = yaml.safe_load(ik_map.read_text())
    landmarks = {name for pair in ET.parse(scale_setup).getroot().iter("MarkerPair")
                 for name in pair.findtext("markers").split()}
    top = max(entry["weight"] for entry in doc["markers"].values())
    for name, entry in doc["markers"].items():
        if name in landmarks:
            entry["weight"] = entry["weight"] or top
            entry["fixed"] = True
    out.write_text(yaml.safe_dump(doc, sort_keys=False))
    return out


def calibration(out: Path) -> dict:
    """Scale factors, static RMS and time of one ``recon3d calibrate`` run."""
    report = json.loads((out / "subject.calibration.json").read_text())
    return {"scales": report["scales"], "seconds": report["seconds"],
            "static_rms_mm": report["static_marker_rms_mm"],
            "moved_mm": {k: v["moved_mm"] for k, v in report["markers"].items()}}


def calibrate_variant(variant: str, generic: Path, g: Path, trials: list[str], out: Path,
                      options: list[str]) -> tuple[Path, Path, dict]:
    """Calibrate the imported generic model on the static trial (+ ``trials``); the subject's URDF,
    map and the report of the run that estimated the factors."""
    stage = out / "scaled" if variant == "placed" else out
    cal_map = generic / f"{G}.yaml"
    if variant != "imported":
        cal_map = landmark_map(cal_map, g / "subject01_Setup_Scale.xml", out.parent / f"{out.name}.yaml")
    common = ["--markers", str(g / "subject01_static.trc"), *(["--trials", *trials] if trials else []),
              "--quiet", *options]
    t0 = time.perf_counter()
    run(["calibrate", "--urdf", str(generic / f"{G}.urdf"), "--map", str(cal_map), "--out-dir",
         str(stage), "--mass", str(MASS_KG), *common])
    report = calibration(stage)
    if variant == "placed":  # OpenSim's MarkerPlacer: every marker placed on the scaled model
        doc = yaml.safe_load((stage / "subject.yaml").read_text())
        for entry in doc["markers"].values():
            entry.pop("fixed", None)
        (stage / "placed.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
        run(["calibrate", "--urdf", str(stage / "subject.urdf"), "--map", str(stage / "placed.yaml"),
             "--out-dir", str(out), "--scale", "none", *common])
        report["static_rms_mm"] = calibration(out)["static_rms_mm"]
    report["wall_seconds"] = time.perf_counter() - t0
    return out / "subject.urdf", out / "subject.yaml", report


def workflow(data: Path, tmp: Path, options: list[str]) -> dict:
    g = data / G
    ik_setup, reference = g / "subject01_Setup_IK.xml", g / "OutputReference/subject01_walk1_ik.mot"
    generic = tmp / "generic"
    run(["import-osim", str(data / "models/gait2354_simbody.osim"), "--out-dir", str(generic),
         "--marker-set", str(g / "gait2354_Scale_MarkerSet.xml"), "--ik-setup", str(ik_setup),
         "--name", G])
    info = json.loads((generic / f"{G}.import.json").read_text())
    scaled = import_osim(g / "OutputReference/subject01_simbody.osim", tmp / "opensim_scaled",
                         ik_setup=ik_setup, name=G)
    walk = read_trial(g / "subject01_walk1.trc")
    lo, hi = time_range(ik_setup)
    half = walk.n_frames // 2
    first = replace(walk, positions=walk.positions[:half], time=walk.time[:half])
    write_trc(tmp / "walk1_first_half.trc", first.labels, first.time, first.positions)
    err_names, errors = read_table(data / "regenerated_opensim46" / G / "subject01_ik_marker_errors.sto")
    opensim_rms = 1000 * errors[:, err_names.index("marker_error_RMS")]
    results: dict = {
        "opensim_scales": opensim_scales(g / "OutputReference/subject01_scaleSet_applied.xml"),
        "cases": {},
    }
    for key, (label, extra, target) in {
        "a": ("static only", [], frames_between(walk, lo, hi, "IK range")),
        "b": ("static + walk1 first half", [str(tmp / "walk1_first_half.trc")],
              frames_between(walk, walk.time[half], walk.time[-1], "second half")),
    }.items():
        inside = (target.time >= lo - 1e-6) & (target.time <= hi + 1e-6)
        rows = [int(np.argmin(np.abs(errors[:, 0] - t))) for t in target.time[inside]]
        case = {
            "label": label, "frames": target.n_frames, "ik_frames": int(inside.sum()),
            "opensim46_rms_mm_on_ik_frames": float(opensim_rms[rows].mean()),
            "opensim_scaled_fit_by_recon3d": fit_case(scaled.paths[0], scaled.paths[1], target, info,
                                                      reference),
        }
        try:
            case["generic"] = fit_case(generic / f"{G}.urdf", generic / f"{G}.yaml", target, info,
                                       reference)
        except Recon3dError as exc:
            case["generic"] = {"error": str(exc)}
        for variant in VARIANTS:
            urdf, map_path, report = calibrate_variant(variant, generic, g, extra,
                                                       tmp / f"{key}_{variant}", options)
            fit = fit_case(urdf, map_path, target, info, reference)
            fit["calibration"] = report
            fit["rms_mm_on_ik_frames"] = float(np.nanmean(fit["rms"][inside]))
            case[variant] = fit
        results["cases"][key] = case
    return results


def _rms(e: np.ndarray) -> str:
    return f"{np.sqrt(np.mean(e**2)):.2f} ({np.abs(e).max():.2f})"


def markdown(results: dict) -> str:
    a, b = results["cases"]["a"], results["cases"]["b"]
    lines = [
        "| marker RMS per frame, mean [mm] (failed frames) | (a) static only → walk1 0.4–1.6 s "
        f"({a['frames']} frames) | (b) static + walk1 first half → second half ({b['frames']} frames) |",
        "|---|---|---|",
        "| OpenSim 4.6 Scale + IK (its scaled model; on OpenSim's IK frames) | "
        f"{a['opensim46_rms_mm_on_ik_frames']:.2f} | {b['opensim46_rms_mm_on_ik_frames']:.2f} "
        f"(1.25–1.6 s, {b['ik_frames']} frames) |",
        "| OpenSim's scaled model, fitted by recon3d | " + " | ".join(
            f"{np.nanmean(c['opensim_scaled_fit_by_recon3d']['rms']):.2f}" for c in (a, b)) + " |",
        "| generic model, not calibrated | " + " | ".join(
            f"{np.nanmean(c['generic']['rms']):.2f} ({c['generic']['failed']})" if "rms" in c["generic"]
            else "no frame solved" for c in (a, b)) + " |",
    ]
    for variant, label in VARIANTS.items():
        cells = []
        for c in (a, b):
            fit = c[variant]
            cell = f"{np.nanmean(fit['rms']):.2f} ({fit['failed']})"
            if c is b:
                cell += f"; on 1.25–1.6 s: {fit['rms_mm_on_ik_frames']:.2f}"
            cells.append(cell)
        lines.append(f"| recon3d calibrated: {label} | " + " | ".join(cells) + " |")
    lines.append("| calibration: static-trial RMS [mm], time [s] | " + "; ".join(
        f"{v}: {a[v]['calibration']['static_rms_mm']:.1f}, {a[v]['calibration']['wall_seconds']:.1f}"
        for v in VARIANTS) + " | " + "; ".join(
        f"{v}: {b[v]['calibration']['static_rms_mm']:.1f}, {b[v]['calibration']['wall_seconds']:.1f}"
        for v in VARIANTS) + " |")
    lines += ["", "| scale factor | OpenSim Scale | (a) imported | (a) landmarks | (b) imported | "
              "(b) landmarks |", "|---|---|---|---|---|---|"]
    for seg, s in results["opensim_scales"].items():
        if seg in a["imported"]["calibration"]["scales"]:
            lines.append(f"| {seg} | {s:.3f} | " + " | ".join(
                f"{c[v]['calibration']['scales'][seg]:.3f}"
                for c in (a, b) for v in ("imported", "landmarks")) + " |")
    columns = [("a", "imported"), ("a", "placed"), ("b", "landmarks")]
    lines += ["", "| coordinate: RMS (max) of recon3d − OpenSim IK | " + " | ".join(
        f"({k}) {v}" for k, v in columns) + " | OpenSim's scaled model in recon3d (a) |",
        "|---|---|---|---|---|"]
    for coord, (_, _, _, unit) in a["imported"]["series"].items():
        cells = [_rms(results["cases"][k][v]["series"][coord][2]) for k, v in columns]
        cells.append(_rms(a["opensim_scaled_fit_by_recon3d"]["series"][coord][2]))
        lines.append(f"| {coord} [{unit}] | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def figure(results: dict, path: Path) -> None:
    """Every coordinate along the walk (not those the IK setup holds at 0): OpenSim's IK, recon3d
    with the calibrated models."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    a, b = results["cases"]["a"], results["cases"]["b"]
    coords = [c for c, v in a["placed"]["series"].items() if np.ptp(v[1]) > 0.01]  # not held
    cols = 4
    fig, axes = plt.subplots(-(-len(coords) // cols), cols, figsize=(15, 14), sharex=True)
    ta = a["placed"]["time"]
    tb = b["landmarks"]["time"]
    tb = tb[(tb >= ta[0] - 1e-6) & (tb <= ta[-1] + 1e-6)]
    for ax, coord in zip(axes.flat, coords, strict=False):
        mine, theirs, _, unit = a["placed"]["series"][coord]
        ax.plot(ta, theirs, "k-", lw=2.4, label="OpenSim Scale + IK")
        ax.plot(ta, mine, "C0-", lw=1.3, label="recon3d (a) static only: landmarks fixed, then placed")
        ax.plot(ta, a["imported"]["series"][coord][0], "C2:", lw=1.3,
                label="recon3d (a) static only: imported map as it is")
        ax.plot(tb, b["landmarks"]["series"][coord][0], "C1--", lw=1.3,
                label="recon3d (b) static + walk first half: landmarks fixed")
        ax.set_title(f"{coord} [{unit}]", fontsize=10)
        ax.grid(alpha=0.3)
    for ax in axes.flat[len(coords):]:
        ax.axis("off")
    for ax in axes[-1]:
        ax.set_xlabel("time [s]")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    axes.flat[-1].legend(handles, labels, loc="center", fontsize=9)  # in the empty last panel
    fig.suptitle("gait2354 subject01 walk1: the generic model calibrated by recon3d and fitted, "
                 "beside OpenSim's Scale + IK", fontsize=12)
    fig.tight_layout(rect=(0, 0, 1, 0.98))
    fig.savefig(path, dpi=72)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--data", default=str(Path(__file__).resolve().parents[2] / "shared/data/opensim_gait"))
    parser.add_argument("--json", help="write the numbers here")
    parser.add_argument("--figure", help="write the joint-angle figure here (PNG)")
    parser.add_argument("--calibrate-options", default="", help="more options of recon3d calibrate")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        results = workflow(Path(args.data), Path(tmp), args.calibrate_options.split())
    print(markdown(results))
    if args.figure:
        figure(results, Path(args.figure))
    if args.json:
        def plain(x):
            if isinstance(x, np.ndarray):
                return x.tolist()
            if isinstance(x, dict):
                return {k: plain(v) for k, v in x.items()}
            if isinstance(x, tuple | list):
                return [plain(v) for v in x]
            return x
        Path(args.json).write_text(json.dumps(plain(results), indent=1) + "\n")


if __name__ == "__main__":
    main()
