"""Benchmark of the Lie-group UKF and the unscented RTS smoother on the default path, beside biorbd's
extended Kalman filter on the same trial and model in the same run.

Simulates a walking trial (10 mm marker noise, a 0.6 s gap on one marker, 2 % random drop-outs) of
the leg (60 s) and the full body (20 s), fits it with Gauss–Newton, then measures:

- frames/s of ``run_filter`` for ``ukf`` and ``smooth`` with both noise levels estimated from the
  trial (σ from the residuals, the process noise by the likelihood search: the default path), CPU
  time of the process, median of ``--runs``; the noise estimation's share of the filter's wall time;
- the whole solve of ``recon3d fit --method ukf|smooth``: Gauss–Newton with the robust gate (CPU
  time, median of ``--runs``) and then the filter, frames / (their sum);
- accuracy against the truth and the per-frame Cramér–Rao bound;
- ``OnlineFilter.step`` latency (median, 95 %), and the part of it spent in the per-frame
  Gauss–Newton (``FrameTracker.step``);
- the smoother's memory: ``tracemalloc`` peak of one run over the frames [kB/frame];
- ``recon3d fit --method ukf|smooth`` as a process on the trial written as C3D (wall time,
  interpreter start and file IO included);
- biorbd 1.12's ``KalmanReconsMarkers`` (``--biorbd-python``, run by ``biorbd_ekf.py``) on the same
  markers with a bioMod written from the same Pinocchio model (checked: the same marker positions
  to 1e-12 m at a test configuration): frames/s and joint-angle accuracy.

Everything runs twice (``--busy both``, the default): quiet with ``OPENBLAS_NUM_THREADS=1``, then
with ``OPENBLAS_NUM_THREADS`` unset and a CPU-bound process beside the benchmark.

    python scripts/bench_filter.py                     # 60 s leg and 20 s full-body trials
    python scripts/bench_filter.py --leg-seconds 10 --human-seconds 0 --busy no
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pinocchio as pin

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import recon3d  # noqa: E402
from recon3d.kinematics import Kinematics  # noqa: E402
from recon3d.solvers import gauss_newton  # noqa: E402
from recon3d.solvers.filtering import FilterResult, run_filter  # noqa: E402
from recon3d.solvers.gauss_newton import fit_trajectory  # noqa: E402
from recon3d.synthetic import simulate, walking_motion  # noqa: E402

RATE = 100.0  # [Hz]
NOISE = 0.01  # [m]
PEERS = Path("/work/venv-peers/bin/python")
BLAS_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
AXES = {"JointModelRX": np.eye(3)[0], "JointModelRY": np.eye(3)[1], "JointModelRZ": np.eye(3)[2]}


def cramer_rao_std(kin: Kinematics, truth: np.ndarray, visible: np.ndarray) -> np.ndarray:
    """Per-coordinate bound [rad or m]: sqrt of the frame mean of σ² diag (JᵀJ)⁻¹ at the truth,
    over the frames whose visible markers determine the configuration."""
    variances = []
    for q, vis in zip(truth, visible, strict=True):
        J = (kin.evaluate(q).marker_jacobian * vis[:, None, None]).reshape(-1, kin.nv)
        if np.linalg.cond(J.T @ J) < 1e12:
            variances.append(np.diag(np.linalg.inv(J.T @ J)))
    return NOISE * np.sqrt(np.mean(variances, axis=0))


def joint_columns(kin: Kinematics) -> np.ndarray:
    """Tangent indices of the 1-dof rotational joints."""
    mask = kin.skeleton.rotation_q_mask
    return np.array([j.idx_v for j in list(kin.model.joints)[1:] if j.nq == 1 and mask[j.idx_q]])


def accuracy(kin: Kinematics, truth: np.ndarray, result: FilterResult, bound: np.ndarray) -> dict:
    """Joint-angle RMS over the bound after 0.5 s (all and worst joint), ±2σ coverage, NIS ratio."""
    joints = joint_columns(kin)
    err = np.array([pin.difference(kin.model, a, b) for a, b in zip(truth, result.q, strict=True)])
    after = slice(int(0.5 * RATE), None)
    rms = np.sqrt(np.mean(err[after][:, joints] ** 2, axis=0))
    return {"rms_over_bound": float(np.sqrt(np.mean(rms**2)) / np.sqrt(np.mean(bound[joints] ** 2))),
            "worst_joint": float(np.max(rms / bound[joints])),
            "within_2sigma": float(np.mean(np.abs(err) <= 2 * result.std)),
            "nis_ratio": result.nis_ratio, "restarts": len(result.restarts)}


def filter_rates(kin: Kinematics, positions: np.ndarray, gn, runs: int) -> dict:
    """Frames/s (CPU) of ``ukf`` and ``smooth`` with the noise estimated, and the estimation's share:
    the median of ``runs``, the two methods alternating (a slow spell of the machine then touches
    one run of each rather than every run of one)."""
    n, methods = len(positions), ("ukf", "smooth")
    seconds, tuning, results = ({m: [] for m in methods} for _ in range(3))
    for _ in range(runs):
        for method in methods:
            cpu = time.process_time()
            result = run_filter(kin, positions, kin.marker_map.weights, RATE, gn,
                                smooth=method == "smooth")
            seconds[method].append(time.process_time() - cpu)
            tuning[method].append(result.tuning_seconds / result.solve_seconds)  # both wall time
            results[method] = result
    return {m: {"frames_per_second": n / float(np.median(seconds[m])),
                "noise_estimation_share": float(np.median(tuning[m])),
                "result": results[m]} for m in methods}


def smoother_memory(kin: Kinematics, positions: np.ndarray, gn, given: FilterResult) -> float:
    """tracemalloc peak of one smoother run (noise given) per frame [kB]."""
    tracemalloc.start()
    run_filter(kin, positions, kin.marker_map.weights, RATE, gn, smooth=True,
               marker_noise=given.marker_noise_m, process_noise=given.process_noise)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return peak / len(positions) / 1e3


def online_latency(kin: Kinematics, positions: np.ndarray, offline: FilterResult) -> dict:
    """``OnlineFilter.step`` over the trial: latency [ms] and the per-frame Gauss–Newton's share."""
    model = recon3d.Model(kin.skeleton, kin.marker_map, kin)
    online = recon3d.OnlineFilter(model, RATE, marker_noise=offline.marker_noise_m,
                                  process_noise=offline.process_noise)
    tracker_step, spent = gauss_newton.FrameTracker.step, [0.0]

    def timed(self, z):
        t = time.perf_counter()
        try:
            return tracker_step(self, z)
        finally:
            spent[0] += time.perf_counter() - t

    latency = []
    gauss_newton.FrameTracker.step = timed
    try:
        for z in positions:
            t = time.perf_counter()
            online.step(z)
            latency.append(time.perf_counter() - t)
    finally:
        gauss_newton.FrameTracker.step = tracker_step
    ms = 1000 * np.array(latency)
    return {"median_ms": float(np.median(ms)), "p95_ms": float(np.percentile(ms, 95)),
            "gauss_newton_ms": 1000 * spent[0] / len(ms)}


