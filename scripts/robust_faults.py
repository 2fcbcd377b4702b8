"""Robust reconstruction on synthetic trials with injected faults: joint-angle error, faulty samples
flagged and false flags per model, fault and method, with the gate on and off (``--robust off``).

    python scripts/robust_faults.py [--models leg human] [--seconds 5] [--noise-mm 2]

Faults, each in its own copy of a clean walking trial (100 Hz): ``swap``, the two closest markers on
different segments exchange labels for 1 s; ``spikes``, 1 % of the samples move 5–50 cm for one
frame; ``ghost``, one marker is replaced for 0.5 s by a point 20 cm away. One ``smooth`` fit gives
the three methods: its Gauss–Newton fit (gn), its forward pass (ukf) and the smoother (smooth).
"""

from __future__ import annotations

import argparse

import numpy as np
import pinocchio as pin

from recon3d.kinematics import Kinematics
from recon3d.markers import load_marker_map
from recon3d.model import default_map_path, load_skeleton, resolve_urdf
from recon3d.pipeline import FitResult, run_fit
from recon3d.solvers.robust import RobustSettings, flagged_samples
from recon3d.synthetic import add_ghost, add_spikes, closest_markers, simulate, swap_labels, walking_motion
from recon3d.trial import Trial

RATE = 100.0
FAULTS = ("clean", "swap", "spikes", "ghost")


def inject(kin: Kinematics, truth: np.ndarray, positions: np.ndarray, fault: str):
    """A copy of ``positions`` with ``fault`` and its faulty samples (n, m)."""
    p, n, rng = positions.copy(), len(positions), np.random.default_rng(7)
    if fault == "clean":
        return p, np.zeros(p.shape[:2], dtype=bool)
    if fault == "swap":
        i, j = closest_markers(kin, truth[n // 4], different_segments=True)
        return p, swap_labels(p, i, j, slice(n // 4, n // 4 + int(RATE)))
    if fault == "spikes":
        return p, add_spikes(p, 0.01, 0.05, 0.5, rng)
    return p, add_ghost(p, 4, slice(n // 2, n // 2 + int(0.5 * RATE)), 0.2, rng)


def per_method(r: FitResult) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Configurations and flagged samples (n, m) of gn, ukf and smooth from one smoothing fit."""
    def flagged(outliers) -> np.ndarray:
        return flagged_samples(r.measured.shape[:2], outliers, r.swaps)

    return {"gn": (r.gn.q, flagged(r.gn.outliers)), "ukf": (r.filter.filtered, flagged(r.outliers)),
            "smooth": (r.q, flagged(r.outliers))}


def joint_rms_deg(model: pin.Model, truth: np.ndarray, q: np.ndarray) -> tuple[float, int]:
    """RMS error of the joint angles [deg] over the solved frames, and the unsolved frames."""
    ok = np.isfinite(q).all(axis=1)
    err = np.array([pin.difference(model, a, b)[6:] for a, b in zip(truth[ok], q[ok], strict=True)])
    return float(np.degrees(np.sqrt(np.mean(err**2)))), int((~ok).sum())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="+", default=["leg", "human"])
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--noise-mm", type=float, default=2.0)
    args = parser.parse_args()
    print("| model | fault | method | joint RMS robust [°] | ratio to clean | joint RMS --robust off [°] "
          "(unsolved frames) | faulty samples flagged | false flags |")
    print("|---|---|---|---|---|---|---|---|")
    for name in args.models:
        urdf = resolve_urdf(name)
        skeleton = load_skeleton(urdf)
        marker_map = load_marker_map(default_map_path(urdf, name))
        kin = Kinematics(skeleton, marker_map)
        truth = walking_motion(skeleton, args.seconds, RATE, seed=1)
        clean = simulate(kin, truth, RATE, noise_m=args.noise_mm / 1000, seed=2).trial
        reference: dict[str, float] = {}
        for fault in FAULTS:
            positions, faulty = inject(kin, truth, clean.positions, fault)
            trial = Trial(clean.labels, clean.time, positions, source=fault)
            fits = [per_method(run_fit(skeleton, marker_map, trial, method="smooth",
                                       robust=RobustSettings(enabled=enabled)))
                    for enabled in (True, False)]
            samples = int(np.isfinite(positions).all(axis=2).sum())
            for method in ("gn", "ukf", "smooth"):
                (q_on, flagged), (q_off, _) = fits[0][method], fits[1][method]
                rms, _ = joint_rms_deg(skeleton.model, truth, q_on)
                rms_off, failed_off = joint_rms_deg(skeleton.model, truth, q_off)
                reference.setdefault(method, rms)
                hit = f"{(flagged & faulty).sum()} / {faulty.sum()}" if faulty.any() else "–"
                false = (flagged & ~faulty).sum()
                print(f"| {name} | {fault} | {method} | {rms:.3f} | {rms / reference[method]:.3f} | "
                      f"{rms_off:.3f} ({failed_off}) | {hit} | {false} ({100 * false / samples:.3f} %) |",
                      flush=True)


if __name__ == "__main__":
    main()
