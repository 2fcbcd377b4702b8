"""Uncertainty of a per-frame fit: the covariance σ²(JᵀWJ)⁻¹ of the configuration, restricted to the
directions the loop closures allow, and the marker noise σ estimated from the fit's residuals.

Marker j has standard deviation σ/√w_j [m] on each coordinate (w_j its map weight), so the
information of one frame is JᵀWJ / σ² with J the visible markers' Jacobian (3m_v, nv) with respect to
the tangent increment of ``pin.integrate`` and W = diag(w_j). With loop closures Φ(q) = 0 the
configuration moves only along N, an orthonormal basis of the null space of Φ_q, and the covariance
is σ² N (Nᵀ JᵀWJ N)⁻¹ Nᵀ. This is also the Cramér–Rao bound of any unbiased per-frame estimator.
The plausible ranges of the two noise levels a user gives (``check_noise_options``) live here too.
"""

from __future__ import annotations

import math

import numpy as np

from .exceptions import InputError, Recon3dError, number
from .kinematics import Kinematics
from .manifold import loop_dimension, tangent_covariance, weighted_jacobian

#: Plausible marker noise σ [m] (10 µm … 10 cm) and white-jerk density s [(rad or m)²/s⁵].
MARKER_NOISE_RANGE = (1e-5, 0.1)
PROCESS_NOISE_RANGE = (1e-6, 1e12)


def _in_range(value: float, bounds: tuple[float, float]) -> bool:
    return math.isfinite(value) and bounds[0] <= value <= bounds[1]


def check_noise_options(marker_noise: float | None, process_noise: float | None,
                        names: tuple[str, str] = ("--marker-noise", "--process-noise")) -> None:
    """σ [m] in ``MARKER_NOISE_RANGE`` and s in ``PROCESS_NOISE_RANGE`` (None: not given), under
    the ``names`` of the caller (the options, or the Python keywords); otherwise an ``InputError``
    that names it and states the unit."""
    if marker_noise is not None:
        marker_noise = number(names[0], marker_noise)
        if not _in_range(marker_noise, MARKER_NOISE_RANGE):
            lo, hi = MARKER_NOISE_RANGE
            mm = ""
            if 1e-2 <= marker_noise <= 100:
                mm = f" (for {marker_noise:g} mm write {marker_noise / 1000:g})"
            raise InputError(f"{names[0]} {marker_noise:g}: σ is in metres and must lie in "
                             f"{lo:g} … {hi:g} m{mm}", names[0])
    if process_noise is not None:
        process_noise = number(names[1], process_noise)
        if not _in_range(process_noise, PROCESS_NOISE_RANGE):
            lo, hi = PROCESS_NOISE_RANGE
            raise InputError(f"{names[1]} {process_noise:g}: the white-jerk density is in "
                             f"(rad or m)²/s⁵ and must lie in {lo:g} … {hi:g}", names[1])


def frame_covariance(kin: Kinematics, q: np.ndarray, visible: np.ndarray, weights: np.ndarray,
                     sigma: float, dimension: int | None = None) -> np.ndarray:
    """σ² N (Nᵀ JᵀWJ N)⁻¹ Nᵀ at ``q`` with the ``visible`` (m,) markers, (nv, nv) [rad² or m²].

    Args:
        kin: kinematics of the model and marker map.
        q: configuration (nq,).
        visible: markers that count, (m,) bool.
        weights: marker weights w_j (m,).
        sigma: marker noise σ [m] of a unit-weight marker.
        dimension: d = nv − rank Φ_q (found at ``q`` when None).

    Raises:
        numpy.linalg.LinAlgError: the visible markers do not determine the configuration.
    """
    A = weighted_jacobian(kin, q, np.sqrt(np.asarray(weights, dtype=float)) * visible,
                          dimension=dimension)
    return tangent_covariance(A.basis, sigma**2 * np.linalg.inv(A.normal()))


def estimate_marker_noise(residuals: np.ndarray, weights: np.ndarray, nv: int,
                          constraint_rank: int = 0) -> float:
    """Marker noise σ [m] of a unit-weight marker from per-frame fit residuals, corrected for the
    degrees of freedom the fit used: σ² = Σ w_j |e_j|² / Σ_k (3 m_k − nv + r), m_k the markers
    frame k used and r the rank of the loop closures.

    Args:
        residuals: marker residual norms [m] (n, m); NaN where a marker was not used or the frame
            was not solved.
        weights: marker weights w_j (m,).
        nv: degrees of freedom of a configuration.
        constraint_rank: r.

    Raises:
        Recon3dError: no frame has more marker coordinates than degrees of freedom.
    """
    seen = np.isfinite(residuals) & (np.asarray(weights) > 0)[None, :]
    dof = 3 * seen.sum(axis=1) - (nv - constraint_rank)
    usable = dof > 0
    if not usable.any():
        raise Recon3dError("cannot estimate the marker noise: no solved frame has more marker "
                           "coordinates than degrees of freedom (give --marker-noise)")
    squares = np.where(seen, residuals, 0.0) ** 2 * np.asarray(weights)[None, :]
    return float(np.sqrt(squares[usable].sum() / dof[usable].sum()))


def configuration_std(kin: Kinematics, Q: np.ndarray, visible: np.ndarray, weights: np.ndarray,
                      sigma: float, dimension: int | None = None) -> np.ndarray:
    """Standard deviations (n, nv) [rad or m] per tangent coordinate of σ² N (Nᵀ JᵀWJ N)⁻¹ Nᵀ at
    each configuration of ``Q`` (n, nq) with that frame's ``visible`` (n, m) markers: at the true
    configurations, the per-frame Cramér–Rao bound. NaN rows where ``Q`` is NaN or the information
    matrix cannot be inverted. ``dimension``: as in ``frame_covariance`` (per frame when None)."""
    std = np.full((len(Q), kin.nv), np.nan)
    for k in np.flatnonzero(np.isfinite(Q).all(axis=1)):
        try:
            cov = frame_covariance(kin, Q[k], visible[k], weights, sigma, dimension)
        except np.linalg.LinAlgError:
            continue
        std[k] = np.sqrt(np.maximum(np.diag(cov), 0.0))
    return std


def gn_std(kin: Kinematics, Q: np.ndarray, residuals: np.ndarray, weights: np.ndarray,
           sigma: float | None = None) -> np.ndarray:
    """Standard deviations (n, nv) [rad or m] of per-frame fits ``Q`` (n, nq) (NaN rows: not
    solved) with their marker ``residuals`` (n, m) [m] (NaN: marker not used), per tangent
    coordinate, from σ²(JᵀWJ)⁻¹ on the loops' null space with the markers each frame used; NaN
    rows for the frames that were not solved. ``sigma`` [m] is estimated from the residuals when
    None."""
    weights = np.asarray(weights, dtype=float)
    solved = np.flatnonzero(np.isfinite(Q).all(axis=1))
    if not len(solved):
        return np.full((len(Q), kin.nv), np.nan)
    dimension = loop_dimension(kin, Q[solved[0]])
    if sigma is None:
        sigma = estimate_marker_noise(residuals, weights, kin.nv, kin.nv - dimension)
    visible = np.isfinite(residuals) & (weights > 0)[None, :]
    return configuration_std(kin, Q, visible, weights, sigma, dimension)
