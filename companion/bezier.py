"""Piecewise Bezier curves: Bernstein basis, hodographs and the exact jerk cost.

The leader's reference within replan k is an M-segment, degree-n Bezier curve
(paper eq. 15):

    p_r(t) = sum_j b_j^n(tau) P_{m,j},   tau = (t - T_m) / (T_{m+1} - T_m) in [0, 1].

The r-th time derivative of a segment is again a Bezier curve (the hodograph) of degree
n - r with control points ``D_r @ P`` (``derivative_matrix``), which is what makes the
dynamic-feasibility bounds and continuity constraints of eq. (16) linear in P. The
smoothness term of eq. (16), the integral of the squared jerk, is the quadratic form
``P[:, d] @ H @ P[:, d]`` summed over the coordinates, with H built in closed form from
products of Bernstein polynomials (``jerk_cost_matrix``); Section 5 replaces it by the
third differences of the control points (``third_difference_cost_matrix``).

Evaluation uses per-segment power-basis coefficients in tau, computed once per segment for
every derivative order, so a call is one gather and a small dot product.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from math import comb, factorial

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.arrays import clamp, frozen_array

# Local times up to this far (relative to the duration) outside [0, duration] are rounding,
# not caller errors: a trajectory computes local times by subtraction.
_TIME_SLACK = 1e-9


def _check_degree(n: int) -> None:
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 0:
        raise ValueError(f"degree n must be an integer >= 0, got {n!r}")


def _check_order(order: int) -> None:
    if isinstance(order, bool) or not isinstance(order, int | np.integer) or order < 0:
        raise ValueError(f"derivative order must be an integer >= 0, got {order!r}")


def _check_duration(duration: float) -> None:
    if not (np.isfinite(duration) and duration > 0):
        raise ValueError(f"duration must be finite and > 0, got {duration!r}")


def bernstein(n: int, tau: ArrayLike) -> NDArray[np.float64]:
    """Bernstein basis b_j^n(tau), j = 0..n, at each tau: (K,) -> (K, n + 1)."""
    _check_degree(n)
    tau = np.asarray(tau, dtype=np.float64)
    if tau.ndim != 1:
        raise ValueError(f"tau must have shape (K,), got {tau.shape}")
    j, binom = _binomials(n)
    # 0**0 = 1 in numpy, so the end points tau = 0 and tau = 1 come out exact.
    return binom * tau[:, None] ** j * (1.0 - tau[:, None]) ** (n - j)


@lru_cache(maxsize=64)
def _binomials(n: int) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """j = 0..n and C(n, j), for `bernstein` (a hot path: the planner's warm start)."""
    j = np.arange(n + 1)
    return j, np.array([comb(n, int(k)) for k in j], dtype=np.float64)


@lru_cache(maxsize=64)
def _difference_matrix(n: int, order: int) -> NDArray[np.float64]:
    """(n + 1 - order, n + 1): forward differences of the given order, unscaled."""
    d = np.eye(n + 1)
    for _ in range(order):
        d = d[1:] - d[:-1]
    d.setflags(write=False)
    return d


def derivative_matrix(n: int, order: int, duration: float) -> NDArray[np.float64]:
    """Hodograph map: ``D @ P`` are the control points of the order-th time derivative.

    Shape (n + 1 - order, n + 1) for 0 <= order <= n; P has shape (n + 1, dim), the
    segment lasts ``duration`` seconds. D = n!/(n - order)! / duration**order times the
    order-th forward difference (each derivative of a Bezier curve in tau is
    k (Q_{j+1} - Q_j) for the current degree k; d tau / dt = 1 / duration).
    """
    _check_degree(n)
    _check_order(order)
    _check_duration(duration)
    if order > n:
        raise ValueError(f"derivative order {order} exceeds the degree {n} (derivative is zero)")
    scale = factorial(n) / factorial(n - order) / duration**order
    return scale * _difference_matrix(n, order)


def endpoint_rows(n: int, order: int, duration: float) -> NDArray[np.float64]:
    """Rows (r0, r1), shape (2, n + 1), with p^(order)(0) = r0 @ P, p^(order)(duration) = r1 @ P.

    A Bezier curve starts at its first and ends at its last control point, so these are the
    first and last rows of the hodograph map. For order > n the derivative vanishes and both
    rows are zero (handy for continuity constraints of low-degree curves).
    """
    _check_degree(n)
    _check_order(order)
    _check_duration(duration)
    if order > n:
        return np.zeros((2, n + 1))
    d = derivative_matrix(n, order, duration)
    return np.stack([d[0], d[-1]])


@lru_cache(maxsize=64)
def _bernstein_gram(m: int) -> NDArray[np.float64]:
    """G_ij = int_0^1 b_i^m b_j^m dtau = C(m,i) C(m,j) / ((2m + 1) C(2m, i + j))."""
    g = np.empty((m + 1, m + 1))
    for i in range(m + 1):
        for j in range(m + 1):
            g[i, j] = comb(m, i) * comb(m, j) / ((2 * m + 1) * comb(2 * m, i + j))
    g.setflags(write=False)
    return g


def derivative_cost_matrix(n: int, order: int, duration: float) -> NDArray[np.float64]:
    """Symmetric PSD H, (n + 1, n + 1): int_0^T ||p^(order)(t)||^2 dt = sum_d P[:, d] @ H @ P[:, d].

    Exact: with Q = D_order @ P the hodograph control points, the integrand is a product of
    degree-(n - order) Bernstein sums and int_0^T b_i b_j dt = T G_ij (``_bernstein_gram``).
    Zero for order > n.
    """
    _check_degree(n)
    _check_order(order)
    _check_duration(duration)
    if order > n:
        return np.zeros((n + 1, n + 1))
    d = derivative_matrix(n, order, duration)
    h = duration * (d.T @ _bernstein_gram(n - order) @ d)
    return 0.5 * (h + h.T)  # exact symmetry for the QP (OSQP takes the upper triangle)


def jerk_cost_matrix(n: int, duration: float) -> NDArray[np.float64]:
    """Exact squared-jerk cost of eq. (16): int_0^T ||p'''||^2 dt as a quadratic form in P."""
    return derivative_cost_matrix(n, 3, duration)


def third_difference_cost_matrix(n: int) -> NDArray[np.float64]:
    """Section 5 proxy: sum_j ||P_{j+3} - 3 P_{j+2} + 3 P_{j+1} - P_j||^2 as a form in P."""
    _check_degree(n)
    if n < 3:
        return np.zeros((n + 1, n + 1))
    d3 = _difference_matrix(n, 3)
    return d3.T @ d3


@lru_cache(maxsize=64)
def interpolation_matrix(n: int) -> NDArray[np.float64]:
    """(n + 1, n + 1): the control points of the degree-n curve through samples at tau = j / n,
    P = matrix @ samples (the inverse of the Bernstein basis at those nodes)."""
    _check_degree(n)
    m = np.linalg.inv(bernstein(n, np.linspace(0.0, 1.0, n + 1)))
    m.setflags(write=False)
    return m


def piecewise_positions(
    control_points: NDArray[np.float64], durations: NDArray[np.float64], t0: float, t: ArrayLike
) -> NDArray[np.float64]:
    """p(t), (K, dim), of segments (M, n + 1, dim) played back to back from t0, t (K,) clamped
    to their span: `BezierTrajectory.eval` without building one (a hot-path helper)."""
    P = np.asarray(control_points, dtype=np.float64)
    T = np.asarray(durations, dtype=np.float64)
    starts = t0 + np.concatenate([[0.0], np.cumsum(T)[:-1]])
    idx, tau = _locate(starts, T, np.asarray(t, dtype=np.float64))
    return np.einsum("kj,kjd->kd", bernstein(P.shape[1] - 1, tau), P[idx])


def _locate(
    starts: NDArray[np.float64], durations: NDArray[np.float64], t: NDArray[np.float64]
) -> tuple[NDArray[np.intp], NDArray[np.float64]]:
    """Segment index and tau in [0, 1] for absolute times t, clamped to the span of segments
    starting at `starts` (absolute) with `durations`; at a breakpoint, the later segment."""
    tc = clamp(t, starts[0], starts[-1] + durations[-1])
    idx = np.searchsorted(starts[1:], tc, side="right")
    return idx, clamp((tc - starts[idx]) / durations[idx], 0.0, 1.0)


@lru_cache(maxsize=64)
def _bernstein_to_power(n: int) -> NDArray[np.float64]:
    """M, (n + 1, n + 1): power coefficients in tau, a = M @ P, so p(tau) = sum_k a_k tau^k.

    b_j^n(tau) = C(n, j) tau^j (1 - tau)^(n - j) = sum_k C(n, j) C(n - j, k - j) (-1)^(k - j) tau^k.
    """
    m = np.zeros((n + 1, n + 1))
    for j in range(n + 1):
        for k in range(j, n + 1):
            m[k, j] = comb(n, j) * comb(n - j, k - j) * (-1.0) ** (k - j)
    m.setflags(write=False)
    return m


@lru_cache(maxsize=128)
def polynomial_derivative_matrices(degree: int, max_order: int) -> NDArray[np.float64]:
    """W, (max_order + 1, degree + 1, degree + 1): W[r] @ a are the power coefficients of q^(r).

    For q(u) = sum_k a_k u^k, the coefficient of u^k in q^(r) is a_{k+r} (k + r)! / k!; rows
    beyond degree - r are zero, so every order has the same padded shape.
    """
    _check_degree(degree)
    _check_order(max_order)
    w = np.zeros((max_order + 1, degree + 1, degree + 1))
    for r in range(max_order + 1):
        for k in range(degree + 1 - r):
            w[r, k, k + r] = factorial(k + r) / factorial(k)
    w.setflags(write=False)
    return w


@lru_cache(maxsize=128)
def power_basis_matrices(n: int, max_order: int) -> NDArray[np.float64]:
    """B, (max_order + 1, n + 1, n + 1): B[r] @ P, power coefficients in tau of d^r p / dtau^r.

    Multiply order r by duration**-r for time derivatives. Orders above n give zero.
    """
    b = polynomial_derivative_matrices(n, max_order) @ _bernstein_to_power(n)
    b.setflags(write=False)
    return b


def _segment_coefficients(
    control_points: NDArray[np.float64], duration: float
) -> NDArray[np.float64]:
    """(n + 1, n + 1, dim): [r, k] = coefficient of tau^k in the r-th *time* derivative."""
    n = control_points.shape[0] - 1
    scale = float(duration) ** -np.arange(n + 1, dtype=np.float64)
    c = scale[:, None, None] * (power_basis_matrices(n, n) @ control_points)
    c.setflags(write=False)
    return c


def _powers(tau: NDArray[np.float64], n: int) -> NDArray[np.float64]:
    """(..., n + 1): tau**k, k = 0..n."""
    return tau[..., None] ** np.arange(n + 1, dtype=np.float64)


@dataclass(frozen=True, slots=True, eq=False)  # eq=False: arrays have no truth value
class BezierSegment:
    """Degree-n Bezier curve on local time [0, duration] (paper eq. 15), any dimension."""

    control_points: NDArray[np.float64]  # (n + 1, dim), m (NED)
    duration: float  # s, > 0
    _coeffs: NDArray[np.float64] = field(init=False, repr=False)  # (n + 1, n + 1, dim)

    def __post_init__(self) -> None:
        cp = np.asarray(self.control_points, dtype=np.float64)
        if cp.ndim != 2 or cp.shape[0] < 1 or cp.shape[1] < 1:
            raise ValueError(f"control_points must have shape (n + 1, dim), got {cp.shape}")
        if not np.all(np.isfinite(cp)):
            raise ValueError("control_points must be finite")
        object.__setattr__(self, "control_points", frozen_array(cp, cp.shape))
        duration = float(self.duration)
        _check_duration(duration)
        object.__setattr__(self, "duration", duration)
        object.__setattr__(self, "_coeffs", _segment_coefficients(self.control_points, duration))

    @property
    def degree(self) -> int:
        """Polynomial degree n."""
        return int(self.control_points.shape[0] - 1)

    @property
    def dim(self) -> int:
        """Number of coordinates (2 for the planar scenario, 3 in space)."""
        return int(self.control_points.shape[1])

    def hodograph(self, order: int = 1) -> NDArray[np.float64]:
        """Control points (n + 1 - order, dim) of the order-th time derivative."""
        return derivative_matrix(self.degree, order, self.duration) @ self.control_points

    def eval(self, t: ArrayLike, order: int = 0) -> NDArray[np.float64]:
        """p^(order)(t) for local time t in [0, duration]: scalar -> (dim,), (K,) -> (K, dim)."""
        _check_order(order)
        t_arr = np.asarray(t, dtype=np.float64)
        if t_arr.ndim > 1:
            raise ValueError(f"t must be a scalar or have shape (K,), got {t_arr.shape}")
        tau = t_arr / self.duration
        if not np.all((tau >= -_TIME_SLACK) & (tau <= 1.0 + _TIME_SLACK)):
            raise ValueError(f"t must lie in [0, {self.duration}], got {t}")
        if order > self.degree:
            return np.zeros((*t_arr.shape, self.dim))
        tau = clamp(tau, 0.0, 1.0)
        return _powers(tau, self.degree) @ self._coeffs[order]

    def derivatives(self, t: float, max_order: int = 4) -> NDArray[np.float64]:
        """(max_order + 1, dim): p, p', ..., p^(max_order) at local time t."""
        return np.stack([self.eval(t, r) for r in range(max_order + 1)])

    def jerk_cost(self) -> float:
        """Exact int_0^T ||p'''||^2 dt."""
        h = jerk_cost_matrix(self.degree, self.duration)
        return float(np.einsum("id,ij,jd->", self.control_points, h, self.control_points))


@dataclass(frozen=True, slots=True, eq=False)
class BezierTrajectory:
    """Segments played back to back from absolute time t0 (paper eq. 15, one replan).

    All segments share degree and dimension. Evaluation clamps t to [t0, t_end], so before
    the start and after the end it returns the derivatives at the boundary; at a breakpoint
    the later segment is used.
    """

    segments: tuple[BezierSegment, ...]
    t0: float = 0.0  # s, start on the shared clock
    _starts: NDArray[np.float64] = field(init=False, repr=False)  # (M,), absolute
    _durations: NDArray[np.float64] = field(init=False, repr=False)  # (M,)
    _coeffs: NDArray[np.float64] = field(init=False, repr=False)  # (M, n + 1, n + 1, dim)

    def __post_init__(self) -> None:
        segments = tuple(self.segments)
        if not segments:
            raise ValueError("a trajectory needs at least one segment")
        if not all(isinstance(s, BezierSegment) for s in segments):
            raise ValueError("segments must be BezierSegment instances")
        n, dim = segments[0].degree, segments[0].dim
        for m, s in enumerate(segments):
            if s.degree != n or s.dim != dim:
                raise ValueError(
                    f"segment {m} has degree {s.degree}, dim {s.dim}; segment 0 has {n}, {dim}"
                )
        t0 = float(self.t0)
        if not np.isfinite(t0):
            raise ValueError(f"t0 must be finite, got {self.t0!r}")
        durations = np.array([s.duration for s in segments])
        starts = t0 + np.concatenate([[0.0], np.cumsum(durations)[:-1]])
        object.__setattr__(self, "segments", segments)
        object.__setattr__(self, "t0", t0)
        object.__setattr__(self, "_durations", frozen_array(durations))
        object.__setattr__(self, "_starts", frozen_array(starts))
        object.__setattr__(self, "_coeffs", frozen_array(np.stack([s._coeffs for s in segments])))

    @property
    def degree(self) -> int:
        """Common polynomial degree n of the segments."""
        return self.segments[0].degree

    @property
    def dim(self) -> int:
        """Number of coordinates."""
        return self.segments[0].dim

    @property
    def durations(self) -> NDArray[np.float64]:
        """(M,) segment durations, s."""
        return self._durations

    @property
    def t_end(self) -> float:
        """Absolute end time, s."""
        return float(self._starts[-1] + self._durations[-1])

    @property
    def control_points(self) -> NDArray[np.float64]:
        """(M, n + 1, dim) control points of all segments."""
        return np.stack([s.control_points for s in self.segments])

    def eval(self, t: ArrayLike, order: int = 0) -> NDArray[np.float64]:
        """p^(order)(t) at absolute time(s): scalar -> (dim,), (K,) -> (K, dim)."""
        _check_order(order)
        t_arr = np.asarray(t, dtype=np.float64)
        if t_arr.ndim > 1:
            raise ValueError(f"t must be a scalar or have shape (K,), got {t_arr.shape}")
        if order > self.degree:
            return np.zeros((*t_arr.shape, self.dim))
        idx, tau = _locate(self._starts, self._durations, t_arr)
        # (..., n+1) powers against (..., n+1, dim) coefficients of the located segments.
        return np.einsum("...k,...kd->...d", _powers(tau, self.degree), self._coeffs[idx, order])

    def derivatives(self, t: float, max_order: int = 4) -> NDArray[np.float64]:
        """(max_order + 1, dim): p, p', ..., p^(max_order) at absolute time t (scalar)."""
        _check_order(max_order)
        idx, tau = _locate(self._starts, self._durations, np.asarray(float(t)))
        n = self.degree
        out = np.zeros((max_order + 1, self.dim))
        top = min(max_order, n)
        out[: top + 1] = _powers(tau, n) @ self._coeffs[idx, : top + 1]
        return out

    def jerk_cost(self) -> float:
        """Exact sum over segments of int ||p'''||^2 dt (eq. 16 smoothness term)."""
        return float(sum(s.jerk_cost() for s in self.segments))
