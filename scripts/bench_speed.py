"""Gauss–Newton speed, end to end, against OpenSim's IK on the same trial (run by ``bench.py``).

For the leg and the full body, a synthetic walking trial (100 Hz, σ 2 mm, occlusion + 0.5 %
drop-outs) is written as C3D and TRC. Measured, paired in the same run:

- solve alone: ``fit_trajectory`` frames/s (median of the runs, one core), µs per frame split into
  kinematics (``Kinematics.evaluate`` / ``marker_positions``), step (Cholesky or QP:
  ``FrameSolver._step``) and the rest of the Python solver, from one instrumented run;
- IO: reading and validating the C3D, writing the result CSV (µs per frame, and % of the solve);
- process: ``recon3d fit`` (default flags, ``--quiet``) as a subprocess, wall time including the
  interpreter start, imports, file reading and writing; with ``--jobs 1`` and ``--jobs N``;
- OpenSim 4.6 (when ``--opensim-python`` points to an interpreter with ``opensim``): the same trial
  (TRC) on the same model (built by ``scripts/opensim_ik.py``), the ``InverseKinematicsSolver``
  tracking loop alone, and its accuracy against the truth beside recon3d's;
- biorbd 1.12 (when ``--biorbd-python`` points to an interpreter with ``biorbd``): the same markers
  on the same model (a .bioMod written by ``scripts/biorbd_ik.py``), ``InverseKinematics.solve``
  alone (scipy least squares per frame), and its accuracy.

Everything is run a second time with a CPU-bound process beside it (``--busy``: both; the default).
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from recon3d.io import read_trial, write_c3d, write_result_csv, write_trc
from recon3d.kinematics import Kinematics
from recon3d.limits import JointLimits
from recon3d.markers import load_marker_map
from recon3d.model import default_map_path, load_skeleton, resolve_urdf
from recon3d.solvers.gauss_newton import FrameSolver, fit_trajectory
from recon3d.synthetic import simulate, walking_motion

ROOT = Path(__file__).resolve().parents[1]
PEERS = Path("/work/venv-peers/bin/python")
RATE = 100.0
HUMAN_SECONDS = 20.0  # at most, for the full body: OpenSim solves it at about 50 frames/s


@dataclass
class Trial:
    """A model and its synthetic trial on disk."""

    name: str
    urdf: str
    kin: Kinematics
    weights: np.ndarray
    truth: np.ndarray
    positions: np.ndarray  # map order [m]
    c3d: Path
    trc: Path

    @property
    def frames(self) -> int:
        return len(self.truth)


def make_trial(name: str, seconds: float, folder: Path) -> Trial:
    """Simulate ``seconds`` of walking for a bundled model; write it as C3D and TRC (mm)."""
    urdf = resolve_urdf(name)
    skeleton = load_skeleton(urdf)
    marker_map = load_marker_map(default_map_path(urdf, name))
    kin = Kinematics(skeleton, marker_map)
    seed = 1 if name == "human" else 0
    truth = walking_motion(skeleton, seconds, RATE, seed=seed)
    sim = simulate(kin, truth, RATE, noise_m=0.002, gaps=True, dropout=0.005, seed=seed)
    c3d, trc = folder / f"{name}.c3d", folder / f"{name}.trc"
    write_c3d(c3d, marker_map.names, sim.trial.time, sim.trial.positions)
    write_trc(trc, marker_map.names, sim.trial.time, sim.trial.positions)
    # OpenSim's TRC reader drops trailing empty fields (missing last markers): write NaN instead.
    lines = trc.read_text().split("\n")
    lines[6:] = ["\t".join(v or "NaN" for v in line.split("\t")) if line else line
                 for line in lines[6:]]
    trc.write_text("\n".join(lines))
    urdf_arg = "human" if name == "human" else str(urdf)
    return Trial(name, urdf_arg, kin, marker_map.weights, truth, sim.trial.positions, c3d, trc)


def solve_rates(trial: Trial, runs: int) -> list[float]:
    """Frames/s of the solve alone, one per run."""
    return [trial.frames / fit_trajectory(trial.kin, trial.positions, trial.weights).solve_seconds
            for _ in range(runs)]


def split(trial: Trial) -> dict[str, float]:
    """µs per frame in kinematics, step (Cholesky / QP) and the rest, from an instrumented run."""
    spent = {"kinematics": 0.0, "step": 0.0}
    kin = trial.kin
    originals = {"evaluate": kin.evaluate, "marker_positions": kin.marker_positions}

    def timed(function, bucket):
        def wrapper(*args):
            t = time.perf_counter()
            try:
                return function(*args)
            finally:
                spent[bucket] += time.perf_counter() - t
        return wrapper

    step = FrameSolver._step
    kin.evaluate = timed(originals["evaluate"], "kinematics")
    kin.marker_positions = timed(originals["marker_positions"], "kinematics")
    FrameSolver._step = timed(step, "step")
    try:
        fit = fit_trajectory(kin, trial.positions, trial.weights)
    finally:
        FrameSolver._step = step
        del kin.evaluate, kin.marker_positions
    total = fit.solve_seconds
    out = {k: 1e6 * v / trial.frames for k, v in spent.items()}
    out["python"] = 1e6 * total / trial.frames - out["kinematics"] - out["step"]
    out["iterations"] = float(fit.iterations[fit.iterations > 0].mean())
    return out


def io_costs(trial: Trial, folder: Path, runs: int) -> dict[str, float]:
    """µs per frame of reading (and validating) the C3D and of writing the result CSV."""
    names = [f"q{i}" for i in range(trial.kin.nq)]
    q = trial.truth
    read, write = [], []
    for _ in range(runs):
        t = time.perf_counter()
        loaded = read_trial(trial.c3d)
        read.append(time.perf_counter() - t)
        t = time.perf_counter()
        write_result_csv(folder / "out.csv", loaded.time, q, names)
        write.append(time.perf_counter() - t)
    return {"read": 1e6 * min(read) / trial.frames, "write": 1e6 * min(write) / trial.frames}


def process_seconds(trial: Trial, folder: Path, jobs: int) -> float:
    """Wall time [s] of ``recon3d fit`` as a subprocess (default flags, --quiet)."""
    command = [sys.executable, "-m", "recon3d", "fit", "--urdf", trial.urdf, "--markers",
               str(trial.c3d), "--out", str(folder / "fit.csv"), "--quiet", "--jobs", str(jobs)]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    t = time.perf_counter()
    subprocess.run(command, check=True, env=env, cwd=folder)
    return time.perf_counter() - t


def opensim_spec(trial: Trial) -> dict:
    """The model as bodies per Pinocchio joint for ``opensim_ik.py``: placements, axes, limits,
    markers (positions in their joint's frame)."""
    model = trial.kin.model
    limits = JointLimits.from_model(model)
    limited = dict(zip(limits.names, zip(limits.lower, limits.upper, strict=True), strict=True))
    joints = []
    for j in range(1, model.njoints):
        joint, name = model.joints[j], model.names[j]
        placement = model.jointPlacements[j]
        kind = joint.shortname()
        entry = {"name": name, "body": f"{name}_body",
                 "parent": None if model.parents[j] == 0 else f"{model.names[model.parents[j]]}_body",
                 "xyz": placement.translation.tolist(), "R": placement.rotation.tolist(),
                 "limits": [float(v) for v in limited[name]] if name in limited else None}
        if kind == "JointModelFreeFlyer":
            entry["type"] = "free"
        else:
            if kind.startswith("JointModelR"):
                entry["type"], target = "revolute", 2  # OpenSim PinJoint: about Z
            else:
                entry["type"], target = "prismatic", 0  # SliderJoint: along X
            axis = joint.extract().axis if "Unaligned" in kind else np.eye(3)["XYZ".index(kind[-1])]
            entry["axis_frame"] = _frame_with_axis(np.asarray(axis, float), target).tolist()
        joints.append(entry)
    kin = trial.kin
    markers = [{"name": n, "body": f"{model.names[int(j)]}_body", "xyz": p.tolist()}
               for n, j, p in zip(kin.marker_map.names, kin.marker_joints, kin.marker_local,
                                  strict=True)]
    return {"name": trial.name, "joints": joints, "markers": markers}


def _frame_with_axis(axis: np.ndarray, column: int) -> np.ndarray:
    """A rotation matrix whose column ``column`` is the unit ``axis``."""
    a = axis / np.linalg.norm(axis)
    helper = np.eye(3)[int(np.argmin(np.abs(a)))]
    b = np.cross(a, helper)
    b /= np.linalg.norm(b)
    c = np.cross(a, b)
    columns = [None, None, None]
    columns[column], columns[(column + 1) % 3], columns[(column + 2) % 3] = a, b, c
    return np.column_stack(columns)


def run_peer(tool: str, trial: Trial, folder: Path, python: Path) -> dict | None:
    """IK of the trial by ``opensim`` (the TRC) or ``biorbd`` (the markers as .npy) in its own
    interpreter (``scripts/<tool>_ik.py``); None when it cannot run."""
    spec = folder / f"{trial.name}_{tool}.json"
    spec.write_text(json.dumps(opensim_spec(trial)))
    data = trial.trc
    if tool == "biorbd":
        data = folder / f"{trial.name}_markers.npy"
        np.save(data, trial.positions)
    out = folder / f"{trial.name}_{tool}_out.json"
    script = Path(__file__).with_name(f"{tool}_ik.py")
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    done = subprocess.run([str(python), str(script), str(spec), str(data), str(out)],
                          capture_output=True, text=True, check=False, env=env)
    if done.returncode != 0:
        print(f"{tool} failed on {trial.name}: {done.stderr.strip()[-500:]}", file=sys.stderr)
        return None
    return json.loads(out.read_text())


def peer_rms_deg(trial: Trial, names: list[str], results: list[dict]) -> float | None:
    """``coordinate_rms_deg`` of a peer's last run (None when it did not run)."""
    if not results:
        return None
    q = np.array([[np.nan if v is None else v for v in row] for row in results[-1]["q"]])
    order = [results[-1]["names"].index(n) for n in names]
    return coordinate_rms_deg(trial, names, q[:, order])


def peer_fps(results: list[dict]) -> float | None:
    """Median frames/s of a peer's runs (None when it did not run)."""
    if not results:
        return None
    return statistics.median(r["frames"] / r["seconds"] for r in results)


def coordinate_rms_deg(trial: Trial, names: list[str], q: np.ndarray) -> float:
    """Median over the 1-dof coordinates ``names`` of the RMS error [deg] against the truth."""
    model = trial.kin.model
    index = [model.joints[model.getJointId(n)].idx_q for n in names]
    error = q - trial.truth[:, index]
    good = np.isfinite(error).all(axis=1)
    return float(np.degrees(np.median(np.sqrt(np.mean(error[good] ** 2, axis=0)))))


@dataclass
class Row:
    """One model's figures under one load condition."""

    name: str
    frames: int
    load: str
    solve: list[float]
    split: dict[str, float]
    io: dict[str, float]
    process: dict[int, float]
    recon3d_rms_deg: float
    opensim: list[dict]
    opensim_rms_deg: float | None
    biorbd: list[dict]
    biorbd_rms_deg: float | None

    @property
    def solve_fps(self) -> float:
        return statistics.median(self.solve)


def measure(trial: Trial, folder: Path, runs: int, jobs: int, peers: dict[str, Path],
            load: str) -> Row:
    """Every figure of one model, recon3d, OpenSim and biorbd alternating run by run (paired);
    ``peers``: the interpreter of each peer tool that can run."""
    solve: list[float] = []
    results: dict[str, list[dict]] = {"opensim": [], "biorbd": []}
    for _ in range(runs):
        solve += solve_rates(trial, 1)
        for tool, python in peers.items():
            if (result := run_peer(tool, trial, folder, python)) is not None:
                results[tool].append(result)
    fit = fit_trajectory(trial.kin, trial.positions, trial.weights)
    model = trial.kin.model
    names = [model.names[j] for j in range(1, model.njoints) if model.joints[j].nq == 1]
    index = [model.joints[model.getJointId(n)].idx_q for n in names]
    process = {1: statistics.median(process_seconds(trial, folder, 1) for _ in range(runs))}
    if jobs > 1:
        process[jobs] = statistics.median(process_seconds(trial, folder, jobs) for _ in range(runs))
    return Row(trial.name, trial.frames, load, solve, split(trial), io_costs(trial, folder, runs),
               process, coordinate_rms_deg(trial, names, fit.q[:, index]), results["opensim"],
               peer_rms_deg(trial, names, results["opensim"]), results["biorbd"],
               peer_rms_deg(trial, names, results["biorbd"]))


def table(rows: list[Row], jobs: int) -> str:
    """The markdown table of every row."""
    header = ["model", "frames", "load", "solve frames/s (1 core)", "µs/frame: kinematics / step / "
              "Python", "GN iterations", "IO µs/frame: read C3D / write CSV (% of solve)",
              "process frames/s, 1 job", f"process frames/s, {jobs} jobs", "OpenSim IK frames/s",
              "recon3d / OpenSim (solve)", "biorbd IK frames/s", "recon3d / biorbd (solve)",
              "RMS error vs truth [deg]: recon3d / OpenSim / biorbd"]
    lines = []
    for r in rows:
        io_share = 100 * (r.io["read"] + r.io["write"]) * r.solve_fps / 1e6
        osim, bio = peer_fps(r.opensim), peer_fps(r.biorbd)
        peer_rms = ["—" if v is None else f"{v:.3f}" for v in (r.opensim_rms_deg, r.biorbd_rms_deg)]
        lines.append([
            r.name, f"{r.frames:,}", r.load, f"{r.solve_fps:,.0f}",
            f"{r.split['kinematics']:.0f} / {r.split['step']:.0f} / {r.split['python']:.0f}",
            f"{r.split['iterations']:.2f}",
            f"{r.io['read']:.0f} / {r.io['write']:.0f} ({io_share:.0f} %)",
            f"{r.frames / r.process[1]:,.0f}",
            f"{r.frames / r.process[jobs]:,.0f}" if jobs in r.process and jobs > 1 else "—",
            "—" if osim is None else f"{osim:,.0f}",
            "—" if osim is None else f"{r.solve_fps / osim:.1f}×",
            "—" if bio is None else f"{bio:,.0f}",
            "—" if bio is None else f"{r.solve_fps / bio:.1f}×",
            f"{r.recon3d_rms_deg:.3f} / {peer_rms[0]} / {peer_rms[1]}",
        ])
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(out + ["| " + " | ".join(cells) + " |" for cells in lines])


def run(models: list[str], seconds: float, runs: int, jobs: int, busy: str,
        interpreters: dict[str, Path | None]) -> str:
    """Measure every model quiet and/or beside a CPU-bound process; the markdown report.
    ``interpreters``: the Python of each peer tool (``opensim``, ``biorbd``), None to skip it."""
    peers = {tool: python for tool, python in interpreters.items()
             if python is not None and python.exists()}
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        trials = [make_trial(name, min(seconds, HUMAN_SECONDS) if name == "human" else seconds,
                             folder) for name in models]
        loads = {"both": ["quiet", "busy"], "no": ["quiet"], "only": ["busy"]}[busy]
        for load in loads:
            burner = None
            if load == "busy":
                burner = subprocess.Popen([sys.executable, "-c", "while True: pass"])
            try:
                for trial in trials:
                    start = os.getloadavg()[0]
                    rows.append(measure(trial, folder, runs, jobs, peers, load))
                    rows[-1].load += f" (load avg {start:.1f})"
                    print(f"{trial.name} {load}: {rows[-1].solve_fps:,.0f} frames/s", file=sys.stderr)
            finally:
                if burner is not None:
                    burner.kill()
                    burner.wait()
    note = "".join(f"\n{tool} not measured: no interpreter with {tool} at {python}.\n"
                   for tool, python in interpreters.items() if tool not in peers)
    return (f"Gauss–Newton speed, {RATE:g} Hz walking trials (leg {seconds:g} s, full body "
            f"{min(seconds, HUMAN_SECONDS):g} s), σ 2 mm, gaps; "
            f"{os.cpu_count()} cores; medians of {runs} paired runs (recon3d, OpenSim and biorbd "
            f"alternating); 'busy': a CPU-bound process running beside. biorbd: "
            f"InverseKinematics.solve('lm'), bounded only on the first frame.\n\n"
            f"{table(rows, jobs)}\n" + note)
