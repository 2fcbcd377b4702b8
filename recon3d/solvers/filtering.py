"""The filters over a whole trial (``--method ukf`` and ``smooth``): the marker noise from the
Gauss–Newton residuals, the process noise from the innovation likelihood (``tuning.py``), the
forward filter (``ukf.ForwardFilter``, the loop ``OnlineFilter`` runs frame by frame) and, for
``smooth``, the unscented RTS backward pass (``smoother.py``)."""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field

import numpy as np

from ..exceptions import Recon3dError, TrialError
from ..kinematics import Kinematics
from ..manifold import loop_dimension, tangent_variance
from ..status import FrameStatus
from ..uncertainty import estimate_marker_noise
from .blas import one_blas_thread
from .gauss_newton import CONVERGED, TrajectoryFit
from .motion import process_covariance, whole_steps
from .robust import OUTLIER_SIGMA, Outlier
from .smoother import CovarianceChain, ForwardTrack, extend_backwards
from .tuning import (
    first_estimate,
    first_estimate_frames,
    linearised_log_likelihood,
    maximise_log_likelihood,
    tangent_path,
    tuning_windows,
    uniform_stretches,
)
from .ukf import ForwardFilter, GNFrame, ManifoldUKF

# The smoother keeps its record of the forward pass (``smoother.ForwardTrack``) whole when it takes
# at most SMOOTHER_WHOLE_BYTES; a longer trial's record is kept for SMOOTHER_BUFFER_BYTES of frames
# at a time (a part), and each earlier part is filtered again from a checkpoint of the forward
# filter.
SMOOTHER_WHOLE_BYTES = 512 * 2**20
SMOOTHER_BUFFER_BYTES = 256 * 2**20


@dataclass(frozen=True)
class FilterResult:
    """A filtered (``ukf``) or smoothed (``smooth``) trial.

    Attributes:
        q: configurations (n, nq); the Gauss–Newton solution before the filter has started, NaN
            where there is none.
        std: tangent-space standard deviations (n, nv) [rad or m] from the covariance.
        marker_noise_m: marker noise σ [m] of a unit-weight marker used.
        process_noise: white-jerk spectral density s [(rad or m)²/s⁵] used.
        noise_estimated: at least one of the two was taken from the trial (not given).
        nis: normalised innovation squared per frame (NaN where no measurement was used).
        nis_dof: its expected value per frame: the number of measurement rows.
        solve_seconds: wall time of the filter (noise estimation, process-noise search, forward and
            backward passes) [s].
        marker_noise_estimated: σ was estimated from the Gauss–Newton residuals.
        process_noise_estimated: s was chosen by maximising the innovation likelihood.
        restarts: frames where the filter restarted from the Gauss–Newton fit (an inconsistent
            innovation, or its first start after a gap of more than ``RESTART_GAP_SECONDS``).
        tuning_seconds: the part of ``solve_seconds`` spent choosing s [s].
        outliers: marker samples the innovation gate kept out of the update (``residual_m`` the
            innovation [m], ``residual_sigma`` its normalised size √(νᵀS⁻¹ν)).
        filtered: for ``smooth``, the forward pass's configurations (n, nq): the ``ukf`` estimate
            with the same noise values and gate decisions; None for ``ukf``.
        predicted: (n,) the filter's estimate of the frame had no marker (its prediction).
    """

    q: np.ndarray
    std: np.ndarray
    marker_noise_m: float
    process_noise: float
    noise_estimated: bool
    nis: np.ndarray
    nis_dof: np.ndarray
    solve_seconds: float
    marker_noise_estimated: bool = False
    process_noise_estimated: bool = False
    restarts: tuple[int, ...] = ()
    tuning_seconds: float = 0.0
    outliers: tuple[Outlier, ...] = ()
    filtered: np.ndarray | None = None
    predicted: np.ndarray | None = None

    @property
    def nis_ratio(self) -> float:
        """Mean NIS over its expected value (1 for a consistent filter); NaN without measurements."""
        used = np.isfinite(self.nis)
        return float(self.nis[used].sum() / self.nis_dof[used].sum()) if used.any() else math.nan


