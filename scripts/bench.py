"""Benchmark suite: speed, iterations, memory and accuracy of every method on every bundled model.

    python scripts/bench.py [--quick] [--part all|speed|methods] [--jobs 2] [--busy both|no|only]
                            [--opensim-python /work/venv-peers/bin/python]
                            [--biorbd-python /work/venv-peers/bin/python]
                            [--runs 5] [--seconds 60] [--models leg crank_slider human]
                            [--methods gn ukf smooth] [--scaling 10 60 600] [--long-runs 1]
                            [--gate-runs 7]
                            [--long-cases leg:gn leg:smooth …] [--out BENCHMARKS.md]

The first part (``--part speed``, see ``scripts/bench_speed.py``) is Gauss–Newton end to end on
the leg and the full body: the solve alone, its µs per frame by kinematics / step / Python, file
IO, ``recon3d fit`` as a process with 1 and ``--jobs`` workers, and OpenSim 4.6's IK on the same
trial and model in the same run (through ``--opensim-python``) and biorbd 1.12's
``InverseKinematics`` (through ``--biorbd-python``), quiet and beside a CPU-bound process. The
second part (``--part methods``) is described below.

Synthetic trials with known truth at 100 Hz: the leg (``models/leg.urdf``) and the full body
(``human``) walk a circle (``walking_motion``) seen with 2 mm noise, a 0.6 s occlusion of one
marker and 0.5 % random drop-outs; the crank-slider (``--root fixed``) turns once per second seen
with 1 cm noise and no gaps, as in the paper. Each method runs through ``recon3d.fit``, the product's
whole fit. Per model and method, in the same run:

- frames/s: frames / ``solve_seconds`` (the solve alone), median of ``--runs`` runs;
- GN iterations per solved frame;
- peak memory: ``tracemalloc`` peak (Python and NumPy allocations, not Pinocchio's or ProxSuite's
  C++ heap) of one extra, untimed run, and that peak / frames;
- accuracy: RMS over frames of ``pin.difference(truth, estimate)`` per tangent coordinate (all of
  them, root translation and rotation included) over the root of the frame-average per-frame
  Cramér–Rao variance σ²(JᵀWJ)⁻¹ at the true configuration with that frame's visible markers
  (on the loop's null space for the crank-slider); the median and the max over coordinates. The
  frames compared are those the method estimated and Gauss–Newton solved (where the bound exists).

A second table is the robust gate's cost (``--gate-runs`` pairs, 0 for none): Gauss–Newton on each
model's same clean trial with the gate on (the default) and off (``--robust off``), alternating which
comes first; the median frames/s of each, the median over the pairs of their solve-time ratio (the
pair shares the machine's speed of the moment) against the target of ≤ 1.2×, and the samples the
gate left out of the fault-free trial.

A third table repeats the fits at the ``--scaling`` trial lengths: every model and method up to
``--seconds``, and the ``--long-cases`` (default: Gauss–Newton and the leg's filters) at the longer
ones, with ``--long-runs`` timed runs. Linear cost shows as constant µs/frame, flat memory as
constant kB/frame. Gauss–Newton runs first for everything; ukf/smooth are included when
importable. The solve is single-threaded (BLAS threads set to 1 below), so it uses one core.
"""

from __future__ import annotations

import os

for _variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

import argparse  # noqa: E402
import datetime  # noqa: E402
import gc  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import tracemalloc  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pinocchio as pin  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout, installed or not

import bench_speed  # noqa: E402
from bench_speed import PEERS  # noqa: E402

import recon3d  # noqa: E402
from recon3d.kinematics import Kinematics  # noqa: E402
from recon3d.markers import MarkerMap  # noqa: E402
from recon3d.model import Skeleton  # noqa: E402
from recon3d.pipeline import METHODS, FitResult  # noqa: E402
from recon3d.solvers.gauss_newton import CONVERGED  # noqa: E402
from recon3d.solvers.robust import RobustSettings  # noqa: E402
from recon3d.synthetic import (  # noqa: E402
    SyntheticTrial,
    crank_slider_motion,
    simulate,
    walking_motion,
)
from recon3d.uncertainty import configuration_std  # noqa: E402

