"""Cost of the robust gate on clean trials: Gauss–Newton frames/s with ``robust`` on and off.

    python scripts/bench_robust.py [--model leg|human] [--seconds 20] [--runs 5]

A synthetic walking trial (2 mm noise, an occlusion, 0.5 % drop-outs; no fault) is fitted ``--runs``
times with the gate on and off, alternately; the table gives the median CPU time (process time) of
each, the median of the ratios of the adjacent on/off pairs (the pair shares the machine's load of
the moment), and the samples left out.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from recon3d.kinematics import Kinematics
from recon3d.markers import load_marker_map
from recon3d.model import default_map_path, load_skeleton, resolve_urdf
from recon3d.solvers.gauss_newton import fit_trajectory
from recon3d.solvers.robust import RobustSettings
from recon3d.synthetic import simulate, walking_motion


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="leg", help="leg, human, or a URDF path")
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--runs", type=int, default=5)
    args = parser.parse_args()
    urdf = resolve_urdf(args.model)
    skeleton = load_skeleton(urdf)
    marker_map = load_marker_map(default_map_path(urdf, args.model))
    kin = Kinematics(skeleton, marker_map)
    truth = walking_motion(skeleton, args.seconds, 100.0)
    positions = simulate(kin, truth, 100.0, noise_m=0.002, gaps=True, dropout=0.005).trial.positions
    n = len(truth)
    seconds: dict[bool, list[float]] = {True: [], False: []}
    flagged = 0
    for run in range(args.runs):
        for enabled in (True, False) if run % 2 else (False, True):
            t0 = time.process_time()
            fit = fit_trajectory(kin, positions, marker_map.weights, robust=RobustSettings(enabled))
            seconds[enabled].append(time.process_time() - t0)
            flagged = len(fit.outliers) if enabled else flagged
    on, off = statistics.median(seconds[True]), statistics.median(seconds[False])
    ratio = statistics.median(a / b for a, b in zip(seconds[True], seconds[False], strict=True))
    samples = int(np.isfinite(positions).all(axis=2).sum())
    print("| model | frames | plain frames/s | robust frames/s | cost ratio | samples left out |")
    print("|---|---|---|---|---|---|")
    print(f"| {args.model} | {n} | {n / off:,.0f} | {n / on:,.0f} | {ratio:.3f} | "
          f"{flagged} of {samples} ({100 * flagged / samples:.3f} %) |")


if __name__ == "__main__":
    main()
