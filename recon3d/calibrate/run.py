"""One subject's calibration from a static trial and/or dynamic trials (``recon3d calibrate``).

Start: every usable frame posed with the generic model (``start.PoseTracker``: root rigid fit,
restarts); markers without a map position placed from the data. Then the joint problem (scales,
marker offsets, poses of all frames) by Levenberg–Marquardt with a Schur complement, re-weighted
by each trial's estimated noise until the noise estimates settle.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np
import pinocchio as pin

from ..exceptions import Recon3dError, suggest
from ..kinematics import Kinematics
from ..limits import JointLimits
from ..markers import MarkerMap, MarkerSpec
from ..model import Skeleton, frame_id
from ..pipeline import measured_in_map_order
from ..plausibility import mask_implausible
from ..preflight import match_markers, require_markers
from ..trial import Trial
from .problem import SCALE_MODES, CalibrationProblem, Priors, State
from .scaling import ScalableModel
from .solver import LMSettings, data_covariance, levenberg_marquardt
from .start import PoseTracker

SCALE_RANGE = (0.5, 2.0)


class ScaleOutOfRange(Recon3dError):
    """A segment's estimated factor is outside ``SCALE_RANGE``: carries the segment and factor."""

    def __init__(self, segment: str, factor: float) -> None:
        super().__init__(
            f"segment {segment}: estimated scale factor {factor:.3g} is outside "
            f"{SCALE_RANGE[0]:g}–{SCALE_RANGE[1]:g} (wrong map, wrong marker labels or wrong units?)")
        self.segment, self.factor = segment, factor


class UnobservableSegment(Recon3dError):
    """A moving segment with no seen marker on it or beyond it: its joints cannot be determined."""

    def __init__(self, segment: str, joint: str) -> None:
        super().__init__(f"segment {segment}: no marker on it or beyond it is ever seen, so joint "
                         f"{joint} cannot be determined (add markers to the map or to the trials)")
        self.segment, self.joint = segment, joint


@dataclass(frozen=True)
class CalibrationOptions:
    """Options of a calibration.

    Attributes:
        scale: ``segments`` (one factor per segment), ``uniform`` or ``none``.
        height: the subject's height [m] (prior on the whole-body factor), or None.
        mass: the subject's mass [kg] for the written model, or None (the model's masses).
        static_pose: joint angle [rad] per joint name for the static trial's frames ({} = all
            zero), or None (no prior).
        priors: prior standard deviations.
        max_frames: at most this many frames per trial (farthest-point in joint space), or None.
        static_frames: at most this many frames of the static trial.
        restarts: random restarts of a start frame in a bad basin.
        noise_rounds: re-weightings by the estimated trial noise.
        stage_frames: frames of the first stage (spread in joint space; the noise is estimated
            there), before every frame is solved together.
        lm_stage, lm: the solver settings of the two stages.
    """

    scale: str = "segments"
    height: float | None = None
    mass: float | None = None
    static_pose: dict[str, float] | None = None
    priors: Priors = field(default_factory=Priors)
    max_frames: int | None = None
    static_frames: int = 10
    restarts: int = 6
    noise_rounds: int = 2
    stage_frames: int = 150
    lm_stage: LMSettings = field(default_factory=lambda: LMSettings(max_iterations=30, tolerance=1e-4,
                                                                    absolute=0.5))
    lm: LMSettings = field(default_factory=lambda: LMSettings(max_iterations=30, absolute=1.0))


@dataclass
class TrialFit:
    """One trial in the calibration: frames used and the marker RMS [mm] before and after."""

    source: str
    frames: np.ndarray
    before_mm: float
    after_mm: float
    static: bool


@dataclass
class CalibrationResult:
    """The calibrated subject.

    Attributes:
        scalable: the generic model as a function of the factors.
        problem: the joint problem solved; ``state`` its solution.
        scales: factor of every segment.
        marker_map: the registered map (positions [m] in the map frames; translation couplings
            multiplied by their segment's factor).
        trials: per trial, the frames used and the marker RMS before/after.
        residuals: |model − measured marker| [m] of the frames used (F, M), NaN = unseen.
        moved: distance [m] of each registered marker from its map position scaled with its
            segment (NaN: the map gave none).
        held_by_prior: the parameters the data could not determine.
        sigma: estimated marker noise [m] of each trial.
        iterations: Levenberg–Marquardt iterations; ``seconds``: the whole calibration's time.
    """

    scalable: ScalableModel
    problem: CalibrationProblem
    state: State
    scales: dict[str, float]
    marker_map: MarkerMap
    trials: list[TrialFit]
    residuals: np.ndarray
    moved: np.ndarray
    held_by_prior: list[str]
    sigma: np.ndarray
    iterations: int
    seconds: float = 0.0

    def kinematics(self) -> Kinematics:
        """Kinematics of the calibrated model and map (translation couplings scaled)."""
        return Kinematics(self.problem.kinematics(self.state).skeleton, self.marker_map)

    def skeleton(self) -> Skeleton:
        """The calibrated model."""
        return self.kinematics().skeleton


