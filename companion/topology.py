"""Directed switching communication graphs G(t) (paper Section 2.2, eq. 5-7, 41-42, Assumption 1).

Conventions, fixed once here:

- Vehicle ids: 0 = leader, 1..N followers.
- ``TopologyMode.receive[i, j]`` is True when receiver i hears sender j. Row 0 (the leader
  receives nothing) is all False; column 0 is the leader access mu_i of eq. (42); the follower
  block holds the edges of eq. (41). Beware the two conventions of the paper: in (41)
  ``a_ij = 1`` means i -> j (j receives from i), which is how the config lists an edge
  ``[sender, receiver]``; in (6) ``a_ij`` weighs the edge (j, i) *into* i. ``receive`` is the
  (6) orientation: ``receive[i, j]`` is the (41) entry ``A[j, i]``.
- A schedule is piecewise constant in time: periodic every T_s (Section 5), random with a minimum
  dwell lambda_D (seeded `numpy.random.Generator`), or an explicit list of (time, mode). Random
  schedules are generated over ``horizon_s`` and then repeat, so every schedule is defined for all
  t >= 0 (t < 0 reads the mode at 0).

`check_assumption1` decides Assumption 1 exactly over the piecewise-constant schedule (for all
t >= 0, using its periodicity or its final constant mode) and reports the smallest window length
lambda that works, or the followers that leader information never reaches.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

if TYPE_CHECKING:
    from companion.config import ModeConfig, NetworkConfig

__all__ = [
    "Assumption1Report",
    "Schedule",
    "TopologyMode",
    "check_assumption1",
    "normalized_weights",
    "reached_from_leader",
]


def _frozen_bool(x: ArrayLike, shape: tuple[int, ...]) -> NDArray[np.bool_]:
    a = np.array(x, dtype=bool, copy=True)
    if a.shape != shape:
        raise ValueError(f"expected shape {shape}, got {a.shape}")
    a.setflags(write=False)
    return a


@dataclass(frozen=True, slots=True, eq=False)
class TopologyMode:
    """One mode of G(t): who hears whom (eq. 41) and who hears the leader (eq. 42)."""

    receive: NDArray[np.bool_]  # (N+1, N+1): receive[i, j] = receiver i hears sender j

    def __post_init__(self) -> None:
        r = np.asarray(self.receive)
        if r.ndim != 2 or r.shape[0] != r.shape[1] or r.shape[0] < 2:
            raise ValueError(f"receive: expected shape (N+1, N+1) with N >= 1, got {r.shape}")
        r = _frozen_bool(r, r.shape)
        if r[0].any():
            raise ValueError("receive: row 0 must be all False (the leader hears nobody)")
        if np.diag(r).any():
            raise ValueError("receive: the diagonal must be False (no self loops, a_ii = 0)")
        object.__setattr__(self, "receive", r)

    @property
    def n_followers(self) -> int:
        return self.receive.shape[0] - 1

    @property
    def leader_access(self) -> NDArray[np.bool_]:
        """mu of eq. (42), (N,): follower i (index i - 1) hears the leader."""
        return self.receive[1:, 0]

    @property
    def follower_adjacency(self) -> NDArray[np.bool_]:
        """The (41) matrix A, (N, N): ``A[a - 1, b - 1]`` = edge a -> b (b receives from a)."""
        return self.receive[1:, 1:].T

    @classmethod
    def from_edges(
        cls, n_followers: int, edges: ArrayLike, leader_access: ArrayLike
    ) -> TopologyMode:
        """Build from [sender, receiver] follower pairs (ids 1..N) and leader-access ids."""
        n = int(n_followers)
        if n < 1:
            raise ValueError(f"n_followers: expected >= 1, got {n}")
        receive = np.zeros((n + 1, n + 1), dtype=bool)
        e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
        if e.size and ((e < 1).any() or (e > n).any() or (e[:, 0] == e[:, 1]).any()):
            raise ValueError(f"edges: expected pairs of different follower ids in 1..{n}")
        receive[e[:, 1], e[:, 0]] = True
        access = np.asarray(leader_access, dtype=np.int64).reshape(-1)
        if access.size and ((access < 1).any() or (access > n).any()):
            raise ValueError(f"leader_access: expected follower ids in 1..{n}")
        receive[access, 0] = True
        return cls(receive)

    @classmethod
    def from_config(cls, mode: ModeConfig, n_followers: int) -> TopologyMode:
        return cls.from_edges(n_followers, mode.edges, mode.leader_access)


def normalized_weights(
    receive_row_mask: ArrayLike, weights: ArrayLike | None = None
) -> NDArray[np.float64]:
    """The normalised weights of eq. (6) for one receiver, or a batch of receivers.

    ``receive_row_mask`` (..., N+1) bool: entry 0 = mu_i (fresh leader value held), entry j =
    j in N_i. ``weights`` (..., N+1) a_ij >= 0 (entry 0 weighs the leader; default all ones,
    the paper's unit adjacency). Returns (..., N+1): entry 0 = mu_bar_i, entry j = a_bar_ij;
    they sum to 1, or are all zero when the receiver hears nobody (kappa is then undefined).
    """
    mask = np.asarray(receive_row_mask, dtype=bool)
    if mask.ndim == 0:
        raise ValueError("receive_row_mask: expected shape (..., N+1)")
    if weights is None:
        w = mask.astype(np.float64)
    else:
        w_in = np.asarray(weights, dtype=np.float64)
        if w_in.shape[-1] != mask.shape[-1]:
            raise ValueError(f"weights: expected shape (..., {mask.shape[-1]}), got {w_in.shape}")
        if (w_in < 0).any() or not np.isfinite(w_in).all():
            raise ValueError("weights: expected finite values >= 0")
        w = np.where(mask, w_in, 0.0)
    total = w.sum(axis=-1, keepdims=True)
    # No neighbour and no leader: return zeros rather than 0/0, the caller holds its estimate.
    return np.divide(w, total, out=np.zeros_like(w), where=total > 0)


@dataclass(frozen=True, eq=False)  # no slots: __post_init__ caches the stacked modes
class Schedule:
    """A piecewise-constant mode signal m(t) over ``modes``.

    Piece k covers [starts[k], starts[k+1]) with mode ``indices[k]``; starts[0] = 0. With a
    ``period`` the pattern repeats (t mod period); without one the last piece lasts forever.
    """

    modes: tuple[TopologyMode, ...]
    starts: NDArray[np.float64]  # (K,), s, starts[0] = 0, strictly increasing
    indices: NDArray[np.int64]  # (K,), mode index of each piece
    period: float | None = None  # s; > starts[-1] when given
    kind: str = "explicit"

    def __post_init__(self) -> None:
        if not self.modes:
            raise ValueError("modes: expected at least one mode")
        n = self.modes[0].n_followers
        if any(m.n_followers != n for m in self.modes):
            raise ValueError("modes: every mode must have the same number of followers")
        starts = np.array(self.starts, dtype=np.float64, copy=True).reshape(-1)
        idx = np.array(self.indices, dtype=np.int64, copy=True).reshape(-1)
        if starts.size == 0 or starts.shape != idx.shape:
            raise ValueError("starts/indices: expected equal, non-empty lengths")
        if starts[0] != 0.0 or (np.diff(starts) <= 0).any() or not np.isfinite(starts).all():
            raise ValueError("starts: expected 0 first, then strictly increasing finite times")
        if (idx < 0).any() or (idx >= len(self.modes)).any():
            raise ValueError(f"indices: expected mode indices in 0..{len(self.modes) - 1}")
        if self.period is not None and not self.period > starts[-1]:
            raise ValueError(f"period: expected > {starts[-1]:g}, got {self.period}")
        starts.setflags(write=False)
        idx.setflags(write=False)
        object.__setattr__(self, "starts", starts)
        object.__setattr__(self, "indices", idx)
        object.__setattr__(self, "modes", tuple(self.modes))
        stack = np.stack([m.receive for m in self.modes])
        stack.setflags(write=False)
        object.__setattr__(self, "_stack", stack)

    @property
    def n_followers(self) -> int:
        return self.modes[0].n_followers

    @property
    def receive_stack(self) -> NDArray[np.bool_]:
        """(M, N+1, N+1) receive matrices of every mode, for vectorised look-ups."""
        return self._stack  # type: ignore[attr-defined, no-any-return]

    @classmethod
    def periodic(cls, modes: tuple[TopologyMode, ...], period_s: float) -> Schedule:
        """Modes 0, 1, ..., M-1 in turn, each for ``period_s`` (Section 5: T_s = 1.2 s)."""
        if not period_s > 0:
            raise ValueError(f"period_s: expected > 0, got {period_s}")
        m = len(modes)
        return cls(modes, np.arange(m) * period_s, np.arange(m), m * period_s, "periodic")

    @classmethod
    def random(
        cls,
        modes: tuple[TopologyMode, ...],
        min_dwell_s: float,
        rng: np.random.Generator,
        horizon_s: float = 3600.0,
    ) -> Schedule:
        """Random switching with dwell times uniform in [lambda_D, 2 lambda_D]; each switch moves
        to a uniformly drawn *different* mode. The pattern repeats after ``horizon_s`` (rounded up
        to a whole dwell), so Assumption 1 (i) holds with lambda_D at every time."""
        if not min_dwell_s > 0:
            raise ValueError(f"min_dwell_s: expected > 0, got {min_dwell_s}")
        if not horizon_s > 0:
            raise ValueError(f"horizon_s: expected > 0, got {horizon_s}")
        m = len(modes)
        count = max(1, math.ceil(horizon_s / min_dwell_s))  # enough dwells to cover the horizon
        dwell = rng.uniform(min_dwell_s, 2.0 * min_dwell_s, size=count)
        ends = np.cumsum(dwell)
        k = int(np.searchsorted(ends, horizon_s)) + 1  # pieces until the horizon is covered
        dwell, ends = dwell[:k], ends[:k]
        idx = np.empty(k, dtype=np.int64)
        idx[0] = rng.integers(m)
        # A step in 1..m-1 modulo m is a uniform choice among the other modes.
        steps = rng.integers(1, m, size=k - 1) if m > 1 else np.zeros(k - 1, dtype=np.int64)
        idx[1:] = (idx[0] + np.cumsum(steps)) % m
        starts = np.concatenate([[0.0], ends[:-1]])
        return cls(modes, starts, idx, float(ends[-1]), "random")

    @classmethod
    def explicit(cls, modes: tuple[TopologyMode, ...], switches: ArrayLike) -> Schedule:
        """Mode ``switches[k][1]`` from time ``switches[k][0]`` on; mode 0 before the first
        switch; the last mode holds forever."""
        sw = np.asarray(switches, dtype=np.float64).reshape(-1, 2)
        if sw.shape[0] == 0:
            raise ValueError("switches: expected at least one [t_s, mode]")
        times, idx = sw[:, 0], sw[:, 1]
        if (times < 0).any() or (idx != np.round(idx)).any():
            raise ValueError("switches: expected times >= 0 and integer mode indices")
        if times[0] > 0:
            times, idx = np.concatenate([[0.0], times]), np.concatenate([[0.0], idx])
        return cls(modes, times, idx.astype(np.int64), None, "explicit")

    @classmethod
    def from_config(
        cls,
        net: NetworkConfig,
        n_followers: int,
        rng: np.random.Generator | None = None,
        horizon_s: float = 3600.0,
    ) -> Schedule:
        """The schedule a `NetworkConfig` describes.

        ``rng`` only matters for ``schedule = "random"``; None means ``default_rng(0)``, so
        processes that build the schedule from the same config agree. Pass
        ``np.random.default_rng(cfg.swarm.seed)`` to tie it to the scenario seed.
        """
        modes = tuple(TopologyMode.from_config(m, n_followers) for m in net.modes)
        if net.schedule == "periodic":
            return cls.periodic(modes, net.switch_period_s)
        if net.schedule == "random":
            gen = rng if rng is not None else np.random.default_rng(0)
            return cls.random(modes, net.min_dwell_s, gen, horizon_s)
        if net.schedule == "explicit":
            return cls.explicit(modes, net.switches)
        raise ValueError(f"network.schedule: unknown kind {net.schedule!r}")

    # --- look-ups ------------------------------------------------------------------------

    def _piece(self, t: ArrayLike) -> NDArray[np.int64]:
        tt = np.maximum(np.asarray(t, dtype=np.float64), 0.0)
        if self.period is not None:
            tt = np.mod(tt, self.period)
        return np.searchsorted(self.starts, tt, side="right") - 1

    def mode_index_at(self, t: float) -> int:
        """Index into ``modes`` of the mode active at time t (s)."""
        return int(self.indices[self._piece(t)])

    def mode_indices_at(self, t: ArrayLike) -> NDArray[np.int64]:
        """Vectorised `mode_index_at` for an array of times."""
        return self.indices[self._piece(t)]

    def mode_at(self, t: float) -> TopologyMode:
        return self.modes[self.mode_index_at(t)]

    def can_receive(self, t: float, receiver: int, sender: int) -> bool:
        """Whether ``receiver`` hears ``sender`` (0 = leader) at time t."""
        n = self.n_followers
        if not (0 <= receiver <= n and 0 <= sender <= n):
            raise ValueError(f"vehicle ids must be in 0..{n}, got {receiver}, {sender}")
        return bool(self.mode_at(t).receive[receiver, sender])

    def switch_times(self, horizon_s: float = 3600.0) -> NDArray[np.float64]:
        """(K,) times in (0, horizon_s] at which a new piece starts (its mode may repeat)."""
        if self.period is None:
            s = self.starts[1:]
            return s[s <= horizon_s].copy()
        reps = math.ceil(horizon_s / self.period) + 1
        all_s = (self.starts[None, :] + self.period * np.arange(reps)[:, None]).ravel()
        return all_s[(all_s > 0) & (all_s <= horizon_s)]

    def pieces(
        self, t_end: float
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64]]:
        """(start, end, mode index) of every piece meeting [0, t_end), ends clipped to t_end."""
        starts = np.concatenate([[0.0], self.switch_times(t_end)])
        starts = starts[starts < t_end]
        ends = np.append(starts[1:], t_end)
        return starts, ends, self.mode_indices_at(starts)


def reached_from_leader(receive: NDArray[np.bool_], single_root: bool = False) -> NDArray[np.bool_]:
    """Followers that leader information reaches in one (union) graph; (N+1, N+1) -> (N,) bool.

    Default: the paper's reading of Assumption 1 ("leader information can reach all followers
    through directed paths"), i.e. a spanning tree rooted at the leader through followers with
    access. ``single_root=True`` is the literal reading: the followers reachable from the single
    best root with leader access (a spanning tree with one root exists iff that is everyone).
    """
    n = receive.shape[0] - 1
    hears = receive[1:, 1:]  # hears[i, j]: follower i+1 receives from follower j+1
    roots = np.flatnonzero(receive[1:, 0])
    if roots.size == 0:
        return np.zeros(n, dtype=bool)
    seeds = [roots] if not single_root else [np.array([r]) for r in roots]
    best = np.zeros(n, dtype=bool)
    for seed in seeds:
        reached = np.zeros(n, dtype=bool)
        reached[seed] = True
        while True:
            # One breadth-first layer: everyone who hears a reached follower.
            new = reached | hears[:, reached].any(axis=1)
            if (new == reached).all():
                break
            reached = new
        if reached.sum() > best.sum():
            best = reached
    return best


@dataclass(frozen=True, slots=True)
class Assumption1Report:
    """Result of `check_assumption1`.

    ``lambda_s`` is the infimum of the window lengths that work: every window [t, t + lambda) with
    lambda > lambda_s contains the spanning tree (0.0: every mode alone has one; inf: none works).
    ``unreached`` lists follower ids that leader information never reaches in the recurring part
    of the schedule (one whole period, or the final constant mode) when it fails.
    ``min_dwell_s`` is the shortest time any edge or leader access stays on once it appears
    (Assumption 1 (i), lambda_D); inf if nothing ever switches off.
    """

    satisfied: bool
    lambda_s: float
    unreached: tuple[int, ...]
    min_dwell_s: float
    worst_window_start_s: float


def _min_dwell(
    schedule: Schedule,
    starts: NDArray[np.float64],
    ends: NDArray[np.float64],
    idx: NDArray[np.int64],
    cyclic: bool,
) -> float:
    """Shortest run of consecutive pieces during which some link stays on."""
    on = schedule.receive_stack[idx].reshape(len(idx), -1)  # (K, links)
    dur = ends - starts
    best = math.inf
    k = len(idx)
    for link in np.flatnonzero(on.any(axis=0) & ~on.all(axis=0)):
        col = on[:, link]
        # Rotate a cyclic pattern so it starts with an "off" piece; runs are then not split.
        shift = int(np.flatnonzero(~col)[0]) if cyclic else 0
        c, d = np.roll(col, -shift), np.roll(dur, -shift)
        run = 0.0
        for j in range(k):
            if c[j]:
                run += d[j]
            elif run > 0:
                best = min(best, run)
                run = 0.0
        # A run still open at the end of an explicit schedule is the final, infinite mode.
        if run > 0 and cyclic:
            best = min(best, run)
    return best


def check_assumption1(schedule: Schedule, single_root: bool = False) -> Assumption1Report:
    """Decide Assumption 1 for all t >= 0, exactly over the piecewise-constant schedule.

    A window [t, t + lambda) meets a run of consecutive pieces; the union graph of a run only
    grows when the run does. For every start piece i let j(i) be the first piece such that pieces
    i..j(i) contain the spanning tree; the worst window starts at the beginning of piece i, so
    lambda must exceed start(j(i)) - start(i). The answer is the maximum of that over one period
    (periodic and random schedules) or over all pieces (explicit schedules, whose last mode lasts
    forever and so must contain the tree on its own).
    """
    n = schedule.n_followers
    stack = schedule.receive_stack
    if schedule.period is not None:
        p = schedule.period
        k = len(schedule.starts)
        # Two periods: a run starting in the first period never needs more than one period more.
        starts = np.concatenate([schedule.starts, schedule.starts + p])
        idx = np.concatenate([schedule.indices, schedule.indices])
        ends = np.append(starts[1:], 2 * p)
        first = k
    else:
        starts = schedule.starts
        idx = schedule.indices
        ends = np.append(starts[1:], math.inf)
        first = len(starts)
    cyclic = schedule.period is not None
    dwell = _min_dwell(
        schedule,
        starts[: len(schedule.starts)],
        ends[: len(schedule.starts)] if cyclic else ends,
        schedule.indices,
        cyclic,
    )

    # The recurring part must reach everyone, or no window length works.
    recurring = stack[schedule.indices].any(axis=0) if cyclic else stack[schedule.indices[-1]]
    reached_all = reached_from_leader(recurring, single_root)
    if not reached_all.all():
        unreached = tuple(int(i) + 1 for i in np.flatnonzero(~reached_all))
        return Assumption1Report(
            False,
            math.inf,
            unreached,
            float(dwell),
            float(schedule.starts[-1]) if not cyclic else 0.0,
        )

    worst, worst_start = 0.0, 0.0
    for i in range(first):
        union = np.zeros((n + 1, n + 1), dtype=bool)
        for j in range(i, len(starts)):
            union |= stack[idx[j]]
            if reached_from_leader(union, single_root).all():
                need = starts[j] - starts[i]
                if need > worst:
                    worst, worst_start = float(need), float(starts[i])
                break
    return Assumption1Report(True, worst, (), float(dwell), worst_start)