def process_rates(name: str, kin: Kinematics, trial, folder: Path) -> dict:
    """Frames/s of ``recon3d fit --method ukf|smooth`` as a process (wall time) on a C3D file."""
    from recon3d.io import write_c3d

    c3d = folder / f"{name}.c3d"
    write_c3d(c3d, kin.marker_map.names, trial.time, trial.positions)
    out = {}
    for method in ("ukf", "smooth"):
        command = [sys.executable, "-m", "recon3d", "fit", "--urdf", name, "--markers", str(c3d),
                   "--method", method, "--out", str(folder / "fit.csv"), "--quiet"]
        t = time.perf_counter()
        subprocess.run(command, check=True, env=dict(os.environ, PYTHONPATH=str(ROOT)), cwd=folder)
        out[method] = trial.n_frames / (time.perf_counter() - t)
    return out


def _axis_to_x(axis: np.ndarray) -> np.ndarray:
    """A rotation R with R e_x = ``axis`` (unit)."""
    a = axis / np.linalg.norm(axis)
    helper = np.eye(3)[2] if abs(a[2]) < 0.9 else np.eye(3)[1]
    b = np.cross(helper, a)
    b /= np.linalg.norm(b)
    return np.column_stack([a, b, np.cross(a, b)])


def biomod(kin: Kinematics) -> str:
    """The model as a bioMod: one segment per Pinocchio joint (the free flyer as translations xyz
    and rotations xyz, a revolute joint as a rotation about its segment's x axis, the segment frame
    turned so that x is the joint axis), markers in their joint's segment. Joint angles are the
    same as Pinocchio's; q = (root translation, root x-y-z angles, joint angles in joint order)."""
    model = kin.model
    turns: dict[int, np.ndarray] = {0: np.eye(3)}  # biorbd segment frame = Pinocchio joint frame · R
    lines = ["version 4", ""]
    for j in range(1, model.njoints):
        joint, name, parent = model.joints[j], model.names[j], model.parents[j]
        kind = joint.shortname()
        if kind == "JointModelFreeFlyer":
            turns[j], dofs = np.eye(3), ["    translations xyz", "    rotations xyz"]
        elif kind in AXES or kind == "JointModelRevoluteUnaligned":
            axis = AXES[kind] if kind in AXES else np.asarray(joint.extract().axis, dtype=float)
            turns[j], dofs = _axis_to_x(axis), ["    rotations x"]
        else:
            raise ValueError(f"joint {name}: {kind} has no bioMod counterpart here")
        placement = model.jointPlacements[j]
        T = np.eye(4)
        T[:3, :3] = turns[parent].T @ placement.rotation @ turns[j]
        T[:3, 3] = turns[parent].T @ placement.translation
        lines += [f"segment {name}"] + ([f"    parent {model.names[parent]}"] if parent else [])
        lines += ["    rtinmatrix 1", "    rt"]
        lines += ["        " + " ".join(f"{v:.17g}" for v in row) for row in T]
        lines += [*dofs, "endsegment", ""]
    for name, joint, local in zip(kin.marker_map.names, kin.marker_joints, kin.marker_local,
                                  strict=True):
        position = turns[int(joint)].T @ local
        lines += [f"marker {name}", f"    parent {model.names[int(joint)]}",
                  "    position " + " ".join(f"{v:.17g}" for v in position), "endmarker", ""]
    return "\n".join(lines)


