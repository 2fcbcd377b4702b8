"""A long trial (one hour of the leg, 360,000 frames at 100 Hz, by default) through the command line:
simulate it, fit it with ``--method gn --markers-out`` (or ``--method ukf|smooth``), read the
model-marker C3D back whole.

Reports the peak resident memory of each fit process and the memory per frame (the slope between a
short and the long trial), the solve speed, and whether every frame of the C3D came back. With
``--extrapolate S`` it also states the peak memory a trial of S seconds would take at that slope.

    OPENBLAS_NUM_THREADS=1 PYTHONPATH=$PWD python scripts/bench_long_trial.py [--seconds 3600]
    python scripts/bench_long_trial.py --model human --method smooth --short 30 --seconds 120 \
        --extrapolate 3600
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from recon3d.io import read_c3d  # noqa: E402
from recon3d.model import models_dir  # noqa: E402

MODELS = {"leg": str(models_dir() / "leg.urdf"), "human": "human"}


def _run(args: list[str]) -> tuple[float, float]:
    """Run ``python -m recon3d ARGS``; return (wall seconds, peak RSS [MB]) of that process."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OPENBLAS_NUM_THREADS": "1"}
    code = (
        "import resource, runpy, sys\n"
        "sys.argv = ['recon3d'] + sys.argv[1:]\n"
        "try:\n"
        "    runpy.run_module('recon3d', run_name='__main__')\n"
        "finally:\n"
        "    print('PEAK_KB', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr)\n"
    )
    t0 = time.perf_counter()
    done = subprocess.run([sys.executable, "-c", code, *args], env=env, capture_output=True,
                          text=True, check=False)
    seconds = time.perf_counter() - t0
    if done.returncode != 0:
        raise SystemExit(f"recon3d {' '.join(args)} failed:\n{done.stderr}")
    peak = next(int(line.split()[1]) for line in done.stderr.splitlines() if line.startswith("PEAK_KB"))
    return seconds, peak / 1024


def fit_trial(folder: Path, seconds: float, model: str = "leg", method: str = "gn") -> dict:
    urdf = MODELS[model]
    trial = folder / f"walk_{seconds:g}s.c3d"
    t_sim, rss_sim = _run(["simulate", "--urdf", urdf, "--out", str(trial), "--seconds", f"{seconds:g}",
                           "--noise-mm", "2", "--quiet"])
    markers_out = folder / f"model_{seconds:g}s.c3d"
    report = folder / f"report_{seconds:g}s.json"
    t_fit, rss_fit = _run(["fit", "--urdf", urdf, "--markers", str(trial), "--method", method,
                           "--out", str(folder / f"r_{seconds:g}s.csv"), "--report", str(report),
                           "--markers-out", str(markers_out), "--quiet"])
    data = json.loads(report.read_text())
    t0 = time.perf_counter()
    back = read_c3d(markers_out)
    read_seconds = time.perf_counter() - t0
    return {
        "model": model,
        "method": method,
        "seconds": seconds,
        "frames": data["frames"],
        "failed_frames": data["failed_frames"],
        "marker_rms_mm": data["marker_rms_mm"],
        "frames_per_second": data["frames_per_second"],
        "simulate_s": t_sim,
        "simulate_peak_MB": rss_sim,
        "fit_wall_s": t_fit,
        "fit_peak_MB": rss_fit,
        "markers_out_MB": markers_out.stat().st_size / 2**20,
        "markers_out_frames_read": back.n_frames,
        "markers_out_finite_fraction": float(np.isfinite(back.positions).all(axis=2).mean()),
        "read_back_s": read_seconds,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=3600.0)
    parser.add_argument("--short", type=float, default=60.0, help="the short trial for the slope")
    parser.add_argument("--model", choices=sorted(MODELS), default="leg")
    parser.add_argument("--method", choices=("gn", "ukf", "smooth"), default="gn")
    parser.add_argument("--extrapolate", type=float, help="state the peak memory of this many seconds")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        short = fit_trial(Path(tmp), args.short, args.model, args.method)
        long = fit_trial(Path(tmp), args.seconds, args.model, args.method)
    per_frame_kB = (long["fit_peak_MB"] - short["fit_peak_MB"]) * 1024 / (long["frames"] - short["frames"])
    for row in (short, long):
        print(json.dumps(row))
    print(f"fit memory per frame: {per_frame_kB:.2f} kB (peak RSS {short['fit_peak_MB']:.0f} MB at "
          f"{short['frames']} frames, {long['fit_peak_MB']:.0f} MB at {long['frames']} frames)")
    print(f"markers-out C3D read back: {long['markers_out_frames_read']} of {long['frames']} frames")
    if args.extrapolate:
        frames = args.extrapolate * long["frames"] / args.seconds
        peak = long["fit_peak_MB"] + per_frame_kB * (frames - long["frames"]) / 1024
        print(f"{args.model} {args.method}, {args.extrapolate:g} s ({frames:,.0f} frames) at that "
              f"slope: peak RSS {peak / 1024:.2f} GB")


if __name__ == "__main__":
    main()
