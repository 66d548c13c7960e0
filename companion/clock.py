"""The shared clock and the fixed-rate loop every node runs (DESIGN.md §3 "Clock", STYLE.md §4).

Every process reads time through one `Clock`: `now()` in seconds and `await sleep_until(t)`.
The default is `WallClock` (`time.time()`), the clock the whole swarm shares: on one machine it is
the same for every process, across machines NTP/PTP/GPS discipline it, and message ages
(the delays d_ij of eq. 7) are differences of it. `MonotonicClock` suits a single process that
only measures intervals; `ManualClock` is moved by hand in tests.

`run_every(period, clock, tick)` calls `tick(t)` at t = t_0, t_0 + T, t_0 + 2T, ... and records
how late each call started and how many deadlines it missed; after an overrun it skips the missed
ticks instead of spiralling (STYLE.md §4).
"""

from __future__ import annotations

import asyncio
import heapq
import inspect
import itertools
import logging
import math
import time
from collections import deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

__all__ = [
    "Clock",
    "LoopStats",
    "ManualClock",
    "MonotonicClock",
    "WallClock",
    "phased_start",
    "run_every",
]

log = logging.getLogger(__name__)

# A wall clock may be stepped (NTP) while we sleep: re-read it at least this often (s).
_MAX_SLEEP_CHUNK_S = 0.5
# The last stretch of a sleep is a blocking thread sleep (s): asyncio rounds its epoll timeout up
# to whole milliseconds, so its wake-ups are 0-1 ms late (median ~0.9 ms on the 2-core VM), while
# `time.sleep` (clock_nanosleep) wakes ~0.1 ms late. Blocking the loop that long is harmless: the
# telemetry reader and Zenoh run on their own threads.
PRECISE_WAIT_S = 0.0015


class Clock(Protocol):
    """Where a process reads time: seconds on one time base, and sleeping until a time on it."""

    def now(self) -> float: ...

    async def sleep_until(self, t: float) -> None: ...


class _SystemClock:
    """A clock read from the host, sleeping on the event loop in bounded chunks."""

    def now(self) -> float:
        raise NotImplementedError

    async def sleep_until(self, t: float) -> None:
        """Sleep on the loop until `PRECISE_WAIT_S` before t, then finish with a thread sleep."""
        if not math.isfinite(t):
            raise ValueError(f"sleep_until: expected a finite time, got {t!r}")
        while True:
            remaining = t - self.now()
            if remaining <= 0.0:
                return
            if remaining <= PRECISE_WAIT_S:
                time.sleep(remaining)
                continue  # re-read: a stepped wall clock may still be short of t
            await asyncio.sleep(min(remaining - PRECISE_WAIT_S, _MAX_SLEEP_CHUNK_S))


class WallClock(_SystemClock):
    """The swarm's shared clock: Unix time `time.time()` in seconds (DESIGN.md default)."""

    def now(self) -> float:
        return time.time()


class MonotonicClock(_SystemClock):
    """`time.monotonic()`: never steps, but each host has its own origin (not shareable)."""

    def now(self) -> float:
        return time.monotonic()


class ManualClock:
    """A clock that only moves when a test calls `advance(dt)` or `set(t)`.

    Sleepers wake when the clock reaches their time; they run once the test yields to the event
    loop (`await clock.step(dt)` advances and yields in one call).
    """

    def __init__(self, t0: float = 0.0) -> None:
        if not math.isfinite(t0):
            raise ValueError(f"ManualClock: expected a finite start time, got {t0!r}")
        self._t = float(t0)
        self._sleepers: list[tuple[float, int, asyncio.Future[None]]] = []
        self._order = itertools.count()  # breaks ties so futures are never compared

    def now(self) -> float:
        return self._t

    async def sleep_until(self, t: float) -> None:
        if not math.isfinite(t):
            raise ValueError(f"sleep_until: expected a finite time, got {t!r}")
        if t <= self._t:
            await asyncio.sleep(0)  # still a suspension point, like a real clock
            return
        fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        heapq.heappush(self._sleepers, (t, next(self._order), fut))
        await fut

    def set(self, t: float) -> None:
        """Move to time t (never backwards) and wake every sleeper due by then."""
        if not t >= self._t:
            raise ValueError(f"ManualClock.set: time cannot go back from {self._t} to {t}")
        self._t = float(t)
        while self._sleepers and self._sleepers[0][0] <= self._t:
            _, _, fut = heapq.heappop(self._sleepers)
            if not fut.done():
                fut.set_result(None)

    def advance(self, dt: float) -> None:
        """Move forward by dt >= 0 seconds."""
        if not dt >= 0.0:
            raise ValueError(f"ManualClock.advance: expected dt >= 0, got {dt!r}")
        self.set(self._t + dt)

    async def step(self, dt: float, yields: int = 5) -> None:
        """Advance by dt, then yield to the loop a few times so woken tasks run their tick."""
        self.advance(dt)
        for _ in range(yields):
            await asyncio.sleep(0)


