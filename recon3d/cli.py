"""The ``recon3d`` command line: ``fit``, ``view``, ``simulate``, ``batch``, ``import-osim`` and
``calibrate`` (see DESIGN.md)."""

from __future__ import annotations

import argparse
import contextlib
import math
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path
from types import ModuleType

from . import __version__
from .exceptions import Recon3dError
from .io.atomic import install_signal_cleanup
from .io.outputs import OutputSet


class _Parser(argparse.ArgumentParser):
    """argparse with one-line ``error: …`` messages and exit status 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        raise Recon3dError(f"{self.prog}: {message}")


class Progress:
    """A one-line progress bar on stderr (only when stderr is a terminal)."""

    def __init__(self, total: int, label: str, enabled: bool) -> None:
        self.total, self.label = max(total, 1), label
        self.enabled = enabled and sys.stderr.isatty()

    def __call__(self, done: int) -> None:
        if self.enabled:
            filled = int(30 * done / self.total)
            sys.stderr.write(f"\r{self.label} [{'#' * filled}{'.' * (30 - filled)}] {done}/{self.total}")
            if done >= self.total:
                sys.stderr.write("\n")
            sys.stderr.flush()


def _say(args: argparse.Namespace, text: str) -> None:
    """Progress and summary text on stdout; ``--quiet`` silences it."""
    if not args.quiet:
        print(text)


def _warn(text: str) -> None:
    """Warnings and the pre-flight report on stderr (shown even with ``--quiet``)."""
    if text:
        print(text, file=sys.stderr)


def _file_stem(option: str, value: str) -> str:
    """``value`` if it is a plain file stem: no folder, not empty, not hidden (``.``, ``..``)."""
    if not value or Path(value).name != value or value.startswith("."):
        raise Recon3dError(f"{option} {value!r} must be a plain file stem (no folder, not hidden)")
    return value


@contextlib.contextmanager
def _folder(path: Path, option: str) -> Iterator[None]:
    """Create the output folder ``path`` if needed; the folders created here are removed again
    when the block fails and leaves them empty (a failed command leaves nothing behind)."""
    created = [p for p in (path, *path.parents) if not p.exists()]  # (deepest first)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise Recon3dError(f"{option} {path}: cannot create it ({exc.strerror})") from None
    try:
        yield
    except BaseException:
        for folder in created:
            with contextlib.suppress(OSError):
                folder.rmdir()  # (only when empty)
        raise


def _model_inputs(args: argparse.Namespace) -> dict[str, Path]:
    """The model files a command reads (for the output checks): the URDF and the marker map."""
    from .api import map_path
    from .model import resolve_urdf

    return {"--urdf": resolve_urdf(args.urdf), "--map": map_path(args.urdf, args.map)}


def _load_model(args: argparse.Namespace):
    """The model and map of ``--urdf``, ``--map`` and ``--root`` (``recon3d.load_model``)."""
    from .api import load_model

    return load_model(args.urdf, map=args.map, root=args.root)


def _add_model_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--urdf", required=True, help="model URDF, or 'human' for the bundled full body")
    p.add_argument("--map", help="YAML marker map (default: the .yaml beside the URDF)")
    p.add_argument("--root", choices=("free", "fixed"), default="free",
                   help="free: a free-flyer root joint (default); fixed: root welded to the world")


def _fit_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fit", help="reconstruct a trial")
    _add_model_args(p)
    p.add_argument("--markers", required=True, help="trial: .c3d or .trc")
    p.add_argument("--method", choices=("gn", "ukf", "smooth"), default="gn")
    p.add_argument("--out", help="result CSV (default: <trial>.recon3d.csv beside the trial)")
    p.add_argument("--report", help="JSON report")
    p.add_argument("--mot", help="OpenSim .mot of the coordinates (degrees for rotations)")
    p.add_argument("--markers-out", help="C3D of the model markers at the solution")
    p.add_argument("--std-out", help="CSV of tangent-space standard deviations")
    p.add_argument("--rrd", help="save a rerun recording")
    p.add_argument("--view", action="store_true", help="spawn the rerun viewer")
    p.add_argument("--marker-noise", type=float,
                   help="marker noise σ [m]: the filters' and the outlier gate's (estimated if not given)")
    p.add_argument("--process-noise", type=float, help="process noise for ukf/smooth")
    p.add_argument("--quiet", action="store_true", help="no progress bar, no summary")
    _add_robust_args(p)
    _add_jobs_arg(p)
    p.set_defaults(func=cmd_fit)


def _fit_outputs(args: argparse.Namespace) -> OutputSet:
    """Every output of ``fit``, checked against its inputs and each other before any work."""
    markers = Path(args.markers)
    if markers.name in ("", ".", ".."):  # (a folder; no file name to derive --out from)
        raise Recon3dError(f"--markers {args.markers}: not a file")
    out = args.out or markers.with_suffix(".recon3d.csv")
    return OutputSet(
        {"--markers": markers, **_model_inputs(args)},
        {"--out": out, "--report": args.report, "--mot": args.mot,
         "--markers-out": args.markers_out, "--std-out": args.std_out, "--rrd": args.rrd,
         "--corrected-out": args.corrected_out},
        suffixes={"--markers-out": (".c3d",), "--corrected-out": (".c3d",)},
    )


def _add_robust_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robust", choices=("on", "off"), default="on",
                   help="leave out samples that do not fit and undo label swaps (default on); "
                        "off: plain least squares")
    p.add_argument("--outlier-sigma", type=float, default=None, metavar="K",
                   help="threshold on a marker's normalised residual, in σ (default 4.5)")
    p.add_argument("--corrected-out",
                   help="C3D of the measured markers with swaps undone and left-out samples "
                        "replaced by the model's markers")


def _robust_settings(args: argparse.Namespace):
    """The ``RobustSettings`` of ``--robust`` and ``--outlier-sigma``."""
    from .solvers.robust import OUTLIER_SIGMA, RobustSettings

    k = OUTLIER_SIGMA if args.outlier_sigma is None else args.outlier_sigma
    if not (math.isfinite(k) and k > 0):
        raise Recon3dError(f"--outlier-sigma must be a positive number, got {k}")
    return RobustSettings(enabled=args.robust == "on", outlier_sigma=k)


def _add_jobs_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--jobs", type=int, default=1,
                   help="worker processes for the Gauss–Newton solve: a long trial is cut into "
                        "chunks solved in parallel (default 1)")


def cmd_fit(args: argparse.Namespace) -> int:
    """``recon3d fit``: solve, then write every requested output (all or nothing)."""
    from .api import fit
    from .io import read_trial
    from .pipeline import prepare_trial
    from .plausibility import implausible_warning
    from .uncertainty import check_noise_options

    if args.rrd and args.view:
        raise Recon3dError("use either --rrd or --view, not both")
    if args.process_noise is not None and args.method == "gn":
        raise Recon3dError("--process-noise is the filters' (--method ukf or smooth), not gn's")
    if args.robust == "off" and (args.outlier_sigma is not None or args.corrected_out):
        given = "--outlier-sigma" if args.outlier_sigma is not None else "--corrected-out"
        raise Recon3dError(f"{given} needs the robust fit; it was turned off (--robust off)")
    if args.jobs < 1:
        raise Recon3dError(f"--jobs must be at least 1, got {args.jobs}")
    if args.view:
        from .viz import require_display

        require_display()  # before the fit, not after it
    check_noise_options(args.marker_noise, args.process_noise)
    robust = _robust_settings(args)
    outputs = _fit_outputs(args)
    model = _load_model(args)
    # Checked and cleaned once, before the fit: errors (no marker in common, units) come before
    # any warning, and the pre-flight report before the progress bar.
    trial, match = prepare_trial(model.kinematics, read_trial(args.markers))
    _warn(implausible_warning(trial))
    report = match.format().split("\n")
    _warn("\n".join(report[1:] if args.quiet else report))
    progress = Progress(trial.n_frames, "fit", not args.quiet)
    result = fit(model, trial, method=args.method, marker_noise=args.marker_noise,
                 process_noise=args.process_noise, progress=progress, match=match, robust=robust,
                 jobs=args.jobs)
    if "--std-out" in outputs:
        result.std  # noqa: B018  (computed before any output is written: it can fail)
    with outputs.commit() as tmp:
        result.write_csv(tmp["--out"])
        if "--report" in tmp:
            result.write_report(tmp["--report"])
        if "--mot" in tmp:
            result.write_mot(tmp["--mot"], title=Path(args.mot).stem)
        if "--markers-out" in tmp:
            result.write_c3d(tmp["--markers-out"])
        if "--std-out" in tmp:
            result.write_std_csv(tmp["--std-out"])
        if "--corrected-out" in tmp:
            result.write_corrected_c3d(tmp["--corrected-out"])
        if "--rrd" in tmp or args.view:
            from .viz import record_fit

            record_fit(result.result, rrd=tmp.get("--rrd"), spawn=args.view)
    opened = f" (open it with: rerun {args.rrd})" if args.rrd else ""
    _say(args, f"wrote {', '.join(map(str, outputs.paths()))}{opened}\n{result.summary()}")
    return 0


def _import_osim_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("import-osim", help="convert an OpenSim model to a URDF and a marker map")
    p.add_argument("model", help="OpenSim model (.osim, 4.x or 3.x)")
    p.add_argument("--out-dir", required=True, help="folder for NAME.urdf, NAME.yaml, NAME.import.json")
    p.add_argument("--ik-setup", help="IK setup: marker weights and coordinate tasks")
    p.add_argument("--marker-set", help="a separate MarkerSet file (for a model without markers)")
    p.add_argument("--name", help="file stem (default: the model file's stem)")
    p.add_argument("--geometry", help="another folder to look for the model's mesh files in")
    p.add_argument("--quiet", action="store_true", help="no summary")
    p.set_defaults(func=cmd_import_osim)


def cmd_import_osim(args: argparse.Namespace) -> int:
    """``recon3d import-osim``: write the URDF, the map and the import report, print a summary."""
    from .osim import import_osim

    out_dir = Path(args.out_dir)
    name = _file_stem("--name", args.name) if args.name is not None else Path(args.model).stem
    if args.geometry is not None and not Path(args.geometry).is_dir():
        raise Recon3dError(f"--geometry {args.geometry}: not a folder")
    if out_dir.is_dir():  # outputs against inputs before any work (the folder may not exist yet)
        OutputSet({"model": args.model, "--ik-setup": args.ik_setup, "--marker-set": args.marker_set},
                  {"--out-dir": None, **{f"--out-dir {name}{suffix}": out_dir / f"{name}{suffix}"
                                         for suffix in (".urdf", ".yaml", ".import.json")}})
    result = import_osim(args.model, args.out_dir, ik_setup=args.ik_setup,
                         marker_set=args.marker_set, name=args.name, geometry=args.geometry)
    _say(args, result.summary())
    return 0


def _view_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("view", help="rerun recording of a saved result, without refitting")
    p.add_argument("result", help="result CSV written by recon3d fit")
    _add_model_args(p)
    p.add_argument("--markers", required=True, help="the trial the result was fitted to")
    p.add_argument("--rrd", help="save the recording to this file (default: spawn the viewer)")
    p.add_argument("--quiet", action="store_true", help="no summary")
    p.set_defaults(func=cmd_view)


def cmd_view(args: argparse.Namespace) -> int:
    """``recon3d view``: the recording of ``fit --rrd`` rebuilt from a result CSV and its trial."""
    from .io import read_result_csv, read_trial
    from .viz import record_result

    outputs = OutputSet({"result": args.result, "--markers": args.markers, **_model_inputs(args)},
                        {"--rrd": args.rrd})
    model = _load_model(args)
    time, columns, q = read_result_csv(args.result)
    trial = read_trial(args.markers)
    with outputs.commit() as tmp:
        record_result(model.skeleton, model.marker_map, trial, time, columns, q, rrd=tmp.get("--rrd"),
                      spawn=args.rrd is None, source=args.result)
    if args.rrd is not None:
        _say(args, f"wrote {args.rrd} ({len(time)} frames; open it with: rerun {args.rrd})")
    return 0


def _simulate_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("simulate", help="make a synthetic walking trial with known truth")
    _add_model_args(p)
    p.add_argument("--out", required=True, help="trial to write: .c3d or .trc")
    p.add_argument("--noise-mm", type=float, default=2.0, help="marker noise σ [mm] (default 2)")
    p.add_argument("--seconds", type=float, default=10.0, help="duration [s] (default 10)")
    p.add_argument("--rate", type=float, default=100.0, help="sampling rate [Hz] (default 100)")
    p.add_argument("--gaps", action="store_true", help="add a 0.6 s occlusion and 1 %% drop-outs")
    p.add_argument("--placement-error-mm", type=float, default=0.0,
                   help="displace each marker in its segment by this much [mm]")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--truth", help="also write the true configurations as a result CSV")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_simulate)


def cmd_simulate(args: argparse.Namespace) -> int:
    """``recon3d simulate``: walking-like motion of every joint → markers + noise → C3D/TRC."""
    from .io import write_c3d, write_result_csv, write_trc
    from .plausibility import check_simulation_options
    from .synthetic import close_loops, simulate, walking_motion

    outputs = OutputSet(_model_inputs(args), {"--out": args.out, "--truth": args.truth},
                        suffixes={"--out": (".c3d", ".trc")})
    model = _load_model(args)
    skeleton, marker_map, kin = model.skeleton, model.marker_map, model.kinematics
    check_simulation_options(args.seconds, args.rate, args.noise_mm, args.placement_error_mm,
                             args.seed, skeleton.model.nq, len(marker_map.names))
    # (with loop closures or couplings, each frame moved onto them: the truth satisfies Φ = 0)
    Q = close_loops(kin, walking_motion(skeleton, args.seconds, args.rate, seed=args.seed))
    sim = simulate(kin, Q, args.rate, noise_m=args.noise_mm / 1000, gaps=args.gaps,
                   dropout=0.01 if args.gaps else 0.0,
                   placement_error_m=args.placement_error_mm / 1000, seed=args.seed)
    writer = write_c3d if Path(args.out).suffix.lower() == ".c3d" else write_trc
    with outputs.commit() as tmp:
        writer(tmp["--out"], sim.trial.labels, sim.trial.time, sim.trial.positions)
        if "--truth" in tmp:
            write_result_csv(tmp["--truth"], sim.trial.time, Q, skeleton.q_names)
    _say(args, f"wrote {args.out}: {len(Q)} frames, {len(marker_map.names)} markers, "
               f"noise {args.noise_mm} mm")
    return 0


def _batch_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("batch", help="fit many trials in parallel with Dask (recon3d[batch])")
    p.add_argument("trials", nargs="+", help="trials: .c3d or .trc")
    _add_model_args(p)
    p.add_argument("--method", choices=("gn", "ukf", "smooth"), default="gn")
    p.add_argument("--out-dir", required=True,
                   help="folder for <trial>.recon3d.csv, <trial>.report.json and summary.md/.csv")
    engine = p.add_mutually_exclusive_group()
    engine.add_argument("--jobs", type=int, help="local worker processes "
                        "(default: one per core, at most one per trial)")
    engine.add_argument("--scheduler", help="address of a running Dask scheduler "
                        "(tcp://host:8786); its workers must see the trials and --out-dir at the "
                        "same paths")
    p.add_argument("--quiet", action="store_true", help="no per-trial lines, no summary table")
    p.set_defaults(func=cmd_batch)


def cmd_batch(args: argparse.Namespace) -> int:
    """``recon3d batch``: one fit per trial on Dask workers; 0 if all succeed, 1 if some failed."""
    from . import batch

    batch.require_dask()
    if args.jobs is not None and args.jobs < 1:
        raise Recon3dError(f"--jobs must be at least 1, got {args.jobs}")
    _load_model(args)  # a bad model or map is bad input: fail before starting any worker
    trials = batch.check_trials(args.trials)
    out_dir = Path(args.out_dir).resolve()
    if out_dir.exists() and not out_dir.is_dir():
        raise Recon3dError(f"--out-dir {args.out_dir}: not a folder")
    if out_dir.is_dir():  # outputs against inputs before any work (the folder may not exist yet)
        written = {f"--out-dir {path.name}": path for trial in trials
                   for path in batch.output_paths(trial, out_dir)}
        written.update({f"--out-dir {path.name}": path for path in batch.summary_paths(out_dir)})
        OutputSet({**{f"trial {t}": t for t in trials}, **_model_inputs(args)}, written)
    with _folder(out_dir, "--out-dir"):
        return _run_batch(args, batch, trials, out_dir)


def _run_batch(args: argparse.Namespace, batch: ModuleType, trials: list[Path], out_dir: Path) -> int:
    """The batch run of ``cmd_batch`` once its inputs and outputs are checked."""
    urdf = str(Path(args.urdf).resolve()) if Path(args.urdf).is_file() else args.urdf
    map_path = str(Path(args.map).resolve()) if args.map else None
    options = batch.BatchOptions(urdf, map_path, args.root, args.method)
    finished: list[str] = []

    def report(outcome: batch.TrialOutcome) -> None:
        finished.append(outcome.trial)
        if not args.quiet:
            state = (f"{outcome.frames} frames, {outcome.marker_rms_mm:.2f} mm" if outcome.ok
                     else f"failed: {outcome.error}")
            print(f"[{len(finished)}/{len(trials)}] {Path(outcome.trial).name}: {state}",
                  file=sys.stderr)

    outcomes = batch.run_batch(trials, out_dir, options, jobs=args.jobs, scheduler=args.scheduler,
                               on_done=report)
    md, _ = batch.write_summary(out_dir, outcomes)
    _say(args, batch.summary_markdown(outcomes) + f"wrote {md}")
    failed = [o for o in outcomes if not o.ok]
    if failed:
        print(f"{len(failed)} of {len(outcomes)} trials failed "
              f"({', '.join(Path(o.trial).name for o in failed)}); see {md}", file=sys.stderr)
        return 1
    return 0


def _calibrate_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("calibrate", help="scale the model and register the markers to one subject")
    _add_model_args(p)
    p.add_argument("--markers", required=True,
                   help="static trial (.c3d or .trc); a dynamic trial also works (a trial whose "
                   "markers move is used as one)")
    p.add_argument("--trials", nargs="+", default=[], help="dynamic trials used as well")
    p.add_argument("--out-dir", required=True, help="folder for NAME.urdf, NAME.yaml, "
                   "NAME.calibration.json (created if needed)")
    p.add_argument("--name", default="subject", help="file stem of the outputs (default: subject)")
    p.add_argument("--scale", default="segments",
                   help="segments (one factor per segment, default), uniform or none")
    p.add_argument("--height", type=float, help="the subject's height [m]")
    p.add_argument("--mass", type=float, help="the subject's mass [kg] (for the model's inertias)")
    p.add_argument("--static-pose", help="zero, or a YAML of joint angles [rad] of the static trial")
    p.add_argument("--rrd", help="recording of the static trial, generic and calibrated model")
    p.add_argument("--quiet", action="store_true", help="no summary")
    p.set_defaults(func=cmd_calibrate)


def _static_pose(value: str | None) -> dict[str, float] | None:
    """``--static-pose``: None, ``zero`` (every joint 0) or a YAML mapping joint → angle [rad]."""
    if value is None:
        return None
    if value == "zero":
        return {}
    import yaml

    from .markers import MapLoader, yaml_problem

    path = Path(value)
    if not path.is_file():
        raise Recon3dError(f"--static-pose {value}: not 'zero' and no such file")
    try:  # the marker maps' loader: duplicate keys are errors, YAML 1.2 numbers (1e-3) are numbers
        doc = yaml.load(path.read_text(encoding="utf-8-sig"), Loader=MapLoader)  # noqa: S506
    except yaml.YAMLError as exc:
        raise Recon3dError(f"--static-pose {path}: {yaml_problem(exc)}") from None
    doc = doc.get("coordinates", doc) if isinstance(doc, dict) else doc
    if not isinstance(doc, dict) or not all(
            isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
            for v in doc.values()):
        raise Recon3dError(f"--static-pose {path}: expected a mapping joint name → angle [rad] "
                           "(finite numbers)")
    return {str(k): float(v) for k, v in doc.items()}


def cmd_calibrate(args: argparse.Namespace) -> int:
    """``recon3d calibrate``: scale factors, registered markers; writes the subject's files."""
    from .calibrate.output import calibration_outputs, summary, write_calibration
    from .calibrate.problem import SCALE_MODES
    from .calibrate.run import CalibrationOptions, calibrate, is_static
    from .io import read_trial
    from .osim.motion import import_info

    if args.scale not in SCALE_MODES:
        raise Recon3dError(f"unknown --scale {args.scale!r} (use one of {', '.join(SCALE_MODES)})")
    _file_stem("--name", args.name)
    out_dir = Path(args.out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise Recon3dError(f"--out-dir {out_dir}: not a folder")
    inputs = {"--markers": args.markers, **{f"--trials {t}": t for t in args.trials},
              **_model_inputs(args)}
    rrd = Path(args.rrd) if args.rrd else None
    if out_dir.is_dir():  # outputs against inputs before any work (the folder may not exist yet)
        imported = import_info(_model_inputs(args)["--urdf"]) is not None
        OutputSet(inputs, calibration_outputs(out_dir, args.name, rrd, imported))
    elif rrd is not None and rrd.parent.resolve() != out_dir.resolve():
        OutputSet(inputs, {"--rrd": rrd})
    options = CalibrationOptions(scale=args.scale, height=args.height, mass=args.mass,
                                 static_pose=_static_pose(args.static_pose))
    from .api import load_model, map_path

    model = load_model(args.urdf, map=args.map, root=args.root, positions_required=False)
    skeleton, marker_map = model.skeleton, model.marker_map
    from .plausibility import implausible_warning, mask_implausible

    trials = [mask_implausible(read_trial(path)) for path in [args.markers, *args.trials]]
    for trial in trials:
        _warn(implausible_warning(trial))
    static = 0 if is_static(trials[0]) else None
    if options.static_pose is not None and static is None:
        raise Recon3dError(f"--static-pose: {args.markers} is not a static trial (its markers move)")
    result = calibrate(skeleton, marker_map, trials, static=static, options=options)
    with _folder(out_dir, "--out-dir"):
        written = write_calibration(result, out_dir, args.name, mass=args.mass,
                                    map_source=map_path(args.urdf, args.map),
                                    inputs=inputs, rrd=rrd, static=trials[0])
    _say(args, f"{summary(result)}\nwrote {', '.join(map(str, written))}\n"
               f"next: recon3d fit --urdf {written[0]} --markers TRIAL.c3d")
    return 0


_POSITIONAL = {"trials", "model", "result"}  # the sub-commands' positional arguments


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every sub-command."""
    parser = _Parser(prog="recon3d", description="Marker-based motion reconstruction.")
    parser.add_argument("--version", action="version", version=f"recon3d {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    _fit_parser(sub)
    _view_parser(sub)
    _simulate_parser(sub)
    _batch_parser(sub)
    _import_osim_parser(sub)
    _calibrate_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; 0 on success, 2 on bad input (one ``error:`` line on stderr)."""
    install_signal_cleanup()
    try:
        args = build_parser().parse_args(argv)
        for key, value in vars(args).items():
            if any(isinstance(v, str) and not v.strip() for v in (value if isinstance(value, list)
                                                                  else [value])):
                option = key if key in _POSITIONAL else "--" + key.replace("_", "-")
                raise Recon3dError(f"{option}: empty value")
        return args.func(args)
    except Recon3dError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except (OverflowError, FloatingPointError) as exc:  # (LinAlgError is a ValueError: below)
        print(f"error: the numbers overflowed ({exc}): check the model's and the map's values",
              file=sys.stderr)
        return 2
    except ValueError as exc:
        import numpy as np

        if not isinstance(exc, np.linalg.LinAlgError):
            raise
        print(f"error: the solve's linear algebra failed ({exc}): check the model's and the map's "
              "values (a position, coupling or coordinate far out of range?)", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
