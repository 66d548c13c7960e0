"""Unit tests of companion.clock: the clocks and the fixed-rate loop's timing and statistics."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable

import pytest

from companion import clock as clock_module
from companion.clock import (
    PRECISE_WAIT_S,
    LoopStats,
    ManualClock,
    MonotonicClock,
    WallClock,
    phased_start,
    run_every,
)


def test_wall_clock_is_unix_time() -> None:
    before = time.time()
    t = WallClock().now()
    assert before <= t <= time.time()


def test_monotonic_clock_never_goes_back() -> None:
    clock = MonotonicClock()
    samples = [clock.now() for _ in range(1000)]
    assert all(b >= a for a, b in zip(samples, samples[1:], strict=False))


def test_system_clock_sleep_until_reaches_the_time() -> None:
    async def main() -> float:
        clock = MonotonicClock()
        target = clock.now() + 0.05
        await clock.sleep_until(target)
        return clock.now() - target

    late = asyncio.run(main())
    # never early; how late is the scheduler's business (measured in bench/swarm.py), so only a
    # sanity bound here, loose enough for a loaded 2-core CI machine
    assert 0.0 <= late < 1.0


def test_system_clock_finishes_a_sleep_with_a_short_thread_sleep(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The loop sleep stops PRECISE_WAIT_S early; a thread sleep of at most that does the rest."""
    waits: list[float] = []
    real_sleep = time.sleep

    def recording_sleep(s: float) -> None:
        waits.append(s)
        real_sleep(s)

    monkeypatch.setattr(clock_module.time, "sleep", recording_sleep)

    async def main() -> float:
        clock = MonotonicClock()
        target = clock.now() + 0.03
        await clock.sleep_until(target)
        return clock.now() - target

    late = asyncio.run(main())
    assert late >= 0.0
    # Unless the loop itself woke past the target (a loaded machine), the end was a thread sleep.
    assert all(0.0 < w <= PRECISE_WAIT_S for w in waits)


def test_phased_start_staggers_on_the_shared_grid() -> None:
    period = 0.05
    starts = [phased_start(1000.012, period, k / 4) for k in range(4)]
    assert starts == pytest.approx([1000.05, 1000.0125, 1000.025, 1000.0375])
    for k, t in enumerate(starts):
        assert t >= 1000.012 and t < 1000.012 + period
        assert (t / period - k / 4) == pytest.approx(round(t / period - k / 4), abs=1e-6)
    assert phased_start(10.0, 0.5, 0.0) == 10.0  # on the grid already
    with pytest.raises(ValueError, match="phase"):
        phased_start(0.0, 0.05, 1.0)
    with pytest.raises(ValueError, match="period"):
        phased_start(0.0, 0.0, 0.5)


def test_sleep_until_rejects_non_finite_times() -> None:
    async def main() -> None:
        await WallClock().sleep_until(float("nan"))

    with pytest.raises(ValueError, match="finite"):
        asyncio.run(main())


def test_manual_clock_wakes_sleepers_in_time_order() -> None:
    async def main() -> list[tuple[str, float]]:
        clock = ManualClock(10.0)
        woke: list[tuple[str, float]] = []

        async def sleeper(name: str, t: float) -> None:
            await clock.sleep_until(t)
            woke.append((name, clock.now()))

        tasks = [asyncio.create_task(sleeper("b", 12.0)), asyncio.create_task(sleeper("a", 11.0))]
        await asyncio.sleep(0)
        await clock.step(0.5)
        assert woke == []
        await clock.step(0.5)  # t = 11: only a
        assert woke == [("a", 11.0)]
        await clock.step(5.0)
        await asyncio.gather(*tasks)
        return woke

    assert asyncio.run(main()) == [("a", 11.0), ("b", 16.0)]


def test_manual_clock_refuses_to_go_back() -> None:
    clock = ManualClock(1.0)
    with pytest.raises(ValueError, match="back"):
        clock.set(0.5)
    with pytest.raises(ValueError, match="dt >= 0"):
        clock.advance(-1.0)


def test_run_every_ticks_on_the_grid_with_manual_clock() -> None:
    async def main() -> tuple[list[float], LoopStats]:
        clock = ManualClock(100.0)
        ticks: list[float] = []
        # Binary fractions: the manual clock's sums and the loop's tick times agree exactly.
        task = asyncio.create_task(run_every(0.0625, clock, ticks.append, until=100.625))
        await asyncio.sleep(0)  # let the loop take its first tick at t0
        for _ in range(20):
            await clock.step(0.0625)
        stats = await task
        return ticks, stats

    ticks, stats = asyncio.run(main())
    assert ticks == [100.0 + 0.0625 * k for k in range(10)]
    assert stats.ticks == 10
    assert stats.deadline_misses == 0 and stats.skipped == 0
    assert stats.max_lateness_s == 0.0