def _rms_mm(values: np.ndarray) -> float:
    finite = values[np.isfinite(values)]
    return float(1000 * np.sqrt(np.mean(finite**2))) if finite.size else float("nan")


def farthest_frames(Q: np.ndarray, count: int) -> np.ndarray:
    """Indices of ``count`` rows of ``Q`` spread in joint space (greedy farthest point), sorted."""
    if len(Q) <= count:
        return np.arange(len(Q))
    X = Q[:, 7:] if Q.shape[1] > 7 else Q
    chosen = [0]
    dist = np.linalg.norm(X - X[0], axis=1)
    for _ in range(count - 1):
        k = int(np.argmax(dist))
        chosen.append(k)
        dist = np.minimum(dist, np.linalg.norm(X - X[k], axis=1))
    return np.sort(np.array(chosen))


def is_static(trial: Trial, still: float = 0.1) -> bool:
    """Whether a trial holds one pose: every marker's range of motion [m] (median over markers
    of the largest coordinate range) below ``still``."""
    seen = np.isfinite(trial.positions).all(axis=2).any(axis=0)
    if not seen.any():
        return True
    P = trial.positions[:, seen]
    ranges = np.nanmax(P, axis=0) - np.nanmin(P, axis=0)
    finite = np.isfinite(ranges).all(axis=1)
    return bool(finite.any() and np.median(ranges[finite].max(axis=1)) < still)


def _static_rows(Z: np.ndarray, count: int) -> np.ndarray:
    """``count`` frames of a static trial spread over its duration, among those with the most
    visible markers."""
    seen = np.isfinite(Z).all(axis=2).sum(axis=1)
    rows = np.flatnonzero(seen == seen.max())
    return rows[np.unique(np.linspace(0, len(rows) - 1, count).round().astype(int))]


def model_height(kin: Kinematics) -> float:
    """Height [m] of a model: the extent of its frame origins and markers along its long axis in
    the neutral pose (the subject's height over it is the whole-body factor's prior)."""
    q = pin.neutral(kin.model)
    pin.framesForwardKinematics(kin.model, kin.data, q)
    points = np.vstack([np.array([f.translation for f in kin.data.oMf]), kin.marker_positions(q)])
    return float(np.max(np.ptp(points, axis=0)))


def _check_observable(skeleton: Skeleton, marker_map: MarkerMap, seen: np.ndarray) -> None:
    """Every joint that moves must carry, on it or beyond it, a marker seen at least once, or be
    held by a coordinate task or a coupling."""
    model = skeleton.model
    covered = np.zeros(model.njoints, dtype=bool)
    for spec in np.array(marker_map.markers, dtype=object)[seen]:
        j = model.frames[frame_id(model, spec.frame)].parentJoint
        while j > 0:
            covered[j] = True
            j = model.parents[j]
    for name in [t.joint for t in marker_map.coordinates] + [c.joint for c in marker_map.couplings]:
        covered[model.getJointId(name)] = True
    for j in range(1, model.njoints):
        if model.joints[j].nv and not covered[j]:
            links = [f.name for f in model.frames
                     if f.type == pin.FrameType.BODY and f.parentJoint == j]
            raise UnobservableSegment(links[0] if links else model.names[j], model.names[j])


def _place_unpositioned(kin: Kinematics, markers: list[MarkerSpec], Qs: list[np.ndarray],
                        measured: list[np.ndarray]) -> list[MarkerSpec]:
    """Markers without a map position get the mean of their measured positions in their frame."""
    missing = [m for m, spec in enumerate(markers) if not np.all(np.isfinite(spec.position))]
    if not missing:
        return list(markers)
    fids = {m: frame_id(kin.model, markers[m].frame) for m in missing}
    local: dict[int, list[np.ndarray]] = {m: [] for m in missing}
    for Q, Z in zip(Qs, measured, strict=True):
        for q, z in zip(Q, Z, strict=True):  # one forward kinematics per frame for every marker
            seen = [m for m in missing if np.all(np.isfinite(z[m]))]
            if not seen or not np.all(np.isfinite(q)):
                continue
            pin.framesForwardKinematics(kin.model, kin.data, q)
            for m in seen:
                local[m].append(kin.data.oMf[fids[m]].actInv(z[m]))
    out = list(markers)
    for m in missing:
        spec = markers[m]
        if not local[m]:
            raise Recon3dError(f"marker {spec.name}: no position in the map and never seen")
        out[m] = MarkerSpec(spec.name, spec.frame, np.mean(local[m], axis=0), spec.weight, spec.fixed)
    return out


