"""Unscented Rauch–Tung–Striebel smoother: the backward pass over a forward filter's estimates on the
configuration manifold, from a compact record of the forward pass.

Backwards, with G_k = C_k (P⁻_{k+1})⁻¹ (C_k the cross-covariance of x_k and x_{k+1}),

    x^s_k = x̂_k ⊕ G_k (x^s_{k+1} ⊖ x̂⁻_{k+1}),    P^s_k = P_k + G_k (P^s_{k+1} − P⁻_{k+1}) G_kᵀ;

⊖ is ``pin.difference`` read in the prediction's local basis and ⊕ the filter's retraction in frame
k's basis. Where the forward chain breaks (before the filter starts, at a restart, at the end) the
smoothed value is the filtered one.

What is stored. The filter's prediction (``ukf.py``) has the moments of a linear model in the local
coordinates x = (η, η_ν, η_α), x_{k+1} = F_k x_k + w_k: F_k the constant-acceleration transition
(``motion.py``; the rates turned into the new local basis R = B_{k+1}ᵀ B_k with loops) whose curved q
rows are A_k T_k, T_k picking y = (η_c, r η_ν,c + ½r² η_α,c) of the c curved coordinates over a step
of r frames and A_k (c, 2c) the sigma points' statistical linearisation; Cov(w_k) is the process
noise with the curved block of P⁻_{k+1} the points' own. The update measures q alone, so
P_k = P⁻_k − B_k M_k B_kᵀ with B_k = P⁻_k[:, :d] and M_k = B_q⁻¹ (B_q − P_qq) B_q⁻¹ (d, d) from the
q blocks of P⁻_k and P_k. Per frame the record (``ForwardTrack``) keeps the filtered and predicted
means, A_k, the curved block of P⁻_{k+1} and r (with loops also the local bases), and

- for small models (d ≤ ``motion.DENSE_TRANSITION``, the leg: 5 kB), P_k itself (its lower
  triangle); the backward pass runs in the RTS form above (few operations on small matrices), with
  P⁻_{k+1} = F_k P_k F_kᵀ + Cov(w_k) computed again from it;
- for larger ones, P_k's q block (its upper triangle): 10 kB for the full body (d = 42, c = 6) in
  place of the covariances' 2 × 127 kB. The covariances are computed again from it
  (``CovarianceChain``), forward over segments of about √(n/2) frames from the prior covariances
  P⁻ kept (lower triangles) at each segment's first frame and at each start of the filter; M_k
  from the kept q block keeps the chain's rounding from accumulating (1e-12 of the standard
  deviations after 400 frames). The covariance recursion runs in the Bryson–Frazier form,

    Λ̂_k = F_kᵀ Λ_{k+1} F_k,   Λ_k = E M_k Eᵀ + J_kᵀ Λ̂_k J_k,   J_k = I − B_k M_k Eᵀ,
    P^s_k = P_k − P_k Λ̂_k P_k

  (E the first d columns of I; the RTS covariance exactly, without the (3d)³ products of the
  gain; only the q block of P^s_k is formed), and the mean's correction is
  G_k v = P_k F_kᵀ (P⁻_{k+1})⁻¹ v with one Cholesky factor of P⁻_{k+1}.

All in double precision.

Trials whose record exceeds the driver's buffer (``filtering.TrialFilter.smooth``) are filtered again
from checkpoints of the forward filter, one part at a time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import pinocchio as pin

from ..kinematics import span
from ..manifold import tangent_std
from .motion import DENSE_TRANSITION
from .unscented import cho_inverse, cho_solve, cholesky


class Retraction(Protocol):
    """The filter's configuration space: ``retract(q, δ)`` returns the moved configuration first."""

    model: pin.Model

    def retract(self, q: np.ndarray, delta: np.ndarray) -> tuple[np.ndarray, object]:
        """Configuration reached from ``q`` along the tangent vector ``delta``."""


# Frames of a segment of the backward pass of a small model (every P_k kept).
SEGMENT_FRAMES = 32

# smoothed (q, rates, Λ) of the next frame, P^s in place of Λ in the RTS form
Later = tuple[np.ndarray, np.ndarray, np.ndarray] | None


