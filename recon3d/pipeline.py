"""The whole fit of one trial: match markers, solve (gn / ukf / smooth), summarise."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .exceptions import InputError, NoSolution, Recon3dError, TrialError
from .kinematics import Kinematics
from .markers import MarkerMap
from .model import Skeleton
from .plausibility import check_units, mask_implausible
from .preflight import MarkerMatch, match_markers, require_markers
from .solvers.gauss_newton import CONVERGED, GNSettings, TrajectoryFit, fit_trajectory
from .solvers.robust import Outlier, RobustSettings, Swap, clean_positions
from .status import FrameStatus
from .trial import Trial

METHODS = ("gn", "ukf", "smooth")


@dataclass
class FitResult:
    """A reconstructed trial.

    Attributes:
        method: ``gn``, ``ukf`` or ``smooth``.
        kin: kinematics of the model and marker map used.
        trial: the measured trial.
        match: how the map's markers were found in the trial.
        measured: measured markers [m] in map order, (n, m, 3), NaN = missing.
        q: configurations (n, nq), NaN rows for frames that could not be solved.
        status: per frame, ``converged`` or why the frame failed.
        residuals: distance between measured and model markers [m], (n, m); NaN where missing.
        gn: the Gauss–Newton fit (also the start of the filters).
        solve_seconds: time of the solve alone [s] (Gauss–Newton plus filter, no file IO).
        std: tangent-space standard deviations (n, nv) for ukf/smooth (GN: see ``uncertainty``).
        filter: the filter's result for ukf/smooth (noise values, diagnostics).
        outliers: marker samples left out, by Gauss–Newton and (ukf/smooth) the innovation gate.
        swaps: label exchanges undone.
        model_markers: the model's markers at ``q`` [m] (n, m, 3), world frame, NaN rows where
            unsolved; computed once, when first needed (``--markers-out``, ``--corrected-out``).
    """

    method: str
    kin: Kinematics
    trial: Trial
    match: MarkerMatch
    measured: np.ndarray
    q: np.ndarray
    status: list[str]
    residuals: np.ndarray
    gn: TrajectoryFit
    solve_seconds: float
    std: np.ndarray | None = None
    filter: object | None = field(default=None, repr=False)
    outliers: list[Outlier] = field(default_factory=list)
    swaps: list[Swap] = field(default_factory=list)
    _model_markers: np.ndarray | None = field(default=None, repr=False)

    @property
    def model_markers(self) -> np.ndarray:
        """The model's markers at ``q`` [m] (n, m, 3) (see the class's attributes)."""
        if self._model_markers is None:
            self._model_markers = self.kin.marker_trajectory(self.q)
        return self._model_markers

    @property
    def skeleton(self) -> Skeleton:
        """The model."""
        return self.kin.skeleton

    @property
    def predicted(self) -> list[int]:
        """Indices of the filters' frames without any marker (``FrameStatus.PREDICTED``)."""
        return [k for k, s in enumerate(self.status) if s == FrameStatus.PREDICTED]

    @property
    def failed(self) -> np.ndarray:
        """Indices of the frames without a solution (neither converged nor predicted)."""
        return np.array([k for k, s in enumerate(self.status)
                         if s != CONVERGED and s != FrameStatus.PREDICTED], dtype=int)


def measured_in_map_order(trial: Trial, match: MarkerMatch) -> np.ndarray:
    """Trial positions [m] reordered to the map, (n, m, 3); markers the trial lacks are NaN."""
    out = np.full((trial.n_frames, len(match.columns), 3), np.nan)
    for k, column in enumerate(match.columns):
        if column is not None:
            out[:, k] = trial.positions[:, column]
    return out


def marker_residuals(kin: Kinematics, q: np.ndarray, measured: np.ndarray) -> np.ndarray:
    """|measured − model marker| [m] per frame and marker, (n, m); NaN where missing or unsolved."""
    return np.linalg.norm(measured - kin.marker_trajectory(q), axis=2)


def check_trial(kin: Kinematics, trial: Trial, match: MarkerMatch | None = None) -> MarkerMatch:
    """The checks before any solve (the map's weights are checked when it is made,
    ``MarkerMap``): markers in common with the map, some of them visible, and a marker cloud of
    the model's size in the trial's unit; returns the match.

    Raises:
        Recon3dError: no usable marker in common.
        UnitError: the markers do not fit the model's size in the trial's unit.
    """
    marker_map = kin.marker_map
    match = require_markers(match or match_markers(marker_map.names, trial), marker_map.source)
    check_units(kin, measured_in_map_order(trial, match), trial, marker_map.source)
    return match


def prepare_trial(kin: Kinematics, trial: Trial,
                  match: MarkerMatch | None = None) -> tuple[Trial, MarkerMatch]:
    """The checks and the clean-up before any solve, once: ``check_trial`` (errors before any
    warning), then non-finite coordinates and those beyond any laboratory made missing
    (``plausibility.mask_implausible``: their count is ``meta["implausible"]``), then the map's
    markers matched to the cleaned trial. A trial this returned (``meta["implausible"]`` set) is
    returned as is, with ``match`` or its match.

    Raises:
        Recon3dError: no usable marker in common.
        UnitError: the markers do not fit the model's size in the trial's unit.
    """
    marker_map = kin.marker_map
    if "implausible" in trial.meta:
        return trial, match or require_markers(match_markers(marker_map.names, trial),
                                               marker_map.source)
    match = check_trial(kin, trial, match)
    cleaned = mask_implausible(trial)
    if cleaned.meta["implausible"]:  # samples made missing may change which markers are seen
        match = require_markers(match_markers(marker_map.names, cleaned), marker_map.source)
    return cleaned, match