def _pose_target(names: tuple[str, ...], pose: dict[str, float]) -> np.ndarray:
    """Joint-angle targets [rad] of the limited joints ``names`` (0 for those ``pose`` leaves out)."""
    unknown = sorted(set(pose) - set(names))
    if unknown:
        raise Recon3dError(f"--static-pose: unknown joint {unknown[0]!r}{suggest(unknown[0], names)}")
    return np.array([float(pose.get(name, 0.0)) for name in names])


def _estimate_noise(problem: CalibrationProblem, state: State) -> float:
    """Set each trial's σ [m] to its per-coordinate marker RMS at ``state``; the largest relative
    change."""
    raw, _ = problem.residuals(state)
    sigma = problem.sigma.copy()
    sq = np.nansum(raw**2, axis=2)
    for t in range(problem.n_trials):
        seen = problem.visible & (problem.trial_of_frame == t)[:, None]
        if seen.any():
            sigma[t] = max(float(np.sqrt(np.sum(sq[seen]) / (3 * seen.sum()))), 1e-4)
    changed = float(np.max(np.abs(sigma / problem.sigma - 1.0)))
    problem.sigma = sigma
    return changed


def _held_by_prior(problem: CalibrationProblem, state: State) -> list[str]:
    """Parameters about which the data (all other parameters and the poses free) say less than
    their prior: a segment whose factor only moves its own markers, a marker never seen, …"""
    cov = data_covariance(problem, state)
    prior_precision = np.einsum("pi,pi->i", problem.prior_A, problem.prior_A)
    held = []
    if problem.mode == "segments":
        for k, name in enumerate(problem.scalable.segments.names):
            if 1.0 / cov[k, k] < prior_precision[k]:
                held.append(f"scale {name}")
    nt = problem.n_theta
    for m, spec in enumerate(problem.scalable.marker_map.markers):
        if not problem.free[m]:
            continue
        block = cov[nt + 3 * m : nt + 3 * m + 3, nt + 3 * m : nt + 3 * m + 3]
        if np.linalg.eigvalsh(block)[-1] > problem.marker_sigma[m] ** 2:
            never = not problem.visible[:, m].any()
            held.append(f"marker {spec.name}" + (" (never seen)" if never else ""))
    return held


