"""Plausibility of data and options before any solve: marker units against the model, coordinates
beyond any laboratory, noise options in metres, simulation sizes.

Each check raises a ``Recon3dError`` (``UnitError`` for a unit mistake) whose message says what
would fit, so a wrong unit is an exit status 2 and never a "converged" answer in the wrong unit.
"""

from __future__ import annotations

import math
import os
from dataclasses import replace

import numpy as np

from .exceptions import Recon3dError, UnitError
from .io.common import UNIT_SCALE
from .kinematics import Kinematics
from .trial import ARRAY_SOURCE, Trial

#: Coordinates farther than this from the origin [m] are no marker of any laboratory.
LAB_LIMIT_M = 1000.0
#: The measured marker cloud may be this much larger or smaller than the model's (subject size).
SIZE_TOLERANCE = 2.5
#: Simulation bounds: at most a day of motion, at most this sampling rate [Hz].
MAX_SIMULATED_SECONDS = 86400.0
MAX_RATE_HZ = 100_000.0
_MIN_PAIR_M = 0.01  # marker pairs closer than this on their segment do not measure the scale
_SAMPLE_FRAMES = 2000  # frames used to measure distances (evenly spread over the trial)


def mask_implausible(trial: Trial) -> Trial:
    """``trial`` with non-finite coordinates and points beyond ``LAB_LIMIT_M`` [m] as missing;
    their number is ``meta["implausible"]`` (0 when there are none). A trial this returned (its
    ``meta["implausible"]`` set) is returned as is."""
    if "implausible" in trial.meta:
        return trial
    positions = trial.positions
    with np.errstate(invalid="ignore", over="ignore"):
        far = ~(np.abs(positions) <= LAB_LIMIT_M).all(axis=2)
    bad = far & ~np.isnan(positions).all(axis=2)
    count = int(bad.sum())
    if not count:
        return replace(trial, meta={**trial.meta, "implausible": 0})
    cleaned = positions.copy()
    cleaned[far] = np.nan
    return replace(trial, positions=cleaned, meta={**trial.meta, "implausible": count})


def implausible_warning(trial: Trial) -> str:
    """Warning lines for the samples ``mask_implausible`` removed and for a file with fewer frames
    than its header announces (truncated?), or ``""``."""
    lines = []
    count = trial.meta.get("implausible", 0)
    if count:
        lines.append(f"warning: {trial.source}: {count} marker sample(s) non-finite or farther "
                     f"than {LAB_LIMIT_M:g} m from the origin, treated as missing")
    announced = trial.meta.get("announced_frames", 0)
    if announced > trial.n_frames:
        lines.append(f"warning: {trial.source}: the header announces {announced} frames but the "
                     f"file has {trial.n_frames} (a truncated file?)")
    return "\n".join(lines)


