"""Robust reconstruction on real trials after subject calibration: what is left out, which labels
are exchanged back, and the joint angles with and without it (robust on vs ``--robust off``), as a
table and a figure.

    python scripts/robust_real.py [--data /work/shared/data/c3d] [--figure docs/robust_real.png]

The trials are kineticstoolkit's tennis serve and pycgm's stair-descent movement trial. The bundled
full body (``human``, its default map) is first calibrated to each subject as
``scripts/calibrate_real.py`` does: on pycgm's static trial for the stair descent, on the first half
of the serve (motion only, the serve has no static trial). The calibrated model then fits the whole
trial by Gauss–Newton with the gate on (σ estimated from the residuals; the default threshold
K = 4.5 and K = 8) and off. The generic model's rows (no calibration) are printed too, for
comparison. The stair descent stores Vicon Plug-in-Gait's own joint angles (``POINT:ANGLES``); the
hip and knee flexion of each fit are compared with them (RMS difference after removing the mean
difference: the two models define their zero angles differently).
"""

from __future__ import annotations

import os

for _variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

import argparse  # noqa: E402
import sys  # noqa: E402
from collections import Counter  # noqa: E402
from pathlib import Path  # noqa: E402

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from recon3d.calibrate.run import calibrate  # noqa: E402
from recon3d.io import read_trial  # noqa: E402
from recon3d.markers import load_marker_map  # noqa: E402
from recon3d.model import default_map_path, load_skeleton, resolve_urdf  # noqa: E402
from recon3d.pipeline import FitResult, run_fit  # noqa: E402
from recon3d.solvers.robust import RobustSettings  # noqa: E402
from recon3d.trial import Trial  # noqa: E402

SERVE = "kineticstoolkit/kinematics_tennis_serve.c3d"
MOVEMENT, STATIC = "pycgm/Movement_trial.c3d", "pycgm/Static_trial.c3d"
JOINTS = ("right_shoulder_Z", "right_elbow_Z", "right_hip_Z", "right_knee_Z", "left_knee_Z")
PIG = {"left_hip_Z": "LHipAngles", "right_hip_Z": "RHipAngles", "left_knee_Z": "LKneeAngles",
       "right_knee_Z": "RKneeAngles"}  # our flexion coordinate: Plug-in-Gait's angle point (x)
SIGMAS = (4.5, 8.0)  # --outlier-sigma of the robust fits
HEADER = ("| trial | model | K | frames | failed (on / off) | samples left out | most left out | worst "
          "left out (frame: mm, σ) | by an unlabelled point | swaps undone (frames) | σ mm | "
          "marker RMS mm (on / off) | joint-angle change median / max | frames > 20° apart |\n"
          "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")


def first_half(trial: Trial) -> Trial:
    """The first half of a trial (the serve's calibration frames)."""
    n = trial.n_frames // 2
    return Trial(trial.labels, trial.time[:n], trial.positions[:n], f"{trial.source} [first half]")


def angles(result: FitResult, joints: tuple[str, ...] = JOINTS) -> np.ndarray:
    """The ``joints`` angles [rad] (n, len(joints)), their q columns."""
    return result.q[:, [result.skeleton.q_names.index(j) for j in joints]]


def sigma_mm(result: FitResult) -> float:
    """σ [mm] of a unit-weight marker from the residuals the fit kept (dof-corrected)."""
    from recon3d.uncertainty import estimate_marker_noise

    return 1000 * estimate_marker_noise(result.gn.residuals, result.kin.marker_map.weights, result.kin.nv)


def row(name: str, model: str, K: float, on: FitResult, off: FitResult) -> str:
    """One markdown table row (see ``HEADER``)."""
    names = on.kin.marker_map.names
    samples = int(np.isfinite(on.measured).all(axis=2).sum())
    per_marker = Counter(names[o.marker] for o in on.outliers).most_common(3)
    worst = sorted(on.outliers, key=lambda o: -o.residual_m)[:3]
    swaps = ", ".join(f"{names[s.markers[0]]}↔{names[s.markers[1]]} {s.first}–{s.last}"
                      for s in on.swaps) or "none"
    both = np.isfinite(on.q).all(axis=1) & np.isfinite(off.q).all(axis=1)
    diff = np.degrees(np.abs(angles(on)[both] - angles(off)[both]))
    rms = [1000 * np.sqrt(np.nanmean(r.residuals**2)) for r in (on, off)]
    worst_text = ", ".join(f"{names[o.marker]} {o.frame}: {1000 * o.residual_m:.0f}, "
                           f"{o.residual_sigma:.0f}" for o in worst) or "none"
    return (
        f"| {name} | {model} | {K:g} | {on.trial.n_frames} | {len(on.failed)} / {len(off.failed)} | "
        f"{len(on.outliers)} ({100 * len(on.outliers) / samples:.2f} %) | "
        f"{', '.join(f'{m} {c}' for m, c in per_marker) or 'none'} | {worst_text} | "
        f"{sum(o.point is not None for o in on.outliers)} | {swaps} | {sigma_mm(on):.1f} | "
        f"{rms[0]:.1f} / {rms[1]:.1f} | "
        f"{np.median(diff):.2f}° / {diff.max():.1f}° | {int((diff.max(axis=1) > 20).sum())} |"
    )


