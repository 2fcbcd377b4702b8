"""OpenSim's one-argument functions, evaluated as OpenSim evaluates them, with their derivative.

Each function has a plain-data form (the ``function:`` of a ``coupling`` constraint in the marker
map) and is built from it by :func:`from_data`:

``{constant: c}``, ``{linear: [slope, intercept]}``, ``{polynomial: [c_n, …, c_1, c_0]}`` (highest
power first, as OpenSim's PolynomialFunction), ``{spline: {x: […], y: […]}}`` (OpenSim's
SimmSpline), ``{natural_cubic_spline: {x, y}}``, ``{piecewise_linear: {x, y}}``,
``{sine: {amplitude, omega, phase, offset}}`` and ``{multiplier: {scale: s, function: {…}}}``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..exceptions import Recon3dError

_TINY = 1e-7  # SimmSpline's smallest knot spacing
_ROUNDOFF = 1e-11  # SimmSpline's "equal within error" tolerance at the end knots


class Function:
    """A scalar function of one coordinate (radians or metres)."""

    def value(self, x: float) -> float:
        raise NotImplementedError

    def derivative(self, x: float) -> float:
        raise NotImplementedError

    def data(self) -> dict:
        """The plain-data form (YAML/JSON) that :func:`from_data` reads back."""
        raise NotImplementedError

    def is_identity(self) -> bool:
        """True when f(x) = x exactly (the axis is the coordinate's own joint)."""
        return False


@dataclass(frozen=True)
class Constant(Function):
    c: float

    def value(self, x: float) -> float:
        return self.c

    def derivative(self, x: float) -> float:
        return 0.0

    def data(self) -> dict:
        return {"constant": self.c}


@dataclass(frozen=True)
class Linear(Function):
    slope: float
    intercept: float

    def value(self, x: float) -> float:
        return self.slope * x + self.intercept

    def derivative(self, x: float) -> float:
        return self.slope

    def data(self) -> dict:
        return {"linear": [self.slope, self.intercept]}

    def is_identity(self) -> bool:
        return self.slope == 1.0 and self.intercept == 0.0


@dataclass(frozen=True)
class Polynomial(Function):
    coefficients: tuple[float, ...]  # highest power first

    def value(self, x: float) -> float:
        return float(np.polyval(self.coefficients, x))

    def derivative(self, x: float) -> float:
        return float(np.polyval(np.polyder(self.coefficients), x)) if len(self.coefficients) > 1 else 0.0

    def data(self) -> dict:
        return {"polynomial": list(self.coefficients)}

    def is_identity(self) -> bool:
        c = np.trim_zeros(np.asarray(self.coefficients), "f")
        return len(c) == 2 and c[0] == 1.0 and c[1] == 0.0


@dataclass(frozen=True)
class Sine(Function):
    amplitude: float
    omega: float
    phase: float
    offset: float

    def value(self, x: float) -> float:
        return self.amplitude * math.sin(self.omega * x + self.phase) + self.offset

    def derivative(self, x: float) -> float:
        return self.amplitude * self.omega * math.cos(self.omega * x + self.phase)

    def data(self) -> dict:
        return {
            "sine": {
                "amplitude": self.amplitude,
                "omega": self.omega,
                "phase": self.phase,
                "offset": self.offset,
            }
        }


@dataclass(frozen=True)
class Multiplier(Function):
    scale: float
    inner: Function

    def value(self, x: float) -> float:
        return self.scale * self.inner.value(x)

    def derivative(self, x: float) -> float:
        return self.scale * self.inner.derivative(x)

    def data(self) -> dict:
        return {"multiplier": {"scale": self.scale, "function": self.inner.data()}}

    def is_identity(self) -> bool:
        return self.scale == 1.0 and self.inner.is_identity()


class _Cubic(Function):
    """A piecewise cubic y_k + b_k dx + c_k dx² + d_k dx³ on knots x, extrapolated linearly."""

    kind = ""

    def __init__(self, x: np.ndarray, y: np.ndarray) -> None:
        self.x, self.y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
        self.b, self.c, self.d = self._coefficients()

    def _coefficients(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        raise NotImplementedError

    def _segment(self, x: float) -> int:
        return int(min(max(np.searchsorted(self.x, x, side="right") - 1, 0), len(self.x) - 2))

    def value(self, x: float) -> float:
        xs, n = self.x, len(self.x)
        if x < xs[0]:
            return float(self.y[0] + (x - xs[0]) * self.b[0])
        if x > xs[-1]:
            return float(self.y[-1] + (x - xs[-1]) * self.b[n - 1])
        k = self._segment(x)
        dx = x - xs[k]
        return float(self.y[k] + dx * (self.b[k] + dx * (self.c[k] + dx * self.d[k])))

    def derivative(self, x: float) -> float:
        xs, n = self.x, len(self.x)
        if x < xs[0]:
            return float(self.b[0])
        if x > xs[-1]:
            return float(self.b[n - 1])
        k = self._segment(x)
        dx = x - xs[k]
        return float(self.b[k] + dx * (2.0 * self.c[k] + 3.0 * dx * self.d[k]))

    def data(self) -> dict:
        return {self.kind: {"x": self.x.tolist(), "y": self.y.tolist()}}

    def __eq__(self, other: object) -> bool:
        return (
            type(other) is type(self) and np.array_equal(self.x, other.x) and np.array_equal(self.y, other.y)
        )

    def __hash__(self) -> int:
        return hash((self.kind, self.x.tobytes(), self.y.tobytes()))


class SimmSpline(_Cubic):
    """OpenSim's SimmSpline: the cubic spline of Forsythe, Malcolm and Moler (end conditions from
    third divided differences, not a natural spline), extrapolated with the end slopes."""

    kind = "spline"

    def _coefficients(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        x, y = self.x, self.y
        n = len(x)
        b, c, d = np.zeros(n), np.zeros(n), np.zeros(n)
        if n == 2:
            b[:] = (y[1] - y[0]) / max(_TINY, x[1] - x[0])
            return b, c, d
        h = np.maximum(_TINY, np.diff(x))
        slope = np.diff(y) / h
        # Tridiagonal system for σ_i (c before scaling): diagonal b, off-diagonal h, right side c.
        d[: n - 1] = h
        b[1 : n - 1] = 2.0 * (h[:-1] + h[1:])
        c[1 : n - 1] = slope[1:] - slope[:-1]
        b[0], b[n - 1] = -h[0], -h[n - 2]
        if n > 3:
            d31, d20 = max(_TINY, x[3] - x[1]), max(_TINY, x[2] - x[0])
            d1, d2 = max(_TINY, x[n - 1] - x[n - 3]), max(_TINY, x[n - 2] - x[n - 4])
            d30, d3 = max(_TINY, x[3] - x[0]), max(_TINY, x[n - 1] - x[n - 4])
            c0 = (c[2] / d31 - c[1] / d20) * h[0] ** 2 / d30
            cn = -(c[n - 2] / d1 - c[n - 3] / d2) * h[n - 2] ** 2 / d3
            c[0], c[n - 1] = c0, cn
        for i in range(1, n):
            t = d[i - 1] / b[i - 1]
            b[i] -= t * d[i - 1]
            c[i] -= t * c[i - 1]
        c[n - 1] /= b[n - 1]
        for i in range(n - 2, -1, -1):
            c[i] = (c[i] - d[i] * c[i + 1]) / b[i]
        b[n - 1] = slope[n - 2] + h[n - 2] * (c[n - 2] + 2.0 * c[n - 1])
        b[: n - 1] = slope - h * (c[1:] + 2.0 * c[:-1])
        d[: n - 1] = (c[1:] - c[:-1]) / h
        c *= 3.0
        d[n - 1] = d[n - 2]
        return b, c, d


class NaturalCubicSpline(_Cubic):
    """OpenSim's NaturalCubicSpline: second derivative zero at both ends."""

    kind = "natural_cubic_spline"

    def _coefficients(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        x, y = self.x, self.y
        n = len(x)
        h = np.diff(x)
        slope = np.diff(y) / h
        A = np.zeros((n, n))
        r = np.zeros(n)
        A[0, 0] = A[-1, -1] = 1.0
        for i in range(1, n - 1):
            A[i, i - 1], A[i, i], A[i, i + 1] = h[i - 1], 2.0 * (h[i - 1] + h[i]), h[i]
            r[i] = 3.0 * (slope[i] - slope[i - 1])
        c = np.linalg.solve(A, r)  # half second derivatives
        b, d = np.zeros(n), np.zeros(n)
        b[:-1] = slope - h * (2.0 * c[:-1] + c[1:]) / 3.0
        d[:-1] = (c[1:] - c[:-1]) / (3.0 * h)
        b[-1] = b[-2] + 2.0 * c[-2] * h[-1] + 3.0 * d[-2] * h[-1] ** 2
        return b, c, d


class PiecewiseLinear(_Cubic):
    """OpenSim's PiecewiseLinearFunction: straight segments, extrapolated with the end slopes."""

    kind = "piecewise_linear"

    def _coefficients(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n = len(self.x)
        b = np.zeros(n)
        b[:-1] = np.diff(self.y) / np.diff(self.x)
        b[-1] = b[-2]
        return b, np.zeros(n), np.zeros(n)


_SPLINES = {cls.kind: cls for cls in (SimmSpline, NaturalCubicSpline, PiecewiseLinear)}
KINDS = ("constant", "linear", "polynomial", "sine", "multiplier", *_SPLINES)


# Largest magnitude of a function's numbers (coefficients, knots, values) [rad, m or 1]: a
# coupling of joint coordinates beyond it is a broken file, and would overflow in use.
NUMBER_LIMIT = 1e6


def numbers(value: object, where: str, least: int = 1) -> list[float]:
    """``value`` (a number or a sequence) as floats: at least ``least``, finite, within
    ``NUMBER_LIMIT``; else a ``Recon3dError`` at ``where``."""
    if isinstance(value, int | float) and not isinstance(value, bool):
        value = [value]
    try:
        out = [float(v) for v in value]  # type: ignore[union-attr]
    except (TypeError, ValueError):
        raise Recon3dError(f"{where}: expected numbers, got {value!r}") from None
    if len(out) < least or not all(math.isfinite(v) for v in out):
        raise Recon3dError(f"{where}: expected at least {least} finite numbers, got {value!r}")
    if any(abs(v) > NUMBER_LIMIT for v in out):
        raise Recon3dError(f"{where}: {max(out, key=abs):g} is beyond ±{NUMBER_LIMIT:g}, not a "
                           "joint coupling's number")
    return out


def make_spline(kind: str, x: list[float], y: list[float], where: str) -> Function:
    """A spline of ``kind`` through (x, y); the knots must increase."""
    if len(x) != len(y) or len(x) < 2:
        raise Recon3dError(f"{where}: a {kind} needs as many x as y values, at least 2")
    if np.any(np.diff(x) <= 0):
        raise Recon3dError(f"{where}: the {kind}'s x values must increase")
    return _SPLINES[kind](np.array(x), np.array(y))


def from_data(data: object, where: str) -> Function:
    """Build a function from its plain-data form (see the module docstring)."""
    if not isinstance(data, dict) or len(data) != 1:
        raise Recon3dError(f"{where}: a function is one of {', '.join(KINDS)} (one key), got {data!r}")
    ((kind, arg),) = data.items()
    if kind == "constant":
        return Constant(numbers(arg, where)[0])
    if kind == "linear":
        slope, intercept = (numbers(arg, where, 2) + [0.0])[:2]
        return Linear(slope, intercept)
    if kind == "polynomial":
        return Polynomial(tuple(numbers(arg, where)))
    if kind == "sine" and isinstance(arg, dict):
        keys = ("amplitude", "omega", "phase", "offset")
        return Sine(*(numbers(arg.get(k, 0.0), f"{where}: {k}")[0] for k in keys))
    if kind == "multiplier" and isinstance(arg, dict) and "function" in arg:
        return Multiplier(
            numbers(arg.get("scale", 1.0), f"{where}: scale")[0], from_data(arg["function"], where)
        )
    if kind in _SPLINES and isinstance(arg, dict):
        return make_spline(
            kind, numbers(arg.get("x"), f"{where}: x", 2), numbers(arg.get("y"), f"{where}: y", 2), where
        )
    raise Recon3dError(f"{where}: unknown or malformed function {kind!r} (use one of {', '.join(KINDS)})")
