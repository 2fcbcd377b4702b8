"""recon3d against OpenSim's own inverse kinematics on the OpenSim "subject01" gait data.

For gait2354 and gait2392 (the scaled models with their IK setups) and the opensim-core IK test
(a model-generated trial): import the .osim with ``import_osim``, fit the trial's IK time range with
Gauss–Newton (plain least squares, as OpenSim: ``--robust off``), and compare every coordinate
with OpenSim's result (RMS in degrees, translations in mm) and the per-frame marker RMS with
OpenSim 4.6's. Optionally times OpenSim's IK on the same
trial in another environment that has the ``opensim`` package (``--opensim-python``).

    python scripts/opensim_compare.py [--data ../shared/data/opensim_gait] [--json OUT.json]
        [--opensim-python /work/venv-peers/bin/python]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import tempfile
import time
import xml.etree.ElementTree as ET
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

import recon3d  # noqa: E402
from recon3d.io import read_trial  # noqa: E402
from recon3d.osim import import_osim  # noqa: E402
from recon3d.osim.motion import opensim_coordinates  # noqa: E402

CASES = {
    "gait2354": (
        "gait2354/OutputReference/subject01_simbody.osim",
        "gait2354/subject01_Setup_IK.xml",
        "gait2354/subject01_walk1.trc",
        "gait2354/OutputReference/subject01_walk1_ik.mot",
        "regenerated_opensim46/gait2354",
    ),
    "gait2392": (
        "gait2392/OutputReference/subject01_simbody.osim",
        "gait2392/subject01_Setup_IK.xml",
        "gait2354/subject01_walk1.trc",
        "gait2392/OutputReference/subject01_walk1_ik.mot",
        "regenerated_opensim46/gait2392",
    ),
    "core synthetic": (
        "opensim_core_ik_test/subject01_simbody.osim",
        "opensim_core_ik_test/subject01_Setup_InverseKinematics.xml",
        "opensim_core_ik_test/subject01_synthetic_marker_data.trc",
        "opensim_core_ik_test/std_subject01_walk1_ik.mot",
        "regenerated_opensim46/core_synthetic",
    ),
}
OPENSIM_TIMING = """
import sys, time, opensim
t = opensim.InverseKinematicsTool(sys.argv[1])
t.set_marker_file(sys.argv[2]); t.set_output_motion_file('out.mot'); t.setResultsDir('.')
t0 = time.perf_counter(); t.run(); print(time.perf_counter() - t0)
"""


def read_table(path: Path) -> tuple[list[str], np.ndarray]:
    """Column names and rows of an OpenSim .mot/.sto (any header before ``endheader``)."""
    lines = path.read_text().splitlines()
    start = next(k for k, line in enumerate(lines) if line.strip().lower() == "endheader")
    names = lines[start + 1].strip().split("\t")
    rows = [[float(v) for v in line.split()] for line in lines[start + 2 :] if line.strip()]
    return names, np.array([row[: len(names)] for row in rows])


def marker_rms_per_frame(residuals: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """OpenSim's per-frame marker RMS [mm] over the weighted markers (unweighted distances)."""
    return 1000 * np.sqrt(np.nanmean(residuals[:, weights > 0] ** 2, axis=1))


def coordinate_series(
    info: dict, q_names: list[str], Q: np.ndarray, time: np.ndarray, reference: Path
) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, str]]:
    """Per OpenSim coordinate of the reference .mot: (recon3d, OpenSim, difference, unit) at the
    frames of ``time`` inside the reference's time range; degrees for rotations, mm otherwise."""
    names, values, rotational = opensim_coordinates(info, q_names, Q)
    ref_names, ref = read_table(reference)
    inside = (time >= ref[0, 0] - 1e-3) & (time <= ref[-1, 0] + 1e-3)
    rows = [int(np.argmin(np.abs(ref[:, 0] - t))) for t in time[inside]]
    ref = ref[rows]
    assert np.abs(ref[:, 0] - time[inside]).max() < 2e-3, "reference rows do not match the trial"
    out = {}
    for i, coord in enumerate(names):
        if coord not in ref_names:
            continue
        unit = 1.0 if rotational[i] else 1000.0
        mine = (np.degrees(values[inside, i]) if rotational[i] else 1000 * values[inside, i])
        theirs = ref[:, ref_names.index(coord)] * unit
        out[coord] = (mine, theirs, mine - theirs, "deg" if rotational[i] else "mm")
    return out


def time_range(setup: Path) -> tuple[float, float]:
    text = next(ET.parse(setup).getroot().iter("time_range")).text
    lo, hi = (float(v) for v in text.split())
    return lo, hi


