"""The leader's parameter vector s(t) and the reference maps P^(j)(s, t), D^(j)(s, t).

Section 3.3: the leader publishes s(t) in R^{n_s} holding the active Bezier control points,
their timing and the formation-size transition; any agent rebuilds p_r^(j)(t) and d_r^(j)(t),
j = 0..4, from it. The followers run consensus on s coordinate by coordinate (eq. 17-18), so
the layout is fixed for a configuration (DESIGN.md section 3):

    [k, t0, T_1..T_M, P (M, n+1, dim) in C order, size model]
    size model  filter:     t_start, tau, d_from, d_to
                polynomial: t_start, duration, c_0..c_9

``reference_derivatives`` evaluates ANY vector of the layout (a consensus estimate is a
convex combination of plans, not a plan): durations, tau and the polynomial duration are
clipped below, and t is clamped to the plan's span, so the map is Lipschitz in s on the
bounded sets the planner produces (Lemma 6). Past the end of the plan p_r holds the end
point with zero derivatives; before t0 it is evaluated at t0.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.arrays import frozen_array
from companion.bezier import (
    BezierSegment,
    BezierTrajectory,
    polynomial_derivative_matrices,
    power_basis_matrices,
)
from companion.errors import CompanionError
from companion.formation import (
    POLY_DEGREE,
    FilterSizeTransition,
    PolynomialSizeTransition,
    SizeTransition,
)

# Lower clips of the timing coordinates on the evaluation path (Lemma 6 needs durations
# bounded away from zero; an estimate mid-consensus may hold anything).
MIN_SEGMENT_S = 0.05
MIN_TAU_S = 0.05
MIN_TRANSITION_S = 0.05

SizeModel = Literal["filter", "polynomial"]
FILTER_FIELDS = ("t_start", "tau", "d_from", "d_to")
POLYNOMIAL_FIELDS = ("t_start", "duration", *(f"c{k}" for k in range(POLY_DEGREE + 1)))

REPLAN_INDEX = 0  # s[0]: replan index k
T0_INDEX = 1  # s[1]: absolute plan start t0 on the shared clock


class ParamsError(CompanionError, ValueError):
    """A parameter vector does not fit its layout or holds an invalid value."""


@dataclass(frozen=True, slots=True)
class Layout:
    """The fixed s(t) layout for M segments of degree n in dim coordinates."""

    segments: int  # M
    degree: int  # n
    dim: int  # 2 (planar) or 3
    size_model: SizeModel

    def __post_init__(self) -> None:
        for name in ("segments", "degree", "dim"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
                raise ValueError(f"layout {name} must be an integer >= 1, got {value!r}")
            object.__setattr__(self, name, int(value))
        if self.size_model not in ("filter", "polynomial"):
            raise ValueError(
                f"size_model must be 'filter' or 'polynomial', got {self.size_model!r}"
            )

    @property
    def control_points_shape(self) -> tuple[int, int, int]:
        """(M, n + 1, dim)."""
        return (self.segments, self.degree + 1, self.dim)

    @property
    def size_fields(self) -> tuple[str, ...]:
        """Names of the size-model coordinates, in vector order."""
        return FILTER_FIELDS if self.size_model == "filter" else POLYNOMIAL_FIELDS

    @property
    def durations(self) -> slice:
        """Segment durations T_1..T_M."""
        return slice(2, 2 + self.segments)

    @property
    def control_points(self) -> slice:
        """Control points, C order of (M, n + 1, dim)."""
        start = self.durations.stop
        return slice(start, start + self.segments * (self.degree + 1) * self.dim)

    @property
    def size_params(self) -> slice:
        """Size-model parameters (``size_fields``)."""
        start = self.control_points.stop
        return slice(start, start + len(self.size_fields))

    @property
    def size(self) -> int:
        """n_s, the vector length."""
        return self.size_params.stop

    def control_point_index(self, m: int, j: int, axis: int) -> int:
        """Index of coordinate ``axis`` of control point P_{m,j}."""
        if not (0 <= m < self.segments and 0 <= j <= self.degree and 0 <= axis < self.dim):
            raise IndexError(f"no control point ({m}, {j}, {axis}) in {self}")
        return self.control_points.start + (m * (self.degree + 1) + j) * self.dim + axis

    def size_index(self, name: str) -> int:
        """Index of a size-model coordinate by name (e.g. 'tau', 'c3')."""
        try:
            return self.size_params.start + self.size_fields.index(name)
        except ValueError:
            raise KeyError(f"{self.size_model} size model has no field {name!r}") from None

    def coordinate_name(self, i: int) -> str:
        """Human name of s[i], for error messages and logs."""
        if not 0 <= i < self.size:
            raise IndexError(f"index {i} outside a layout of size {self.size}")
        if i == REPLAN_INDEX:
            return "replan"
        if i == T0_INDEX:
            return "t0"
        if i < self.durations.stop:
            return f"durations[{i - self.durations.start}]"
        if i < self.control_points.stop:
            m, j, axis = np.unravel_index(i - self.control_points.start, self.control_points_shape)
            return f"control_points[{m},{j},{axis}]"
        return f"size.{self.size_fields[i - self.size_params.start]}"


def _size_vector(size: SizeTransition) -> NDArray[np.float64]:
    if isinstance(size, FilterSizeTransition):
        return np.array([size.t_start, size.tau, size.d_from, size.d_to])
    return np.concatenate([[size.t_start, size.duration], size.coefficients])


@dataclass(frozen=True, slots=True, eq=False)  # eq=False: arrays have no truth value
class PlanParams:
    """s(t), published by the leader (paper Section 3.3): one replan's Bezier segments,
    their timing and the formation-size transition."""

    replan: int  # replan index k, >= 0
    t0: float  # s, plan start on the shared clock
    durations: NDArray[np.float64]  # (M,), s, each > 0
    control_points: NDArray[np.float64]  # (M, n + 1, dim), m, NED
    size: SizeTransition  # d_r(t)

    def __post_init__(self) -> None:
        if isinstance(self.replan, bool) or not isinstance(self.replan, int | np.integer):
            raise ValueError(f"replan must be an integer, got {self.replan!r}")
        if self.replan < 0:
            raise ValueError(f"replan must be >= 0, got {self.replan}")
        object.__setattr__(self, "replan", int(self.replan))
        t0 = float(self.t0)
        if not np.isfinite(t0):
            raise ValueError(f"t0 must be finite, got {self.t0!r}")
        object.__setattr__(self, "t0", t0)
        durations = frozen_array(self.durations, (None,))
        if durations.size < 1:
            raise ValueError("durations must hold at least one segment")
        if not np.all(np.isfinite(durations) & (durations > 0)):
            raise ValueError(f"durations must be finite and > 0, got {durations}")
        object.__setattr__(self, "durations", durations)
        cp = frozen_array(self.control_points, (durations.size, None, None))
        if cp.shape[1] < 2 or cp.shape[2] < 1:
            raise ValueError(f"control_points must have shape (M, n + 1 >= 2, dim), got {cp.shape}")
        if not np.all(np.isfinite(cp)):
            raise ValueError("control_points must be finite")
        object.__setattr__(self, "control_points", cp)
        if not isinstance(self.size, FilterSizeTransition | PolynomialSizeTransition):
            raise ValueError(f"size must be a size transition, got {type(self.size).__name__}")

    @property
    def layout(self) -> Layout:
        """The vector layout this plan fits."""
        m, n1, dim = self.control_points.shape
        model: SizeModel = "filter" if isinstance(self.size, FilterSizeTransition) else "polynomial"
        return Layout(segments=m, degree=n1 - 1, dim=dim, size_model=model)

    @property
    def t_end(self) -> float:
        """End of the plan's span, s."""
        return self.t0 + float(self.durations.sum())

    def to_vector(self) -> NDArray[np.float64]:
        """s, shape (n_s,), in the one fixed layout."""
        return np.concatenate(
            [
                [float(self.replan), self.t0],
                self.durations,
                self.control_points.ravel(),
                _size_vector(self.size),
            ]
        )

    @classmethod
    def from_vector(cls, s: ArrayLike, layout: Layout) -> PlanParams:
        """Inverse of ``to_vector``; raises ParamsError naming the offending coordinate."""
        v = np.asarray(s, dtype=np.float64)
        if v.shape != (layout.size,):
            raise ParamsError(
                f"expected a vector of shape ({layout.size},) for {layout}, got {v.shape}"
            )
        bad = np.flatnonzero(~np.isfinite(v))
        if bad.size:
            i = int(bad[0])
            raise ParamsError(f"s[{i}] ({layout.coordinate_name(i)}) is not finite: {v[i]}")
        k = v[REPLAN_INDEX]
        if not (k >= 0 and k == np.round(k) and k < 2.0**53):
            raise ParamsError(f"s[0] (replan) must be a non-negative integer, got {k}")
        durations = v[layout.durations]
        if np.any(durations <= 0):
            i = layout.durations.start + int(np.argmax(durations <= 0))
            raise ParamsError(f"s[{i}] ({layout.coordinate_name(i)}) must be > 0, got {v[i]}")
        sp = v[layout.size_params]
        try:
            if layout.size_model == "filter":
                size: SizeTransition = FilterSizeTransition(*(float(x) for x in sp))
            else:
                size = PolynomialSizeTransition(float(sp[0]), float(sp[1]), sp[2:])
        except ValueError as exc:
            raise ParamsError(f"size parameters {tuple(sp)}: {exc}") from exc
        return cls(
            replan=int(k),
            t0=float(v[T0_INDEX]),
            durations=durations,
            control_points=v[layout.control_points].reshape(layout.control_points_shape),
            size=size,
        )

    def trajectory(self) -> BezierTrajectory:
        """p_r(t) of this replan as a trajectory on the shared clock."""
        segments = tuple(
            BezierSegment(cp, float(T))
            for cp, T in zip(self.control_points, self.durations, strict=True)
        )
        return BezierTrajectory(segments, self.t0)


