"""The host-stall probe the benchmarks run beside what they measure.

On a shared VM the host now and then keeps every process off the CPU for tens of milliseconds.
A probe process sleeps 1 ms in a loop and records every wake-up more than 2 ms late as a stall
(wall-clock start and end). When permitted it runs under SCHED_FIFO `PROBE_RT_PRIORITY`, above
everything the benchmarks start (the simulated world's nice -10, a companion's `--rt-priority`), so
that no work of ours keeps it waiting: what it records is the host's doing (or the kernel's), not
the load under test. A benchmark reports its
figures as measured, and again without the samples whose interval overlapped a stall: a separate
figure (what the code itself costs), never a replacement. The probe judges the host, not the code
under test: code that is merely slow makes its own samples late without any stall being recorded.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np

PROBE_RT_PRIORITY = 50

PROBE = """
import json, os, signal, time
realtime = False
try:  # above all our work: then only the host (or the kernel) keeps it off the CPU
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(PRIORITY))
    realtime = True
except (AttributeError, OSError):  # not Linux, or not permitted: normal priority
    pass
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
                  "max": late[-1] if late else None, "stalls": stalls,
                  "realtime": realtime}))
""".replace("PRIORITY", str(PROBE_RT_PRIORITY))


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
        return {"p50": None, "p99": None, "max": None, "stalls": [], "realtime": False}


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