@dataclass
class ForwardTrack:
    """The forward filter's record for the backward pass over a run of frames; row r is frame
    ``start`` + r. Local coordinates have dimension d per block (q, ν, α); ν = vΔt and α = aΔt²
    are the rates; c is the number of curved coordinates.

    Attributes:
        start: the first frame of the rows.
        q: filtered configurations (n, nq); NaN rows where the filter had not started.
        rates: filtered rates (n, 2, nv) [rad or m per frame, per frame²].
        posterior_q: the filtered covariance of q, P_k[:d, :d], upper triangle row by row
            (n, d(d+1)/2); 0 without an update (large models; (n, 0) for small ones).
        measured: (n,) the frame had an update.
        q_next: configuration of frame k + 1 predicted from frame k (n, nq).
        rates_next: rates predicted for frame k + 1 (n, 2, nv).
        curved_gain: A_k (n, c, 2c).
        curved_cov: the curved block of P⁻_{k+1} (n, c, c).
        steps: the step r from frame k to k + 1 [frames] (n,).
        linked: (n,) frame k + 1 was predicted from frame k.
        basis: local bases of the estimates (n, nv, d); None means the identity (no loops).
        basis_next: local bases of the predictions of frame k + 1 (n, nv, d), or None.
        posteriors: small models: P_k, its lower triangle row by row (n, 3d(3d+1)/2); None for
            large ones.
        priors: large models: P⁻_k by frame, its lower triangle row by row (3d(3d+1)/2,), every
            ``stride`` frames from ``start`` and where the filter started (there P_k itself,
            without an update).
        stride: the frames between kept priors (a segment of the backward pass, unless 1).
    """

    start: int
    q: np.ndarray
    rates: np.ndarray
    posterior_q: np.ndarray
    measured: np.ndarray
    q_next: np.ndarray
    rates_next: np.ndarray
    curved_gain: np.ndarray
    curved_cov: np.ndarray
    steps: np.ndarray
    linked: np.ndarray
    basis: np.ndarray | None
    basis_next: np.ndarray | None
    posteriors: np.ndarray | None = None
    priors: dict[int, np.ndarray] = field(default_factory=dict)
    stride: int = 1

    @classmethod
    def empty(cls, n: int, nq: int, nv: int, dimension: int, curved: int, loops: bool,
              small: bool) -> ForwardTrack:
        """Storage for ``n`` frames; bases are kept only with ``loops``, every P_k for ``small``
        models (``CovarianceChain.dense``), P_k's q block for the others."""
        d, c, s = dimension, curved, 3 * dimension
        return cls(
            0,
            np.full((n, nq), np.nan),
            np.zeros((n, 2, nv)),
            np.zeros((n, 0 if small else d * (d + 1) // 2)),
            np.zeros(n, bool),
            np.full((n, nq), np.nan),
            np.zeros((n, 2, nv)),
            np.zeros((n, c, 2 * c)),
            np.zeros((n, c, c)),
            np.ones(n),
            np.zeros(n, bool),
            np.zeros((n, nv, d)) if loops else None,
            np.zeros((n, nv, d)) if loops else None,
            np.zeros((n, s * (s + 1) // 2)) if small else None,
        )

    @staticmethod
    def frame_bytes(nq: int, nv: int, dimension: int, curved: int, loops: bool, small: bool
                    ) -> int:
        """Bytes stored per frame (the record, not the kept priors of a large model)."""
        d, c, s = dimension, curved, 3 * dimension
        covariance = s * (s + 1) // 2 if small else d * (d + 1) // 2
        return 8 * (2 * nq + 4 * nv + covariance + 3 * c * c + 1
                    + (2 * nv * d if loops else 0)) + 2

    @property
    def rows(self) -> int:
        """Frames the storage holds."""
        return len(self.q)

    def reset(self, start: int, frames: int) -> None:
        """Reuse the storage for ``frames`` frames from ``start`` on; a large model's priors every
        √(frames / 2) frames, which minimises their memory and the segment's (a kept prior, its
        lower triangle, is half a covariance of the segment)."""
        self.start = start
        self.stride = math.isqrt(max(frames, 1) // 2) + 1
        self.q[:] = np.nan
        self.linked[:] = False
        self.measured[:] = False
        self.priors = {}


def _entries(P: np.ndarray, positions: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """The entries of ``P`` at flat ``positions`` (in P, in Pᵀ), read without copying P when it
    is C- or Fortran-ordered."""
    if P.flags.f_contiguous and not P.flags.c_contiguous:
        return P.T.take(positions[1])
    return P.take(positions[0])


def _symmetric_index(n: int, triangle: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """(n, n) positions in the packed ``triangle`` of a symmetric matrix's entries."""
    index = np.empty((n, n), dtype=np.intp)
    index[triangle] = np.arange(len(triangle[0]))
    index[triangle[1], triangle[0]] = index[triangle]
    return index


class CovarianceChain:
    """The covariance algebra of a ``ForwardTrack``: what to record from a forward step, the
    prediction and update again from the record, and the backward pass.

    Args:
        dimension: d.
        curved: local q coordinates the prediction moves nonlinearly (``ManifoldUKF.curved``).
        process: Cov(w) of one frame (3d, 3d).
    """

    def __init__(self, dimension: int, curved: np.ndarray, process: np.ndarray) -> None:
        d = self.d = dimension
        s = 3 * d
        self.c = len(curved)
        self._curved = np.asarray(curved)
        self.process = process
        self._q, self._nu, self._alpha = (span(curved, o) for o in (0, d, 2 * d))
        # flat positions in a (3d, 3d) matrix (``take`` is faster than a pair of index arrays):
        # its lower triangle row by row, its q block's upper triangle, its curved q block (c, c)
        # and the same positions in its transpose (a Fortran-ordered matrix is read through its
        # C-ordered transpose: ``take`` would copy it first)
        self._packed, self._upper, self._curved_q = (
            (np.ravel_multi_index((i, j), (s, s)), np.ravel_multi_index((j, i), (s, s)))
            for i, j in (np.tril_indices(s), np.triu_indices(d), np.ix_(curved, curved)))
        # index of each entry of a symmetric matrix in its packed triangle
        self._from_upper = _symmetric_index(d, np.triu_indices(d))
        self._from_packed = _symmetric_index(s, np.tril_indices(s))
        self._identity = np.eye(d)
        self._noise: dict[float, tuple[np.ndarray, np.ndarray]] = {}
        # Up to DENSE_TRANSITION coordinates F is a matrix (fewer array operations); above, block
        # operations (no O(d³) product).
        self.dense = d <= DENSE_TRANSITION
        self._dense: dict[float, tuple[np.ndarray, np.ndarray]] = {}

    # -- the record ---------------------------------------------------------------------------

    def record(self, track: ForwardTrack, r: int, estimate, link, steps: float, measured: bool,
               loops: bool) -> None:
        """Row ``r`` of ``track`` from a forward step: its ``estimate``, its ``link`` to the previous
        frame (None at a start; that frame's link fields go into row r − 1), the ``steps`` of that
        link and whether the frame had an update."""
        track.q[r], track.rates[r] = estimate.q, estimate.rates
        if loops:
            track.basis[r] = estimate.basis
        frame = track.start + r
        if track.posteriors is not None:
            track.posteriors[r] = _entries(estimate.cov, self._packed)
        if link is None:
            if track.posteriors is None:
                track.priors[frame] = _entries(estimate.cov, self._packed)
                track.posterior_q[r] = 0.0
            return
        prior = link.prediction.cov
        track.measured[r] = measured
        if track.posteriors is None:
            if r % track.stride == 0:
                track.priors[frame] = _entries(prior, self._packed)
            track.posterior_q[r] = _entries(estimate.cov, self._upper) if measured else 0.0
        if r == 0:
            return
        p = r - 1
        track.linked[p], track.steps[p] = True, steps
        track.q_next[p], track.rates_next[p] = link.prediction.q, link.prediction.rates
        if loops:
            track.basis_next[p] = link.prediction.basis
        if self.c:
            track.curved_gain[p] = link.curved
        track.curved_cov[p] = _entries(prior, self._curved_q)

    @staticmethod
    def gain(prior_q: np.ndarray, posterior_q: np.ndarray) -> np.ndarray:
        """M (d, d) with P = P⁻ − B M Bᵀ, B = P⁻[:, :d], for the prior's q block ``prior_q`` and
        the filtered one ``posterior_q``: M = B_q⁻¹ (B_q − P_qq) B_q⁻¹. Computed again along the
        chain from the filter's own P_qq, it keeps the chain's rounding from accumulating."""
        inverse = cho_inverse(cholesky(prior_q))
        M = inverse @ (prior_q - posterior_q) @ inverse
        return 0.5 * (M + M.T)

    def _y(self, X: np.ndarray, steps: float) -> np.ndarray:
        """T X: the rows (η_c, r η_ν,c + ½r² η_α,c) of X (3d, …)."""
        drift = X[self._nu] * steps + X[self._alpha] * (0.5 * steps * steps)
        return np.concatenate([X[self._q], drift])

    def _unpack(self, track: ForwardTrack, r: int) -> np.ndarray:
        return track.posterior_q[r].take(self._from_upper)

    # -- the linear model of a link -------------------------------------------------------------

    def _matrices(self, steps: float) -> tuple[np.ndarray, np.ndarray]:
        """F without its curved rows' linearisation and rotation, and T, as matrices."""
        if steps not in self._dense:
            d, c, r = self.d, self.c, steps
            F = np.kron(np.array([[1.0, r, 0.5 * r * r], [0.0, 1.0, r], [0.0, 0.0, 1.0]]), np.eye(d))
            T = np.zeros((2 * c, 3 * d))
            T[np.arange(c), self._curved] = 1.0
            T[c + np.arange(c), d + self._curved] = r
            T[c + np.arange(c), 2 * d + self._curved] = 0.5 * r * r
            self._dense[steps] = F, T
        return self._dense[steps]

    @staticmethod
    def rotation(track: ForwardTrack, p: int) -> np.ndarray | None:
        """The rotation R = B_{k+1}ᵀ B_k of the rates of the link from row ``p`` into the next
        local basis (None without loops)."""
        return None if track.basis is None else track.basis_next[p].T @ track.basis[p]

    def _fill(self, F: np.ndarray, steps: float, R: np.ndarray | None,
              curved_gain: np.ndarray | None) -> None:
        """Write into ``F`` (…, 3d, 3d) the transitions of links of ``steps`` frames: the motion,
        the rotation ``R`` (…, d, d) of the rates into the next local basis (loops), and the
        curved rows A_k T_k from ``curved_gain`` A_k (…, c, 2c)."""
        d = self.d
        block, T = self._matrices(steps)
        F[...] = block
        if R is not None:
            F[..., d : 2 * d, d : 2 * d] = F[..., 2 * d :, 2 * d :] = R
            F[..., d : 2 * d, 2 * d :] = R * steps
        if curved_gain is not None:
            F[..., self._q, :] = curved_gain @ T

    def rows(self, X: np.ndarray, track: ForwardTrack, p: int, R: np.ndarray | None,
             out: np.ndarray | None = None) -> np.ndarray:
        """F X for the link from row ``p`` with rotation ``R`` (X (3d, …)), into ``out`` if
        given."""
        d, r = self.d, track.steps[p]
        q, nu, alpha = X[:d], X[d : 2 * d], X[2 * d :]
        out = np.empty_like(X) if out is None else out
        top, middle, bottom = out[:d], out[d : 2 * d], out[2 * d :]
        np.multiply(alpha, 0.5 * r * r, out=top)
        top += q
        if r == 1.0:
            top += nu
            rate = alpha
        else:
            top += nu * r
            rate = alpha * r
        if R is None:
            np.add(nu, rate, out=middle)
            bottom[...] = alpha
        else:
            np.matmul(R, nu + rate, out=middle)
            np.matmul(R, alpha, out=bottom)
        if self.c:
            out[self._q] = track.curved_gain[p] @ self._y(X, r)
        return out

    def transposed_rows(self, X: np.ndarray, track: ForwardTrack, p: int, R: np.ndarray | None
                        ) -> np.ndarray:
        """Fᵀ X for the link from row ``p`` with rotation ``R`` (X (3d, …))."""
        d, r, c = self.d, track.steps[p], self.c
        out = np.empty_like(X)
        top, middle, bottom = out[:d], out[d : 2 * d], out[2 * d :]
        top[...] = X[:d]
        if c:
            Z = track.curved_gain[p].T @ X[self._q]  # (2c, …)
            top[self._q] = 0.0
        nu, alpha = (X[d : 2 * d], X[2 * d :]) if R is None else (R.T @ X[d : 2 * d], R.T @ X[2 * d :])
        np.multiply(top, 0.5 * r * r, out=bottom)
        bottom += alpha
        if r == 1.0:
            np.add(top, nu, out=middle)
            bottom += nu
        else:
            np.multiply(top, r, out=middle)
            middle += nu
            bottom += nu * r
        if c:
            top[self._q] = Z[:c]
            out[self._nu] += Z[c:] * r
            out[self._alpha] += Z[c:] * (0.5 * r * r)
        return out

    def _process(self, steps: float) -> tuple[np.ndarray, np.ndarray]:
        """Cov(w) of a step of ``steps`` frames in per-frame rates (``ukf.ManifoldUKF.predict``):
        its nonzero entries (on the diagonals of its d × d blocks) and their flat positions."""
        if steps not in self._noise:
            scale = np.repeat([1.0, steps, steps * steps], self.d)
            noise = self.process * steps**5 / np.outer(scale, scale)
            where = np.flatnonzero(noise)
            self._noise[steps] = noise.ravel()[where], where
        return self._noise[steps]

    def predict(self, cov: np.ndarray, track: ForwardTrack, p: int, out: np.ndarray) -> None:
        """P⁻ of the frame after row ``p`` from its filtered covariance ``cov``, into ``out``
        (C-contiguous)."""
        R = self.rotation(track, p)
        self.rows(self.rows(cov, track, p, R).T, track, p, R, out=out)
        self._add_noise(out[None], track, np.array([p]))

    def _add_noise(self, moved: np.ndarray, track: ForwardTrack, rows: np.ndarray) -> None:
        """F P Fᵀ → P⁻ in place for the links from ``rows`` (``moved`` (len(rows), 3d, 3d),
        C-contiguous): + Cov(w) of each step, the curved block the sigma points' own."""
        flat = moved.reshape(len(rows), -1)
        steps = track.steps[rows]
        if (steps == steps[0]).all():  # (uniform sampling: one step)
            values, where = self._process(float(steps[0]))
            flat[:, where] += values
        else:
            for value in np.unique(steps):
                values, where = self._process(float(value))
                flat[np.ix_(steps == value, where)] += values
        if self.c:
            flat[:, self._curved_q[0].ravel()] = track.curved_cov[rows].reshape(len(rows), -1)

    def update(self, prior: np.ndarray, M: np.ndarray) -> np.ndarray:
        """P = P⁻ − B M Bᵀ, B = P⁻[:, :d]."""
        B = prior[:, : self.d]
        cov = prior - (B @ M) @ B.T
        return 0.5 * (cov + cov.T)

    # -- the backward pass ----------------------------------------------------------------------

    def _segment(self, track: ForwardTrack, first: int, stop: int, priors: np.ndarray,
                 infos: np.ndarray) -> None:
        """Prior covariances of rows first … stop (inclusive where held) into ``priors`` and the
        M of the rows into ``infos``, computed forward from the kept priors."""
        last = min(stop, track.rows - 1)
        d = self.d
        rows = np.arange(first, last + 1)
        held = np.isfinite(track.q[rows, 0])
        kept = [track.priors.get(track.start + r) for r in rows]
        for i, r in enumerate(rows):
            if not held[i]:
                continue
            if kept[i] is not None:
                kept[i].take(self._from_packed, out=priors[i])
            else:  # after a frame of this segment with an estimate
                cov = self.update(priors[i - 1], infos[i - 1]) if track.measured[r - 1] else priors[i - 1]
                self.predict(cov, track, r - 1, priors[i])
            if track.measured[r]:
                infos[i] = self.gain(priors[i][:d, :d], self._unpack(track, r))
            else:
                infos[i] = 0.0

    def smooth(self, track: ForwardTrack, space: Retraction, q: np.ndarray, std: np.ndarray,
               rows: int, later: Later = None) -> Later:
        """Backward pass over the first ``rows`` rows of ``track`` (the row after them, if held,
        links the last one to ``later``): writes the smoothed configurations into ``q``
        (rows, nq) and the tangent standard deviations into ``std`` (rows, nv); ``later`` is the
        smoothed frame after the last row (None: none). Returns the smoothed first row, the
        ``later`` of the rows before."""
        d, s = self.d, 3 * self.d
        if self.dense:  # every P_k kept
            length = SEGMENT_FRAMES
            for first in range((rows - 1) // length * length, -1, -length):
                count = min(first + length, rows) - first
                later = self._gains_backward(track, space, first, count, later, q, std)
            return later
        length = track.stride
        priors, infos = np.zeros((length + 1, s, s)), np.zeros((length + 1, d, d))
        for first in range((rows - 1) // length * length, -1, -length):
            stop = min(first + length, rows)
            self._segment(track, first, stop, priors, infos)
            count = stop - first
            BqM = priors[:count, :d, :d] @ infos[:count]  # B_q M_k of every row
            # the filtered variances of q: diag(B_q − B_q M B_q)
            filtered = (np.diagonal(priors[:count, :d, :d], axis1=1, axis2=2)
                        - np.einsum("nij,nji->ni", BqM, priors[:count, :d, :d]))
            for r in range(stop - 1, first - 1, -1):
                i = r - first
                if not np.isfinite(track.q[r, 0]):
                    later = None
                    continue
                following = priors[i + 1] if track.linked[r] and later is not None else None
                later = self._frame(track, space, r, priors[i], infos[i], BqM[i], filtered[i],
                                    following, later, q, std)
        return later

    def _gains_backward(self, track: ForwardTrack, space: Retraction, first: int, count: int,
                        later: Later, q: np.ndarray, std: np.ndarray) -> Later:
        """The backward pass over a segment of a small model in the RTS form (few operations on
        small matrices). For all its frames at once: the filtered covariances P_k from the record,
        P⁻_{k+1} = F P_k Fᵀ + Cov(w) and the gains G_k = P_k Fᵀ (P⁻_{k+1})⁻¹; then frame by frame
        the means and P^s_k = P_k + G_k (P^s_{k+1} − P⁻_{k+1}) G_kᵀ; ``later`` holds P^s."""
        d = self.d
        rows = np.arange(first, first + count)
        held = np.isfinite(track.q[rows, 0])
        kept = np.flatnonzero(held)
        s = 3 * d
        cov = np.zeros((count, s, s))  # (new per segment: ``later`` holds a view of a row)
        cov[kept] = track.posteriors[rows[kept]][:, self._from_packed]
        linked = np.flatnonzero(held & track.linked[rows])  # (the next row is held)
        slot = np.full(count, -1)
        slot[linked] = np.arange(len(linked))
        if len(linked):
            F = self.transitions(track, rows[linked])
            cross = cov[linked] @ F.transpose(0, 2, 1)  # P_k Fᵀ
            priors = F @ cross
            self._add_noise(priors, track, rows[linked])  # P⁻_{k+1}
            gains = np.empty_like(cross)
            for j in range(len(linked)):
                np.matmul(cross[j], cho_inverse(cholesky(priors[j])), out=gains[j])
            del cross
        smoothed = cov  # P^s_k in place of P_k, row by row
        loops = track.basis is not None
        for i in range(count - 1, -1, -1):
            r = first + i
            if not held[i]:
                later = None
                continue
            j = slot[i]
            if j >= 0 and later is not None:
                cov_next = later[2]
                gain = gains[j]
                q[r], rates = self._moved(track, space, r,
                                          gain @ self._from_prediction(track, space, r, later))
                smoothed[i] += gain @ (cov_next - priors[j]) @ gain.T
            else:
                q[r], rates = track.q[r], track.rates[r]
            later = (q[r], rates, smoothed[i])
        std[rows[held]] = tangent_std(track.basis[rows[held]] if loops else None,
                                      smoothed[held, :d, :d])
        return later

    def transitions(self, track: ForwardTrack, rows: np.ndarray) -> np.ndarray:
        """F of the links from ``rows`` as matrices (len(rows), 3d, 3d): the motion of their steps,
        the rates turned into the next local basis (loops), the curved rows A_k T_k."""
        d, steps = self.d, track.steps[rows]
        F = np.empty((len(rows), 3 * d, 3 * d))
        values = np.unique(steps)
        for value in values:
            same = rows[steps == value]
            group = F if len(values) == 1 else np.empty((len(same), 3 * d, 3 * d))
            R = (None if track.basis is None
                 else track.basis_next[same].transpose(0, 2, 1) @ track.basis[same])
            self._fill(group, float(value), R, track.curved_gain[same] if self.c else None)
            if group is not F:
                F[steps == value] = group
        return F

    @staticmethod
    def _from_prediction(track: ForwardTrack, space: Retraction, r: int, later: Later
                         ) -> np.ndarray:
        """x^s_{k+1} ⊖ x̂⁻_{k+1} (3d,): the smoothed next frame (``later``) less row ``r``'s
        prediction of it, in the prediction's local basis."""
        q_next, rates_next = later[0], later[1]
        step = pin.difference(space.model, track.q_next[r], q_next)
        rate_step = rates_next - track.rates_next[r]
        if track.basis is not None:
            step, rate_step = step @ track.basis_next[r], rate_step @ track.basis_next[r]
        return np.concatenate([step, rate_step.ravel()])

    def _moved(self, track: ForwardTrack, space: Retraction, r: int, correction: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
        """Row ``r``'s filtered configuration and rates moved by a local ``correction`` (3d,)."""
        d = self.d
        if track.basis is None:
            return (space.retract(track.q[r], correction[:d])[0],
                    track.rates[r] + correction[d:].reshape(2, d))
        basis = track.basis[r]
        return (space.retract(track.q[r], basis @ correction[:d])[0],
                track.rates[r] + correction[d:].reshape(2, d) @ basis.T)

    def _frame(self, track: ForwardTrack, space: Retraction, r: int, prior: np.ndarray,
               M: np.ndarray, BqM: np.ndarray, filtered: np.ndarray,
               following: np.ndarray | None, later: Later, q: np.ndarray, std: np.ndarray
               ) -> Later:
        """One frame of the backward pass: ``prior`` P⁻_k, ``M`` M_k, ``BqM`` its B_q M_k,
        ``filtered`` the diagonal of P_k's q block, ``following`` P⁻_{k+1} (None where the chain
        breaks)."""
        d = self.d
        B, Bq = prior[:, :d], prior[:d, :d]
        loops = track.basis is not None
        if following is None:
            q[r], rates = track.q[r], track.rates[r]
            lam = np.zeros_like(prior)
            lam[:d, :d] = M
            reduction = None
        else:
            lam_next = later[2]
            R = self.rotation(track, r)
            H = self.transposed_rows(lam_next, track, r, R)
            lam = self.transposed_rows(H.T, track, r, R)  # Λ̂_k = Fᵀ Λ_{k+1} F
            v = self._from_prediction(track, space, r, later)
            w = self.transposed_rows(cho_solve(cholesky(following, clean=False), v), track, r, R)
            correction = prior @ w - B @ (M @ (B.T @ w))  # P_k Fᵀ (P⁻_{k+1})⁻¹ v
            q[r], rates = self._moved(track, space, r, correction)
            Y = lam @ B
            X = B.T @ Y  # Bᵀ Λ̂ B
            N = self._identity - BqM  # P_k[:, :d] = B Nᵀ
            reduction = N @ X  # P_k Λ̂ P_k = N X Nᵀ on the q block
            if track.measured[r]:  # Λ_k = sym(Λ̂ − 2 V Eᵀ) + E (M X M + M) Eᵀ, V = Λ̂ B M
                lam[:, :d] -= 2.0 * (Y @ M)
                lam[:d, :d] += M @ X @ M + M
            lam = 0.5 * (lam + lam.T)
        if loops:
            cov_q = Bq - BqM @ Bq
            if reduction is not None:
                cov_q -= reduction @ N.T
            std[r] = tangent_std(track.basis[r], cov_q)
        else:
            var = filtered if reduction is None else filtered - np.einsum("ij,ij->i", reduction, N)
            std[r] = np.sqrt(np.maximum(var, 0.0))
        return q[r], rates, lam




def extend_backwards(q: np.ndarray, std: np.ndarray, fallback: np.ndarray,
                     fallback_std: np.ndarray, space: Retraction) -> None:
    """Fill, in place, the frames just before each start of the filter (where the backward pass has
    nothing and ``fallback``, the Gauss–Newton solution, has a value): the straight line through
    the first three smoothed frames after them (their mean rate; a parabola's curvature,
    extrapolated, would amplify their noise), extended backwards, with the fallback's standard
    deviations. Frames with fewer than three smoothed frames after them keep the fallback."""
    n = len(q)
    missing = ~np.isfinite(q[:, 0]) & np.isfinite(fallback[:, 0])
    k = n - 1
    while k >= 0:
        if not missing[k]:
            k -= 1
            continue
        first = k + 1  # the start of the filter's run after these frames
        run = np.isfinite(q[first : first + 3, 0]) if first + 3 <= n else np.zeros(0, bool)
        if len(run) == 3 and run.all():
            nu = 0.5 * pin.difference(space.model, q[first], q[first + 2])
        while k >= 0 and missing[k]:
            t = float(k - first)
            if len(run) == 3 and run.all():
                q[k] = space.retract(q[first], nu * t)[0]
            else:
                q[k] = fallback[k]
            std[k] = fallback_std[k]
            k -= 1
