"""Benchmark of the rerun recording against the fit it shows: seconds, frames/s, file size.

    python scripts/bench_viz.py [--model leg|human|crank_slider] [--seconds 60] [--method gn]
                                [--runs 3]

A synthetic trial (2 mm noise, an occlusion, 1 % drop-outs) is fitted once with ``recon3d.fit``; then
``record_fit`` writes the .rrd ``--runs`` times. The table gives the solve time of the fit and the
median recording time (URDF visuals, kinematics pass, columnar logging, file written and closed).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import recon3d
from recon3d.synthetic import crank_slider_motion, simulate, walking_motion
from recon3d.viz import record_fit

RATE = 100.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="leg", help="leg, human or crank_slider")
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--method", default="gn", choices=("gn", "ukf", "smooth"))
    parser.add_argument("--runs", type=int, default=3)
    args = parser.parse_args()

    root = "fixed" if args.model == "crank_slider" else "free"
    model = recon3d.load_model(args.model, root=root)
    skeleton, kin = model.skeleton, model.kinematics
    if root == "fixed":
        truth = crank_slider_motion(kin, args.seconds, RATE)
    else:
        truth = walking_motion(skeleton, args.seconds, RATE)
    trial = simulate(kin, truth, RATE, noise_m=0.002, gaps=True, dropout=0.01, seed=1).trial
    result = recon3d.fit(model, trial, method=args.method).result

    seconds, size = [], 0
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "bench.rrd"
        for _ in range(args.runs):
            start = time.perf_counter()
            record_fit(result, rrd=path)
            seconds.append(time.perf_counter() - start)
            size = path.stat().st_size
    n = trial.n_frames
    record_s = statistics.median(seconds)
    print(f"model {args.model}: {n} frames, {kin.n_markers} markers, nq {kin.nq}, "
          f"method {args.method}")
    print(f"  fit (solve alone)  {result.solve_seconds:8.3f} s  {n / result.solve_seconds:9.0f} "
          "frames/s")
    print(f"  record .rrd        {record_s:8.3f} s  {n / record_s:9.0f} frames/s  "
          f"(best {min(seconds):.3f} s; {size / 1e6:.1f} MB)")
    print(f"  record / fit       {record_s / result.solve_seconds:8.2f}")


if __name__ == "__main__":
    main()
