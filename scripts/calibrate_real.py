"""Subject calibration on public real trials: marker RMS of ``recon3d fit`` before and after.

    python scripts/calibrate_real.py [--data ../shared/data/c3d] [--out CALIBRATION.md]

Cases (bundled full-body model ``human`` and its map):
- pycgm (a) static only: calibrate on Static_trial.c3d, fit Movement_trial.c3d;
- pycgm (b) static + the first half of Movement_trial.c3d, fit the second half;
- pycgm (c) motion only: the first half of Movement_trial.c3d, fit the second half;
- kineticstoolkit tennis serve: its first half (motion only), fit the second half;
"Generic" is the fit with the bundled model and map as they are. Marker RMS: mean over frames of
the per-frame RMS [mm]; failed: frames without a solution; seconds: the calibration's wall time.
"""

from __future__ import annotations

import os

for _variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

import argparse  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import recon3d  # noqa: E402
from recon3d.calibrate.run import calibrate  # noqa: E402
from recon3d.exceptions import Recon3dError  # noqa: E402
from recon3d.io import read_trial  # noqa: E402
from recon3d.trial import Trial  # noqa: E402


def halves(trial: Trial) -> tuple[Trial, Trial]:
    """The first and second half of a trial."""
    n = trial.n_frames // 2
    return (Trial(trial.labels, trial.time[:n], trial.positions[:n], f"{trial.source} [first half]"),
            Trial(trial.labels, trial.time[n:], trial.positions[n:], f"{trial.source} [second half]"))


def fit_stats(skeleton, marker_map, trial: Trial) -> tuple[float, int]:
    """Mean over frames of the per-frame marker RMS [mm], and the failed frames."""
    fit = recon3d.fit(recon3d.load_model(skeleton.model, map=marker_map), trial).result
    r = fit.residuals
    rows = np.isfinite(r).any(axis=1)
    per_frame = np.sqrt(np.nanmean(r[rows] ** 2, axis=1))
    return float(1000 * per_frame.mean()), len(fit.failed)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default=str(Path(__file__).resolve().parents[2] / "shared/data/c3d"))
    parser.add_argument("--out", help="write the Markdown table here as well")
    args = parser.parse_args()
    data = Path(args.data)
    model = recon3d.load_model("human")
    skeleton, marker_map = model.skeleton, model.marker_map
    static = read_trial(data / "pycgm/Static_trial.c3d")
    movement = read_trial(data / "pycgm/Movement_trial.c3d")
    first, second = halves(movement)
    serve_first, serve_second = halves(read_trial(data / "kineticstoolkit/kinematics_tennis_serve.c3d"))
    cases = [
        ("pycgm (a) static only", [static], 0, movement),
        ("pycgm (b) static + first half", [static, first], 0, second),
        ("pycgm (c) motion only (first half)", [first], None, second),
        ("tennis serve, first half (motion only)", [serve_first], None, serve_second),
    ]
    lines = ["| case | fitted trial | generic: RMS mm (failed) | calibrated: RMS mm (failed) | "
             "calibration s |", "|---|---|---|---|---|"]
    for label, trials, static_index, target in cases:
        generic = fit_stats(skeleton, marker_map, target)
        try:
            result = calibrate(skeleton, marker_map, trials, static=static_index)
            after = fit_stats(result.skeleton(), result.marker_map, target)
            cell, seconds = f"{after[0]:.1f} ({after[1]})", f"{result.seconds:.1f}"
        except Recon3dError as exc:
            cell, seconds = f"error: {exc}", "–"
        lines.append(f"| {label} | {Path(target.source.split(' [')[0]).name}"
                     f"{' [' + target.source.split(' [')[1] if ' [' in target.source else ''} | "
                     f"{generic[0]:.1f} ({generic[1]}) | {cell} | {seconds} |")
        print(lines[-1], flush=True)
    table = "\n".join(lines)
    print(table)
    if args.out:
        Path(args.out).write_text(table + "\n")


if __name__ == "__main__":
    main()