RATE = 100.0  # [Hz]
DROPOUT = 0.005  # probability that a marker is missing in a frame (trials with gaps)
# Speed targets [frames/s] on one core, and the accuracy target (max RMS/CRB) that goes with them.
# ukf/smooth: frames / solve time of the whole fit (Gauss–Newton, then the filter with the noise
# estimated); ``scripts/bench_filter.py`` times the filter alone, quiet and busy, beside biorbd's EKF.
SPEED_TARGETS = {("leg", "gn"): 5000, ("leg", "ukf"): 4000, ("leg", "smooth"): 3000,
                 ("human", "gn"): 2000, ("human", "smooth"): 500}
BOUND_TARGETS = {("human", "gn"): 1.05}
GATE_TARGET = 1.2  # robust Gauss–Newton's solve time on a clean trial, at most this × plain's
# Run at the trial lengths above --seconds by default: Gauss–Newton everywhere and the leg's filters
# (the other filters take tens of minutes per 600 s trial).
LONG_CASES = ("leg:gn", "leg:ukf", "leg:smooth", "crank_slider:gn", "human:gn")
LEGEND = ("frames/s: frames / solve time (the solve alone, no file IO), median of the timed runs; "
          "µs/frame: its inverse. Peak memory: tracemalloc peak of one more, untimed run_fit "
          "(Python and NumPy allocations; Pinocchio's and ProxSuite's C++ heap not counted); per "
          "frame: peak / frames. RMS/CRB: per tangent coordinate (all nv, root included), the RMS "
          "of pin.difference(truth, estimate) over the root of the frame-mean Cramér–Rao variance "
          "σ²(JᵀWJ)⁻¹ at the truth with that frame's visible markers (on the loop's null space "
          "for the crank-slider), on the frames Gauss–Newton solved; median and max over the "
          "coordinates. GN iterations per solved frame.")


@dataclass(frozen=True)
class Case:
    """A bundled model and how its synthetic trials are made: noise σ [m], gaps, seed."""

    name: str
    root: str
    noise_m: float
    gaps: bool
    seed: int

    @property
    def description(self) -> str:
        """Noise and gaps in words."""
        gaps = ", occlusion + 0.5 % drop-outs" if self.gaps else ", no gaps"
        return f"σ {1000 * self.noise_m:g} mm{gaps}"


CASES = {case.name: case for case in (Case("leg", "free", 0.002, True, 0),
                                      Case("crank_slider", "fixed", 0.01, False, 3),
                                      Case("human", "free", 0.002, True, 1))}


@dataclass(frozen=True)
class Model:
    """A loaded case: skeleton, marker map and kinematics."""

    case: Case
    skeleton: Skeleton
    marker_map: MarkerMap
    kin: Kinematics

    @classmethod
    def load(cls, case: Case) -> Model:
        """Load the bundled URDF and its marker map."""
        model = recon3d.load_model(case.name, root=case.root)
        return cls(case, model.skeleton, model.marker_map, model.kinematics)


@dataclass(frozen=True)
class Reference:
    """A synthetic trial and its per-frame Cramér–Rao variances at the truth, (n, nv)."""

    sim: SyntheticTrial
    bound_variance: np.ndarray

    @classmethod
    def make(cls, model: Model, seconds: float) -> Reference:
        """Simulate ``seconds`` of the case's motion and compute the bound frame by frame."""
        case, kin = model.case, model.kin
        if case.root == "fixed":
            truth = crank_slider_motion(kin, seconds, RATE)
        else:
            truth = walking_motion(model.skeleton, seconds, RATE, seed=case.seed)
        sim = simulate(kin, truth, RATE, noise_m=case.noise_m, gaps=case.gaps,
                       dropout=DROPOUT if case.gaps else 0.0, seed=case.seed)
        weights = model.marker_map.weights
        visible = np.isfinite(sim.trial.positions).all(axis=2) & (weights > 0)[None, :]
        std = configuration_std(kin, truth, visible, weights, case.noise_m)
        return cls(sim, std**2)


@dataclass(frozen=True)
class Row:
    """The measurements of one model, method and trial length."""

    model: Model
    method: str
    seconds: float
    frames: int
    runs: int
    frames_per_second: float
    iterations: float | None
    failed: int
    peak_bytes: int
    ratio_median: float
    ratio_max: float

    @property
    def target(self) -> str:
        """The speed (and accuracy) target of this model and method, and whether it is met."""
        key = (self.model.case.name, self.method)
        if key not in SPEED_TARGETS:
            return ""
        speed = SPEED_TARGETS[key]
        text, met = f"≥ {speed:,} frames/s", self.frames_per_second >= speed
        if key in BOUND_TARGETS:
            text += f" at ≤ {BOUND_TARGETS[key]} × bound"
            met = met and self.ratio_max <= BOUND_TARGETS[key]
        return f"{text}: {'met' if met else 'not met'}"


