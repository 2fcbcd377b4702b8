"""The Python interface: load a model with its marker map, fit a trial or an (n, m, 3) array, get
the result as arrays with their column names, write it. The command line and ``batch`` use it."""

from __future__ import annotations

import functools
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pinocchio as pin

from .exceptions import InputError, MapError, ModelError, Recon3dError, TrialError, number
from .kinematics import Kinematics
from .manifold import CLOSABLE_TRIES, closable
from .markers import MarkerMap, load_marker_map, marker_map_from_dict
from .model import ROOT_JOINT, Skeleton, check_model, default_map_path, load_skeleton, resolve_urdf
from .pipeline import METHODS, FitResult, run_fit
from .preflight import MarkerMatch
from .solvers.gauss_newton import GNSettings
from .solvers.robust import RobustSettings
from .status import FrameStatus
from .trial import ARRAY_SOURCE, Trial

if TYPE_CHECKING:
    import pandas

MapSource = str | os.PathLike | Mapping | MarkerMap | None


@dataclass(frozen=True)
class Model:
    """A skeleton with its marker map and their kinematics.

    Attributes:
        skeleton: the Pinocchio model (``skeleton.model``), its URDF (None in memory) and root.
        marker_map: markers, loop closures, couplings and coordinate tasks.
        kinematics: marker positions, Jacobians and constraints of the two together.
    """

    skeleton: Skeleton
    marker_map: MarkerMap
    kinematics: Kinematics

    @property
    def columns(self) -> list[str]:
        """Names of the configuration entries q (the result CSV's columns after ``time``)."""
        return self.skeleton.q_names

    @property
    def tangent_columns(self) -> list[str]:
        """Names of the tangent entries (the standard deviations' columns)."""
        return self.skeleton.v_names

    @property
    def marker_names(self) -> list[str]:
        """The map's markers, in the order an array's second axis must follow."""
        return self.marker_map.names


def map_path(source: str | os.PathLike, map: str | os.PathLike | None = None) -> Path:
    """The marker map file of a model: ``map`` when given, else the bundled map of a bundled name or
    the YAML beside the URDF (``leg.urdf`` → ``leg.yaml``)."""
    return Path(map) if map is not None else default_map_path(resolve_urdf(source), source)


def load_model(source: str | os.PathLike | pin.Model, map: MapSource = None,
               root: str | None = None, *, positions_required: bool = True) -> Model:
    """Load a model and its marker map.

    Args:
        source: ``"leg"``, ``"human"``, ``"crank_slider"``, a URDF path, or an in-memory ``pin.Model``
            (then its root is whatever it was built with, and ``map`` is required).
        map: a YAML path, a dict with the YAML's structure (validated the same way), a ``MarkerMap``,
            or None for the model's default map.
        root: ``"free"`` (a free-flyer root joint, the default) or ``"fixed"``; for a URDF only.
        positions_required: False lets markers leave ``position`` out (NaN; calibration only).

    Raises:
        ModelError: the model cannot be loaded. MapError (UnknownFrame, UnknownJoint): the map is
            malformed or names what the model lacks.
    """
    if isinstance(source, pin.Model):
        if map is None:
            raise ModelError("an in-memory model needs a marker map (map=…)")
        if root is not None:
            raise ModelError(f"root={root!r} is for a URDF: an in-memory model keeps the root it was "
                             "built with", "root")
        check_model(source, "the in-memory model")
        first = source.joints[1].shortname() if source.njoints > 1 else ""
        free = first == "JointModelFreeFlyer" and source.names[1] == ROOT_JOINT
        skeleton = Skeleton(model=source, urdf=None, root="free" if free else "fixed")
    elif isinstance(source, str | os.PathLike):
        skeleton = load_skeleton(source, root=root or "free")
    else:
        raise ModelError("a model is a bundled name, a URDF path or a pin.Model, got "
                         f"{type(source).__name__}")
    if isinstance(map, MarkerMap):
        marker_map = map
    elif isinstance(map, Mapping):
        marker_map = marker_map_from_dict(dict(map), "marker map (dict)", positions_required)
    elif map is None or isinstance(map, str | os.PathLike):
        marker_map = load_marker_map(map_path(source, map), positions_required)
    else:
        raise MapError("a marker map is a YAML path, a dict or a MarkerMap, got "
                       f"{type(map).__name__}")
    marker_map.validate(skeleton.model)
    kinematics = Kinematics(skeleton, marker_map)
    if not closable(kinematics):
        raise MapError(f"{marker_map.source}: its loop closures and couplings cannot all hold in any "
                       f"configuration tried (Newton steps on them from the neutral pose and "
                       f"{CLOSABLE_TRIES} others): check their points and functions")
    return Model(skeleton, marker_map, kinematics)


