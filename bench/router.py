"""Benchmark of the network emulator (`sitl.router`) over loopback with real Zenoh.

A router process (`sitl.router.run_router`, as `sitl router` runs it) and one Zenoh client
session per vehicle (1 leader + 24 followers) in this process, on a sparse paper-like topology
(three modes, each a tree rooted at the one follower with leader access, every follower with one
or two in-neighbours, switching every 1.2 s):

1. **added latency**: d̄ = 0, no loss, every vehicle publishing at 50 Hz; arrival time at the
   receiver minus the sender's stamp (the whole client -> router -> client path);
2. **injected-delay accuracy**: d̄ = 0.1 s uniform; |arrival - scheduled delivery time| (the
   router attaches the scheduled time to every delivery);
3. **maximum sustained deliveries per second**: a full mesh (every message to every other
   follower), d̄ = 0, the publish rate doubled until the router falls behind (fewer than 99 % of
   the expected deliveries arrive, or a standing queue lifts the median latency above 5 ms).

Alongside, a separate process sleeping 1 ms in a loop measures how late the host itself wakes a
thread (``host_wakeup_*``) and records every stall over 2 ms, and every interval in which the
hypervisor stole CPU time from the VM (``host_cpu_stolen_s``, `bench/hoststall.py`). On a shared
VM such stalls (tens of ms, several per second, hitting every process) set the tail: each one
makes every message in flight late. The figures are reported as measured, and again without the
samples whose flight (sender's stamp to arrival, +- 1 ms) overlapped a host stall
(``*_without_host_stalls``). The exclusion judges the host, not the router: the probe is a
process of its own, so a router that is merely slow makes its samples late without any stall
being recorded; only CPU the router burns could delay the probe, and ``router_cpu_percent``
shows how much it uses. A message sent just after a stall, queued behind the backlog the stall
left, is *not* excluded. The router's own lateness (its put time minus the scheduled time,
measured inside the router, stalls included) is reported too (``*_router_p99_ms``), and so are
the two legs of the d̄ = 0 latency, split at the router's scheduled time, which is then its
arrival time (``*_inbound_p99_ms``: sender to router; ``*_outbound_p99_ms``: router to
receiver).

Figures go to stdout; the last line is one JSON object with ``added_latency_p50_ms``,
``added_latency_p99_ms``, ``delay_error_p99_ms``, ``max_deliveries_per_s`` (and more).
Run: ``.venv/bin/python -m bench.router [--quick]`` (about a minute; ``--quick`` about 30 s).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from bench import hoststall
from companion.config import ScenarioConfig, load, to_table, with_overrides
from companion.transport import open_session, tx_key
from companion.wire import Kind, encode
from sitl.ports import free_endpoint

ROOT = Path(__file__).resolve().parents[1]
N_FOLLOWERS = 24
PAYLOAD_LEN = 9  # the paper's point-mode signal (3 dim + 3 values, dim = 2)
ROUTER_SCRIPT = """
import json, sys
from pathlib import Path
from companion.config import parse
from sitl.router import run_router
cfg = parse(json.loads(Path(sys.argv[1]).read_text()))
raise SystemExit(run_router(cfg, listen=sys.argv[2], out_dir=Path(sys.argv[3]),
                            epoch=float(sys.argv[4])))
"""
REFINE_STEPS = 2  # bisections of the throughput ladder's last doubling (to within 19 %)
STALL_MARGIN_S = 0.001  # a sample "meets" a host stall if its flight overlaps it +- this


def sparse_modes(n: int) -> list[dict[str, Any]]:
    """Three modes; mode m is a binary tree over the followers rotated to start at its root
    1 + m n / 3 (the one follower with leader access), plus a chain edge into every other node."""
    modes = []
    for m in range(3):
        root = 1 + (m * n) // 3
        order = [1 + (root - 1 + k) % n for k in range(n)]
        edges = [[order[(c - 1) // 2], order[c]] for c in range(1, n)]
        edges += [
            [order[c - 1], order[c]] for c in range(3, n, 2) if order[c - 1] != order[(c - 1) // 2]
        ]
        modes.append({"edges": edges, "leader_access": [root]})
    return modes


def full_mesh(n: int) -> list[dict[str, Any]]:
    edges = [[a, b] for a in range(1, n + 1) for b in range(1, n + 1) if a != b]
    return [{"edges": edges, "leader_access": list(range(1, n + 1))}]


def scenario(modes: list[dict[str, Any]], **network: Any) -> ScenarioConfig:
    base = load(ROOT / "configs" / "paper.toml")
    angles = [360.0 * k / N_FOLLOWERS for k in range(N_FOLLOWERS)]
    return with_overrides(
        base,
        swarm={"name": "bench"},
        formation={"angles_deg": angles},
        network={"modes": modes, "switch_period_s": 1.2, **network},
    )


@contextmanager
def router_process(cfg: ScenarioConfig, endpoint: str, epoch: float) -> Iterator[dict[str, Any]]:
    """`run_router` in its own process (as `sitl router` runs it); the yielded dict receives
    the router's final statistics under "stats" when the block ends."""
    result: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="bench-router-") as tmp:
        cfg_path = Path(tmp) / "cfg.json"
        cfg_path.write_text(json.dumps(to_table(cfg)))
        out = Path(tmp) / "out"
        proc = subprocess.Popen(
            [sys.executable, "-c", ROUTER_SCRIPT, str(cfg_path), endpoint, str(out), repr(epoch)],
            stdout=subprocess.PIPE,
            text=True,
            cwd=ROOT,
            env={**os.environ, "PYTHONPATH": str(ROOT)},
        )
        try:
            assert proc.stdout is not None
            line = proc.stdout.readline()  # "router listening on ..." (blocks until ready)
            if "listening" not in line:
                raise RuntimeError(f"router did not start: {line!r}")
            result["pid"] = proc.pid
            yield result
        finally:
            proc.terminate()
            proc.communicate(timeout=10)
        stats_file = out / "router_stats.json"
        result["stats"] = json.loads(stats_file.read_text()) if stats_file.exists() else {}