def bound_ratio(model: Model, reference: Reference, result: FitResult) -> np.ndarray:
    """Per tangent coordinate, RMS error against the truth over the root mean Cramér–Rao variance,
    on the frames the method estimated and Gauss–Newton solved, (nv,)."""
    truth, variance = reference.sim.truth, reference.bound_variance
    frames = (np.isfinite(result.q).all(axis=1) & np.isfinite(variance).all(axis=1)
              & np.array([s == CONVERGED for s in result.gn.status]))
    errors = np.array([pin.difference(model.skeleton.model, a, b)
                       for a, b in zip(truth[frames], result.q[frames], strict=True)])
    return np.sqrt(np.mean(errors**2, axis=0) / np.mean(variance[frames], axis=0))


def fit(model: Model, reference: Reference, method: str,
        robust: RobustSettings | None = None) -> FitResult:
    """One fit through the product path (robust by default), after a garbage collection."""
    gc.collect()
    loaded = recon3d.Model(model.skeleton, model.marker_map, model.kin)
    return recon3d.fit(loaded, reference.sim.trial, method=method, robust=robust).result


@dataclass(frozen=True)
class GateRow:
    """Gauss–Newton on a clean trial with the robust gate on (the default) and off."""

    model: Model
    frames: int
    runs: int
    plain: float  # frames/s, median
    robust: float  # frames/s, median
    ratio: float  # median over adjacent (robust, plain) pairs of their solve-time ratio
    flagged: int  # samples the gate left out (the trial has no fault)
    samples: int  # visible samples


def measure_gate(model: Model, reference: Reference, runs: int) -> GateRow:
    """``runs`` pairs of Gauss–Newton fits with the gate off and on, alternating which comes first
    (a pair shares the machine's speed of the moment)."""
    frames = reference.sim.trial.n_frames
    seconds: dict[bool, list[float]] = {True: [], False: []}
    flagged = 0
    for run in range(runs):
        for enabled in (True, False) if run % 2 else (False, True):
            result = fit(model, reference, "gn", RobustSettings(enabled))
            seconds[enabled].append(result.solve_seconds)
            flagged = len(result.outliers) if enabled else flagged
    ratio = statistics.median(a / b for a, b in zip(seconds[True], seconds[False], strict=True))
    samples = int(np.isfinite(reference.sim.trial.positions).all(axis=2).sum())
    return GateRow(model, frames, runs, frames / statistics.median(seconds[False]),
                   frames / statistics.median(seconds[True]), ratio, flagged, samples)


def gate_table(rows: list[GateRow]) -> str:
    """The robust gate's cost per model, against ``GATE_TARGET``."""
    header = ["model", "frames", f"plain GN frames/s (median of {rows[0].runs})",
              "robust GN frames/s", "cost (median of the pairs' ratios)", "samples left out",
              "target"]
    lines = [[model_cell(r.model), f"{r.frames:,}", f"{r.plain:,.0f}", f"{r.robust:,.0f}",
              f"{r.ratio:.3f}×", f"{r.flagged} of {r.samples:,} ({100 * r.flagged / r.samples:.3f} %)",
              f"≤ {GATE_TARGET}×: {'met' if r.ratio <= GATE_TARGET else 'not met'}"] for r in rows]
    return markdown(header, lines)


def measure(model: Model, reference: Reference, method: str, runs: int) -> Row:
    """Fit ``runs`` timed times and once under ``tracemalloc``; accuracy of the last timed fit."""
    frames = reference.sim.trial.n_frames
    rates = []
    for _ in range(runs):
        result = fit(model, reference, method)
        rates.append(frames / result.solve_seconds)
    tracemalloc.start()
    fit(model, reference, method)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    solved = np.array([s == CONVERGED for s in result.gn.status])
    iterations = float(result.gn.iterations[solved].mean()) if method == "gn" else None
    ratio = bound_ratio(model, reference, result)
    return Row(model, method, len(reference.sim.truth) / RATE, frames, runs,
               statistics.median(rates), iterations,
               int(np.sum(~np.isfinite(result.q).all(axis=1))), peak, float(np.median(ratio)),
               float(ratio.max()))


