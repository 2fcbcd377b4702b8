"""A long trial's per-frame Gauss–Newton solved in chunks by parallel worker processes.

Frame k's solution depends on the frames before it only through its start (the previous solution)
and the jump detector's running scale, both of which forget the past within a few frames. So each
chunk after the first starts ``overlap`` frames early, from scratch; those warm-up frames settle the
start and the scale and are then dropped. Every frame of the trial is solved by exactly one chunk,
to the same per-frame optimum as the serial run (within the solver tolerance), and a jump at a
chunk border is still detected (the warm-up gives the detector its history). The robust gate's
outlier test is the same in every chunk when the marker noise σ is given; when it is estimated,
each chunk pools its own frames, so a sample within a few per cent of the threshold can be decided
differently than in the serial run.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed

import numpy as np

from ..kinematics import Kinematics
from .gauss_newton import CONVERGED, GNSettings, TrajectoryFit, fit_trajectory
from .robust import RobustSettings

OVERLAP = 50  # warm-up frames solved before a chunk's first frame and dropped
MIN_CHUNK = 500  # fewer frames per chunk than this are not worth a process

# The problem, inherited by forked workers (never pickled: Pinocchio models do not need to be).
_PROBLEM: tuple[Kinematics, np.ndarray, np.ndarray, GNSettings | None, RobustSettings | None,
                np.ndarray | None] | None = None


def chunk_bounds(n: int, jobs: int) -> list[tuple[int, int]]:
    """Split frames [0, n) into at most ``jobs`` contiguous chunks of ≥ ``MIN_CHUNK`` frames."""
    count = max(1, min(jobs, n // MIN_CHUNK))
    edges = np.linspace(0, n, count + 1).round().astype(int)
    return [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:], strict=True)]


def _solve_chunk(bounds: tuple[int, int]) -> tuple[int, TrajectoryFit]:
    """Solve frames [start − OVERLAP, stop) of the inherited problem; return the offset of the
    first frame kept and the fit."""
    assert _PROBLEM is not None
    kin, positions, weights, settings, robust, unlabelled = _PROBLEM
    start, stop = bounds
    first = max(start - OVERLAP, 0)
    points = None if unlabelled is None else unlabelled[first:stop]
    return start - first, fit_trajectory(kin, positions[first:stop], weights, settings, None, robust,
                                         points)


def _quaternions(kin: Kinematics) -> list[slice]:
    """The q entries of every unit quaternion of the model (free-flyer and spherical joints)."""
    out = []
    for joint in kin.model.joints:
        if (joint.nq, joint.nv) == (7, 6):
            out.append(slice(joint.idx_q + 3, joint.idx_q + 7))
        elif (joint.nq, joint.nv) == (4, 3):
            out.append(slice(joint.idx_q, joint.idx_q + 4))
    return out


def _kept(
    kin: Kinematics, fit: TrajectoryFit, skip: int, start: int, before: np.ndarray | None
) -> TrajectoryFit:
    """The frames of a chunk's fit after its warm-up, jump frames renumbered to the trial.

    A chunk that started from scratch may hold a quaternion as −Q where the serial run, which
    started earlier, has Q (the same rotation); ``before``, the previous chunk's last configuration,
    fixes the sign up to the first frame the chunk solved afresh (where the serial run restarts too).
    """
    q = fit.q[skip:].copy()
    if skip and before is not None and np.isfinite(before).all() and np.isfinite(fit.q[skip - 1]).all():
        fresh = [k for k, status in enumerate(fit.status[skip:]) if status != CONVERGED]
        end = fresh[0] if fresh else len(q)
        for quaternion in _quaternions(kin):
            if before[quaternion] @ fit.q[skip - 1, quaternion] < 0:
                q[:end, quaternion] *= -1.0
    shift = start - skip
    jumps = [dict(j, frame=j["frame"] + shift) for j in fit.jumps if j["frame"] >= skip]
    outliers = [dataclasses.replace(o, frame=o.frame + shift) for o in fit.outliers if o.frame >= skip]
    swaps = [dataclasses.replace(w, first=max(w.first, skip) + shift, last=w.last + shift)
             for w in fit.swaps if w.last >= skip]
    return TrajectoryFit(q, fit.status[skip:], fit.iterations[skip:], fit.residuals[skip:],
                         fit.at_limit[skip:], jumps, fit.solve_seconds, outliers, swaps)


def fit_trajectory_parallel(
    kin: Kinematics,
    positions: np.ndarray,
    weights: np.ndarray,
    settings: GNSettings | None = None,
    jobs: int = 2,
    progress: Callable[[int], None] | None = None,
    robust: RobustSettings | None = None,
    unlabelled: np.ndarray | None = None,
) -> TrajectoryFit:
    """``fit_trajectory`` with the trial cut into chunks solved by ``jobs`` worker processes.

    Falls back to the serial solve when the trial is too short to split or the platform cannot
    fork. ``solve_seconds`` is the wall time of the whole parallel solve.
    """
    global _PROBLEM
    n = len(positions)
    bounds = chunk_bounds(n, jobs)
    if len(bounds) == 1 or "fork" not in multiprocessing.get_all_start_methods():
        return fit_trajectory(kin, positions, weights, settings, progress, robust, unlabelled)
    t0 = time.perf_counter()
    _PROBLEM = (kin, positions, weights, settings, robust, unlabelled)
    fits: dict[int, tuple[int, TrajectoryFit]] = {}
    done = 0
    try:
        context = multiprocessing.get_context("fork")
        with ProcessPoolExecutor(len(bounds), mp_context=context) as pool:
            futures = {pool.submit(_solve_chunk, b): b for b in bounds}
            for future in as_completed(futures):
                start, stop = futures[future]
                fits[start] = future.result()
                done += stop - start
                if progress is not None:
                    progress(done)
    finally:
        _PROBLEM = None
    ordered: list[TrajectoryFit] = []
    for start, _ in bounds:
        skip, fit = fits[start]
        ordered.append(_kept(kin, fit, skip, start, ordered[-1].q[-1] if ordered else None))
    return TrajectoryFit(
        np.concatenate([p.q for p in ordered]),
        [s for p in ordered for s in p.status],
        np.concatenate([p.iterations for p in ordered]),
        np.concatenate([p.residuals for p in ordered]),
        [names for p in ordered for names in p.at_limit],
        [j for p in ordered for j in p.jumps],
        time.perf_counter() - t0,
        [o for p in ordered for o in p.outliers],
        [w for p in ordered for w in p.swaps],
    )
