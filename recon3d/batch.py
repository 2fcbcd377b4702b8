"""Many trials through Dask: one fit per trial on a worker, its outputs and report, a summary.

Workers receive file paths and options only; each loads the model, the map and its trial itself, so
the same code runs on a ``LocalCluster`` of this machine or on the workers of an existing Dask
cluster (which must then see the trials and the output folder at the same paths).
"""

from __future__ import annotations

import csv
import io
import logging
import os
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from .api import fit, load_model
from .exceptions import Recon3dError
from .io import TRIAL_SUFFIXES, atomic_path, read_trial
from .report import write_report

INSTALL_HINT = "recon3d batch needs Dask: pip install 'recon3d[batch]'"
SCHEDULER_TIMEOUT = "10s"
SUMMARY_COLUMNS = ("trial", "status", "frames", "failed frames", "marker RMS [mm]", "frames/s",
                   "error")


@dataclass(frozen=True)
class BatchOptions:
    """What every trial is fitted with: ``urdf`` is a path or a bundled name (resolved by each
    worker), ``map`` a YAML path or None for the model's default map."""

    urdf: str
    map: str | None = None
    root: str = "free"
    method: str = "gn"


@dataclass(frozen=True)
class TrialOutcome:
    """One trial of a batch: its figures when it was fitted, else ``error`` (one line).

    Attributes:
        trial: path of the trial.
        frames: number of frames.
        failed_frames: frames without a solution.
        marker_rms_mm: RMS distance measured ↔ model markers over the trial [mm].
        frames_per_second: solve speed (the solve alone, no file IO) [frames/s].
        seconds: wall time of the whole trial on its worker, file IO included [s].
        error: why the trial could not be fitted, or None.
    """

    trial: str
    frames: int | None = None
    failed_frames: int | None = None
    marker_rms_mm: float | None = None
    frames_per_second: float | None = None
    seconds: float = 0.0
    error: str | None = None

    @property
    def ok(self) -> bool:
        """Whether the trial was fitted and its outputs written."""
        return self.error is None


def output_paths(trial: str | Path, out_dir: str | Path) -> tuple[Path, Path]:
    """``<out_dir>/<trial stem>.recon3d.csv`` and ``<out_dir>/<trial stem>.report.json``."""
    stem = Path(trial).stem
    return Path(out_dir) / f"{stem}.recon3d.csv", Path(out_dir) / f"{stem}.report.json"


def check_trials(trials: Sequence[str | Path]) -> list[Path]:
    """The trials as absolute paths; every one must exist and their stems (hence outputs) differ.

    Raises:
        Recon3dError: a trial file is missing, or two trials would write the same outputs.
    """
    paths, by_stem = [], {}
    for trial in trials:
        path = Path(trial).resolve()
        if not path.is_file():
            raise Recon3dError(f"trial {trial} not found")
        if path.suffix.lower() not in TRIAL_SUFFIXES:
            raise Recon3dError(f"trial {trial}: not a marker file ({', '.join(TRIAL_SUFFIXES)})")
        if path.stem in by_stem:
            raise Recon3dError(f"trials {by_stem[path.stem]} and {trial} would write the same "
                               f"outputs ({path.stem}.recon3d.csv); rename one")
        by_stem[path.stem] = trial
        paths.append(path)
    return paths


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text if isinstance(exc, Recon3dError) else f"{type(exc).__name__}: {text}"


def fit_trial(trial: str, out_dir: str, options: BatchOptions) -> TrialOutcome:
    """Fit one trial and write its result CSV and JSON report into ``out_dir`` (runs on a worker).

    Never raises for a bad trial: the outcome carries the error, the report holds it too, and no
    result CSV of that trial is left in ``out_dir``.
    """
    start = time.perf_counter()
    result_csv, report_json = output_paths(trial, out_dir)
    try:
        model = load_model(options.urdf, map=options.map, root=options.root)
        result = fit(model, read_trial(trial), method=options.method)
        report = result.report
        result.write_csv(result_csv)
        result.write_report(report_json)
    except Exception as exc:  # a failing trial is reported, the others go on
        error = _one_line(exc)
        result_csv.unlink(missing_ok=True)
        write_report(report_json, {"trial": trial, "error": error})
        return TrialOutcome(trial, seconds=time.perf_counter() - start, error=error)
    return TrialOutcome(trial, report["frames"], report["failed_frames"], report["marker_rms_mm"],
                        report["frames_per_second"], time.perf_counter() - start)


def require_dask() -> None:
    """Raise a Recon3dError that says how to install Dask when ``distributed`` is missing."""
    try:
        import distributed  # noqa: F401
    except ImportError:
        raise Recon3dError(INSTALL_HINT) from None