RECEIVER_SCRIPT = """
import json, struct, sys, time
from companion.transport import enqueue_callback, open_session, rx_subscription
from companion.wire import HEADER
name, endpoint, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
samples = []  # (payload, attachment, arrival); appends are atomic, so no lock
def on(sample):
    t = time.time()
    att = sample.attachment
    samples.append((sample.payload.to_bytes(), None if att is None else att.to_bytes(), t))
sessions = [open_session("client", endpoint) for _ in range(n)]
subs = [s.declare_subscriber(rx_subscription(name, i), enqueue_callback(on))
        for i, s in enumerate(sessions, start=1)]
print("ready", flush=True)
taken = 0
for line in sys.stdin:
    if line.strip() == "settle":  # until nothing more arrives for 0.3 s (at most 5 s)
        deadline, count = time.monotonic() + 5.0, -1
        while len(samples) != count and time.monotonic() < deadline:
            count = len(samples)
            time.sleep(0.3)
        print("settled", flush=True)
        continue
    end = len(samples)
    rows = [(HEADER.unpack_from(p)[5], struct.unpack("<d", a)[0] if a else float("nan"), t)
            for p, a, t in samples[taken:end]]
    taken = end
    print(json.dumps(rows), flush=True)
for s in sessions:
    s.close()
"""


class Receivers:
    """The followers' receiving ends: a process of their own with one client session per
    receiver, as companions receive in processes apart from the senders (in this process, their
    callbacks would queue behind the 25 senders' puts for one Zenoh thread and the GIL).
    Callbacks only record (sender's stamp, scheduled time, arrival)."""

    def __init__(self, name: str, endpoint: str, n: int) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-c", RECEIVER_SCRIPT, name, endpoint, str(n)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=ROOT,
            env={**os.environ, "PYTHONPATH": str(ROOT)},
        )  # fmt: skip
        if self._ask(None) != "ready":
            raise RuntimeError("receivers did not start")

    def _ask(self, command: str | None) -> str:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        if command is not None:
            self.proc.stdin.write(command + "\n")
            self.proc.stdin.flush()
        return self.proc.stdout.readline().strip()

    def settle(self) -> None:
        """Wait until nothing more arrives for 0.3 s (at most 5 s)."""
        self._ask("settle")

    def take(self) -> np.ndarray:
        """What arrived since the last take: (K, 3) stamp, scheduled, arrival (s)."""
        return np.array(json.loads(self._ask("take")), dtype=np.float64).reshape(-1, 3)

    def close(self) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.close()
        self.proc.wait(timeout=10)


def publish_for(
    name: str, sessions: list[zenoh.Session], rate_hz: float, duration_s: float
) -> tuple[int, float]:
    """Every vehicle publishes at rate_hz for duration_s, staggered over the period; returns the
    number of messages and the achieved duration."""
    pubs = [
        s.declare_publisher(
            tx_key(name, v), express=True, congestion_control=zenoh.CongestionControl.BLOCK
        )
        for v, s in enumerate(sessions)
    ]
    kinds = [Kind.PARAMS] + [Kind.ESTIMATE] * (len(sessions) - 1)
    period = 1.0 / rate_hz
    slot = period / len(pubs)
    payload = np.zeros(PAYLOAD_LEN)
    t0 = time.time() + 0.05
    seq = 0
    sent = 0
    while True:
        tick = t0 + seq * period
        if tick - t0 >= duration_s:
            break
        seq += 1
        for v, pub in enumerate(pubs):
            due = tick + v * slot
            while (wait := due - time.time()) > 0:
                time.sleep(min(wait, 0.002))
            pub.put(encode(kinds[v], v, seq, time.time(), payload))
            sent += 1
    for p in pubs:
        p.undeclare()
    return sent, time.time() - t0