def test_run_every_skips_overrun_ticks_and_keeps_the_phase() -> None:
    async def main() -> tuple[list[float], LoopStats]:
        clock = ManualClock(0.0)
        ticks: list[float] = []

        def tick(t: float) -> None:
            ticks.append(t)
            if len(ticks) == 3:
                clock.advance(0.3125)  # this tick's work took 2.5 periods

        task = asyncio.create_task(run_every(0.125, clock, tick, until=1.25))
        await asyncio.sleep(0)
        for _ in range(30):
            await clock.step(0.0625)
        return ticks, await task

    ticks, stats = asyncio.run(main())
    # Tick 3 (t = 0.25) ends at 0.5625: ticks 0.375 and 0.5 are skipped, the next is 0.625.
    assert ticks == [0.0, 0.125, 0.25, 0.625, 0.75, 0.875, 1.0, 1.125]
    assert stats.deadline_misses == 1
    assert stats.skipped == 2
    assert stats.max_duration_s == 0.3125


def test_run_every_counts_no_skips_past_its_end() -> None:
    """The last tick overrunning `until` skips nothing: every slot is ticked or skipped, once."""

    async def main() -> LoopStats:
        clock = ManualClock(0.0)

        def tick(t: float) -> None:
            if t == 1.0:  # the last slot before until = 1.125
                clock.advance(0.3125)

        task = asyncio.create_task(run_every(0.125, clock, tick, until=1.125))
        await asyncio.sleep(0)
        for _ in range(30):
            await clock.step(0.0625)
        return await task

    stats = asyncio.run(main())
    assert stats.ticks == 9  # 0, 0.125, ..., 1.0
    assert stats.skipped == 0 and stats.deadline_misses == 0


def test_run_every_records_lateness() -> None:
    async def main() -> LoopStats:
        clock = ManualClock(0.0)
        task = asyncio.create_task(run_every(1.0, clock, lambda t: None, until=3.0))
        await asyncio.sleep(0)
        # Wake the sleeper 0.3 s after its tick time: lateness 0.3 s for ticks 1 and 2.
        for t in (1.3, 2.3, 3.3):
            clock.set(t)
            for _ in range(5):
                await asyncio.sleep(0)
        return await task

    stats = asyncio.run(main())
    assert stats.ticks == 3
    assert stats.max_lateness_s == pytest.approx(0.3)
    assert stats.lateness_percentile_s(50) == pytest.approx(0.3)
    assert stats.summary()["lateness_max_ms"] == pytest.approx(300.0)


def test_run_every_awaits_coroutine_ticks() -> None:
    async def main() -> list[float]:
        clock = ManualClock(0.0)
        seen: list[float] = []

        async def tick(t: float) -> None:
            await asyncio.sleep(0)
            seen.append(t)

        task = asyncio.create_task(run_every(0.5, clock, tick, until=2.0))
        await asyncio.sleep(0)
        for _ in range(8):
            await clock.step(0.5)
        await task
        return seen

    assert asyncio.run(main()) == pytest.approx([0.0, 0.5, 1.0, 1.5])


def test_run_every_starts_at_a_future_time() -> None:
    async def main() -> list[float]:
        clock = ManualClock(0.0)
        seen: list[float] = []
        task = asyncio.create_task(run_every(1.0, clock, seen.append, start=5.0, until=7.0))
        for _ in range(10):
            await clock.step(1.0)
        await task
        return seen

    assert asyncio.run(main()) == pytest.approx([5.0, 6.0])


def test_run_every_on_a_real_clock_keeps_the_rate() -> None:
    async def main() -> LoopStats:
        clock = MonotonicClock()
        t0 = clock.now()
        return await run_every(0.01, clock, lambda t: None, start=t0, until=t0 + 0.2)

    stats = asyncio.run(main())
    # Every grid slot is either ticked or counted as skipped; a loaded box may skip a few.
    assert stats.ticks + stats.skipped == 20
    assert stats.ticks >= 10
    assert stats.lateness_percentile_s(50) < 0.005


def test_run_every_rejects_a_bad_period() -> None:
    with pytest.raises(ValueError, match="period"):
        asyncio.run(run_every(0.0, ManualClock(), lambda t: None))


def test_run_every_records_each_ticks_cpu_time_not_its_wall_time() -> None:
    """A tick that computes for 20 ms of CPU and one that sleeps 20 ms: only the first costs."""

    def compute() -> None:
        end = time.thread_time() + 0.02
        while time.thread_time() < end:
            pass

    async def main(work: Callable[[], None]) -> LoopStats:
        clock = ManualClock(0.0)
        task = asyncio.create_task(run_every(1.0, clock, lambda t: work(), until=3.0))
        await asyncio.sleep(0)
        for _ in range(5):
            await clock.step(1.0)
        return await task

    busy = asyncio.run(main(compute))
    idle = asyncio.run(main(lambda: time.sleep(0.02)))
    assert busy.ticks == idle.ticks == 3
    assert busy.cpu_percentile_s(50) >= 0.02
    assert idle.cpu_percentile_s(99) < 0.01
    assert busy.summary()["cpu_p50_ms"] == pytest.approx(1e3 * busy.cpu_percentile_s(50))
    assert LoopStats(period_s=1.0).summary()["cpu_p99_ms"] == 0.0  # before the first tick
