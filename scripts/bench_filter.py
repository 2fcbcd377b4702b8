"""Benchmark of the Lie-group UKF and the unscented RTS smoother: frames per second and accuracy.

Simulates a walking trial (10 mm marker noise, a 0.6 s gap on one marker, 2 % random drop-outs),
fits it with Gauss–Newton, then times ``run_filter`` for ``ukf`` and ``smooth``, once with the noise
values given (the filter alone) and once with both estimated from the trial (σ from the residuals,
the process noise by the likelihood search). Prints frames/s (wall and CPU time of this process) and
the accuracy against the truth and the per-frame Cramér–Rao bound.

Run on one core: the script pins the BLAS to one thread before numpy loads.

    python scripts/bench_filter.py                # 60 s leg trial and 20 s full-body trial
    python scripts/bench_filter.py --leg-seconds 10 --human-seconds 0
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pinocchio as pin  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import recon3d  # noqa: E402
from recon3d.kinematics import Kinematics  # noqa: E402
from recon3d.solvers.filtering import FilterResult, run_filter  # noqa: E402
from recon3d.solvers.gauss_newton import fit_trajectory  # noqa: E402
from recon3d.synthetic import simulate, walking_motion  # noqa: E402

RATE = 100.0  # [Hz]
NOISE = 0.01  # [m]


def cramer_rao_std(kin: Kinematics, truth: np.ndarray, visible: np.ndarray) -> np.ndarray:
    """Per-coordinate bound [rad or m]: sqrt of the frame mean of σ² diag (JᵀJ)⁻¹ at the truth,
    over the frames whose visible markers determine the configuration."""
    variances = []
    for q, vis in zip(truth, visible, strict=True):
        J = (kin.evaluate(q).marker_jacobian * vis[:, None, None]).reshape(-1, kin.nv)
        if np.linalg.cond(J.T @ J) < 1e12:
            variances.append(np.diag(np.linalg.inv(J.T @ J)))
    return NOISE * np.sqrt(np.mean(variances, axis=0))


def timed(kin: Kinematics, positions: np.ndarray, gn, smooth: bool, given: FilterResult | None,
          ) -> tuple[FilterResult, float, float]:
    """run_filter with the noise values of ``given`` (or estimated); its result, wall and CPU [s]."""
    wall, cpu = time.perf_counter(), time.process_time()
    result = run_filter(kin, positions, kin.marker_map.weights, RATE, gn, smooth=smooth,
                        marker_noise=given.marker_noise_m if given else None,
                        process_noise=given.process_noise if given else None)
    return result, time.perf_counter() - wall, time.process_time() - cpu


def accuracy(kin: Kinematics, truth: np.ndarray, result: FilterResult, bound: np.ndarray,
             joints: np.ndarray) -> str:
    """Joint-angle RMS over the bound (after 0.5 s), calibration, unit quaternions, largest step
    over the median step in any coordinate of q."""
    err = np.array([pin.difference(kin.model, a, b) for a, b in zip(truth, result.q, strict=True)])
    after = slice(int(0.5 * RATE), None)
    ratio = np.sqrt(np.mean(err[after][:, joints] ** 2)) / np.sqrt(np.mean(bound[joints] ** 2))
    worst = np.max(np.sqrt(np.mean(err[after][:, joints] ** 2, axis=0)) / bound[joints])
    inside = np.mean(np.abs(err) <= 2 * result.std)
    step = np.abs(np.diff(result.q, axis=0))  # in the coordinates of q (the result CSV's)
    jump = np.max(step.max(axis=0) / np.median(step, axis=0))
    quat = np.max(np.abs(np.linalg.norm(result.q[:, 3:7], axis=1) - 1.0))
    return (f"joint RMS/bound {ratio:.3f} (worst joint {worst:.3f}), within ±2σ {100 * inside:.1f} %, "
            f"NIS/expected {result.nis_ratio:.3f}, max jump/median {jump:.2f}, "
            f"| |quat| − 1 | ≤ {quat:.1e}, restarts {len(result.restarts)}")


def bench(name: str, kin: Kinematics, seconds: float) -> None:
    """Simulate, fit, filter and smooth one trial; print throughput and accuracy."""
    truth = walking_motion(kin.skeleton, seconds, RATE)
    trial = simulate(kin, truth, RATE, noise_m=NOISE, gaps=True, dropout=0.02, seed=1).trial
    positions = trial.positions
    n = len(truth)
    t = time.perf_counter()
    gn = fit_trajectory(kin, positions, kin.marker_map.weights)
    gn_seconds = time.perf_counter() - t
    visible = np.all(np.isfinite(positions), axis=2)
    bound = cramer_rao_std(kin, truth, visible)
    mask = kin.skeleton.rotation_q_mask
    joints = np.array([j.idx_v for j in list(kin.model.joints)[1:] if j.nq == 1 and mask[j.idx_q]])
    print(f"\n{name}: {n} frames, nv {kin.nv}, {kin.n_markers} markers; Gauss–Newton "
          f"{n / gn_seconds:.0f} frames/s, {len(gn.failed)} failed")
    for method, smooth in (("ukf", False), ("smooth", True)):
        estimated, wall_e, cpu_e = timed(kin, positions, gn, smooth, None)
        fixed, wall_f, cpu_f = timed(kin, positions, gn, smooth, estimated)
        print(f"  {method:6s} noise given:     {n / wall_f:7.0f} frames/s wall, {n / cpu_f:7.0f} "
              f"frames/s CPU")
        print(f"  {method:6s} noise estimated: {n / wall_e:7.0f} frames/s wall, {n / cpu_e:7.0f} "
              f"frames/s CPU (process-noise search {estimated.tuning_seconds:.2f} s); "
              f"σ = {1000 * estimated.marker_noise_m:.2f} mm (true {1000 * NOISE:g}), "
              f"s = {estimated.process_noise:.3g}")
        print(f"         {accuracy(kin, truth, estimated, bound, joints)}")
    online_latency(kin, positions, estimated)


def online_latency(kin: Kinematics, positions: np.ndarray, offline: FilterResult) -> None:
    """``OnlineFilter.step`` over the trial (per-frame Gauss–Newton inside): latency per frame."""
    model = recon3d.Model(kin.skeleton, kin.marker_map, kin)
    online = recon3d.OnlineFilter(model, RATE, marker_noise=offline.marker_noise_m,
                                  process_noise=offline.process_noise)
    latency = []
    for z in positions:
        t = time.perf_counter()
        online.step(z)
        latency.append(time.perf_counter() - t)
    ms = 1000 * np.array(latency)
    print(f"  online step (Gauss–Newton + filter): median {np.median(ms):.3f} ms, 95 % "
          f"{np.percentile(ms, 95):.3f} ms, max {ms.max():.2f} ms")


def main() -> None:
    """Leg and full-body benchmarks."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--leg-seconds", type=float, default=60.0)
    parser.add_argument("--human-seconds", type=float, default=20.0)
    args = parser.parse_args()
    if args.leg_seconds > 0:
        bench("leg", recon3d.load_model("leg").kinematics, args.leg_seconds)
    if args.human_seconds > 0:
        bench("full body", recon3d.load_model("human").kinematics,
              args.human_seconds)


if __name__ == "__main__":
    main()