def run_phase(cfg: ScenarioConfig, rate_hz: float, duration_s: float) -> dict[str, Any]:
    """One router process, one publish run; latency and delivery figures."""
    name = cfg.swarm.name
    endpoint = free_endpoint()
    epoch = time.time()
    with router_process(cfg, endpoint, epoch) as router:
        receivers = Receivers(name, endpoint, N_FOLLOWERS)
        senders = [open_session("client", endpoint) for _ in range(N_FOLLOWERS + 1)]
        try:
            time.sleep(0.5)  # let the subscriptions propagate to the router
            receivers.take()
            cpu0 = cpu_seconds(router["pid"]), time.monotonic()
            probe = hoststall.start()
            sent, span = publish_for(name, senders, rate_hz, duration_s)
            cpu1 = cpu_seconds(router["pid"]), time.monotonic()
            receivers.settle()
            host = hoststall.stop(probe)  # after the last arrival, which it must judge too
            samples = receivers.take()
        finally:
            for s in senders:
                s.close()
            receivers.close()
    stats = router["stats"]
    stamps, sched, arrivals = samples.T
    # Samples in flight while the host stalled every process (seen by the wake-up probe).
    stalled = hoststall.overlapping(stamps, arrivals, host["stalls"], STALL_MARGIN_S)
    return {
        "sent": sent,
        "span_s": span,
        "received": len(samples),
        "router_delivered": stats.get("delivered"),
        "router_timing_ms": stats.get("timing_error_ms"),
        "router_cpu_percent": 100 * (cpu1[0] - cpu0[0]) / (cpu1[1] - cpu0[1]),
        "latency_ms": 1e3 * (arrivals - stamps),
        # With d_bar = 0 the scheduled time is when the router received it: the two legs.
        "inbound_ms": 1e3 * (sched - stamps),
        "outbound_ms": 1e3 * (arrivals - sched),
        "error_ms": 1e3 * np.abs(arrivals - sched),
        "host_wakeup_ms": [1e3 * host[k] for k in ("p50", "p99", "max")],
        "host_stall_s": hoststall.stalled_seconds(host),
        "host_cpu_stolen_s": host["steal_s"],
        "stalled": stalled,
    }