# --- the hot path: P^(j)(s, t), D^(j)(s, t) -------------------------------------------


def _check_inputs(s: NDArray[np.float64], layout: Layout, t: float, max_order: int) -> float:
    if s.shape[-1:] != (layout.size,):
        raise ParamsError(f"expected vectors of length {layout.size} for {layout}, got {s.shape}")
    if isinstance(max_order, bool) or not isinstance(max_order, int) or max_order < 0:
        raise ValueError(f"max_order must be an integer >= 0, got {max_order!r}")
    t = float(t)
    if not np.isfinite(t):
        raise ValueError(f"t must be finite, got {t}")
    return t


@lru_cache(maxsize=32)
def _flat_bezier_basis(n: int, max_order: int) -> NDArray[np.float64]:
    """(n + 1, R (n + 1)): [p, r (n + 1) + j] = B[r, p, j] of ``power_basis_matrices``."""
    w = np.ascontiguousarray(power_basis_matrices(n, max_order).transpose(1, 0, 2))
    w = w.reshape(n + 1, -1)
    w.setflags(write=False)
    return w


@lru_cache(maxsize=32)
def _flat_poly_derivatives(max_order: int) -> NDArray[np.float64]:
    """(10, R 10): [c, r 10 + p] = W[r, p, c], coefficients -> power coefficients of d^r/du^r."""
    w = polynomial_derivative_matrices(POLY_DEGREE, max_order).transpose(2, 0, 1)
    w = np.ascontiguousarray(w).reshape(POLY_DEGREE + 1, -1)
    w.setflags(write=False)
    return w