@contextmanager
def _dask_client(jobs: int, scheduler: str | None) -> Iterator[object]:
    """A ``distributed.Client`` on ``scheduler``, or on a new LocalCluster of ``jobs`` processes."""
    require_dask()
    from distributed import Client, LocalCluster

    if scheduler is not None:
        try:
            client = Client(scheduler, timeout=SCHEDULER_TIMEOUT)
        except (OSError, TimeoutError, ValueError) as exc:
            raise Recon3dError(f"cannot reach the Dask scheduler at {scheduler} ({exc})") from None
        with client:
            yield client
        return
    with LocalCluster(n_workers=jobs, threads_per_worker=1, processes=True,
                      dashboard_address=None, silence_logs=logging.ERROR) as cluster, \
            Client(cluster) as client:
        yield client


def run_batch(trials: Sequence[str | Path], out_dir: str | Path, options: BatchOptions, *,
              jobs: int | None = None, scheduler: str | None = None,
              on_done: Callable[[TrialOutcome], None] | None = None) -> list[TrialOutcome]:
    """Fit every trial on Dask workers; outputs go to ``out_dir`` (see ``fit_trial``).

    Args:
        trials: trial files (.c3d, .trc); paths as the workers see them.
        out_dir: existing output folder, visible to the workers.
        options: model, map, root and method.
        jobs: worker processes of the LocalCluster (default: one per core; at most one per trial);
            single-threaded each.
        scheduler: address of a running Dask scheduler to use instead of a LocalCluster.
        on_done: called with each outcome as soon as its trial is finished.

    Returns:
        One outcome per trial, in the order of ``trials`` (a worker that died: an error outcome).

    Raises:
        Recon3dError: Dask is not installed, or the scheduler cannot be reached.
    """
    names = [str(t) for t in trials]
    jobs = min(jobs or os.cpu_count() or 1, max(len(names), 1))  # (no idle workers)
    done: dict[int, TrialOutcome] = {}
    with _dask_client(jobs, scheduler) as client:
        from distributed import as_completed

        futures = client.map(fit_trial, names, out_dir=str(out_dir), options=options, pure=False)
        index = {future.key: i for i, future in enumerate(futures)}
        for future in as_completed(futures):
            i = index[future.key]
            try:
                outcome = future.result()
            except Exception as exc:  # the worker itself failed (killed, out of memory, …)
                outcome = TrialOutcome(names[i], error=_one_line(exc))
            done[i] = outcome
            if on_done is not None:
                on_done(outcome)
    return [done[i] for i in range(len(names))]


def _cells(outcome: TrialOutcome) -> list[str]:
    """One summary row, in the order of ``SUMMARY_COLUMNS``."""
    name = Path(outcome.trial).name
    if not outcome.ok:
        return [name, "error", "", "", "", "", outcome.error or ""]
    rms = "" if outcome.marker_rms_mm is None else f"{outcome.marker_rms_mm:.2f}"
    fps = "" if outcome.frames_per_second is None else f"{outcome.frames_per_second:.0f}"
    return [name, "ok", str(outcome.frames), str(outcome.failed_frames), rms, fps, ""]


def summary_markdown(outcomes: Sequence[TrialOutcome]) -> str:
    """The summary as a Markdown table, one row per trial."""
    lines = ["| " + " | ".join(SUMMARY_COLUMNS) + " |", "|" + " --- |" * len(SUMMARY_COLUMNS)]
    lines += ["| " + " | ".join(c.replace("|", "\\|") for c in _cells(o)) + " |" for o in outcomes]
    return "\n".join(lines) + "\n"


def summary_paths(out_dir: str | Path) -> tuple[Path, Path]:
    """The batch summary's files in ``out_dir``: ``summary.md`` and ``summary.csv``."""
    return Path(out_dir) / "summary.md", Path(out_dir) / "summary.csv"


def write_summary(out_dir: str | Path, outcomes: Sequence[TrialOutcome]) -> tuple[Path, Path]:
    """Write ``summary.md`` and ``summary.csv`` (same rows) into ``out_dir``, atomically."""
    md, table = summary_paths(out_dir)
    with atomic_path(md) as tmp:
        tmp.write_text(summary_markdown(outcomes), encoding="utf-8")
    text = io.StringIO()
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow(SUMMARY_COLUMNS)
    writer.writerows(_cells(o) for o in outcomes)
    with atomic_path(table) as tmp:
        tmp.write_text(text.getvalue(), encoding="utf-8")
    return md, table