def markdown(header: list[str], lines: list[list[str]]) -> str:
    """A markdown table."""
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(cells) + " |" for cells in lines]
    return "\n".join(out)


def model_cell(model: Model) -> str:
    """Model name, size and trial noise."""
    return (f"{model.case.name} (nv {model.kin.nv}, {model.kin.n_markers} markers, "
            f"{model.case.description})")


def main_table(rows: list[Row]) -> str:
    """Speed, iterations, memory, accuracy and target per model and method."""
    runs = rows[0].runs
    header = ["model", "method", "frames", f"frames/s (median of {runs})", "µs/frame",
              "GN iterations/frame", "failed frames", "peak memory", "per frame",
              "RMS/CRB median", "RMS/CRB max", "target"]
    lines = [[model_cell(r.model), r.method, f"{r.frames:,}", f"{r.frames_per_second:,.0f}",
              f"{1e6 / r.frames_per_second:,.0f}",
              "—" if r.iterations is None else f"{r.iterations:.2f}", f"{r.failed}",
              f"{r.peak_bytes / 1e6:.1f} MB", f"{r.peak_bytes / r.frames / 1e3:.2f} kB",
              f"{r.ratio_median:.3f}", f"{r.ratio_max:.3f}", r.target] for r in rows]
    return markdown(header, lines)


def scaling_table(rows: list[Row]) -> str:
    """Cost and memory per frame against the trial length."""
    header = ["model", "method", "trial", "frames", "runs", "frames/s (median)", "µs/frame",
              "peak memory", "per frame", "RMS/CRB max"]
    lines = [[r.model.case.name, r.method, f"{r.seconds:g} s", f"{r.frames:,}", f"{r.runs}",
              f"{r.frames_per_second:,.0f}", f"{1e6 / r.frames_per_second:,.1f}",
              f"{r.peak_bytes / 1e6:.1f} MB", f"{r.peak_bytes / r.frames / 1e3:.2f} kB",
              f"{r.ratio_max:.3f}"] for r in rows]
    return markdown(header, lines)


def machine() -> str:
    """CPU model and core count."""
    cpuinfo = Path("/proc/cpuinfo")
    lines = cpuinfo.read_text().splitlines() if cpuinfo.exists() else []
    names = [line.split(":", 1)[1].strip() for line in lines if line.startswith("model name")]
    return f"{names[0] if names else 'unknown CPU'}, {os.cpu_count()} cores"


def available_methods(requested: list[str]) -> list[str]:
    """The requested methods whose solvers can be imported (ukf/smooth need ``solvers.ukf``)."""
    try:
        import recon3d.solvers.filtering  # noqa: F401
    except ImportError as error:
        print(f"ukf/smooth left out: {error}", file=sys.stderr)
        return [m for m in requested if m == "gn"]
    return requested


