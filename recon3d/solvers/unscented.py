"""Unscented algebra on vectors and on the configuration manifold: the sigma-point spread and
weights, Cholesky factors, the Kalman correction from sigma-point moments, and the weighted mean of
configurations through ``pin.integrate`` / ``pin.difference``.

Sigma points: a central point and ±√3 times each column of a Cholesky factor, each outer point of
weight 1/6, the central one 1 − n/3 (Julier's κ = 3 − n: the Gaussian's fourth moments along every
axis, and points as close to the mean in 42 dimensions as in 3). Covariances are taken about the
central point, which keeps them positive when its weight is negative.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import numpy as np
import pinocchio as pin

from .blas import limit_loaded

SPREAD = math.sqrt(3.0)
POINT_WEIGHT = 1.0 / 6.0
# Iterated mean: stop when the step is below this fraction of the points' spread; what remains is of
# the order of the step times the spread (a Lie bracket), far below the statistical error.
MEAN_TOLERANCE = 1e-3
MEAN_ITERATIONS = 10


@functools.cache
def _lapack():
    """scipy's LAPACK wrappers, imported on first use (scipy.linalg costs a quarter of a second of
    the command line's start). LAPACK is called directly: the matrices are small and the call
    overhead is the cost."""
    from scipy.linalg import lapack

    limit_loaded()  # (scipy's own OpenBLAS, if this is the first import inside a solver)
    return lapack


def cholesky(P: np.ndarray, clean: bool = True) -> np.ndarray:
    """Lower Cholesky factor of P (its lower triangle is read), with a growing diagonal jitter if
    needed; ``clean`` False leaves the upper triangle as it was (a factor for ``cho_solve`` and
    ``cho_inverse`` alone, one pass less)."""
    dpotrf = _lapack().dpotrf
    chol, info = dpotrf(P, lower=1, clean=int(clean))
    if info == 0:
        return chol
    P = 0.5 * (P + P.T)
    jitter = 1e-12 * max(float(np.trace(P)) / len(P), 1e-300)
    for _ in range(20):
        chol, info = dpotrf(P + jitter * np.eye(len(P)), lower=1)
        if info == 0:
            return chol
        jitter *= 10.0
    raise np.linalg.LinAlgError("covariance is not positive definite")


def solve_lower(L: np.ndarray, B: np.ndarray, transpose: bool = False) -> np.ndarray:
    """L⁻¹ B (L⁻ᵀ B with ``transpose``) for a lower-triangular L (LAPACK ``dtrtrs``)."""
    return _lapack().dtrtrs(L, B, lower=1, trans=int(transpose))[0]


def kalman(
    cov: np.ndarray, sensitivity: np.ndarray, innovation: np.ndarray, S: np.ndarray
) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Kalman correction of a state with covariance ``cov`` by a measurement of its first k
    coordinates: state–measurement cross covariance cov[:, :k] · ``sensitivity`` (k, rows) (Hᵀ of
    a linear measurement z = H x[:k] + noise), innovation (rows,) and its covariance ``S``. Returns
    the correction K·innovation, the corrected covariance cov − K S Kᵀ, the normalised innovation
    squared and log det S (K = cov[:, :k] · sensitivity · S⁻¹)."""
    chol = cholesky(S)
    k = len(sensitivity)
    B = np.empty((len(S), k + 1))
    B[:, :k] = sensitivity.T
    B[:, k] = innovation
    W = solve_lower(chol, B)  # L⁻¹ [Hᵀ… | ν]: the whitened sensitivity and innovation
    M = W.T @ W  # [[H S⁻¹ Hᵀ, H S⁻¹ ν], [·, νᵀ S⁻¹ ν]]
    left = cov[:, :k]
    G = left @ M[:k]  # [cov[:, :k] H S⁻¹ Hᵀ | the correction]
    return (G[:, k], cov - G[:, :k] @ left.T, float(M[k, k]),
            2.0 * float(np.log(chol.diagonal()).sum()))


@functools.cache
def _identity(n: int, scale: float = 1.0) -> np.ndarray:
    """``scale`` I (n, n), read only."""
    out = scale * np.eye(n)
    out.flags.writeable = False
    return out


@functools.cache
def _point_differences(k: int) -> np.ndarray:
    """√w SPREAD [I; −I] (2k, k): the sigma points' steps per unit of the whitened coordinates."""
    return math.sqrt(POINT_WEIGHT) * SPREAD * np.vstack([np.eye(k), -np.eye(k)])


class RowNoise(NamedTuple):
    """Independent noise of measurement rows: ``precision`` 1/σ² (rows,), ``root`` 1/σ (rows,),
    ``point_root`` √w/σ (rows,: w = POINT_WEIGHT) and ``log_precision`` Σ log(1/σ²) (``of`` makes
    one; a filter keeps the one of a complete frame)."""

    precision: np.ndarray
    root: np.ndarray
    point_root: np.ndarray
    log_precision: float

    @classmethod
    def of(cls, precision: np.ndarray) -> RowNoise:
        """The noise of rows with inverse variances ``precision``."""
        root = np.sqrt(precision)
        return cls(precision, root, math.sqrt(POINT_WEIGHT) * root, float(np.log(precision).sum()))


