"""Delayed nonlinear consensus estimator over directed switching graphs (paper eq. 17-18, 6).

Each follower i holds an estimate s_hat_i of the leader's signal and runs, coordinate by
coordinate,

    d/dt s_hat_i = phi(s_hat_i - kappa_i),                                            (17)
    kappa_i = sum_j a_bar_ij s_hat_j(t - d_ij) + mu_bar_i s(t - d_i0),                (18)

with phi(r) = -k tanh(r / eps) (Section 5) or phi(r) = -k r (Remark 3), and the weights of (6).

What the vector is depends on the estimation mode (`companion.reference` builds and reads it):
``params`` runs consensus on the whole plan vector s of `companion.params.Layout` (Section 3.3;
the replan index and t0 are coordinates like any other), ``point`` on the leader's reference point
[p_r, v_r, a_r, d_r, d_r', d_r''] (Section 5 runs consensus on p_r and d_r; carrying the first two
derivatives lets the trackers feed forward velocity and acceleration).

Integration (`step`) is exact for kappa held over the step, so it never overshoots kappa for any
dt: linear, r(t) = r0 e^{-k t}; tanh, sinh(r/eps) decays as e^{-k t / eps}, i.e.
r(t) = eps asinh(sinh(r0 / eps) e^{-k t / eps}), evaluated in logs when sinh would overflow.

Point-mode predictor (``estimator.predict``, default on): a value that is tau old enters kappa
moved to the present with the derivatives it carries (`companion.reference.propagate_point`), and
the own estimate is moved by dt before the step: (18) with delay-compensated values and (17) with
the carried derivative as a drift, the "internal model" the paper says asymptotic tracking of a
time-varying leader needs (Section 3.3, before Theorem 1). With the literal (17)-(18) a chain of
followers tracking a moving p_r lags by about eps atanh(|v| / k) + |v| d per hop, and around the
directed cycle of the paper's mode 3 this compounds to ~0.5-0.7 m at the scenario's 0.6 m/s; with
the predictor the lag is that of the acceleration changes only (~0.05 m). ``predict = false``
gives the literal equations. In ``params`` mode s is piecewise constant and there is nothing to
predict. A companion applies it to each held message before calling `consensus_target`.

kappa is undefined for a follower that hears no neighbour and no leader (all weights zero): the
estimate is then held (kappa := s_hat_i, so the step leaves it unchanged), which is the natural
continuation of (17) when the sum in (18) is empty and is what a vehicle cut off from the
network can do.

Everything here is pure and vectorised over a leading axis of followers; a companion process
calls the same functions with a single row.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.topology import normalized_weights

if TYPE_CHECKING:
    from companion.config import EstimatorConfig

__all__ = [
    "EstimatorGains",
    "consensus_target",
    "consensus_target_from_history",
    "phi",
    "step",
]

# |r / eps| above this: sinh(x) = e^x / 2 to double precision (e^{-2x} < 1e-26), so work in logs.
_LOG_BRANCH = 30.0
_LN2 = math.log(2.0)
# |r / eps| below this: sinh cannot overflow (it does past ~710), so the direct formula is safe.
_SINH_SAFE = 700.0


@dataclass(frozen=True, slots=True)
class EstimatorGains:
    """phi of eq. (17): ``tanh`` -> -gain tanh(r / epsilon), ``linear`` -> -gain r."""

    phi: Literal["tanh", "linear"] = "tanh"
    gain: float = 3.0  # k_phi, 1/s for linear, units/s for tanh
    epsilon: float = 0.18  # units of the coordinate (tanh only)

    def __post_init__(self) -> None:
        if self.phi not in ("tanh", "linear"):
            raise ValueError(f"phi: expected 'tanh' or 'linear', got {self.phi!r}")
        if not (math.isfinite(self.gain) and self.gain > 0):
            raise ValueError(f"gain: expected a finite value > 0, got {self.gain}")
        if not (math.isfinite(self.epsilon) and self.epsilon > 0):
            raise ValueError(f"epsilon: expected a finite value > 0, got {self.epsilon}")

    @classmethod
    def from_config(cls, est: EstimatorConfig) -> EstimatorGains:
        return cls(est.phi, est.gain, est.epsilon)

    def sector_gain(self, radius: float) -> float:
        """The k of Assumption 4 (r phi(r) <= -k r^2) on |r| <= radius: the slope of the chord.

        tanh has no global sector constant (phi(r)/r -> 0), only one on a bounded domain."""
        if self.phi == "linear":
            return self.gain
        if radius <= 0:
            return self.gain / self.epsilon
        return self.gain * math.tanh(radius / self.epsilon) / radius


def phi(r: ArrayLike, gains: EstimatorGains) -> NDArray[np.float64]:
    """The nonlinearity of eq. (17), element-wise."""
    x = np.asarray(r, dtype=np.float64)
    if gains.phi == "linear":
        return -gains.gain * x
    return -gains.gain * np.tanh(x / gains.epsilon)


def _decay_tanh(u0: NDArray[np.float64], a: float) -> NDArray[np.float64]:
    """Exact flow of du/dt = -(k/eps) tanh(u) over a time with a = k dt / eps: sinh(u) e^{-a}."""
    mag = np.abs(u0)
    # log sinh|u0| = |u0| - ln 2 on the large branch; the clip keeps the unused branch finite.
    small = np.minimum(mag, _LOG_BRANCH)
    log_y = np.where(mag > _LOG_BRANCH, mag - _LN2, np.log(np.sinh(np.maximum(small, 1e-300))))
    log_y = log_y - a
    big = log_y > _LOG_BRANCH
    out = np.where(big, log_y + _LN2, np.arcsinh(np.exp(np.minimum(log_y, _LOG_BRANCH))))
    return np.copysign(np.where(mag == 0.0, 0.0, out), u0)


def step(
    estimates: ArrayLike,
    kappa: ArrayLike,
    dt: float,
    gains: EstimatorGains,
) -> NDArray[np.float64]:
    """Advance eq. (17) by ``dt`` with kappa held: exact, so never past kappa. (..., n) -> (..., n).

    ``estimates`` and ``kappa`` have the same shape, e.g. (N, n) for N followers.
    """
    x = np.asarray(estimates, dtype=np.float64)
    k = np.asarray(kappa, dtype=np.float64)
    if x.shape != k.shape:
        raise ValueError(f"kappa: expected shape {x.shape}, got {k.shape}")
    if not dt >= 0:
        raise ValueError(f"dt: expected >= 0, got {dt}")
    r = np.subtract(x, k)
    if gains.phi == "linear":
        r *= math.exp(-gains.gain * dt)
        r += k
        return r
    eps = gains.epsilon
    r *= 1.0 / eps
    a = gains.gain * dt / eps
    if r.size and max(float(r.max()), -float(r.min())) <= _SINH_SAFE:
        # Fast path, in place (the 100-follower step budget is tens of microseconds).
        np.sinh(r, out=r)
        r *= math.exp(-a)
        np.arcsinh(r, out=r)
    else:
        r = _decay_tanh(r, a)
    r *= eps
    r += k
    return r


def consensus_target(
    own: ArrayLike,
    mask: ArrayLike,
    values: ArrayLike,
    weights: ArrayLike | None = None,
) -> NDArray[np.float64]:
    """kappa of eq. (18) from the latest delayed values each receiver holds.

    ``own`` (..., n): the receiver's current estimate; ``mask`` (..., N+1) bool: entry 0 = a fresh
    leader value is held (mu_i), entry j = follower j is an active, fresh neighbour (j in N_i);
    ``values`` (..., N+1, n): the delayed values, row 0 = leader's s(t - d_i0), row j =
    s_hat_j(t - d_ij) (rows with mask False are ignored, any finite or not); ``weights``
    (..., N+1) optional a_ij. Returns (..., n); rows with no information return ``own`` (hold).
    One follower: own (n,), mask (N+1,), values (N+1, n).
    """
    x = np.asarray(own, dtype=np.float64)
    m = np.asarray(mask, dtype=bool)
    v = np.asarray(values, dtype=np.float64)
    if v.shape != m.shape + x.shape[-1:] or m.shape[:-1] != x.shape[:-1]:
        raise ValueError(
            f"shapes: own {x.shape}, mask {m.shape}, values {v.shape} do not match "
            "(own (..., n), mask (..., N+1), values (..., N+1, n))"
        )
    w = normalized_weights(m, weights)
    # Masked rows may hold garbage (NaN, stale data): zero them before the weighted sum.
    v = np.where(m[..., None], v, 0.0)
    kappa = np.einsum("...j,...jn->...n", w, v)
    empty = ~m.any(axis=-1)
    return np.where(empty[..., None], x, kappa)


def consensus_target_from_history(
    own: NDArray[np.float64],
    ages: NDArray[np.int64],
    history: NDArray[np.float64],
    weights: NDArray[np.float64] | None = None,
) -> NDArray[np.float64]:
    """kappa of eq. (18) for all followers at once, from a short history of published values.

    ``own`` (N, n); ``ages`` (N, N+1) int: for receiver i and sender j (0 = leader), how many
    steps old the value i holds from j is, or -1 (or any value >= len(history)) when i holds no
    fresh value from j; ``history`` (D+1, N+1, n): ``history[d, j]`` = what sender j published d
    steps ago. ``weights`` (N, N+1) optional a_ij >= 0. Same result as `consensus_target` with
    values[i, j] = history[ages[i, j], j], computed sparsely over the fresh links only (the cost
    follows the number of edges, not N^2 n).
    """
    depth = history.shape[0]
    fresh = (ages >= 0) & (ages < depth)
    rows, cols = np.nonzero(fresh)  # row-major: each receiver's links are contiguous
    kappa = np.array(own, dtype=np.float64, copy=True)  # receivers with no link hold
    if rows.size == 0:
        return kappa
    vals = history[ages[rows, cols], cols]  # (links, n)
    first = np.flatnonzero(np.concatenate([[True], rows[1:] != rows[:-1]]))
    if weights is None:
        sums = np.add.reduceat(vals, first, axis=0)
        count = np.diff(np.append(first, rows.size)).astype(np.float64)
    else:
        w = np.asarray(weights, dtype=np.float64)[rows, cols]
        sums = np.add.reduceat(vals * w[:, None], first, axis=0)
        count = np.add.reduceat(w, first)
    got = count > 0  # all-zero weights: nothing to average, hold as well
    receivers = rows[first]
    kappa[receivers[got]] = sums[got] / count[got, None]
    return kappa


def adopt_newest_plan(
    own: NDArray[np.float64],
    ages: NDArray[np.int64],
    history: NDArray[np.float64],
    index: int = 0,
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Plan-aware inputs for the `params` mode (an extension, ``estimator.plan_aware``).

    Coordinate `index` of s is the replan counter k. Eq. (17) run on every coordinate of s blends
    two different plans while a replan propagates, and a blend of two Bezier parameterisations
    (other t0, durations, control points) is no trajectory near either — metres off for about a
    second. Instead each follower, as soon as it holds a value of a newer plan than its own
    estimate, adopts that value, and mixes only values of the plan it holds: consensus then runs
    among estimates of the same plan, where Theorem 1 applies unchanged (s constant). The jump
    this causes in the reconstructed reference is small, because a new plan starts from the old
    plan's reference state (C2 across replans).

    Same shapes as `consensus_target_from_history`; returns the (possibly replaced) estimates and
    the ages with links of older plans masked out (-1).
    """
    own = np.array(own, dtype=np.float64, copy=True)
    ages = np.array(ages, dtype=np.int64, copy=True)
    depth = history.shape[0]
    fresh = (ages >= 0) & (ages < depth)
    rows, cols = np.nonzero(fresh)
    if rows.size == 0:
        return own, ages
    vals = history[ages[rows, cols], cols]  # (links, n)
    plan = np.rint(vals[:, index])
    newest = np.rint(own[:, index])
    np.maximum.at(newest, rows, plan)
    newer = newest > np.rint(own[:, index])
    if newer.any():
        # the freshest value of the newest plan each such receiver holds
        pick = np.flatnonzero((plan == newest[rows]) & newer[rows])
        order = np.lexsort((ages[rows[pick], cols[pick]], rows[pick]))
        pick = pick[order]
        first = np.concatenate([[True], rows[pick][1:] != rows[pick][:-1]])
        own[rows[pick][first]] = vals[pick][first]
    stale = plan < newest[rows]
    ages[rows[stale], cols[stale]] = -1
    return own, ages
