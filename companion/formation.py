"""Formation geometry and the formation-size transition d_r(t).

Follower i keeps the offset c_i d_r(t) from the leader reference p_r(t) (paper eq. 4, and
eq. 40 of Section 5), and its reference derivatives are p_r^(j) + c_i d_r^(j) (eq. 21). The
unit directions come from the angles of eq. (3) in space, or [cos theta_i, sin theta_i] in
the planar scenario of Section 5.

The planned size d_k of each replan becomes a smooth d_r(t) by one of two models:

- ``PolynomialSizeTransition``: a 9th-order polynomial from the current d_r and its first
  four derivatives to (d_k, 0, 0, 0, 0) (Section 3.2, "boundary derivative matching up to
  order 4"), so d_r stays C^4 across replans;
- ``FilterSizeTransition``: the first-order filter of Section 5 with time constant tau_d,
  d_r(t) = d_k + (d_r(t_k) - d_k) exp(-(t - t_k) / tau_d), continuous (C^0) across replans.

``continue_transition`` builds the next transition from the active one at replan time t.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from math import factorial

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.arrays import clamp, frozen_array
from companion.bezier import polynomial_derivative_matrices

POLY_DEGREE = 9  # 10 coefficients: five boundary conditions at each end
MAX_ORDER = 4  # d_r is matched up to its 4th derivative (snap), as p_r

# Peak of d/du of the rest-to-rest 9th-order blend 126u^5 - 420u^6 + 540u^7 - 315u^8 + 70u^9:
# 630 u^4 (1 - u)^4 at u = 1/2, i.e. 630 / 256.
REST_TO_REST_PEAK_RATE = 630.0 / 256.0
DEFAULT_MIN_DURATION_S = 0.5
# Candidate stretch factors tried by transition_duration when the start is not at rest.
_STRETCH = tuple(1.0 + 0.25 * i for i in range(13))  # 1.0 .. 4.0
_RATE_GRID = np.linspace(0.0, 1.0, 65)


def _require_positive(name: str, value: float) -> float:
    v = float(value)
    if not (np.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be finite and > 0, got {value!r}")
    return v


def _require_finite(name: str, value: float) -> float:
    v = float(value)
    if not np.isfinite(v):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return v


def _check_max_order(max_order: int) -> None:
    if isinstance(max_order, bool) or not isinstance(max_order, int | np.integer) or max_order < 0:
        raise ValueError(f"derivative order must be an integer >= 0, got {max_order!r}")


# --- geometry ---------------------------------------------------------------------------


def direction_3d(phi: float, theta: float) -> NDArray[np.float64]:
    """c(phi, theta) of eq. (3), angles in rad: [sin th cos ph, sin th sin ph, cos th].

    In NED, theta = 0 puts the follower straight below the leader (z down); theta = pi/2 is
    the horizontal ring, phi measured from north toward east.
    """
    return np.array(
        [np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)],
        dtype=np.float64,
    )


def direction_2d(theta: float) -> NDArray[np.float64]:
    """Planar direction of Section 5, theta in rad: [cos theta, sin theta] (north, east)."""
    return np.array([np.cos(theta), np.sin(theta)], dtype=np.float64)


def formation_directions(
    angles_deg: Sequence[float], dim: int, azimuth_deg: Sequence[float] | None = None
) -> NDArray[np.float64]:
    """Unit offsets c_i, (N, dim), one per follower.

    dim = 2: ``angles_deg`` are the theta_i of Section 5 and ``azimuth_deg`` must be None.
    dim = 3: ``angles_deg`` are the polar angles theta_i and ``azimuth_deg`` the phi_i of
    eq. (3), both required and of equal length.
    """
    angles = np.asarray(angles_deg, dtype=np.float64)
    if angles.ndim != 1 or angles.size == 0:
        raise ValueError(f"angles_deg must be a non-empty list, got {angles_deg!r}")
    if not np.all(np.isfinite(angles)):
        raise ValueError(f"angles_deg must be finite, got {angles_deg!r}")
    theta = np.deg2rad(angles)
    if dim == 2:
        if azimuth_deg is not None:
            raise ValueError("azimuth_deg is only used in 3-D (dim = 3)")
        return np.stack([np.cos(theta), np.sin(theta)], axis=1)
    if dim == 3:
        if azimuth_deg is None:
            raise ValueError("a 3-D formation needs azimuth_deg (phi_i of eq. 3)")
        az = np.asarray(azimuth_deg, dtype=np.float64)
        if az.shape != angles.shape or not np.all(np.isfinite(az)):
            raise ValueError(
                f"azimuth_deg must be {angles.size} finite values, got {azimuth_deg!r}"
            )
        return np.stack([direction_3d(p, t) for p, t in zip(np.deg2rad(az), theta, strict=True)])
    raise ValueError(f"dim must be 2 or 3, got {dim!r}")


def formation_reference(
    p_r_derivs: ArrayLike, d_r_derivs: ArrayLike, c: ArrayLike
) -> NDArray[np.float64]:
    """Eq. (4)/(21): p_{r,i}^(j) = p_r^(j) + c_i d_r^(j).

    p_r_derivs (J, dim), d_r_derivs (J,), c (N, dim) -> (N, J, dim).
    """
    p = np.asarray(p_r_derivs, dtype=np.float64)
    d = np.asarray(d_r_derivs, dtype=np.float64)
    c_arr = np.asarray(c, dtype=np.float64)
    if p.ndim != 2 or d.shape != (p.shape[0],) or c_arr.ndim != 2 or c_arr.shape[1] != p.shape[1]:
        raise ValueError(
            f"expected p_r_derivs (J, dim), d_r_derivs (J,), c (N, dim); "
            f"got {p.shape}, {d.shape}, {c_arr.shape}"
        )
    return p[None, :, :] + c_arr[:, None, :] * d[None, :, None]


# --- size transitions ------------------------------------------------------------------


def _end_matrix() -> NDArray[np.float64]:
    """(5, 5): rows j = 0..4, columns k = 5..9, value k!/(k-j)! = d^j u^k / du^j at u = 1."""
    m = np.array(
        [[factorial(k) / factorial(k - j) for k in range(5, 10)] for j in range(5)],
        dtype=np.float64,
    )
    m.setflags(write=False)
    return m


_END = _end_matrix()
# Same matrix for the first five coefficients (k = 0..4); zero where k < j.
_END_LOW = np.array(
    [[factorial(k) / factorial(k - j) if k >= j else 0.0 for k in range(5)] for j in range(5)]
)


@dataclass(frozen=True, slots=True, eq=False)
class PolynomialSizeTransition:
    """C^4 size transition (Section 3.2): d(t) = sum_k c_k u^k, u = (t - t_start) / duration.

    Before t_start it is evaluated at t_start (value and derivatives); after the end it is
    the end value with zero derivatives (those vanish at the end for ``from_boundary``
    curves, so d stays C^4 there). Coefficients are in normalised time so that the
    parameter vector s(t) is linear in the curve.
    """

    t_start: float  # s, shared clock
    duration: float  # s, > 0
    coefficients: NDArray[np.float64]  # (10,), m, c_0..c_9 in normalised time u
    _w: NDArray[np.float64] = field(init=False, repr=False)  # (10, 10, 10) derivative maps

    def __post_init__(self) -> None:
        object.__setattr__(self, "t_start", _require_finite("t_start", self.t_start))
        object.__setattr__(self, "duration", _require_positive("duration", self.duration))
        coeffs = frozen_array(self.coefficients, (POLY_DEGREE + 1,))
        if not np.all(np.isfinite(coeffs)):
            raise ValueError(f"coefficients must be finite, got {coeffs}")
        if not coeffs[0] > 0:
            raise ValueError(f"start size d(t_start) = c_0 must be > 0, got {coeffs[0]}")
        if not coeffs.sum() > 0:
            raise ValueError(f"end size d(t_end) = sum(c) must be > 0, got {coeffs.sum()}")
        object.__setattr__(self, "coefficients", coeffs)
        object.__setattr__(self, "_w", polynomial_derivative_matrices(POLY_DEGREE, POLY_DEGREE))

    @classmethod
    def from_boundary(
        cls, t_start: float, duration: float, start_derivs: ArrayLike, d_target: float
    ) -> PolynomialSizeTransition:
        """The 9th-order polynomial with d^(j)(t_start) = start_derivs[j] (j = 0..4, time
        derivatives, SI) and (d_target, 0, 0, 0, 0) at t_start + duration."""
        duration = _require_positive("duration", duration)
        d_target = _require_positive("d_target", d_target)
        start = np.asarray(start_derivs, dtype=np.float64)
        if start.shape != (MAX_ORDER + 1,) or not np.all(np.isfinite(start)):
            raise ValueError(f"start_derivs must be 5 finite values, got {start_derivs!r}")
        _require_positive("start size start_derivs[0]", start[0])
        j = np.arange(MAX_ORDER + 1)
        # d^j/du^j = duration^j d^j/dt^j, and the u^j coefficient is (d^j q/du^j)(0) / j!.
        low = start * duration**j / np.array([factorial(int(k)) for k in j], dtype=np.float64)
        target = np.zeros(MAX_ORDER + 1)
        target[0] = d_target
        high = np.linalg.solve(_END, target - _END_LOW @ low)
        return cls(t_start, duration, np.concatenate([low, high]))

    @classmethod
    def hold(
        cls, d: float, t_start: float = 0.0, duration: float = 1.0
    ) -> PolynomialSizeTransition:
        """Constant size d (a plan's first transition)."""
        return cls.from_boundary(t_start, duration, [_require_positive("d", d), 0, 0, 0, 0], d)

    @property
    def t_end(self) -> float:
        """End of the transition, s."""
        return self.t_start + self.duration

    @property
    def d_start(self) -> float:
        """Size at t_start, m."""
        return float(self.coefficients[0])

    @property
    def d_target(self) -> float:
        """Size at and after the end, m."""
        return float(self.coefficients.sum())

    def eval(self, t: ArrayLike, order: int = 0) -> NDArray[np.float64] | float:
        """d^(order)(t), vectorised over t (scalar in, float out)."""
        _check_max_order(order)
        t_arr = np.asarray(t, dtype=np.float64)
        out = np.zeros(t_arr.shape)
        if order <= POLY_DEGREE:
            u = clamp((t_arr - self.t_start) / self.duration, 0.0, 1.0)
            poly = self._w[order] @ self.coefficients  # power coefficients of q^(order)
            out = np.polynomial.polynomial.polyval(u, poly) / self.duration**order
            if order > 0:
                out = np.where(t_arr > self.t_end, 0.0, out)
        return float(out) if np.ndim(out) == 0 else out

    def derivatives(self, t: float, max_order: int = MAX_ORDER) -> NDArray[np.float64]:
        """(max_order + 1,): d, d', ..., d^(max_order) at t (as `eval`, all orders at once)."""
        _check_max_order(max_order)
        t = float(t)
        u = min(max((t - self.t_start) / self.duration, 0.0), 1.0)
        powers = u ** np.arange(POLY_DEGREE + 1)
        out = (self._w[: max_order + 1] @ self.coefficients) @ powers
        out /= self.duration ** np.arange(max_order + 1)
        if t > self.t_end:
            out[1:] = 0.0
        return out

    def continued(self, t: float, d_target: float, duration: float) -> PolynomialSizeTransition:
        """Next transition from this one's state at time t toward d_target: C^4 at t."""
        return PolynomialSizeTransition.from_boundary(
            t, duration, self.derivatives(t, MAX_ORDER), d_target
        )


@dataclass(frozen=True, slots=True, eq=False)
class FilterSizeTransition:
    """First-order filter of Section 5: d(t) = d_to + (d_from - d_to) exp(-(t - t_start) / tau).

    d_from (with zero derivatives) before t_start; derivatives jump at t_start (C^0 model).
    """

    t_start: float  # s, shared clock
    tau: float  # s, time constant tau_d, > 0
    d_from: float  # m, > 0
    d_to: float  # m, > 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "t_start", _require_finite("t_start", self.t_start))
        object.__setattr__(self, "tau", _require_positive("tau", self.tau))
        object.__setattr__(self, "d_from", _require_positive("d_from", self.d_from))
        object.__setattr__(self, "d_to", _require_positive("d_to", self.d_to))

    @classmethod
    def hold(cls, d: float, t_start: float = 0.0, tau: float = 0.6) -> FilterSizeTransition:
        """Constant size d (a plan's first transition)."""
        return cls(t_start, tau, d, d)

    @property
    def d_target(self) -> float:
        """Size the filter converges to, m."""
        return self.d_to

    def eval(self, t: ArrayLike, order: int = 0) -> NDArray[np.float64] | float:
        """d^(order)(t), vectorised over t (scalar in, float out)."""
        _check_max_order(order)
        t_arr = np.asarray(t, dtype=np.float64)
        # Elapsed time clipped at 0 keeps exp() <= 1 (no overflow) on the branch not taken.
        decay = np.exp(-np.maximum(t_arr - self.t_start, 0.0) / self.tau)
        after = t_arr >= self.t_start
        if order == 0:
            out = np.where(after, self.d_to + (self.d_from - self.d_to) * decay, self.d_from)
        else:
            gain = (self.d_from - self.d_to) * (-1.0 / self.tau) ** order
            out = np.where(after, gain * decay, 0.0)
        return float(out) if np.ndim(out) == 0 else out

    def derivatives(self, t: float, max_order: int = MAX_ORDER) -> NDArray[np.float64]:
        """(max_order + 1,): d, d', ..., d^(max_order) at t."""
        _check_max_order(max_order)
        return np.array([self.eval(float(t), r) for r in range(max_order + 1)])

    def continued(self, t: float, d_target: float) -> FilterSizeTransition:
        """Next filter from this one's value at time t toward d_target (same tau): C^0 at t."""
        return FilterSizeTransition(t, self.tau, float(self.eval(float(t))), d_target)


SizeTransition = PolynomialSizeTransition | FilterSizeTransition


def transition_duration(
    d_from: float,
    d_to: float,
    max_rate: float,
    *,
    min_duration: float = DEFAULT_MIN_DURATION_S,
    start_derivs: ArrayLike | None = None,
) -> float:
    """Polynomial transition duration (s) keeping |d'| <= max_rate (m/s) where possible.

    Rule: from rest, the 9th-order blend peaks at |d'| = (630/256) |d_to - d_from| / T
    (at mid-transition), so T = max(min_duration, 630/256 |d_to - d_from| / max_rate) is
    the shortest duration meeting the limit exactly. With ``start_derivs`` (the active
    transition's d, d', .., d'''' at the start, not at rest) the peak is measured on a
    65-point grid for T stretched by 1, 1.25, .., 4 times the rest rule; the first stretch
    meeting the limit is returned, or the one with the smallest peak if none does (e.g.
    when |d'| already exceeds the limit at the start).
    """
    d_from = _require_positive("d_from", d_from)
    d_to = _require_positive("d_to", d_to)
    max_rate = _require_positive("max_rate", max_rate)
    min_duration = _require_positive("min_duration", min_duration)
    base = max(min_duration, REST_TO_REST_PEAK_RATE * abs(d_to - d_from) / max_rate)
    if start_derivs is None:
        return base
    start = np.asarray(start_derivs, dtype=np.float64)
    if start.shape != (MAX_ORDER + 1,) or not np.all(np.isfinite(start)):
        raise ValueError(f"start_derivs must be 5 finite values, got {start_derivs!r}")
    start = start.copy()
    start[0] = d_from
    best, best_peak = base, np.inf
    for stretch in _STRETCH:
        duration = base * stretch
        curve = PolynomialSizeTransition.from_boundary(0.0, duration, start, d_to)
        peak = float(np.max(np.abs(curve.eval(_RATE_GRID * duration, 1))))
        if peak <= max_rate:
            return duration
        if peak < best_peak:
            best, best_peak = duration, peak
    return best


def continue_transition(
    active: SizeTransition,
    t: float,
    d_target: float,
    *,
    max_rate: float | None = None,
    duration: float | None = None,
    min_duration: float = DEFAULT_MIN_DURATION_S,
) -> SizeTransition:
    """Next transition toward d_target built at replan time t from the active one.

    Filter: same tau, starting from the active value (C^0). Polynomial: starts from the
    active d..d'''' at t (C^4); its duration is ``duration`` if given, else
    ``transition_duration(.., max_rate, start_derivs=..)``.
    """
    if isinstance(active, FilterSizeTransition):
        return active.continued(t, d_target)
    if isinstance(active, PolynomialSizeTransition):
        if duration is None:
            if max_rate is None:
                raise ValueError("a polynomial transition needs max_rate or duration")
            start = active.derivatives(t, MAX_ORDER)
            duration = transition_duration(
                float(start[0]), d_target, max_rate, min_duration=min_duration, start_derivs=start
            )
        return active.continued(t, d_target, duration)
    raise ValueError(f"unknown size transition {type(active).__name__}")