def as_trial(data: Trial | np.ndarray, rate: float | None = None,
             labels: list[str] | None = None, names: list[str] | None = None) -> Trial:
    """A ``Trial`` as is, or one made from an (n, m, 3) array [m] (NaN = missing) sampled at
    ``rate`` [Hz] with marker ``labels`` (default ``names``, the map's markers in order).

    Raises:
        TrialError: bad shape, rate or labels.
    """
    if isinstance(data, Trial):
        if labels is not None:
            raise TrialError("labels=… names an array's columns: a Trial has its own labels", "labels")
        if rate is not None and abs(number("rate", rate, positive=True) - data.rate) > 1e-6 * data.rate:
            raise TrialError(f"rate={rate:g} Hz given for a trial sampled at {data.rate:g} Hz (a "
                             "Trial has its own times; leave rate out)", "rate")
        return data
    try:
        positions = np.asarray(data, dtype=float)
    except (TypeError, ValueError):
        raise TrialError("marker positions must be numbers (an (n, m, 3) array in metres), got "
                         f"{type(data).__name__}") from None
    if positions.ndim != 3 or positions.shape[2] != 3:
        raise TrialError(f"marker array of shape {positions.shape}: expected (frames, markers, 3)")
    labels = list(names or []) if labels is None else [str(x) for x in labels]
    if len(labels) != positions.shape[1]:
        raise TrialError(f"marker array has {positions.shape[1]} markers but {len(labels)} labels "
                         "(give labels=…, one per marker column)")
    if len(set(labels)) != len(labels):
        duplicated = sorted({x for x in labels if labels.count(x) > 1})
        raise TrialError(f"duplicate marker labels {', '.join(duplicated)}", *duplicated)
    if rate is None:
        raise TrialError("a marker array needs its sampling rate (rate=… Hz)", "rate")
    time = np.arange(len(positions)) / number("rate", rate, positive=True)
    return Trial(tuple(labels), time, positions, source=ARRAY_SOURCE)


class Fit:
    """A reconstructed trial: configurations, their column names and times, frame status,
    standard deviations, the report; writers for the result files.

    Attributes:
        result: the full result (matched markers, Gauss–Newton fit, filter diagnostics).
    """

    def __init__(self, result: FitResult) -> None:
        self.result = result

    @property
    def method(self) -> str:
        """``gn``, ``ukf`` or ``smooth``."""
        return self.result.method

    @property
    def q(self) -> np.ndarray:
        """Configurations (n, nq) [rad or m, quaternions for free flyers]; NaN rows where unsolved."""
        return self.result.q

    @property
    def columns(self) -> list[str]:
        """Names of the columns of ``q``."""
        return self.result.skeleton.q_names

    @property
    def tangent_columns(self) -> list[str]:
        """Names of the columns of ``std``."""
        return self.result.skeleton.v_names

    @property
    def time(self) -> np.ndarray:
        """Sample times [s] (n,)."""
        return self.result.trial.time

    @property
    def reasons(self) -> list[str]:
        """Per frame, ``converged`` or why the frame has no solution."""
        return [str(s) for s in self.result.status]

    @functools.cached_property
    def status(self) -> np.ndarray:
        """Per frame a ``FrameStatus`` (n,) (object array)."""
        known = {s.value: s for s in FrameStatus}
        return np.array([known.get(str(s), FrameStatus.FAILED) for s in self.result.status],
                        dtype=object)

    @functools.cached_property
    def std(self) -> np.ndarray:
        """Standard deviations (n, nv) per tangent coordinate [rad or m] (``Model.tangent_columns``;
        a free-flyer root's in its own local frame, as ``pin.integrate`` applies a step): the
        filter's covariance for ukf/smooth, σ²(JᵀWJ)⁻¹ on the loops' null space for gn
        (``uncertainty.gn_std``)."""
        if self.result.std is not None:
            return self.result.std
        from .uncertainty import gn_std

        gn = self.result.gn
        return gn_std(self.result.kin, gn.q, gn.residuals, self.result.kin.marker_map.weights)

    @functools.cached_property
    def report(self) -> dict:
        """The report (DESIGN.md): residuals per marker, failures, timing, noise values."""
        from .report import build_report

        return build_report(self.result)

    def summary(self) -> str:
        """A few lines for a terminal: frames, failures, residuals, speed."""
        from .report import summary

        return summary(self.result)

    def to_dataframe(self) -> pandas.DataFrame:
        """The configurations as a pandas DataFrame indexed by time [s], one column per q entry.

        Raises:
            Recon3dError: pandas is not installed.
        """
        try:
            import pandas as pd
        except ImportError:
            raise Recon3dError("to_dataframe needs pandas (pip install pandas); "
                               "Fit.q, Fit.columns and Fit.time hold the same data") from None
        return pd.DataFrame(self.q, index=pd.Index(self.time, name="time"), columns=self.columns)

    def write_csv(self, path: str | os.PathLike) -> None:
        """The result CSV: ``time`` then the q columns; an unsolved frame is a row of empty cells."""
        from .io import write_result_csv

        write_result_csv(path, self.time, self.q, self.columns)

    def write_std_csv(self, path: str | os.PathLike) -> None:
        """The standard deviations as a CSV: ``time`` then the tangent columns."""
        from .io import write_result_csv

        write_result_csv(path, self.time, self.std, self.tangent_columns)

    def write_mot(self, path: str | os.PathLike, title: str | None = None) -> None:
        """An OpenSim .mot: OpenSim's coordinates for an imported model (its NAME.import.json), else
        the configuration columns (degrees for revolute joints); ``title`` is its first header
        line (default: the file's stem)."""
        from .io import write_mot
        from .osim.motion import import_info, opensim_coordinates

        skeleton = self.result.skeleton
        info = None if skeleton.urdf is None else import_info(skeleton.urdf)
        if info is None:
            write_mot(path, self.time, self.q, skeleton.q_names, skeleton.rotation_q_mask, title)
            return
        names, values, rotational = opensim_coordinates(info, skeleton.q_names, self.q)
        write_mot(path, self.time, values, names, rotational, title)

    def write_c3d(self, path: str | os.PathLike) -> None:
        """A C3D of the model's markers at the solution (NaN frames are missing samples)."""
        from .io import write_c3d

        write_c3d(path, self.result.kin.marker_map.names, self.time, self.result.model_markers)

    def write_corrected_c3d(self, path: str | os.PathLike) -> None:
        """A C3D of the measured markers with label swaps undone and left-out samples replaced by
        the model's markers (``solvers.robust.corrected_markers``)."""
        from .io import write_c3d
        from .solvers.robust import corrected_markers

        r = self.result
        write_c3d(path, r.kin.marker_map.names, self.time,
                  corrected_markers(r.measured, r.swaps, r.outliers, r.model_markers,
                                    r.trial.unlabelled))

    def write_report(self, path: str | os.PathLike) -> None:
        """The JSON report."""
        from .report import write_report

        write_report(path, self.report)