def biorbd_configuration(kin: Kinematics, q: np.ndarray) -> np.ndarray:
    """Pinocchio's configuration of a biorbd q of ``biomod``'s model."""
    out = np.zeros(kin.nq)
    out[:3] = q[:3]
    R = pin.exp3(np.eye(3)[0] * q[3]) @ pin.exp3(np.eye(3)[1] * q[4]) @ pin.exp3(np.eye(3)[2] * q[5])
    out[3:7] = pin.Quaternion(R).coeffs()
    out[7:] = q[6:]
    return out


def run_biorbd(kin: Kinematics, positions: np.ndarray, truth: np.ndarray, bound: np.ndarray,
               python: Path, folder: Path) -> dict:
    """biorbd's EKF on the trial: frames/s (CPU of its filter loop), joint-angle accuracy, and the
    check that its model puts the markers where Pinocchio does."""
    check = np.random.default_rng(0).uniform(-0.5, 0.5, kin.nq - 1)
    source, target = folder / "biorbd_in.npz", folder / "biorbd_out.npz"
    np.savez(source, biomod=biomod(kin), positions=positions, rate=RATE, q_check=check)
    done = subprocess.run([str(python), str(ROOT / "scripts" / "biorbd_ekf.py"), str(source),
                           str(target)], capture_output=True, text=True, check=False)
    if done.returncode != 0:
        return {"error": done.stderr.strip().splitlines()[-1] if done.stderr else "failed"}
    out = np.load(target)
    mismatch = float(np.abs(out["markers_check"] -
                            kin.marker_positions(biorbd_configuration(kin, check))).max())
    joints = joint_columns(kin)
    err = out["q"][:, 6:][:, joints - 6] - truth[:, 7:][:, joints - 6]
    err = (err + np.pi) % (2 * np.pi) - np.pi
    rms = np.sqrt(np.mean(err[int(0.5 * RATE):] ** 2, axis=0))
    return {"frames_per_second": len(positions) / float(out["seconds"]),
            "rms_over_bound": float(np.sqrt(np.mean(rms**2)) / np.sqrt(np.mean(bound[joints] ** 2))),
            "worst_joint": float(np.max(rms / bound[joints])), "model_mismatch_m": mismatch}


def bench(name: str, seconds: float, runs: int, python: Path | None) -> dict:
    """Every figure of one model."""
    kin = recon3d.load_model(name).kinematics
    truth = walking_motion(kin.skeleton, seconds, RATE)
    trial = simulate(kin, truth, RATE, noise_m=NOISE, gaps=True, dropout=0.02, seed=1).trial
    positions = trial.positions
    gn_seconds = []
    for _ in range(runs):
        cpu = time.process_time()
        gn = fit_trajectory(kin, positions, kin.marker_map.weights)
        gn_seconds.append(time.process_time() - cpu)
    gn_cpu = float(np.median(gn_seconds))
    bound = cramer_rao_std(kin, truth, np.all(np.isfinite(positions), axis=2))
    rates = filter_rates(kin, positions, gn, runs)
    n = len(positions)
    row = {"model": name, "frames": n, "nv": kin.nv, "gauss_newton_frames_per_second": n / gn_cpu}
    results = {method: figures.pop("result") for method, figures in rates.items()}
    for method, figures in rates.items():
        row[method] = {**figures, **accuracy(kin, truth, results[method], bound)}
        # the whole solve of ``recon3d fit --method ukf|smooth``: Gauss–Newton, then the filter
        row[method]["whole_solve_frames_per_second"] = n / (gn_cpu + n / figures["frames_per_second"])
    result = results["smooth"]
    row["smoother_kB_per_frame"] = smoother_memory(kin, positions, gn, result)
    row["online"] = online_latency(kin, positions, result)
    with tempfile.TemporaryDirectory() as tmp:
        row["process_frames_per_second"] = process_rates(name, kin, trial, Path(tmp))
        if python is not None and python.exists():
            row["biorbd_ekf"] = run_biorbd(kin, positions, truth, bound, python, Path(tmp))
    return row