def parse_args() -> argparse.Namespace:
    """Command-line options; ``--quick`` is a smoke run: 3 s trials, 1 run, scaling at 1, 3 and 6 s
    (6 s for Gauss–Newton only)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="+", default=list(CASES), choices=list(CASES))
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    parser.add_argument("--seconds", type=float, default=60.0, help="main table trials [s]")
    parser.add_argument("--runs", type=int, default=5, help="timed runs per row")
    parser.add_argument("--scaling", type=float, nargs="*", default=[10.0, 60.0, 600.0],
                        help="trial lengths of the scaling table [s] (none: no table)")
    parser.add_argument("--long-cases", nargs="+", metavar="MODEL:METHOD", default=list(LONG_CASES),
                        help="model:method pairs run at the scaling lengths above --seconds")
    parser.add_argument("--long-runs", type=int, default=1,
                        help="timed runs for scaling trials longer than --seconds")
    parser.add_argument("--gate-runs", type=int, default=7,
                        help="pairs of Gauss–Newton fits with the robust gate on and off (0: none)")
    parser.add_argument("--quick", action="store_true", help="smoke run")
    parser.add_argument("--part", choices=("all", "speed", "methods"), default="all")
    parser.add_argument("--jobs", type=int, default=2, help="workers of the process run (speed)")
    parser.add_argument("--busy", choices=("both", "no", "only"), default="both",
                        help="speed part quiet and/or beside a CPU-bound process")
    parser.add_argument("--opensim-python", type=Path, default=PEERS,
                        help="an interpreter with opensim 4.6 for the speed part's comparison")
    parser.add_argument("--biorbd-python", type=Path, default=PEERS,
                        help="an interpreter with biorbd 1.12 for the speed part's comparison")
    parser.add_argument("--speed-seconds", type=float, default=60.0, help="speed part trials [s]")
    parser.add_argument("--out", type=Path, help="also write the tables to this markdown file")
    args = parser.parse_args()
    if args.quick:
        args.speed_seconds, args.speed_runs = 10.0, 1
        args.seconds, args.runs, args.scaling, args.long_runs = 3.0, 1, [1.0, 3.0, 6.0], 1
        args.gate_runs = 1
    else:
        args.speed_runs = 3
    known = {f"{name}:{method}" for name in CASES for method in METHODS}
    if not set(args.long_cases) <= known:
        parser.error(f"unknown --long-cases {sorted(set(args.long_cases) - known)} "
                     f"(use model:method, e.g. leg:gn)")
    return args


def main() -> None:
    """Measure every row (Gauss–Newton first), print the tables, optionally write them."""
    args = parse_args()
    text = []
    if args.part in ("all", "speed"):
        speed_models = [name for name in args.models if name in ("leg", "human")]
        text += [bench_speed.run(speed_models, args.speed_seconds, args.speed_runs, args.jobs,
                                 args.busy, {"opensim": args.opensim_python,
                                             "biorbd": args.biorbd_python}), ""]
    if args.part == "speed":
        finish("\n".join(text), args.out)
        return
    methods = available_methods(args.methods)
    models = {name: Model.load(CASES[name]) for name in args.models}
    pairs = [(name, method) for name in models for method in methods]
    long = [p for p in pairs if ":".join(p) in args.long_cases]
    lengths = sorted({*args.scaling, args.seconds}) if args.scaling else []
    scaling = [(name, method, s) for name, method in pairs for s in lengths
               if s <= args.seconds or (name, method) in long]
    jobs = [(name, method, args.seconds, args.runs) for name, method in pairs]
    jobs += [(name, method, s, args.runs if s <= args.seconds else args.long_runs)
             for name, method, s in scaling if s != args.seconds]
    jobs.sort(key=lambda job: job[1] != "gn")
    references: dict[tuple[str, float], Reference] = {}
    rows: dict[tuple[str, str, float], Row] = {}
    load_start, start = os.getloadavg()[0], time.perf_counter()
    for name, method, seconds, runs in jobs:
        if (name, seconds) not in references:
            references[(name, seconds)] = Reference.make(models[name], seconds)
        row = measure(models[name], references[(name, seconds)], method, runs)
        rows[(name, method, seconds)] = row
        print(f"[{time.perf_counter() - start:7.1f} s] {name} {method} {seconds:g} s: "
              f"{row.frames_per_second:,.0f} frames/s, RMS/CRB max {row.ratio_max:.3f}",
              file=sys.stderr, flush=True)

    gate_rows = []
    if "gn" in methods and args.gate_runs:
        for name in models:
            gate_rows.append(measure_gate(models[name], references[(name, args.seconds)],
                                          args.gate_runs))
            print(f"[{time.perf_counter() - start:7.1f} s] {name} gate: {gate_rows[-1].ratio:.3f}×",
                  file=sys.stderr, flush=True)
    main_rows = [rows[(name, method, args.seconds)] for name, method in pairs]
    scaling_rows = [rows[key] for key in scaling]
    text += [f"recon3d benchmarks, {datetime.date.today().isoformat()}: {machine()}, one core "
            f"(single-threaded solve); load average {load_start:.2f} at the start, "
            f"{os.getloadavg()[0]:.2f} at the end; {RATE:g} Hz synthetic trials of "
            f"{args.seconds:g} s.", "", main_table(main_rows)]
    if gate_rows:
        text += ["", "The robust gate's cost: Gauss–Newton on the same clean trials with the gate on "
                 "and off (--robust off), alternating:", "", gate_table(gate_rows)]
    if scaling_rows:
        text += ["", "Trial-length scaling (runs: timed runs of the row):", "",
                 scaling_table(scaling_rows)]
    text += ["", LEGEND]
    finish("\n".join(text), args.out)


def finish(output: str, out: Path | None) -> None:
    """Print the report; also write it to ``out``."""
    print(output)
    if out:
        out.write_text(output + "\n")


if __name__ == "__main__":
    main()