@dataclass
class LoopStats:
    """What `run_every` measured: tick count, lateness of each start, deadline misses, CPU.

    Lateness is how long after its scheduled time a tick started (s). A deadline miss is a tick
    whose work ran past the next tick's scheduled time; the ticks it overlapped are skipped and
    counted in `skipped`. A tick's CPU time is what the loop's thread used while it ran, which
    separates what a tick costs from how long it waited for a core.
    """

    period_s: float
    ticks: int = 0
    deadline_misses: int = 0
    skipped: int = 0
    max_lateness_s: float = 0.0
    max_duration_s: float = 0.0
    recent_lateness_s: deque[float] = field(default_factory=lambda: deque(maxlen=4096))
    recent_cpu_s: deque[float] = field(default_factory=lambda: deque(maxlen=4096))

    def record(self, lateness_s: float, duration_s: float, missed: int, cpu_s: float) -> None:
        self.ticks += 1
        self.max_lateness_s = max(self.max_lateness_s, lateness_s)
        self.max_duration_s = max(self.max_duration_s, duration_s)
        self.recent_lateness_s.append(lateness_s)
        self.recent_cpu_s.append(cpu_s)
        if missed > 0:
            self.deadline_misses += 1
            self.skipped += missed

    def lateness_percentile_s(self, q: float) -> float:
        """Percentile q in [0, 100] of the recent tick lateness (s); 0 before the first tick."""
        return _percentile(self.recent_lateness_s, q)

    def cpu_percentile_s(self, q: float) -> float:
        """Percentile q in [0, 100] of the recent ticks' CPU time (s); 0 before the first tick."""
        return _percentile(self.recent_cpu_s, q)

    @property
    def miss_ratio(self) -> float:
        return self.deadline_misses / self.ticks if self.ticks else 0.0

    def summary(self) -> dict[str, float]:
        """Plain numbers for logs and run folders (ms for times)."""
        return {
            "period_ms": 1e3 * self.period_s,
            "ticks": float(self.ticks),
            "deadline_misses": float(self.deadline_misses),
            "skipped": float(self.skipped),
            "lateness_p50_ms": 1e3 * self.lateness_percentile_s(50),
            "lateness_p99_ms": 1e3 * self.lateness_percentile_s(99),
            "lateness_max_ms": 1e3 * self.max_lateness_s,
            "duration_max_ms": 1e3 * self.max_duration_s,
            "cpu_p50_ms": 1e3 * self.cpu_percentile_s(50),
            "cpu_p99_ms": 1e3 * self.cpu_percentile_s(99),
        }


def _percentile(values: deque[float], q: float) -> float:
    return float(np.percentile(np.fromiter(values, dtype=float), q)) if values else 0.0


def phased_start(now: float, period: float, phase: float) -> float:
    """The first time >= now of the grid k * period + phase * period (phase in [0, 1)).

    On the shared clock this staggers processes that tick at the same rate: with phase i / n,
    n companions on one machine start their ticks in turn instead of all at once (they would
    queue for the CPU and make each other late)."""
    if not (math.isfinite(period) and period > 0.0):
        raise ValueError(f"phased_start: expected a period > 0 s, got {period!r}")
    if not 0.0 <= phase < 1.0:
        raise ValueError(f"phased_start: expected a phase in [0, 1), got {phase!r}")
    offset = phase * period
    t = math.floor((now - offset) / period) * period + offset
    return t if t >= now else t + period


TickFn = Callable[[float], None | Awaitable[None]]


async def run_every(
    period: float,
    clock: Clock,
    tick: TickFn,
    *,
    stats: LoopStats | None = None,
    start: float | None = None,
    until: float | None = None,
) -> LoopStats:
    """Call `tick(t)` every `period` seconds of `clock`, with t the scheduled tick time.

    `tick` may be a plain function or a coroutine function (awaited before the next tick; its
    CPU time then includes whatever else the loop's thread ran while it was suspended). The
    first tick is at `start` (default: now); the loop returns once the next tick time would be
    at or after `until` (default: never; cancel the task to stop it). Returns the stats, which
    are also updated in place when passed in.
    """
    if not (math.isfinite(period) and period > 0.0):
        raise ValueError(f"run_every: expected a period > 0 s, got {period!r}")
    stats = stats if stats is not None else LoopStats(period_s=period)
    t0 = clock.now() if start is None else float(start)
    # Tick times are t0 + k T from an integer k, so they neither drift nor round past `until`.
    end = math.inf if until is None else float(until) - 1e-9 * period
    k = 0
    if t0 > clock.now():
        await clock.sleep_until(t0)
    while (next_t := t0 + k * period) < end:
        began = clock.now()
        cpu0 = time.thread_time()
        result = tick(next_t)
        if inspect.isawaitable(result):
            await result
        cpu = time.thread_time() - cpu0
        ended = clock.now()
        # Ticks whose scheduled time passed while this one ran are skipped, not queued.
        due = next_t + period
        missed = math.floor((ended - due) / period) + 1 if ended > due else 0
        if missed and math.isfinite(end):  # only the ticks the loop would still have run
            missed = min(missed, math.ceil((end - t0) / period) - 1 - k)
        stats.record(max(0.0, began - next_t), ended - began, missed, cpu)
        if missed and stats.deadline_misses % 100 == 1:  # the first miss, then every 100th
            log.debug(
                "tick at %.3f overran by %.1f ms (%d skipped, %d misses so far)",
                next_t,
                1e3 * (ended - due),
                missed,
                stats.deadline_misses,
            )
        k += 1 + missed
        await clock.sleep_until(t0 + k * period)
    return stats
