"""The host-stall probe the benchmarks run beside what they measure.

On a shared VM the host now and then keeps every process off the CPU for tens of milliseconds.
A probe process sleeps 1 ms in a loop and records every wake-up more than 2 ms late as a stall
(wall-clock start and end). A benchmark reports its figures as measured, and again without the
samples whose interval overlapped a stall: a separate figure (what the code itself costs), never
a replacement. The probe judges the host, not the code under test: code that is merely slow makes
its own samples late without any stall being recorded.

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
stop = []
signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
late, stalls = [], []
while not stop:
    t = time.time()
    time.sleep(0.001)
    now = time.time()
    late.append(now - t - 0.001)
    if now - t > 0.003:  # the host kept this thread off the CPU for over 2 ms
        stalls.append((t, now))
late.sort()
n = max(len(late) - 1, 0)
print(json.dumps({"p50": late[n // 2] if late else None,
                  "p99": late[int(0.99 * n)] if late else None,
                  "max": late[-1] if late else None, "stalls": stalls}))
"""


def start() -> subprocess.Popen[str]:
    """Start the probe (stop it with `stop`)."""
    return subprocess.Popen(
        [sys.executable, "-c", PROBE], stdout=subprocess.PIPE, text=True,
        cwd=Path(__file__).resolve().parents[1],
    )  # fmt: skip


def stop(probe: subprocess.Popen[str]) -> dict[str, Any]:
    """Stop the probe: its wake-up lateness p50 / p99 / max (s) and the stalls [(t0, t1)]."""
    probe.terminate()
    out, _ = probe.communicate(timeout=30)
    try:
        return dict(json.loads(out.strip().splitlines()[-1]))
    except (IndexError, json.JSONDecodeError):
        return {"p50": None, "p99": None, "max": None, "stalls": []}


def overlapping(
    begin: np.ndarray, end: np.ndarray, stalls: list[tuple[float, float]], margin: float
) -> np.ndarray:
    """Which intervals [begin, end] (wall clock, s) overlap a stall, +- margin, (K,) bool."""
    begin, end = np.asarray(begin, dtype=np.float64), np.asarray(end, dtype=np.float64)
    if not stalls:
        return np.zeros(len(begin), dtype=bool)
    st = np.asarray(sorted(stalls), dtype=np.float64)  # (S, 2), sequential, non-overlapping
    # The last stall that began before the interval ended is the one that ends latest.
    k = np.searchsorted(st[:, 0], end + margin, side="right") - 1
    return (k >= 0) & (st[np.maximum(k, 0), 1] >= begin - margin)


def stalled_seconds(host: dict[str, Any]) -> float:
    return float(sum(t1 - t0 for t0, t1 in host["stalls"]))
