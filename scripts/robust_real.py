"""Robust reconstruction on real trials: what is left out, which labels are exchanged back, and the
joint angles with and without it (``--robust on`` vs ``off``), as a table and a figure.

    python scripts/robust_real.py [--data /work/shared/data/c3d] [--figure docs/robust_real.png]

The trials are kineticstoolkit's tennis serve and pycgm's stair-descent movement trial, fitted with
the bundled full body (``--urdf human``, its default map) by Gauss–Newton. The model is not scaled
to the subjects (no calibration yet), so the marker residuals are tens of millimetres and σ, the
noise the gate measures against, is estimated from them.
"""

from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from recon3d.io import read_trial  # noqa: E402
from recon3d.markers import load_marker_map  # noqa: E402
from recon3d.model import default_map_path, load_skeleton, resolve_urdf  # noqa: E402
from recon3d.pipeline import FitResult, run_fit  # noqa: E402
from recon3d.solvers.robust import RobustSettings  # noqa: E402

TRIALS = {
    "tennis serve": "kineticstoolkit/kinematics_tennis_serve.c3d",
    "stair descent": "pycgm/Movement_trial.c3d",
}
JOINTS = ("right_shoulder_Z", "right_elbow_Z", "right_hip_Z", "right_knee_Z", "left_knee_Z")


def _summary(name: str, on: FitResult, off: FitResult) -> str:
    """One markdown table row: frames, failed (on/off), samples left out, the most flagged markers,
    swaps, marker RMS (on/off), frames/s (on/off), largest joint-angle difference."""
    names = on.kin.marker_map.names
    samples = int(np.isfinite(on.measured).all(axis=2).sum())
    per_marker = Counter(names[o.marker] for o in on.outliers).most_common(3)
    swaps = ", ".join(f"{names[s.markers[0]]}↔{names[s.markers[1]]} {s.first}–{s.last}"
                      for s in on.swaps) or "none"
    both = np.isfinite(on.q).all(axis=1) & np.isfinite(off.q).all(axis=1)
    diff = np.degrees(np.abs(_angles(on)[both] - _angles(off)[both]))
    rms = [1000 * np.sqrt(np.nanmean(r.residuals**2)) for r in (on, off)]
    fps = [r.trial.n_frames / r.solve_seconds for r in (on, off)]
    return (
        f"| {name} | {on.trial.n_frames} | {len(on.failed)} / {len(off.failed)} | "
        f"{len(on.outliers)} ({100 * len(on.outliers) / samples:.2f} %) | "
        f"{', '.join(f'{m} {c}' for m, c in per_marker) or 'none'} | {swaps} | "
        f"{rms[0]:.1f} / {rms[1]:.1f} | {fps[0]:.0f} / {fps[1]:.0f} | "
        f"{np.median(diff):.2f}° / {diff.max():.1f}° |"
    )


def _angles(result: FitResult) -> np.ndarray:
    """The ``JOINTS`` angles [rad] (n, len(JOINTS)), their q columns."""
    return result.q[:, [result.skeleton.q_names.index(j) for j in JOINTS]]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="/work/shared/data/c3d", help="folder of the C3D samples")
    parser.add_argument("--figure", default="docs/robust_real.png")
    args = parser.parse_args()
    urdf = resolve_urdf("human")
    skeleton = load_skeleton(urdf)
    marker_map = load_marker_map(default_map_path(urdf, "human"))
    fits = {}
    for name, path in TRIALS.items():
        trial = read_trial(Path(args.data) / path)
        fits[name] = [run_fit(skeleton, marker_map, trial, robust=RobustSettings(enabled=enabled))
                      for enabled in (True, False)]
    print("| trial | frames | failed (on / off) | samples left out | most left out | swaps "
          "undone (frames) | marker RMS mm (on / off) | frames/s (on / off) | "
          "joint-angle change median / max |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, (on, off) in fits.items():
        print(_summary(name, on, off))

    fig, axes = plt.subplots(len(JOINTS), len(TRIALS), figsize=(12, 2.2 * len(JOINTS)), sharex="col")
    for c, (name, (on, off)) in enumerate(fits.items()):
        time = on.trial.time - on.trial.time[0]
        a_on, a_off = np.degrees(_angles(on)), np.degrees(_angles(off))
        flagged = np.zeros(on.trial.n_frames, bool)
        flagged[[o.frame for o in on.outliers]] = True
        for r, joint in enumerate(JOINTS):
            ax = axes[r, c]
            ax.plot(time, a_off[:, r], color="tab:red", lw=1.0, label="--robust off")
            ax.plot(time, a_on[:, r], color="tab:blue", lw=1.0, label="robust (default)")
            low, high = ax.get_ylim()
            ax.vlines(time[flagged], low, low + 0.04 * (high - low), color="k", lw=0.5,
                      label="frame with a sample left out")
            ax.set_ylim(low, high)
            ax.set_ylabel(f"{joint} [°]", fontsize=8)
            if r == 0:
                ax.set_title(f"{name} ({on.trial.n_frames} frames, {on.trial.rate:g} Hz)")
        axes[-1, c].set_xlabel("time [s]")
    axes[0, 0].legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(args.figure, dpi=110)
    print(f"wrote {args.figure}")


if __name__ == "__main__":
    main()