@dataclass
class ForwardPass:
    """One forward run: per-frame estimates and diagnostics, and the innovation log-likelihood."""

    q: np.ndarray
    std: np.ndarray
    nis: np.ndarray
    nis_dof: np.ndarray
    predicted: np.ndarray
    log_likelihood: float = 0.0
    restarts: list[int] = field(default_factory=list)
    outliers: list[Outlier] = field(default_factory=list)


class TrialFilter:
    """The filter of one trial: its frames, their Gauss–Newton solutions and the real time steps."""

    def __init__(self, kin: Kinematics, positions: np.ndarray, weights: np.ndarray, rate: float,
                 gn: TrajectoryFit, marker_noise: float, dimension: int,
                 sample_times: np.ndarray | None = None,
                 outlier_sigma: float | None = OUTLIER_SIGMA) -> None:
        self.ukf = ManifoldUKF(kin, weights, rate, marker_noise, dimension, outlier_sigma)
        self.kin, self.positions, self.gn = kin, positions, gn
        n = len(positions)
        # Each step's length in frames of Δt (1 for uniform sampling, more across a time gap).
        self.steps = (np.ones(n) if sample_times is None
                      else whole_steps(np.r_[1.0, np.diff(np.asarray(sample_times, dtype=float)) * rate]))
        weights = np.asarray(weights, dtype=float)
        self.visible = np.all(np.isfinite(positions), axis=2) & (weights > 0)[None, :]
        solved = np.array([s == CONVERGED for s in gn.status])
        used = self.visible & np.isfinite(gn.residuals)  # what each Gauss–Newton solution used
        self.frames = [GNFrame(gn.q[k], used[k], gn.residuals[k]) if solved[k] else None
                       for k in range(n)]
        padded = np.r_[False, False, solved]
        self.can_start = bool((padded[:-2] & padded[1:-1] & padded[2:]).any())

    @one_blas_thread
    def run(self, jerk_density: float) -> ForwardPass:
        """Filter every frame with jerk spectral density ``jerk_density`` [(rad or m)²/s⁵]."""
        out = self._new_pass()
        self._steps(ForwardFilter(self.ukf, jerk_density), range(len(self.positions)), out)
        return out

    @one_blas_thread
    def smooth(self, jerk_density: float) -> tuple[ForwardPass, np.ndarray, np.ndarray]:
        """Filter, then the backward pass: the forward pass, the smoothed configurations (n, nq) and
        their tangent standard deviations (n, nv).

        The forward pass's record (``smoother.ForwardTrack``) is kept whole up to
        ``SMOOTHER_WHOLE_BYTES``, else for ``SMOOTHER_BUFFER_BYTES`` of frames at a time: the forward
        filter's state is saved at the start of each such part, and every part but the last is
        filtered again from its checkpoint when the backward pass reaches it (the same arithmetic,
        so the same values)."""
        kin, ukf = self.kin, self.ukf
        n, loops = len(self.positions), ukf.space.loops
        chain = CovarianceChain(ukf.d, ukf.curved, process_covariance(jerk_density, ukf.dt, ukf.d))
        shape = (kin.nq, kin.nv, ukf.d, len(ukf.curved), loops, chain.dense)
        frame_bytes = ForwardTrack.frame_bytes(*shape)
        length = (n if n * frame_bytes <= SMOOTHER_WHOLE_BYTES
                  else int(min(n, max(SMOOTHER_BUFFER_BYTES // frame_bytes, 1))))
        starts = list(range(0, n, length))
        track = ForwardTrack.empty(length + 1, *shape)
        out = self._new_pass()
        forward = ForwardFilter(ukf, jerk_density)
        checkpoints = []
        for b, e in zip(starts, starts[1:] + [n], strict=True):
            checkpoints.append(forward.checkpoint())
            last = e == n
            if last:
                track.reset(b, e - b)
            self._steps(forward, range(b, e), out, (track, chain) if last else None)
        q, std = np.full((n, kin.nq), np.nan), np.full((n, kin.nv), np.nan)
        later = None
        for i in range(len(starts) - 1, -1, -1):
            b = starts[i]
            e = starts[i + 1] if i + 1 < len(starts) else n
            if e < n:  # filter the part again, one frame past it for its last link
                track.reset(b, e - b)
                self._steps(checkpoints[i], range(b, e + 1), None, (track, chain))
            later = chain.smooth(track, ukf.space, q[b:e], std[b:e], e - b, later)
        return out, q, std

    def _new_pass(self) -> ForwardPass:
        n, nq, nv = len(self.positions), self.kin.nq, self.kin.nv
        return ForwardPass(np.full((n, nq), np.nan), np.full((n, nv), np.nan), np.full(n, np.nan),
                           np.zeros(n, dtype=int), np.zeros(n, dtype=bool))

    def _steps(self, forward: ForwardFilter, frames: range, out: ForwardPass | None,
               record: tuple[ForwardTrack, CovarianceChain] | None = None) -> None:
        """Filter ``frames`` from the state of ``forward``; the estimates and diagnostics into
        ``out`` (if given), the smoother's record into the rows of the track of ``record`` (if
        given) that cover its frames."""
        ukf, d = self.ukf, self.ukf.d
        loops = ukf.space.loops
        for k in frames:
            step = forward.step(self.positions[k], self.visible[k], self.frames[k], self.steps[k], k)
            est = step.estimate
            if out is not None:  # (out.std holds variances until after the loop)
                if est is None:
                    gn = self.frames[k]
                    if gn is not None:
                        ukf.frame_covariance(gn, ukf.space.identity)
                        out.q[k], out.std[k] = gn.q, np.diag(gn.cov)
                else:
                    if step.restarted:
                        out.restarts.append(k)
                    out.outliers.extend(step.outliers)
                    out.q[k] = est.q
                    out.std[k] = tangent_variance(est.basis if loops else None, est.cov[:d, :d])
                    out.nis[k], out.nis_dof[k] = step.nis, step.nis_dof
                    out.predicted[k] = step.status is FrameStatus.PREDICTED
            if record is None or est is None:
                continue
            track, chain = record
            chain.record(track, k - track.start, est, step.link, self.steps[k], step.nis_dof > 0,
                         loops)
        if out is not None:
            std = out.std[frames.start : frames.stop]
            np.sqrt(np.maximum(std, 0.0, out=std), out=std)
            out.log_likelihood = forward.log_likelihood

    @functools.cached_property
    def _windows(self) -> list[tuple[range, np.ndarray, list]]:
        """The tuning windows (``tuning.tuning_windows``) with their ``tuning.tangent_path``."""
        return [(w, *tangent_path(self.ukf, self.frames[w.start : w.stop]))
                for w in tuning_windows(len(self.frames))]

    @one_blas_thread
    def tuning_log_likelihood(self, jerk_densities: np.ndarray) -> np.ndarray:
        """Innovation log-likelihood of each s of ``jerk_densities`` (k,) on the tuning windows, the
        Gauss–Newton solutions as measurements (``tuning.linearised_log_likelihood``)."""
        return sum(linearised_log_likelihood(self.ukf, self.frames[w.start : w.stop], path, bases,
                                             self.steps[w.start : w.stop], jerk_densities)
                   for w, path, bases in self._windows)

    def first_process_noise(self) -> float | None:
        """Closed-form s [(rad or m)²/s⁵] from the third differences of the Gauss–Newton path over
        ``tuning.first_estimate_frames`` (``tuning.first_estimate``), with the mean Gauss–Newton
        variance over the tuning windows."""
        ukf, frames = self.ukf, self.frames
        variances = [np.diag(ukf.frame_covariance(frames[w.start + j], basis))
                     for w, _, bases in self._windows for j, basis in enumerate(bases)
                     if basis is not None]
        if not variances:  # no solved frame in the windows
            return None
        noise = np.mean(variances, axis=0)
        span = first_estimate_frames(len(frames))
        path = tangent_path(ukf, frames[span.start : span.stop])[0]
        solved = np.array([f is not None for f in frames[span.start : span.stop]])
        stretches = uniform_stretches(solved, self.steps[span.start : span.stop])
        return first_estimate([path[s.start : s.stop] for s in stretches], noise, ukf.dt)

    def choose_process_noise(self) -> float:
        """Jerk spectral density s [(rad or m)²/s⁵] maximising ``tuning_log_likelihood``, the search
        started at ``first_process_noise``."""
        return maximise_log_likelihood(self.tuning_log_likelihood, self.first_process_noise())


@one_blas_thread
def run_filter(
    kin: Kinematics,
    positions: np.ndarray,
    weights: np.ndarray,
    rate: float,
    gn: TrajectoryFit,
    *,
    smooth: bool,
    marker_noise: float | None = None,
    process_noise: float | None = None,
    sample_times: np.ndarray | None = None,
    outlier_sigma: float | None = OUTLIER_SIGMA,
) -> FilterResult:
    """Filter (``smooth=False``: ``--method ukf``) or smooth (``--method smooth``) a trial.

    Args:
        kin: kinematics of the model and marker map.
        positions: measured markers [m], world frame, (n, m, 3) in map order; NaN = missing.
        weights: marker weights (m,); marker j has noise σ/√w_j.
        rate: sampling rate [Hz].
        gn: the Gauss–Newton fit of the same trial: the starting points, and σ from its residuals.
        smooth: add the unscented RTS backward pass.
        marker_noise: σ [m] of a unit-weight marker; estimated from ``gn`` when None.
        process_noise: white-jerk spectral density s [(rad or m)²/s⁵]; chosen by maximising the
            innovation likelihood when None.
        sample_times: times [s] (n,); each prediction then spans its real time step (gaps).
            None: uniform steps of 1 / ``rate``.
        outlier_sigma: K of the per-marker innovation gate (χ²(3) > K² stays out of the update);
            None: every sample enters.

    Raises:
        Recon3dError: bad shapes or noise values, or no three consecutive solved frames to start.
    """
    t0 = time.perf_counter()
    positions = np.asarray(positions, dtype=float)
    weights = np.asarray(weights, dtype=float)
    n = len(positions)
    if positions.shape != (n, kin.n_markers, 3) or len(gn.status) != n:
        raise Recon3dError(
            f"the filter needs positions of shape (n, {kin.n_markers}, 3) and a "
            f"Gauss–Newton fit of the same n frames, got {positions.shape} and "
            f"{len(gn.status)} frames"
        )
    if not (math.isfinite(rate) and rate > 0):
        raise Recon3dError(f"the filter needs a positive sampling rate, got {rate}")
    for name, value in (("marker noise", marker_noise), ("process noise", process_noise)):
        if value is not None and not (math.isfinite(value) and value > 0):
            raise Recon3dError(f"the {name} must be a positive number, got {value}")
    solved = [k for k, s in enumerate(gn.status) if s == CONVERGED]
    if not solved:
        raise Recon3dError("the filter starts from Gauss–Newton, which solved no frame")
    dimension = loop_dimension(kin, gn.q[solved[0]])
    sigma = (
        marker_noise
        if marker_noise is not None
        else estimate_marker_noise(gn.residuals, weights, kin.nv, kin.nv - dimension)
    )
    filt = TrialFilter(kin, positions, weights, rate, gn, sigma, dimension, sample_times,
                       outlier_sigma)
    if not filt.can_start:
        raise TrialError(
            "the filter needs three consecutive frames solved by Gauss–Newton to start: of the "
            f"trial's {n} frames {len(solved)} are solved, no three of them in a row"
        )
    t_tune = time.perf_counter()
    jerk = process_noise if process_noise is not None else filt.choose_process_noise()
    tuning_seconds = time.perf_counter() - t_tune
    if smooth:
        forward, q, std = filt.smooth(jerk)
        extend_backwards(q, std, forward.q, forward.std, filt.ukf.space)
    else:
        forward = filt.run(jerk)
        q, std = forward.q, forward.std
    estimated = (marker_noise is None, process_noise is None)
    return FilterResult(
        q,
        std,
        sigma,
        jerk,
        any(estimated),
        forward.nis,
        forward.nis_dof,
        time.perf_counter() - t0,
        estimated[0],
        estimated[1],
        tuple(forward.restarts),
        tuning_seconds,
        tuple(forward.outliers),
        forward.q if smooth else None,
        forward.predicted,
    )