def fits(skeleton, marker_map, trial: Trial, sigmas: tuple[float, ...]) -> dict[str, FitResult]:
    """Gauss–Newton with the gate off (``off``) and on with each ``--outlier-sigma`` K (``K``)."""
    out = {"off": run_fit(skeleton, marker_map, trial, robust=RobustSettings(enabled=False))}
    for K in sigmas:
        out[f"{K:g}"] = run_fit(skeleton, marker_map, trial, robust=RobustSettings(outlier_sigma=K))
    return out


def pig_rows(path: Path, results: dict[str, FitResult]) -> list[str]:
    """Per flexion angle in ``PIG``: RMS difference [°] to the trial's Plug-in-Gait angle (after the
    mean difference) of each fit."""
    import ezc3d

    c3d = ezc3d.c3d(str(path))
    labels = [str(v) for v in c3d["parameters"]["POINT"]["LABELS"]["value"]]
    lines = []
    for joint, point in PIG.items():
        reference = c3d["data"]["points"][0, labels.index(point), :]
        cells = []
        for result in results.values():
            d = np.degrees(angles(result, (joint,))[:, 0]) - reference
            cells.append(f"{np.sqrt(np.nanmean((d - np.nanmean(d)) ** 2)):.2f}")
        lines.append(f"| {joint} ({point} x) | {' | '.join(cells)} |")
    return lines


def figure(fits: dict[str, dict[str, FitResult]], path: str) -> None:
    """Joint angles robust (K = 4.5 and 8) vs ``--robust off`` per trial (columns), frames with a
    sample left out (K = 4.5) ticked at the bottom, swapped stretches shaded."""
    fig, axes = plt.subplots(len(JOINTS), len(fits), figsize=(12, 2.2 * len(JOINTS)), sharex="col")
    for c, (name, results) in enumerate(fits.items()):
        on, off, on8 = results["4.5"], results["off"], results["8"]
        time = on.trial.time - on.trial.time[0]
        a_on, a_off, a_8 = (np.degrees(angles(r)) for r in (on, off, on8))
        flagged = np.zeros(on.trial.n_frames, bool)
        flagged[[o.frame for o in on.outliers]] = True
        for r, joint in enumerate(JOINTS):
            ax = axes[r, c]
            ax.plot(time, a_off[:, r], color="tab:red", lw=1.0, label="--robust off")
            ax.plot(time, a_on[:, r], color="tab:blue", lw=1.0, label="robust (default K = 4.5)")
            ax.plot(time, a_8[:, r], color="tab:green", lw=0.8, ls="--", label="--outlier-sigma 8")
            low, high = ax.get_ylim()
            ax.vlines(time[flagged], low, low + 0.04 * (high - low), color="k", lw=0.5,
                      label="frame with a sample left out (K = 4.5)")
            for s in on.swaps + on8.swaps:
                ax.axvspan(time[s.first], time[s.last], color="tab:orange", alpha=0.25, lw=0)
            ax.set_ylim(low, high)
            ax.set_ylabel(f"{joint} [°]", fontsize=8)
            if r == 0:
                ax.set_title(f"{name}, calibrated ({on.trial.n_frames} frames, {on.trial.rate:g} Hz)",
                             fontsize=9)
        axes[-1, c].set_xlabel("time [s]")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=8)
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    fig.savefig(path, dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="/work/shared/data/c3d", help="folder of the C3D samples")
    parser.add_argument("--figure", default="docs/robust_real.png")
    args = parser.parse_args()
    data = Path(args.data)
    urdf = resolve_urdf("human")
    skeleton = load_skeleton(urdf)
    marker_map = load_marker_map(default_map_path(urdf, "human"))
    serve, movement = read_trial(data / SERVE), read_trial(data / MOVEMENT)
    calibrations = {
        "tennis serve": (serve, [first_half(serve)], None, "first half of the serve"),
        "stair descent": (movement, [read_trial(data / STATIC)], 0, "Static_trial.c3d"),
    }
    rows, calibrated = [], {}
    for name, (trial, trials, static, used) in calibrations.items():
        cal = calibrate(skeleton, marker_map, trials, static=static)
        print(f"{name}: calibrated on {used} in {cal.seconds:.1f} s", flush=True)
        results = calibrated[name] = fits(cal.skeleton(), cal.marker_map, trial, SIGMAS)
        generic = fits(skeleton, marker_map, trial, SIGMAS[:1])
        rows += [row(name, "calibrated", K, results[f"{K:g}"], results["off"]) for K in SIGMAS]
        rows.append(row(name, "generic", SIGMAS[0], generic["4.5"], generic["off"]))
        print(*rows[-3:], sep="\n", flush=True)
    print(HEADER, *rows, sep="\n")
    print("\nstair descent, calibrated: RMS difference [°] to Plug-in-Gait's angles (after the mean)")
    print("| angle | --robust off | robust K = 4.5 | robust K = 8 |\n|---|---|---|---|")
    print(*pig_rows(data / MOVEMENT, calibrated["stair descent"]), sep="\n")
    figure(calibrated, args.figure)
    print(f"wrote {args.figure}")


if __name__ == "__main__":
    main()
