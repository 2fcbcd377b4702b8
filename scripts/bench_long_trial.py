"""A one-hour leg trial (360,000 frames at 100 Hz) through the command line: simulate it, fit it with
``--method gn --markers-out``, read the model-marker C3D back whole.

Reports the peak resident memory of each fit process and the memory per frame (the slope between a
short and the long trial), the solve speed, and whether every frame of the C3D came back.

    OPENBLAS_NUM_THREADS=1 PYTHONPATH=$PWD python scripts/bench_long_trial.py [--seconds 3600]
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

LEG = str(models_dir() / "leg.urdf")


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


def fit_trial(folder: Path, seconds: float) -> dict:
    trial = folder / f"walk_{seconds:g}s.c3d"
    t_sim, rss_sim = _run(["simulate", "--urdf", LEG, "--out", str(trial), "--seconds", f"{seconds:g}",
                           "--noise-mm", "2", "--quiet"])
    markers_out = folder / f"model_{seconds:g}s.c3d"
    report = folder / f"report_{seconds:g}s.json"
    t_fit, rss_fit = _run(["fit", "--urdf", LEG, "--markers", str(trial), "--method", "gn",
                           "--out", str(folder / f"r_{seconds:g}s.csv"), "--report", str(report),
                           "--markers-out", str(markers_out), "--quiet"])
    data = json.loads(report.read_text())
    t0 = time.perf_counter()
    back = read_c3d(markers_out)
    read_seconds = time.perf_counter() - t0
    return {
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
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        short = fit_trial(Path(tmp), args.short)
        long = fit_trial(Path(tmp), args.seconds)
    per_frame_kB = (long["fit_peak_MB"] - short["fit_peak_MB"]) * 1024 / (long["frames"] - short["frames"])
    for row in (short, long):
        print(json.dumps(row))
    print(f"fit memory per frame: {per_frame_kB:.2f} kB (peak RSS {short['fit_peak_MB']:.0f} MB at "
          f"{short['frames']} frames, {long['fit_peak_MB']:.0f} MB at {long['frames']} frames)")
    print(f"markers-out C3D read back: {long['markers_out_frames_read']} of {long['frames']} frames")


if __name__ == "__main__":
    main()