def child(args: argparse.Namespace) -> None:
    """One load condition: every model's figures as JSON lines."""
    for name, seconds in (("leg", args.leg_seconds), ("human", args.human_seconds)):
        if seconds > 0:
            print(json.dumps(bench(name, seconds, args.runs, args.biorbd_python)), flush=True)


def table(rows: dict[str, list[dict]]) -> str:
    """Markdown table: one line per model and load."""
    header = ["model", "load", "frames", "ukf frames/s", "smooth frames/s",
              "whole solve ukf / smooth frames/s", "noise estimation",
              "ukf RMS/CRB", "smooth RMS/CRB", "±2σ ukf / smooth", "online step median (GN)",
              "online 95 %", "smoother kB/frame", "process ukf / smooth frames/s",
              "biorbd EKF frames/s", "biorbd RMS/CRB"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for load, models in rows.items():
        for r in models:
            ekf = r.get("biorbd_ekf", {})
            ekf_fps = f"{ekf['frames_per_second']:,.0f}" if "frames_per_second" in ekf else ekf.get(
                "error", "—")
            ekf_rms = f"{ekf['rms_over_bound']:.2f}" if "rms_over_bound" in ekf else "—"
            u, s, o = r["ukf"], r["smooth"], r["online"]
            p = r["process_frames_per_second"]
            lines.append("| " + " | ".join([
                f"{r['model']} (nv {r['nv']})", load, f"{r['frames']:,}",
                f"{u['frames_per_second']:,.0f}", f"{s['frames_per_second']:,.0f}",
                f"{u['whole_solve_frames_per_second']:,.0f} / {s['whole_solve_frames_per_second']:,.0f}",
                f"{100 * u['noise_estimation_share']:.0f} % / {100 * s['noise_estimation_share']:.0f} %",
                f"{u['rms_over_bound']:.3f}", f"{s['rms_over_bound']:.3f}",
                f"{100 * u['within_2sigma']:.1f} / {100 * s['within_2sigma']:.1f} %",
                f"{o['median_ms']:.2f} ms ({o['gauss_newton_ms']:.2f})", f"{o['p95_ms']:.2f} ms",
                f"{r['smoother_kB_per_frame']:.1f}", f"{p['ukf']:,.0f} / {p['smooth']:,.0f}",
                ekf_fps, ekf_rms]) + " |")
    return "\n".join(lines)


def main() -> None:
    """Run the load conditions in child processes; print the table (and the JSON)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--leg-seconds", type=float, default=60.0)
    parser.add_argument("--human-seconds", type=float, default=20.0)
    parser.add_argument("--runs", type=int, default=5, help="timed runs per filter (median)")
    parser.add_argument("--busy", choices=("both", "no", "only"), default="both")
    parser.add_argument("--biorbd-python", type=Path, default=PEERS,
                        help="an interpreter with biorbd for its EKF (skipped if missing)")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args)
        return
    rows: dict[str, list[dict]] = {}
    for load in {"both": ["quiet", "busy"], "no": ["quiet"], "only": ["busy"]}[args.busy]:
        env = {k: v for k, v in os.environ.items() if k not in BLAS_VARIABLES}
        if load == "quiet":
            env.update(dict.fromkeys(BLAS_VARIABLES, "1"))
        command = [sys.executable, __file__, "--child", "--leg-seconds", str(args.leg_seconds),
                   "--human-seconds", str(args.human_seconds), "--runs", str(args.runs),
                   "--biorbd-python", str(args.biorbd_python)]
        burner = (subprocess.Popen([sys.executable, "-c", "while True: pass"])
                  if load == "busy" else None)
        try:
            done = subprocess.run(command, env=env, capture_output=True, text=True, check=True)
        finally:
            if burner is not None:
                burner.kill()
                burner.wait()
        rows[load] = [json.loads(line) for line in done.stdout.splitlines() if line.startswith("{")]
        for row in rows[load]:
            print(json.dumps({"load": load, **row}), file=sys.stderr)
    print(f"load average {os.getloadavg()[0]:.2f}; quiet: OPENBLAS_NUM_THREADS=1; busy: unset, "
          f"a CPU-bound process beside\n")
    print(table(rows))


if __name__ == "__main__":
    main()