def _segment_pairs(kin: Kinematics) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pairs (i, j) of markers on the same segment at least ``_MIN_PAIR_M`` apart, and their
    distance in the map [m]."""
    joints, local = kin.marker_joints, kin.marker_local
    i, j = np.triu_indices(len(joints), k=1)
    same = joints[i] == joints[j]
    i, j = i[same], j[same]
    distance = np.linalg.norm(local[i] - local[j], axis=1)
    keep = distance >= _MIN_PAIR_M
    return i[keep], j[keep], distance[keep]


def size_ratio(kin: Kinematics, measured: np.ndarray) -> float:
    """Measured over model size of the marker cloud: the median, over marker pairs of one segment,
    of their median measured distance over their distance in the map (rigid, so pose-free). Without
    such pairs, the trial's spread about its centroid over the model's at the neutral pose.
    NaN when the trial shows too little to tell.

    Args:
        kin: kinematics of the model and map.
        measured: markers [m] in map order, (n, m, 3), NaN = missing.
    """
    n = len(measured)
    frames = measured[np.unique(np.linspace(0, n - 1, min(n, _SAMPLE_FRAMES)).astype(int))]
    i, j, model = _segment_pairs(kin)
    if len(i):
        with np.errstate(over="ignore", invalid="ignore"):  # absurd coordinates give inf: robust
            d = np.linalg.norm(frames[:, i] - frames[:, j], axis=2)  # (k, pairs), NaN where missing
        seen = np.isfinite(d).any(axis=0)
        if seen.any():
            return float(np.median(np.nanmedian(d[:, seen], axis=0) / model[seen]))
    import pinocchio as pin

    model_cloud = kin.marker_positions(pin.neutral(kin.model))
    model_spread = float(np.sqrt(((model_cloud - model_cloud.mean(axis=0)) ** 2).sum(axis=1).mean()))
    spreads = []
    for z in frames:
        visible = np.isfinite(z).all(axis=1)
        if visible.sum() >= max(3, 0.5 * len(z)):
            v = z[visible]
            spreads.append(np.sqrt(((v - v.mean(axis=0)) ** 2).sum(axis=1).mean()))
    if not spreads or model_spread < _MIN_PAIR_M:
        return math.nan
    return float(np.median(spreads)) / model_spread


def check_units(kin: Kinematics, measured: np.ndarray, trial: Trial, map_source: str) -> float:
    """Raise ``UnitError`` when the marker cloud is far larger or smaller than the model (a unit
    mistake: ×10, ×100, ×1000 or their inverses), naming the unit that would fit; returns the
    measured/model size ratio (NaN when it cannot be measured)."""
    ratio = size_ratio(kin, measured)
    if ratio == 0:
        raise UnitError(f"{trial.source}: the markers of one segment coincide (the marker cloud has "
                        "no size): not marker positions, or every label on one point")
    if not math.isfinite(ratio) or ratio < 0 or 1 / SIZE_TOLERANCE < ratio < SIZE_TOLERANCE:
        return ratio
    declared = str(trial.meta.get("unit", "m")).strip().lower()
    scale = UNIT_SCALE.get(declared, 1.0)
    # The unit u with scale_u ≈ scale / ratio would bring the ratio to 1.
    best = min(UNIT_SCALE, key=lambda u: abs(math.log(UNIT_SCALE[u] * ratio / scale)))
    fitted = UNIT_SCALE[best] * ratio / scale
    array = trial.source == ARRAY_SOURCE  # (``api.as_trial``: numbers given in metres)
    if best != declared and 1 / SIZE_TOLERANCE < fitted < SIZE_TOLERANCE:
        hint = (f"its numbers fit '{best}' (scale the array by {UNIT_SCALE[best]:g} to metres)" if array
                else f"its numbers fit '{best}', not '{declared}' (fix the file's unit)")
    else:
        hint = ("check the array's unit (metres) and the map's positions" if array
                else "check the file's unit and the map's positions (metres)")
    raise UnitError(
        f"{trial.source}: the markers are {ratio:.3g}× the size of the model's in {map_source}: "
        f"{hint}",
        best,
    )


def _memory_bytes() -> float:
    """Physical memory of the machine [bytes] (infinite when unknown)."""
    try:
        return float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return math.inf


def check_simulation_options(
    seconds: float, rate: float, noise_mm: float, placement_error_mm: float, seed: int, nq: int,
    n_markers: int,
) -> int:
    """Validate ``simulate``'s options; returns the number of frames.

    Raises ``Recon3dError`` for a non-finite, non-positive or too long duration (over a day), a
    bad rate, negative noise or seed, or a trial that would not fit in half the machine's memory.
    """
    for name, value in (("--noise-mm", noise_mm), ("--placement-error-mm", placement_error_mm)):
        if not (math.isfinite(value) and 0 <= value <= 1000):
            raise Recon3dError(f"{name} must be a number of millimetres in 0 … 1000, got {value:g}")
    if not (math.isfinite(seconds) and 0 < seconds <= MAX_SIMULATED_SECONDS):
        raise Recon3dError(
            f"--seconds must be a duration in seconds, more than 0 and at most "
            f"{MAX_SIMULATED_SECONDS:g} (a day), got {seconds:g}"
        )
    if not (math.isfinite(rate) and 0 < rate <= MAX_RATE_HZ):
        raise Recon3dError(f"--rate must be in Hz, more than 0 and at most {MAX_RATE_HZ:g}, got {rate:g}")
    if seed < 0:
        raise Recon3dError(f"--seed must be ≥ 0, got {seed}")
    frames = int(round(seconds * rate))
    if frames < 2:
        raise Recon3dError(f"--seconds {seconds:g} at --rate {rate:g} Hz gives fewer than two frames")
    # Truth, noisy and clean marker arrays and their temporaries, in float64.
    needed = 8.0 * frames * (2 * nq + 4 * 3 * n_markers)
    if needed > 0.5 * _memory_bytes():
        raise Recon3dError(
            f"--seconds {seconds:g} at {rate:g} Hz is {frames} frames, about "
            f"{needed / 2**30:.1f} GiB: more than half of this machine's memory"
        )
    return frames