def run_fit(
    skeleton: Skeleton,
    marker_map: MarkerMap,
    trial: Trial,
    *,
    method: str = "gn",
    marker_noise: float | None = None,
    process_noise: float | None = None,
    settings: GNSettings | None = None,
    progress: Callable[[int], None] | None = None,
    match: MarkerMatch | None = None,
    robust: RobustSettings | None = None,
    jobs: int = 1,
    kinematics: Kinematics | None = None,
) -> FitResult:
    """Reconstruct ``trial`` with ``method``.

    Args:
        skeleton: the model.
        marker_map: markers and loop constraints of the model.
        trial: measured markers.
        method: ``gn`` (per-frame constrained Gauss–Newton), ``ukf`` or ``smooth``.
        marker_noise: measurement noise σ [m] for the filters (estimated when None).
        process_noise: acceleration random-walk intensity for the filters (chosen when None).
        settings: Gauss–Newton options.
        progress: called with the number of Gauss–Newton frames done.
        match: the map's markers matched to the trial, when already computed (pre-flight report).
        robust: outlier and swap handling (on by default; σ from ``marker_noise`` when given).
        jobs: worker processes for the Gauss–Newton solve (a long trial is cut into chunks).
        kinematics: the kinematics of ``skeleton`` and ``marker_map`` when already built
            (``Model.kinematics``); built here when None.

    The trial is checked and cleaned first (``prepare_trial``; a trial it returned is not
    checked again).

    Raises:
        Recon3dError: unknown method, no usable marker in common, or no frame could be solved.
        UnitError: the markers do not fit the model's size in the trial's unit.
    """
    if method not in METHODS:
        raise InputError(f"unknown method {method!r} (use one of {', '.join(METHODS)})", str(method))
    if trial.n_frames == 0:
        raise TrialError(f"{trial.source}: the trial has no frames", trial.source)
    if kinematics is None:
        kinematics = Kinematics(skeleton, marker_map)
    elif kinematics.skeleton is not skeleton or kinematics.marker_map is not marker_map:
        raise Recon3dError("run_fit: kinematics of another skeleton or marker map")
    kin = kinematics
    trial, match = prepare_trial(kin, trial, match)
    measured = measured_in_map_order(trial, match)
    weights = marker_map.weights
    robust = robust or RobustSettings()
    if robust.marker_noise is None and marker_noise is not None:
        robust = dataclasses.replace(robust, marker_noise=marker_noise)
    if jobs > 1:
        from .solvers.parallel import fit_trajectory_parallel

        gn = fit_trajectory_parallel(kin, measured, weights, settings, jobs, progress, robust,
                                     trial.unlabelled)
    else:
        gn = fit_trajectory(kin, measured, weights, settings, progress, robust, trial.unlabelled)
    if len(gn.failed) == trial.n_frames:
        reasons = sorted(set(gn.status))
        raise NoSolution(f"{trial.source}: no frame could be solved ({'; '.join(reasons)})", tuple(reasons))
    if method == "gn":
        return FitResult(
            method, kin, trial, match, measured, gn.q, gn.status, gn.residuals, gn, gn.solve_seconds,
            outliers=list(gn.outliers), swaps=list(gn.swaps),
        )
    from .solvers.filtering import run_filter

    rate = trial.rate
    if rate <= 0:
        raise TrialError(f"{trial.source}: the filters need at least two frames", trial.source)
    # The filter measures what Gauss–Newton kept (swaps undone, left-out samples removed).
    used = clean_positions(measured, gn.swaps, gn.outliers, trial.unlabelled)
    fr = run_filter(
        kin,
        used,
        weights,
        rate,
        gn,
        smooth=method == "smooth",
        marker_noise=marker_noise,
        process_noise=process_noise,
        sample_times=trial.time,
        outlier_sigma=robust.outlier_sigma if robust.enabled else None,
    )
    # Frames before the filter could start (no three solved Gauss–Newton frames yet) are NaN rows.
    status = [FrameStatus.NOT_STARTED if not np.isfinite(row).all() else
              FrameStatus.PREDICTED if predicted else CONVERGED
              for row, predicted in zip(fr.q, fr.predicted, strict=True)]
    model_markers = kin.marker_trajectory(fr.q)
    return FitResult(
        method,
        kin,
        trial,
        match,
        measured,
        fr.q,
        status,
        np.linalg.norm(clean_positions(used, [], list(fr.outliers)) - model_markers, axis=2),
        gn,
        gn.solve_seconds + fr.solve_seconds,
        std=fr.std,
        filter=fr,
        outliers=sorted([*gn.outliers, *fr.outliers], key=lambda o: (o.frame, o.marker)),
        swaps=list(gn.swaps),
        _model_markers=model_markers,
    )