def calibrate(
    skeleton: Skeleton,
    marker_map: MarkerMap,
    trials: list[Trial],
    static: int | None = 0,
    options: CalibrationOptions | None = None,
) -> CalibrationResult:
    """Calibrate a model and its marker map to one subject.

    Args:
        skeleton: the generic model (``root`` free or fixed).
        marker_map: its markers; ``fixed`` ones keep their position, position-less ones are placed.
        trials: the static trial and/or dynamic trials (positions [m]).
        static: index in ``trials`` of the static trial (``static_pose`` applies to it), or None.
        options: what to estimate and the priors.

    Raises:
        Recon3dError: bad options, no marker in common, no usable frame, a moving segment without
            seen markers, a factor outside 0.5–2 (``ScaleOutOfRange``).
    """
    t0 = time.perf_counter()
    options = options or CalibrationOptions()
    if options.scale not in SCALE_MODES:
        raise Recon3dError(f"unknown --scale {options.scale!r} (use one of {', '.join(SCALE_MODES)})")
    for name in ("height", "mass"):
        value = getattr(options, name)
        if value is not None and not (np.isfinite(value) and value > 0):
            raise Recon3dError(f"--{name} must be a positive number, got {value}")
    if marker_map.constraints:
        raise Recon3dError(f"{marker_map.source}: calibration of maps with loop-closure "
                           "constraints is not supported yet (couplings are)")
    if not trials:
        raise Recon3dError("calibrate needs a static trial or dynamic trials")
    measured = []
    # non-finite coordinates and those beyond any laboratory are missing (as for a fit)
    trials = [mask_implausible(t) for t in trials]
    for trial in trials:
        if trial.n_frames == 0:
            raise Recon3dError(f"{trial.source}: the trial has no frames")
        match = require_markers(match_markers(marker_map.names, trial), marker_map.source)
        measured.append(measured_in_map_order(trial, match))

    seen = np.any([np.isfinite(Z).all(axis=2).any(axis=0) for Z in measured], axis=0)
    _check_observable(skeleton, marker_map, seen & (marker_map.weights > 0))
    positioned = np.array([np.all(np.isfinite(m.position)) for m in marker_map.markers])
    start_map = replace(marker_map, markers=tuple(
        MarkerSpec(m.name, m.frame, np.nan_to_num(m.position), m.weight if ok else 0.0, m.fixed)
        for m, ok in zip(marker_map.markers, positioned, strict=True)))
    kin0 = Kinematics(skeleton, start_map)
    tracker = PoseTracker(kin0, start_map.weights, restarts=options.restarts)
    # A static trial repeats one pose: its frames carry the information of a few, so only a few,
    # spread over the trial, are used (otherwise its systematic errors count hundreds of times).
    rows = [_static_rows(Z, options.static_frames) if t == static else np.arange(len(Z))
            for t, Z in enumerate(measured)]
    measured = [Z[r] for Z, r in zip(measured, rows, strict=True)]
    Qs, before = [], []
    for trial, Z in zip(trials, measured, strict=True):
        Q, _ = tracker.track(Z)
        if not np.isfinite(Q).all(axis=1).any():
            raise Recon3dError(f"{trial.source}: no frame has enough visible markers of map "
                               f"{marker_map.source}")
        Qs.append(Q)
        before.append(_rms_mm(np.linalg.norm(kin0.marker_trajectory(Q) - Z, axis=2)[:, positioned]))
    markers = _place_unpositioned(kin0, list(marker_map.markers), Qs, measured)
    registered_input = replace(marker_map, markers=tuple(markers))
    scalable = ScalableModel(skeleton, registered_input)

    frames, used, owner = [], [], []
    for t, (Q, Z) in enumerate(zip(Qs, measured, strict=True)):
        ok = np.flatnonzero(np.isfinite(Q).all(axis=1))
        if options.max_frames is not None and t != static:
            ok = ok[farthest_frames(Q[ok], options.max_frames)]
        frames.append(rows[t][ok])
        used.append((Q[ok], Z[ok]))
        owner.append(np.full(len(ok), t))
    Q_all = np.concatenate([u[0] for u in used])
    Z_all = np.concatenate([u[1] for u in used])
    trial_of_frame = np.concatenate(owner)

    height_factor = None
    if options.height is not None:
        height_factor = options.height / model_height(Kinematics(skeleton, registered_input))
    limits_names = JointLimits.from_model(skeleton.model).names
    pose_target = None
    if options.static_pose is not None and static is not None:
        target = _pose_target(limits_names, options.static_pose)
        pose_target = np.where((trial_of_frame == static)[:, None], target[None, :], np.nan)
    marker_sigma = np.where(positioned, options.priors.marker, 1.0)

    def problem_of(rows: np.ndarray) -> CalibrationProblem:
        target = None if pose_target is None else pose_target[rows]
        return CalibrationProblem(scalable, Z_all[rows], trial_of_frame[rows], options.scale,
                                  options.priors, height_factor, target, marker_sigma)

    # Stage 1: the frames most spread in joint space, with the noise of each trial estimated.
    sub = farthest_frames(Q_all, options.stage_frames)
    problem = problem_of(sub)
    state = problem.initial_state(Q_all[sub], height_factor)
    iterations = 0
    for _ in range(options.noise_rounds):
        solution = levenberg_marquardt(problem, state, options.lm_stage)
        state, iterations = solution.state, iterations + solution.iterations
        changed = _estimate_noise(problem, state)
        if changed < 0.1:
            break
    # Stage 2: every frame, from the stage-1 parameters, with the stage-1 noise estimates.
    if len(sub) < len(Q_all):
        sigma = problem.sigma
        problem = problem_of(np.arange(len(Q_all)))
        problem.sigma = sigma
        Q_start = Q_all.copy()
        Q_start[sub] = state.Q
        state = State(Q_start, state.theta, state.offsets)
    solution = levenberg_marquardt(problem, state, options.lm)
    state, iterations = solution.state, iterations + solution.iterations
    scales = problem.scales(state)
    for name, s in zip(scalable.segments.names, scales, strict=True):
        if not SCALE_RANGE[0] <= s <= SCALE_RANGE[1]:
            raise ScaleOutOfRange(name, float(s))
    raw, _ = problem.residuals(state)
    residuals = np.linalg.norm(raw, axis=2)
    registered = problem.registered_map(state)
    moved = np.where(positioned, np.linalg.norm(state.offsets, axis=1), np.nan)
    fits = [TrialFit(trial.source, idx, b, _rms_mm(residuals[trial_of_frame == t]), t == static)
            for t, (trial, idx, b) in enumerate(zip(trials, frames, before, strict=True))]
    return CalibrationResult(
        scalable, problem, state, dict(zip(scalable.segments.names, map(float, scales), strict=True)),
        registered, fits, residuals, moved, _held_by_prior(problem, state), problem.sigma.copy(),
        iterations, time.perf_counter() - t0)
