"""Reference reconstruction from a consensus estimate (paper eq. 21, Lemma 6), in both modes.

A follower turns its estimate s_hat_i into the leader reference p_hat_r^(j)(t), the size
d_hat_r^(j)(t), j = 0..4, and its own reference

    p_hat_r,i^(j)(t) = p_hat_r^(j)(t) + c_i d_hat_r^(j)(t).                            (21)

The estimate's meaning depends on the estimation mode (`companion.estimator`):

- ``params`` (Section 3.3): s_hat_i has the layout of `companion.params.Layout`; P^(j), D^(j)
  are the analytic Bezier / size-model maps of `companion.params.reference_derivatives_many`.
- ``point`` (Section 5): s_hat_i = [p_r, p_r', p_r'' (dim each), d_r, d_r', d_r''], the
  leader's reference point and its first two derivatives, sampled when the leader publishes. The
  reconstruction reads them back; the 3rd and 4th derivatives are zero (not carried: the velocity
  trackers need none, the SE(3) tracker feeds forward the acceleration and uses zero jerk/snap).

`propagate_point` / `point_propagator` move a point vector tau seconds ahead with its second
derivative held (the point-mode predictor of `companion.estimator`).

The leader side is here too: `leader_signal` is what the leader publishes in each mode, and
`shift_position` moves the position part of a signal (the initial estimator perturbation of
Section 5: translating every control point translates the curve by the same offset).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.params import Layout, reference_derivatives, reference_derivatives_many

__all__ = [
    "EstimationMode",
    "follower_references",
    "leader_signal",
    "point_size",
    "point_vector",
    "point_propagator",
    "propagate_point",
    "reconstruct",
    "reference_from_point",
    "shift_position",
    "signal_size",
]

EstimationMode = Literal["point", "params"]
MAX_ORDER = 4  # p_r and d_r are C^4 (Section 3.2); orders 0..4 are reconstructed
POINT_ORDERS = 3  # point mode carries orders 0, 1, 2


def _check_mode(mode: str) -> None:
    if mode not in ("point", "params"):
        raise ValueError(f"estimation mode: expected 'point' or 'params', got {mode!r}")


def point_size(dim: int) -> int:
    """Length of the point-mode vector: 3 dim + 3."""
    return POINT_ORDERS * dim + POINT_ORDERS


def signal_size(mode: EstimationMode, layout: Layout) -> int:
    """Length n of the consensus vector in ``mode``."""
    _check_mode(mode)
    return layout.size if mode == "params" else point_size(layout.dim)


def point_vector(p_derivs: ArrayLike, d_derivs: ArrayLike) -> NDArray[np.float64]:
    """[p, p', p'', d, d', d''] from derivatives (..., R >= 3, dim) and (..., R >= 3)."""
    p = np.asarray(p_derivs, dtype=np.float64)
    d = np.asarray(d_derivs, dtype=np.float64)
    if p.ndim < 2 or p.shape[-2] < POINT_ORDERS or d.shape[-1] < POINT_ORDERS:
        raise ValueError(
            f"expected p derivatives (..., >= 3, dim) and d derivatives (..., >= 3), got "
            f"{p.shape} and {d.shape}"
        )
    lead = p.shape[:-2]
    flat = p[..., :POINT_ORDERS, :].reshape(*lead, -1)
    return np.concatenate([flat, d[..., :POINT_ORDERS]], axis=-1)


def reference_from_point(v: ArrayLike, dim: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Inverse of `point_vector`: (..., 3 dim + 3) -> p^(0..4) (..., 5, dim), d^(0..4) (..., 5).

    Orders 3 and 4 are zero (the point vector does not carry them)."""
    x = np.asarray(v, dtype=np.float64)
    if x.shape[-1:] != (point_size(dim),):
        raise ValueError(f"expected point vectors of length {point_size(dim)}, got {x.shape}")
    lead = x.shape[:-1]
    p = np.zeros((*lead, MAX_ORDER + 1, dim))
    p[..., :POINT_ORDERS, :] = x[..., : POINT_ORDERS * dim].reshape(*lead, POINT_ORDERS, dim)
    d = np.zeros((*lead, MAX_ORDER + 1))
    d[..., :POINT_ORDERS] = x[..., POINT_ORDERS * dim :]
    return p, d