def _time_scales(durations: NDArray[np.float64], max_order: int) -> NDArray[np.float64]:
    """(..., max_order + 1): durations ** -r."""
    return durations[..., None] ** -np.arange(max_order + 1, dtype=np.float64)


def reference_derivatives(
    s: ArrayLike, layout: Layout, t: float, max_order: int = 4
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """p_r^(j)(t), (max_order + 1, dim), and d_r^(j)(t), (max_order + 1,), from any vector s."""
    v = np.asarray(s, dtype=np.float64)
    t = _check_inputs(v, layout, t, max_order)
    if v.ndim != 1:
        raise ParamsError(f"s must have shape ({layout.size},), got {v.shape}")
    n = layout.degree
    durations = np.maximum(v[layout.durations], MIN_SEGMENT_S)
    ends = v[T0_INDEX] + np.cumsum(durations)
    t_end = float(ends[-1])
    tc = min(max(t, float(v[T0_INDEX])), t_end)
    m = min(int(np.searchsorted(ends, tc, side="right")), layout.segments - 1)
    tau = min(max((tc - (ends[m] - durations[m])) / durations[m], 0.0), 1.0)
    cp = v[layout.control_points].reshape(layout.control_points_shape)[m]
    basis = (tau ** np.arange(n + 1)) @ power_basis_matrices(n, max_order)  # (R, n + 1)
    p = (_time_scales(durations[m], max_order)[:, None] * basis) @ cp
    if t > t_end:
        p[1:] = 0.0  # holding the end point
    return p, _size_derivatives(v[None, layout.size_params], layout, t, max_order)[0]


def reference_derivatives_many(
    S: ArrayLike, layout: Layout, t: float, max_order: int = 4
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Vectorised ``reference_derivatives`` over K vectors S (K, n_s), one time t.

    Returns (K, max_order + 1, dim) and (K, max_order + 1). About 65 us (filter) and 75 us
    (polynomial) for K = 100, M = 3, n = 5, dim = 2 on one core of the development machine
    (tests/unit/test_params.py prints the figure).
    """
    V = np.asarray(S, dtype=np.float64)
    t = _check_inputs(V, layout, t, max_order)
    if V.ndim != 2:
        raise ParamsError(f"S must have shape (K, {layout.size}), got {V.shape}")
    k = V.shape[0]
    n, M = layout.degree, layout.segments
    rows = np.arange(k)
    durations = np.maximum(V[:, layout.durations], MIN_SEGMENT_S)  # (K, M)
    t0 = V[:, T0_INDEX]
    ends = t0[:, None] + np.cumsum(durations, axis=1)  # (K, M)
    t_end = ends[:, -1]
    tc = np.minimum(np.maximum(t, t0), t_end)
    # Segment index: how many of the first M - 1 ends lie at or before tc (later segment wins).
    m = np.sum(ends[:, : M - 1] <= tc[:, None], axis=1)
    dur = durations[rows, m]
    tau = np.minimum(np.maximum((tc - (ends[rows, m] - dur)) / dur, 0.0), 1.0)
    cp = V[:, layout.control_points].reshape(k, *layout.control_points_shape)[rows, m]
    # Row k of basis @ P_k: the tau-power-basis derivatives of order r, one batched dot.
    basis = (tau[:, None] ** np.arange(n + 1)) @ _flat_bezier_basis(n, max_order)
    p = basis.reshape(k, max_order + 1, n + 1) @ cp  # (K, R, dim), d^r/dtau^r
    p *= _time_scales(dur, max_order)[:, :, None]
    p[t > t_end, 1:] = 0.0  # holding the end point
    return p, _size_derivatives(V[:, layout.size_params], layout, t, max_order)


def _size_derivatives(
    sp: NDArray[np.float64], layout: Layout, t: float, max_order: int
) -> NDArray[np.float64]:
    """d_r^(j)(t), (K, max_order + 1), from size parameters sp (K, n_size)."""
    t_start = sp[:, 0]
    if layout.size_model == "filter":
        tau = np.maximum(sp[:, 1], MIN_TAU_S)
        d_from, d_to = sp[:, 2], sp[:, 3]
        # Elapsed time clipped at 0 keeps exp() <= 1 on the branch not taken.
        decay = np.exp(-np.maximum(t - t_start, 0.0) / tau)
        # (-1/tau)^r as a sign times a positive power: pow() of a negative base is ~10x slower.
        gains = ((d_from - d_to)[:, None] * (-1.0) ** np.arange(max_order + 1)) * _time_scales(
            tau, max_order
        )
        d = gains * decay[:, None]
        d[:, 0] += d_to
        before = t < t_start
        d[before, 0] = d_from[before]
        d[before, 1:] = 0.0
        return d
    duration = np.maximum(sp[:, 1], MIN_TRANSITION_S)
    u = np.minimum(np.maximum((t - t_start) / duration, 0.0), 1.0)
    powers = u[:, None] ** np.arange(POLY_DEGREE + 1, dtype=np.float64)  # (K, 10)
    # Power coefficients of every derivative order, then one batched dot with u^p.
    derived = (sp[:, 2:] @ _flat_poly_derivatives(max_order)).reshape(
        -1, max_order + 1, POLY_DEGREE + 1
    )
    d = (derived @ powers[:, :, None])[:, :, 0] * _time_scales(duration, max_order)
    d[t > t_start + duration, 1:] = 0.0  # at the target, at rest
    return d