def cpu_seconds(pid: int) -> float:
    """CPU time (user + system, s) process `pid` has used so far (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def router_line(r: dict[str, Any]) -> str:
    t = r["router_timing_ms"] or {}
    if t.get("p50") is None:
        return "router put lateness n/a"
    return (
        f"router put lateness (in the router) p50 {t['p50']:.3f} ms, p99 {t['p99']:.2f} ms, "
        f"max {t['max']:.1f} ms; router CPU {r['router_cpu_percent']:.0f} %"
    )


def pct(x: np.ndarray, q: float) -> float:
    return float(np.percentile(x, q)) if x.size else float("nan")


def host_line(r: dict[str, Any]) -> str:
    p50, p99, mx = r["host_wakeup_ms"]
    share = 100 * float(np.mean(r["stalled"])) if len(r["stalled"]) else 0.0
    return (
        f"host wake-up lateness p50 {p50:.3f} ms, p99 {p99:.2f} ms, max {mx:.1f} ms, "
        f"stalled {r['host_stall_s']:.2f} s in all ({r['host_cpu_stolen_s']:.2f} s CPU stolen), "
        f"{share:.1f} % of samples in flight then"
    )


def calm(x: np.ndarray, r: dict[str, Any]) -> np.ndarray:
    """`x` without the samples that were in flight during a host stall."""
    return x[~r["stalled"]]


def main() -> int:
    ap = argparse.ArgumentParser(description="Benchmark of the lossy / delaying Zenoh router.")
    ap.add_argument("--quick", action="store_true", help="shorter phases")
    args = ap.parse_args()
    dur = 3.0 if args.quick else 8.0
    result: dict[str, Any] = {"load_average_start": os.getloadavg()[0]}

    cfg = scenario(sparse_modes(N_FOLLOWERS), delay_max_s=0.0)
    r = run_phase(cfg, 50.0, dur)
    lat = r["latency_ms"]
    print(
        f"[1] d_bar=0, 1+{N_FOLLOWERS} vehicles at 50 Hz, sparse topology: {r['sent']} sent, "
        f"{r['received']} deliveries ({r['received'] / r['span_s']:.0f}/s, router "
        f"{r['router_delivered']}); added latency p50 {pct(lat, 50):.3f} ms, "
        f"p99 {pct(lat, 99):.3f} ms, max {pct(lat, 100):.1f} ms; {router_line(r)}; {host_line(r)}"
    )
    quiet = calm(lat, r)
    print(
        f"    without the {int(r['stalled'].sum())} samples in flight during host stalls: "
        f"p50 {pct(quiet, 50):.3f} ms, p99 {pct(quiet, 99):.3f} ms, max {pct(quiet, 100):.2f} ms"
    )
    inbound, outbound = r["inbound_ms"], r["outbound_ms"]
    print(
        f"    legs: sender -> router p50 {pct(inbound, 50):.3f} ms, p99 {pct(inbound, 99):.2f} ms; "
        f"router -> receiver p50 {pct(outbound, 50):.3f} ms, p99 {pct(outbound, 99):.2f} ms"
    )
    result["added_latency_p50_ms"] = pct(lat, 50)
    result["added_latency_p99_ms"] = pct(lat, 99)
    result["added_latency_max_ms"] = pct(lat, 100)
    result["added_latency_p99_ms_without_host_stalls"] = pct(quiet, 99)
    result["added_latency_router_p99_ms"] = (r["router_timing_ms"] or {}).get("p99")
    result["added_latency_inbound_p99_ms"] = pct(inbound, 99)
    result["added_latency_outbound_p99_ms"] = pct(outbound, 99)
    result["router_cpu_percent"] = r["router_cpu_percent"]
    result["host_wakeup_p99_ms"] = r["host_wakeup_ms"][1]
    result["host_stall_s"] = r["host_stall_s"]
    result["host_cpu_stolen_s"] = r["host_cpu_stolen_s"]

    cfg = scenario(sparse_modes(N_FOLLOWERS), delay_max_s=0.1)
    r = run_phase(cfg, 50.0, dur)
    err, lat = r["error_ms"], r["latency_ms"]
    print(
        f"[2] d_bar=0.1 s uniform: {r['received']} deliveries; |delivered - scheduled| "
        f"p50 {pct(err, 50):.3f} ms, p99 {pct(err, 99):.3f} ms, max {pct(err, 100):.1f} ms; "
        f"delays {pct(lat, 0):.1f}..{pct(lat, 100):.1f} ms; {router_line(r)}; {host_line(r)}"
    )
    quiet = calm(err, r)
    print(
        f"    without the {int(r['stalled'].sum())} samples in flight during host stalls: "
        f"|delivered - scheduled| p99 {pct(quiet, 99):.3f} ms, max {pct(quiet, 100):.2f} ms"
    )
    result["delay_error_p50_ms"] = pct(err, 50)
    result["delay_error_p99_ms"] = pct(err, 99)
    result["delay_error_p99_ms_without_host_stalls"] = pct(quiet, 99)
    result["delay_error_router_p99_ms"] = (r["router_timing_ms"] or {}).get("p99")
    result["delivered_delay_max_ms"] = pct(lat, 100)

    cfg = scenario(full_mesh(N_FOLLOWERS), delay_max_s=0.0)

    def sustains(rate: float) -> tuple[bool, float]:
        r = run_phase(cfg, rate, min(dur, 4.0))
        # Each follower's message goes to the N - 1 others, the leader's to all N followers.
        rounds = r["sent"] / (N_FOLLOWERS + 1)
        expected = rounds * (N_FOLLOWERS * (N_FOLLOWERS - 1) + N_FOLLOWERS)
        ratio = r["received"] / expected
        p50, p99 = pct(r["latency_ms"], 50), pct(r["latency_ms"], 99)
        per_s = r["received"] / r["span_s"]
        # Falling behind builds a standing queue: the median latency then grows with the run.
        ok = ratio >= 0.99 and p50 <= 5.0
        print(
            f"[3] full mesh at {rate:.0f} Hz per vehicle: {per_s:.0f} deliveries/s, "
            f"{100 * ratio:.1f} % of expected, latency p50 {p50:.2f} ms p99 {p99:.1f} ms; "
            f"{router_line(r)} -> {'sustained' if ok else 'falls behind'}"
        )
        return ok, per_s

    # Double the rate until the router falls behind, then narrow the gap by bisection (on a
    # log scale) between the last rate it sustained and the first it did not.
    best, lo, hi, rate = 0.0, None, None, 5.0
    while rate <= 320.0:
        ok, per_s = sustains(rate)
        if not ok:
            hi = rate
            break
        best, lo = max(best, per_s), rate
        rate *= 2
    for _ in range(REFINE_STEPS):
        if lo is None or hi is None:
            break
        mid = math.sqrt(lo * hi)
        ok, per_s = sustains(mid)
        if ok:
            best, lo = max(best, per_s), mid
        else:
            hi = mid
    result["max_deliveries_per_s"] = best
    result["load_average_end"] = os.getloadavg()[0]
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
