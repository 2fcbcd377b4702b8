"""Benchmark of the per-frame Gauss–Newton solve: frames/s, iterations, accuracy vs truth and CRB.

    python scripts/bench_fit.py [--model leg|human] [--seconds 60] [--noise-mm 2] [--runs 5]

A synthetic walking trial with known truth is fitted ``--runs`` times; the table gives the median
(and best) frames/s of the solve alone, the mean Gauss–Newton iterations per frame, and the RMS
error of every coordinate against the truth divided by the per-frame Cramér–Rao bound.
"""

from __future__ import annotations

import argparse
import statistics
import time
import tracemalloc

import numpy as np
import pinocchio as pin

import recon3d
from recon3d.solvers.gauss_newton import fit_trajectory
from recon3d.synthetic import simulate, walking_motion
from recon3d.uncertainty import configuration_std


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="leg", help="leg, human, or a URDF path")
    parser.add_argument("--map", help="marker map (default: the model's)")
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--rate", type=float, default=100.0)
    parser.add_argument("--noise-mm", type=float, default=2.0)
    parser.add_argument("--runs", type=int, default=5)
    args = parser.parse_args()

    model = recon3d.load_model(args.model, map=args.map)
    skeleton, marker_map, kin = model.skeleton, model.marker_map, model.kinematics
    truth = walking_motion(skeleton, args.seconds, args.rate)
    sim = simulate(kin, truth, args.rate, noise_m=args.noise_mm / 1000, gaps=True, dropout=0.005)
    n = len(truth)
    rates, fit = [], None
    for _ in range(args.runs):
        t0 = time.perf_counter()
        fit = fit_trajectory(kin, sim.trial.positions, marker_map.weights)
        rates.append(n / (time.perf_counter() - t0))
    tracemalloc.start()
    fit_trajectory(kin, sim.trial.positions[: n // 10], marker_map.weights)
    peak_tenth = tracemalloc.get_traced_memory()[1]
    tracemalloc.reset_peak()
    fit_trajectory(kin, sim.trial.positions, marker_map.weights)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    ok = np.isfinite(fit.q).all(axis=1)
    err = np.array([pin.difference(skeleton.model, a, b) for a, b in zip(truth[ok], fit.q[ok], strict=True)])
    rms = np.sqrt(np.mean(err**2, axis=0))
    visible = np.isfinite(sim.trial.positions[ok]).all(axis=2)
    bound_std = configuration_std(kin, truth[ok], visible, marker_map.weights, args.noise_mm / 1000)
    ratio = rms / np.sqrt(np.nanmean(bound_std**2, axis=0))
    print(
        f"| model | nv | markers | frames | noise | frames/s (median of {args.runs}) | best | "
        "iterations/frame | failed | RMS/CRB median | RMS/CRB max | peak memory (n, n/10) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    print(
        f"| {args.model} | {kin.nv} | {kin.n_markers} | {n} | {args.noise_mm} mm | "
        f"{statistics.median(rates):,.0f} | {max(rates):,.0f} | {fit.iterations[ok].mean():.2f} | "
        f"{len(fit.failed)} | {np.median(ratio):.3f} | {ratio.max():.3f} | "
        f"{peak / 1e6:.1f} MB, {peak_tenth / 1e6:.1f} MB |"
    )


if __name__ == "__main__":
    main()