def propagate_point(v: ArrayLike, tau: ArrayLike, dim: int) -> NDArray[np.float64]:
    """Advance point vectors (..., 3 dim + 3) by tau seconds (scalar or (...)) with the second
    derivative held: p + p' tau + p'' tau^2 / 2, p' + p'' tau, p'' (and the same for d).

    The predictor of the ``point`` mode (``estimator.predict``): a value that is tau old is
    moved to the present before it enters kappa."""
    x = np.array(v, dtype=np.float64, copy=True)
    if x.shape[-1:] != (point_size(dim),):
        raise ValueError(f"expected point vectors of length {point_size(dim)}, got {x.shape}")
    t = np.asarray(tau, dtype=np.float64)[..., None]
    lead = x.shape[:-1]
    p = x[..., : POINT_ORDERS * dim].reshape(*lead, POINT_ORDERS, dim)
    d = x[..., POINT_ORDERS * dim :]
    p0 = p[..., 0, :] + t * p[..., 1, :] + 0.5 * t * t * p[..., 2, :]
    p1 = p[..., 1, :] + t * p[..., 2, :]
    tt = t[..., 0]
    d0 = d[..., 0] + tt * d[..., 1] + 0.5 * tt * tt * d[..., 2]
    d1 = d[..., 1] + tt * d[..., 2]
    x[..., :dim] = p0
    x[..., dim : 2 * dim] = p1
    x[..., POINT_ORDERS * dim] = d0
    x[..., POINT_ORDERS * dim + 1] = d1
    return x


def point_propagator(tau: float, dim: int) -> NDArray[np.float64]:
    """The matrix of `propagate_point` for one tau: ``propagate_point(v, tau, dim) == v @ M.T``
    (the map is linear), (3 dim + 3, 3 dim + 3)."""
    n = point_size(dim)
    return propagate_point(np.eye(n), tau, dim).T


def leader_signal(
    mode: EstimationMode, s: ArrayLike, layout: Layout, t: float
) -> NDArray[np.float64]:
    """What the leader publishes at time t: s itself (params) or its reference point (point)."""
    _check_mode(mode)
    v = np.asarray(s, dtype=np.float64)
    if mode == "params":
        if v.shape != (layout.size,):
            raise ValueError(f"expected s of length {layout.size}, got {v.shape}")
        return v.copy()
    p, d = reference_derivatives(v, layout, t, max_order=POINT_ORDERS - 1)
    return point_vector(p, d)


def shift_position(
    mode: EstimationMode, v: ArrayLike, layout: Layout, offset: ArrayLike
) -> NDArray[np.float64]:
    """Translate the position part of signals v (..., n) by offset (..., dim).

    params: every control point moves, so the whole curve p_r(t) moves by the offset;
    point: p_r moves. Derivatives and the size are unchanged."""
    _check_mode(mode)
    x = np.array(v, dtype=np.float64, copy=True)
    off = np.asarray(offset, dtype=np.float64)
    dim = layout.dim
    if off.shape[-1:] != (dim,):
        raise ValueError(f"offset: expected shape (..., {dim}), got {off.shape}")
    if mode == "point":
        x[..., :dim] += off
        return x
    sl = layout.control_points
    lead = x.shape[:-1]
    cps = x[..., sl].reshape(*lead, -1, dim)
    cps += off[..., None, :]
    x[..., sl] = cps.reshape(*lead, -1)
    return x


def follower_references(
    p_derivs: ArrayLike, d_derivs: ArrayLike, directions: ArrayLike
) -> NDArray[np.float64]:
    """Eq. (21): p_r,i^(j) = p_r^(j) + c_i d_r^(j). (N, R, dim), (N, R), (N, dim) -> (N, R, dim).

    Also the ideal reference (4) when given the leader's true p_r, d_r broadcast to (N, ...)."""
    p = np.asarray(p_derivs, dtype=np.float64)
    d = np.asarray(d_derivs, dtype=np.float64)
    c = np.asarray(directions, dtype=np.float64)
    return p + d[..., :, None] * c[..., None, :]


def reconstruct(
    mode: EstimationMode,
    estimates: ArrayLike,
    t: float,
    layout: Layout,
    directions: ArrayLike,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """All followers' reconstructions at time t from their estimates (N, n).

    Returns p_hat_r^(0..4) (N, 5, dim), d_hat_r^(0..4) (N, 5) and p_hat_r,i^(0..4) (N, 5, dim).
    ``directions`` (N, dim) are the followers' c_i."""
    _check_mode(mode)
    x = np.atleast_2d(np.asarray(estimates, dtype=np.float64))
    if mode == "params":
        p, d = reference_derivatives_many(x, layout, t, MAX_ORDER)
    else:
        p, d = reference_from_point(x, layout.dim)
    return p, d, follower_references(p, d, directions)
