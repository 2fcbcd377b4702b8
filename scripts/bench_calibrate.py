"""Speed and accuracy of ``recon3d calibrate`` on a synthetic full-body subject, one core.

    python scripts/bench_calibrate.py [--static 2] [--dynamic 10] [--rate 100] [--runs 1]
                                      [--max-frames N]

The subject: the bundled ``human`` model with every segment scaled by a factor in 0.85–1.15
(left and right alike), every marker moved by 10 mm in its segment; a standing static trial
(``--static`` s) and a walking trial (``--dynamic`` s), both at ``--rate`` Hz with 2 mm noise.
Reported: the calibration's wall time (start, both solver stages, observability; no file IO),
the frames used, the iterations, the marker RMS before/after, and the errors of the factors of the
long bones (thigh, shank, upper arm, forearm).
"""

from __future__ import annotations

import os

for _variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import recon3d  # noqa: E402
from recon3d.calibrate.run import CalibrationOptions, calibrate  # noqa: E402
from recon3d.calibrate.scaling import ScalableModel  # noqa: E402
from recon3d.kinematics import Kinematics  # noqa: E402
from recon3d.markers import MarkerMap, MarkerSpec  # noqa: E402
from recon3d.model import Skeleton  # noqa: E402
from recon3d.synthetic import simulate, walking_motion  # noqa: E402

LONG_BONES = ("upperleg", "lowerleg", "upperarm", "lowerarm")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--static", type=float, default=2.0, help="static trial [s]")
    parser.add_argument("--dynamic", type=float, default=10.0, help="walking trial [s]")
    parser.add_argument("--rate", type=float, default=100.0)
    parser.add_argument("--runs", type=int, default=1)
    parser.add_argument("--max-frames", type=int, help="frames per dynamic trial (subsampling)")
    args = parser.parse_args()
    model = recon3d.load_model("human")
    skeleton, marker_map = model.skeleton, model.marker_map
    scalable = ScalableModel(skeleton, marker_map)
    rng = np.random.default_rng(0)
    s = rng.uniform(0.85, 1.15, scalable.n_segments)
    for a, b in scalable.segments.pairs():
        s[b] = s[a]
    d = rng.standard_normal((len(marker_map.markers), 3))
    d *= 0.010 / np.linalg.norm(d, axis=1, keepdims=True)
    positions = scalable.marker_positions(s, d)
    true_map = MarkerMap(tuple(MarkerSpec(m.name, m.frame, p)
                               for m, p in zip(marker_map.markers, positions, strict=True)))
    true_skeleton = Skeleton(scalable.model(s), skeleton.urdf, "free")
    kin = Kinematics(true_skeleton, true_map)
    walk = walking_motion(true_skeleton, args.dynamic, args.rate, seed=1)
    still = walking_motion(true_skeleton, args.static, args.rate, seed=2)
    still[:] = still[0]
    still[:, 7:] = 0.0
    trials = [simulate(kin, still, args.rate, noise_m=0.002, seed=3).trial,
              simulate(kin, walk, args.rate, noise_m=0.002, seed=4).trial]
    options = CalibrationOptions(max_frames=args.max_frames)
    times, result = [], None
    for _ in range(args.runs):
        result = calibrate(skeleton, marker_map, trials, static=0, options=options)
        times.append(result.seconds)
    errors = {name: 100 * (result.scales[name] / s[k] - 1)
              for k, name in enumerate(scalable.segments.names)
              if any(bone in name for bone in LONG_BONES)}
    print(f"full body, {args.static:g} s static + {args.dynamic:g} s walking at {args.rate:g} Hz "
          f"({sum(t.n_frames for t in trials)} frames): calibration {statistics.median(times):.1f} s "
          f"(median of {args.runs}), {sum(len(t.frames) for t in result.trials)} frames used, "
          f"{result.iterations} iterations")
    for t in result.trials:
        print(f"  {'static' if t.static else 'walking'}: marker RMS {t.before_mm:.1f} mm → "
              f"{t.after_mm:.1f} mm")
    print("  long-bone factor errors [%]: "
          + ", ".join(f"{k} {v:+.2f}" for k, v in errors.items()))


if __name__ == "__main__":
    main()