def sigma_point_update(cov: np.ndarray, chol: np.ndarray, deviations: np.ndarray,
                       innovation: np.ndarray, noise: RowNoise
                       ) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Kalman correction of a state with covariance ``cov`` by a measurement h of its first k
    coordinates, from h at the sigma points x̂, x̂ ± SPREAD·L_i (L = ``chol``, the lower Cholesky
    factor of cov[:k, :k]).

    Args:
        cov: state covariance (n, n).
        chol: L (k, k).
        deviations: h at the + points then at the − points minus h at x̂, ΔZ (2k, rows).
        innovation: measurement minus the points' mean ν (rows,).
        noise: the rows' noise; R = diag(1 / ``noise.precision``).

    Returns:
        The correction K·ν, the corrected covariance cov − K S Kᵀ, the normalised innovation
        squared νᵀS⁻¹ν and log det S, for the innovation covariance S = w ΔZᵀΔZ + R and the
        cross covariance cov[:, :k] L⁻ᵀ · w SPREAD (ΔZ₊ − ΔZ₋) of the points (w = POINT_WEIGHT).

    S (rows, rows) is never formed: with Y = √w ΔZ R^-½ (2k, rows), S⁻¹ = R^-½ (I − Yᵀ C⁻¹ Y) R^-½
    for C = I + Y Yᵀ (Woodbury) and log det S = log det R + log det C, so the factorisation is of
    size 2k, whatever the number of rows.
    """
    k = len(chol)
    E = np.empty((2 * k + 1, len(innovation)))
    np.multiply(deviations, noise.point_root, out=E[:-1])
    np.multiply(innovation, noise.root, out=E[-1])
    B = E @ E.T  # [[Y Yᵀ, Y ν̃], [·, ν̃ᵀ ν̃]], ν̃ = R^-½ ν
    chol_c = cholesky(B[:-1, :-1] + _identity(2 * k), clean=False)  # of C = I + Y Yᵀ
    rhs = np.empty((2 * k, k + 1))
    rhs[:, :k] = _point_differences(k)
    rhs[:, k] = B[:-1, -1]  # Y ν̃
    W = solve_lower(chol_c, rhs)
    M = W.T @ W  # [[D C⁻¹ Dᵀ, D C⁻¹ Y ν̃], [·, ν̃ᵀ Yᵀ C⁻¹ Y ν̃]], D = _point_differences(k)ᵀ
    # the measurement's information in the whitened coordinates: D Dᵀ − D C⁻¹ Dᵀ, D Dᵀ = 2w SPREAD² I
    information = _identity(k, 2.0 * POINT_WEIGHT * SPREAD**2) - M[:k, :k]
    left = solve_lower(chol, cov[:k]).T  # cov[:, :k] L⁻ᵀ
    log_det = 2.0 * float(np.log(chol_c.diagonal()).sum()) - noise.log_precision
    return (left @ M[:k, k], cov - (left @ information) @ left.T, float(B[-1, -1] - M[k, k]),
            log_det)


def manifold_mean(
    copies: pin.Model, single: pin.Model, points: np.ndarray, weights: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Weighted mean of configurations ``points`` (p, nq) of the model ``single``, iterated from the
    first point: q̄ ← q̄ ⊕ Σ w_i (q_i ⊖ q̄), one ``pin.difference`` for all points on ``copies``, p
    copies of ``single`` (``kinematics.joint_copies``). Returns it and the points' tangent
    deviations from it (p, nv)."""
    p = len(points)
    flat = points.ravel()
    mean = points[0]
    tiled = np.empty_like(points)
    for _ in range(MEAN_ITERATIONS):
        tiled[:] = mean
        dev = pin.difference(copies, tiled.ravel(), flat).reshape(p, -1)
        step = weights @ dev
        mean = pin.integrate(single, mean, step)
        dev -= step
        if abs(step).max() <= MEAN_TOLERANCE * abs(dev).max():
            break
    return mean, dev


def chi2_quantile(probability: float, dof: np.ndarray) -> np.ndarray:
    """χ² value exceeded with ``probability`` for each number of degrees of freedom (``chi2.isf``,
    through the inverse regularised gamma function: no scipy.stats import)."""
    from scipy.special import gammainccinv

    limit_loaded()
    return 2.0 * gammainccinv(0.5 * np.asarray(dof, dtype=float), probability)


def cho_solve(chol: np.ndarray, B: np.ndarray) -> np.ndarray:
    """P⁻¹ B from the lower Cholesky factor ``chol`` of P (LAPACK ``dpotrs``)."""
    return _lapack().dpotrs(chol, B, lower=1)[0]


def cho_inverse(chol: np.ndarray) -> np.ndarray:
    """P⁻¹ = L⁻ᵀ L⁻¹ from the lower Cholesky factor ``chol`` = L of P, its upper triangle zero
    (``cholesky(P)``): LAPACK ``dtrtri`` and one product (faster than ``dpotri`` and filling in
    the other triangle)."""
    inverse = _lapack().dtrtri(chol, lower=1)[0]
    return inverse.T @ inverse