def compare(name: str, data: Path, out: Path, opensim_python: str | None) -> dict:
    osim, setup, trc, reference, rerun = (data / p for p in CASES[name])
    result = import_osim(osim, out / name.replace(" ", "_"), ik_setup=setup, name="model")
    model = recon3d.load_model(result.paths[0], map=result.paths[1])
    skeleton, marker_map = model.skeleton, model.marker_map
    trial = read_trial(trc)
    lo, hi = time_range(setup)
    keep = (trial.time >= lo - 1e-6) & (trial.time <= hi + 1e-6)
    trial = replace(trial, positions=trial.positions[keep], time=trial.time[keep])
    t0 = time.perf_counter()
    # OpenSim solves plain weighted least squares: the same problem, so recon3d's robust gate is off
    # (with it, recon3d leaves out the samples that fit worst and the coordinates differ)
    fit = recon3d.fit(model, trial, robust=recon3d.RobustSettings(enabled=False)).result
    wall = time.perf_counter() - t0
    coordinates = {
        c: {"rms": float(np.sqrt(np.mean(d**2))), "max": float(np.abs(d).max()), "unit": unit}
        for c, (_, _, d, unit) in coordinate_series(result.info, skeleton.q_names, fit.q, trial.time,
                                                    reference).items()
    }
    ours = marker_rms_per_frame(fit.residuals, marker_map.weights)
    err_names, errors = read_table(rerun / "subject01_ik_marker_errors.sto")
    theirs = 1000 * errors[:, err_names.index("marker_error_RMS")]
    report = {
        "frames": trial.n_frames,
        "coordinates": coordinates,
        "marker_rms_mm": float(ours.mean()),
        "opensim_marker_rms_mm": float(theirs.mean()),
        "frames_per_second": trial.n_frames / fit.gn.solve_seconds,
        "fit_wall_seconds": wall,
        "iterations_per_frame": float(fit.gn.iterations.mean()),
        "failed_frames": int(len(fit.failed)),
        "couplings": len(marker_map.couplings),
    }
    if opensim_python:
        report["opensim_seconds"] = time_opensim(opensim_python, osim, setup, trc)
        report["opensim_frames_per_second"] = trial.n_frames / report["opensim_seconds"]
    return report


def time_opensim(python: str, osim: Path, setup: Path, trc: Path) -> float | None:
    """Wall time [s] of OpenSim's InverseKinematicsTool.run() on the same setup (median of 3)."""
    with tempfile.TemporaryDirectory() as tmp:
        for f in (osim, setup, trc):
            shutil.copy(f, tmp)
        tasks = next(ET.parse(setup).getroot().iter("IKTaskSet")).get("file")
        if tasks:
            shutil.copy(setup.parent / tasks.strip(), tmp)
        times = []
        for _ in range(3):
            run = subprocess.run(
                [python, "-c", OPENSIM_TIMING, setup.name, trc.name],
                cwd=tmp,
                capture_output=True,
                text=True,
                env={**os.environ, "OPENBLAS_NUM_THREADS": "1"},
            )
            if run.returncode != 0:
                return None
            times.append(float(run.stdout.strip().splitlines()[-1]))
        return float(np.median(times))


def markdown(results: dict) -> str:
    names = list(results)
    lines = [
        "| coordinate | " + " | ".join(f"{n} RMS (max)" for n in names) + " |",
        "|---|" + "---|" * len(names),
    ]
    coords = list(dict.fromkeys(c for r in results.values() for c in r["coordinates"]))
    for c in coords:
        cells = []
        for n in names:
            e = results[n]["coordinates"].get(c)
            cells.append("–" if e is None else f"{e['rms']:.3f} ({e['max']:.3f}) {e['unit']}")
        lines.append(f"| {c} | " + " | ".join(cells) + " |")
    lines.append(
        "| **marker RMS per frame, mean: recon3d / OpenSim 4.6** | "
        + " | ".join(
            f"{r['marker_rms_mm']:.3f} / {r['opensim_marker_rms_mm']:.3f} mm" for r in results.values()
        )
        + " |"
    )
    lines.append(
        "| **frames/s: recon3d GN / OpenSim IK** | "
        + " | ".join(
            f"{r['frames_per_second']:.0f} / "
            + (
                f"{r['opensim_frames_per_second']:.0f}"
                if r.get("opensim_frames_per_second")
                else "not measured"
            )
            for r in results.values()
        )
        + " |"
    )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--data", default=str(Path(__file__).resolve().parents[2] / "shared/data/opensim_gait")
    )
    parser.add_argument("--json", help="write the numbers here")
    parser.add_argument("--opensim-python", help="a Python with the opensim package, to time its IK")
    args = parser.parse_args()
    data = Path(args.data)
    with tempfile.TemporaryDirectory() as tmp:
        results = {name: compare(name, data, Path(tmp), args.opensim_python) for name in CASES}
    print(markdown(results))
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1) + "\n")


if __name__ == "__main__":
    main()
