"""Benchmark: how late a sleeping control loop wakes on a busy machine, by time slice.

What `companion.sched.time_slice` buys a companion (``companion run --slice-ms``) beside heavy
work on its computer: ``--hogs`` busy loops (default: one more than there are cores, at normal
priority, so that no core is ever free) keep the machine saturated while a probe thread sleeps
to the next 5 ms tick and records how late it woke. The probe runs in alternating rounds with
the kernel's default slice and with the short one, each on a fresh thread (a slice belongs to
the thread that asked for it). A short slice changes when a waking task preempts a running one,
not its share of the CPU.

The last line of output is one JSON object with ``wakeup_p50_ms_default``,
``wakeup_p99_ms_default``, ``wakeup_p50_ms_short``, ``wakeup_p99_ms_short`` (medians over the
rounds), ``p99_ratio`` (default over short) and ``slice_honoured`` (False on kernels before
6.12, which accept custom slices and ignore them).

    .venv/bin/python -m bench.wakeup [--rounds 5] [--samples 1000] [--hogs N] [--slice-ms 0.1]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from companion.sched import SLICE_MIN_S, current_slice_s, time_slice  # noqa: E402

PERIOD_S = 0.005
HOG = "while True: pass"


def probe(samples: int, slice_s: float) -> tuple[np.ndarray, str]:
    """Wake-up lateness (s) of `samples` sleeps to the next tick, on a fresh thread running
    in `slice_s` (0: the kernel's default), and what `time_slice` reported."""
    late = np.empty(samples)
    state: list[str] = []

    def body() -> None:
        state.append(time_slice(slice_s))
        t = time.monotonic()
        for k in range(samples):
            t += PERIOD_S
            wait = t - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            late[k] = time.monotonic() - t

    thread = threading.Thread(target=body, name="probe")
    thread.start()
    thread.join(timeout=10 * samples * PERIOD_S + 10)
    if thread.is_alive() or not state:
        raise RuntimeError("the probe thread did not finish")
    return late, state[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=5, help="rounds per arm (default 5)")
    ap.add_argument("--samples", type=int, default=1000, help="wake-ups per round (default 1000)")
    ap.add_argument("--hogs", type=int, default=(os.cpu_count() or 1) + 1, help="busy loops")
    ap.add_argument("--slice-ms", type=float, default=1e3 * SLICE_MIN_S, help="short slice")
    args = ap.parse_args()
    if args.rounds < 1 or args.samples < 10 or args.hogs < 0:
        ap.error("expected --rounds >= 1, --samples >= 10 and --hogs >= 0")
    short_s = 1e-3 * args.slice_ms

    hogs = [subprocess.Popen([sys.executable, "-c", HOG]) for _ in range(args.hogs)]
    figures: dict[str, list[float]] = {f"{q}_{arm}": [] for q in ("p50", "p99") for arm in "ds"}
    states = set()
    try:
        time.sleep(0.5)  # let the hogs start
        for r in range(args.rounds):
            for arm, slice_s in (("d", 0.0), ("s", short_s)):
                late, state = probe(args.samples, slice_s)
                states.add(state)
                p50, p99 = (1e3 * float(np.percentile(late, q)) for q in (50, 99))
                figures[f"p50_{arm}"].append(p50)
                figures[f"p99_{arm}"].append(p99)
                name = "default slice" if arm == "d" else f"{args.slice_ms:g} ms slice"
                print(
                    f"round {r + 1} {name:>15}: wake-up lateness p50 {p50:.3f} ms, p99 {p99:.3f} ms"
                )
    finally:
        for h in hogs:
            h.kill()
        for h in hogs:
            h.wait(timeout=10)

    med = {k: float(np.median(v)) for k, v in figures.items()}
    honoured = f"slice {args.slice_ms:.3g} ms" in states and current_slice_s() is not None
    print(
        f"{args.hogs} busy loops on {os.cpu_count()} cores, Linux {platform.release()}: "
        f"median p99 {med['p99_d']:.3f} ms with the default slice, {med['p99_s']:.3f} ms with "
        f"{args.slice_ms:g} ms ({med['p99_d'] / med['p99_s']:.1f}x); slices seen: {sorted(states)}"
    )
    print(
        json.dumps(
            {
                "wakeup_p50_ms_default": round(med["p50_d"], 4),
                "wakeup_p99_ms_default": round(med["p99_d"], 4),
                "wakeup_p50_ms_short": round(med["p50_s"], 4),
                "wakeup_p99_ms_short": round(med["p99_s"], 4),
                "p99_ratio": round(med["p99_d"] / med["p99_s"], 2),
                "slice_ms": args.slice_ms,
                "slice_honoured": honoured,
                "hogs": args.hogs,
                "kernel": platform.release(),
            }
        )
    )


if __name__ == "__main__":
    main()