def fit(
    model: Model,
    data: Trial | np.ndarray,
    rate: float | None = None,
    labels: list[str] | None = None,
    method: str = "gn",
    marker_noise: float | None = None,
    process_noise: float | None = None,
    *,
    settings: GNSettings | None = None,
    progress: Callable[[int], None] | None = None,
    match: MarkerMatch | None = None,
    robust: RobustSettings | None = None,
    jobs: int = 1,
) -> Fit:
    """Reconstruct a trial.

    Args:
        model: from ``load_model``.
        data: a ``Trial`` (``read_trial``) or an (n, m, 3) array of marker positions [m] in the
            laboratory frame, NaN = missing.
        rate: sampling rate [Hz] of an array.
        labels: marker names of the array's columns (default: the map's markers in map order).
        method: ``gn``, ``ukf`` or ``smooth``; ``marker_noise``, ``process_noise``, ``settings``,
            ``progress``, ``robust`` (outliers and label swaps), ``jobs`` (worker processes of
            the Gauss–Newton solve): as ``pipeline.run_fit``.
        match: the map's markers already matched to the trial (the command line's pre-flight).

    Raises:
        Recon3dError and its subclasses: bad input (TrialError, UnitError, …), NoSolution.
    """
    if not isinstance(model, Model):
        raise InputError(f"model: expected a recon3d.Model (from recon3d.load_model), got "
                         f"{type(model).__name__}", "model")
    if method not in METHODS:
        raise InputError(f"unknown method {method!r} (use one of {', '.join(METHODS)})", str(method))
    for name, value, kind in (("settings", settings, GNSettings), ("robust", robust, RobustSettings),
                              ("match", match, MarkerMatch)):
        if value is not None and not isinstance(value, kind):
            raise InputError(f"{name}: expected a {kind.__name__}, got {type(value).__name__}", name)
    if isinstance(jobs, bool) or not isinstance(jobs, int | np.integer) or jobs < 1:
        raise InputError(f"jobs must be a whole number of worker processes ≥ 1, got {jobs!r}", "jobs")
    from .uncertainty import check_noise_options

    check_noise_options(marker_noise, process_noise, ("marker_noise", "process_noise"))
    trial = as_trial(data, rate, labels, model.marker_names)
    return Fit(run_fit(model.skeleton, model.marker_map, trial, method=method,
                       marker_noise=marker_noise, process_noise=process_noise, settings=settings,
                       progress=progress, match=match, robust=robust, jobs=jobs,
                       kinematics=model.kinematics))
