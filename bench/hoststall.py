"""The host-stall probe the benchmarks and timing tests run beside what they measure.

On a shared VM the host now and then keeps our processes off the CPU for tens of milliseconds.
A probe process sleeps 1 ms in a loop and records two kinds of stall (wall-clock start, end):
- a wake-up more than 2 ms late: the host kept every process, the probe too, off the CPU;
- steal time (`/proc/stat`, read every 5 ms) that grew: the hypervisor ran someone else on one
  of our virtual CPUs. The probe, on the other one, may wake on time while the process it watches
  is frozen, and only this counter says so (it counts in 10 ms jiffies, hence the coarse grid).
A benchmark reports its figures as measured, and again without the samples whose interval
overlapped a stall: a separate figure (what the code itself costs), never a replacement. The
probe judges the host, not the code under test: code that is merely slow makes its own samples
late without any stall being recorded.

The probe runs at normal priority, so that heavy load of ours can delay it too (the swarm
benchmark says so). Under SCHED_FIFO it would see only the host's stalls, but, preempting
everything 1,000 times a second, it slowed the swarm it watched: 24 followers missed 13.6 % of
their deadlines instead of 7.5 % and the SITL fell behind real time (two runs each).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np

PROBE = """
import json, signal, time

def steal():  # jiffies the hypervisor took from our virtual CPUs (0 where not reported)
    try:
        with open("/proc/stat", "rb") as f:
            fields = f.readline().split()
        return int(fields[8]) if len(fields) > 8 else 0
    except OSError:
        return 0

stop = []
signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
late, stalls, steals = [], [], []
read_at, stolen = time.time(), steal()
while not stop:
    t = time.time()
    time.sleep(0.001)
    now = time.time()
    late.append(now - t - 0.001)
    if now - t > 0.003:  # the host kept this thread off the CPU for over 2 ms
        stalls.append((t, now))
    if now - read_at >= 0.005:
        s = steal()
        if s > stolen:  # stolen somewhere in the last read interval, and up to a jiffy before
            steals.append((read_at - 0.01, now, (s - stolen) / 100))
        read_at, stolen = now, s
late.sort()
n = max(len(late) - 1, 0)
print(json.dumps({"p50": late[n // 2] if late else None,
                  "p99": late[int(0.99 * n)] if late else None,
                  "max": late[-1] if late else None, "stalls": stalls, "steals": steals}))
"""


def start() -> subprocess.Popen[str]:
    """Start the probe (stop it with `stop`)."""
    return subprocess.Popen(
        [sys.executable, "-c", PROBE], stdout=subprocess.PIPE, text=True,
        cwd=Path(__file__).resolve().parents[1],
    )  # fmt: skip


def stop(probe: subprocess.Popen[str]) -> dict[str, Any]:
    """Stop the probe. Its wake-up lateness "p50" / "p99" / "max" (s); the raw "late_wakeups"
    [(t0, t1)] and "steals" [(t0, t1, stolen s)]; "steal_s", the CPU time stolen in all; and
    "stalls", both kinds merged into sorted disjoint intervals [(t0, t1)], which is what
    `overlapping` and `stalled_seconds` take."""
    probe.terminate()
    out, _ = probe.communicate(timeout=30)
    try:
        raw = dict(json.loads(out.strip().splitlines()[-1]))
    except (IndexError, json.JSONDecodeError):
        raw = {"p50": None, "p99": None, "max": None, "stalls": [], "steals": []}
    wakeups, steals = raw.pop("stalls"), raw.pop("steals")
    return raw | {
        "late_wakeups": wakeups,
        "steals": steals,
        "steal_s": float(sum(s for _, _, s in steals)),
        "stalls": merged(wakeups + [(t0, t1) for t0, t1, _ in steals]),
    }


def merged(intervals: list[Any]) -> list[tuple[float, float]]:
    """Intervals [(t0, t1)] as sorted, disjoint ones covering the same time."""
    out: list[tuple[float, float]] = []
    for t0, t1 in sorted((float(a), float(b)) for a, b in intervals):
        if out and t0 <= out[-1][1]:
            out[-1] = (out[-1][0], max(out[-1][1], t1))
        else:
            out.append((t0, t1))
    return out


def overlapping(
    begin: np.ndarray, end: np.ndarray, stalls: list[tuple[float, float]], margin: float
) -> np.ndarray:
    """Which intervals [begin, end] (wall clock, s) overlap a stall, +- margin, (K,) bool."""
    begin, end = np.asarray(begin, dtype=np.float64), np.asarray(end, dtype=np.float64)
    if not stalls:
        return np.zeros(len(begin), dtype=bool)
    st = np.asarray(merged(stalls), dtype=np.float64)  # (S, 2), sorted, disjoint
    # The last stall that began before the interval ended is the one that ends latest.
    k = np.searchsorted(st[:, 0], end + margin, side="right") - 1
    return (k >= 0) & (st[np.maximum(k, 0), 1] >= begin - margin)


def stalled_seconds(host: dict[str, Any]) -> float:
    return float(sum(t1 - t0 for t0, t1 in host["stalls"]))
