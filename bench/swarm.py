"""Benchmark: the largest swarm `sitl up` flies in real time on this machine.

For N = 4, 8, 12, 16, 20, 24 followers (stopping after the first N that is not real time even
without the stalls' ticks, see below, unless ``--all``) it runs
`sitl up` — router, SITL fleet and N + 1 companion processes, all real — on a generated scenario:
a straight 8 m flight, N followers evenly spaced on a ring (wide enough that they never touch),
three topology modes of a chain 1 -> 2 -> ... -> N with the leader's access rotating over it
(Assumption 1 holds), no injected delay (d_bar = 0, so latency is the system's own).

Per N it reports, from the run folder and a probe:

- real time: follower deadline misses < 1 % of their control ticks and the pooled p99 of the
  followers' tick lateness (start of a tick after its scheduled time) <= 2 ms, during formation
  flight;
- CPU per companion process: its process CPU time (all threads) over formation flight, % of one
  core, the mean over companions; and what one follower tick costs, the CPU time of its loop's
  thread per tick over the whole run (``tick_cpu_p50_ms``, the median over followers), which
  separates what a tick costs from how long it waited for a core;
- s(t) end-to-end latency leader -> follower: a Zenoh probe in this process subscribed to every
  ``swarm/<name>/rx/*/0`` (what the router delivers to the followers) records arrival time minus
  the leader's stamp for every message (publish, router, delivery; not the follower's wait for
  its next tick, which is up to one period and is reported separately as the age at use).

Alongside each run a probe process sleeps 1 ms in a loop (as in `bench/router.py`) and records
every interval over 3 ms in which it was kept off the CPU, and every one in which the hypervisor
stole CPU time from the VM (``cpu_stolen_s_during_flight``): a stall of the host (a shared VM) or
of the whole machine (this swarm's own load and anything else running), which delays every
process at once. The tick lateness is reported as measured (the headline and the real-time
criterion) and again without the ticks that overlapped such a stall
(``*_without_stalls``, clearly a different figure: what the companions' own scheduling costs),
and ``max_realtime_followers_without_stalls`` is the largest N that meets the criterion on those
ticks and on the misses that met no stall (read off the series: a tick that overran skips the
next). At large N the swarm's own load starves the probe too, so that figure
flatters the swarm there; it tracks the code's cost from run to run, it does not replace the
criterion.

The last line of output is one JSON object with at least ``max_realtime_followers``,
``cpu_per_companion_pct``, ``s_latency_p50_ms`` and ``s_latency_p99_ms`` (those three at the
largest N that ran), plus the per-N details.

``--slice-ms MS`` runs the companions in time slices of MS ms (`companion.sched.time_slice`),
for comparing against the default; the followers' slice is in each run's
``follower_scheduling``.

    .venv/bin/python -m bench.swarm [--sizes 4,8,16,24] [--all] [--keep DIR] [--slice-ms MS]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench import hoststall  # noqa: E402
from companion.cli_common import slice_ms  # noqa: E402
from companion.config import load, parse, to_table  # noqa: E402
from companion.lifecycle import Phase  # noqa: E402
from companion.node import SERIES_COLUMNS, series_path  # noqa: E402
from companion.wire import HEADER, WireError, decode  # noqa: E402
from sitl.launch import read_series, write_scenario  # noqa: E402
from sitl.ports import loopback_overrides  # noqa: E402

SIZES = (4, 8, 12, 16, 20, 24)
STALL_MARGIN_S = 0.0005  # a tick "meets" a stall if [scheduled, started] overlaps it +- this
MISS_RATIO_MAX = 0.01
LATENESS_P99_MAX_MS = 2.0
COL = {name: k for k, name in enumerate(SERIES_COLUMNS)}


def scenario(n: int) -> dict[str, Any]:
    """The benchmark scenario for n followers as a config table (based on configs/paper.toml)."""
    table = to_table(load(ROOT / "configs" / "paper.toml"))
    # A ring on which neighbours stay >= 0.5 m apart (contact is at 0.2 m).
    d_nom = round(max(1.0, 0.5 / (2 * math.sin(math.pi / n))), 2)
    chain = [[i, i + 1] for i in range(1, n)]
    table["swarm"].update(name=f"bench{n}", start=[0.0, 0.0], goal=[8.0, 0.0], t_end_s=60.0, seed=1)
    table["obstacles"] = []
    table["formation"].update(
        angles_deg=[360.0 * k / n for k in range(n)], d_nom_m=d_nom, d_min_m=min(0.45, d_nom)
    )
    table["planner"].update(box_inflation_m=1.2 * d_nom + 0.5, max_speed_mps=0.7)
    table["network"].update(
        delay_max_s=0.0,
        skew_tolerance_s=0.1,
        modes=[
            {"edges": chain, "leader_access": [1]},
            {"edges": chain, "leader_access": [1 + n // 3]},
            {"edges": [*chain, [n, 1]], "leader_access": [1 + (2 * n) // 3]},
        ],
    )
    for section, values in loopback_overrides(n + 1).items():
        table[section].update(values)
    return table


class Probe:
    """Zenoh subscriber to what the router delivers from the leader: arrival - stamp, s."""

    def __init__(self, name: str, endpoint: str) -> None:
        from companion.transport import open_session  # noqa: PLC0415 - zenoh

        self.latency: list[float] = []
        self._lock = threading.Lock()
        self._session = open_session("client", endpoint, connect_timeout_s=10.0)
        self._sub = self._session.declare_subscriber(f"swarm/{name}/rx/*/0", self._on_sample)

    def _on_sample(self, sample: Any) -> None:
        now = time.time()
        data = sample.payload.to_bytes()
        try:
            msg = decode(data[: HEADER.size + 8 * HEADER.unpack_from(data)[6]])
        except (WireError, Exception):  # noqa: BLE001 - a probe never fails the benchmark
            return
        with self._lock:
            self.latency.append(now - msg.stamp)

    def close(self) -> None:
        self._sub.undeclare()
        self._session.close()


def _cpu_ticks(pid: int) -> int | None:
    """utime + stime of a process (clock ticks), None once it is gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat[stat.rindex(")") + 2 :].split()
    return int(fields[11]) + int(fields[12])


def _leader_events(run: Path) -> list[str]:
    path = series_path(run / "vehicles", 0, "events.jsonl")
    try:
        return [json.loads(ln)["kind"] for ln in path.read_text().splitlines() if ln.strip()]
    except (OSError, json.JSONDecodeError, KeyError):
        return []


def flight_misses(
    rows: np.ndarray, period_s: float, stalls: list[tuple[float, float]]
) -> tuple[int, int, int, int]:
    """Deadline misses in formation flight of one follower, read off its series (every tick's
    row, in order): a tick that overran skips the next tick(s) (`companion.clock.run_every`), so
    the scheduled times (start - lateness) of consecutive rows are more than one period apart.
    Returns (flight ticks, their misses, misses whose tick and overrun met a stall, flight ticks
    that met a stall)."""
    flying = rows[:, COL["phase"]] == Phase.FLYING.code
    start = rows[:, COL["t"]]
    sched = start - rows[:, COL["lateness"]]
    missed = np.diff(sched) > 1.5 * period_s
    # A miss spans its tick's scheduled time up to the start of the next tick that ran.
    met = hoststall.overlapping(sched[:-1], start[1:], stalls, STALL_MARGIN_S)
    ticks_met = hoststall.overlapping(sched, start, stalls, STALL_MARGIN_S)
    in_flight = flying[:-1]
    return (
        int(flying.sum()),
        int((missed & in_flight).sum()),
        int((missed & met & in_flight).sum()),
        int((ticks_met & flying).sum()),
    )


def run_size(n: int, work: Path, slice_ms: float = 0.0) -> dict[str, Any]:
    table = scenario(n)
    cfg = parse(table)
    cfg_path = write_scenario(cfg, work / f"bench{n}.toml")
    run = work / f"run{n}"
    out = (work / f"run{n}.out").open("wb")
    t0 = time.monotonic()
    proc = subprocess.Popen(
        [sys.executable, "-m", "sitl.cli", "--log-level", "WARNING", "up", str(cfg_path),
         "--out", str(run), "--no-plots", "--slice-ms", f"{slice_ms:g}"],
        stdout=out, stderr=subprocess.STDOUT, cwd=ROOT,
    )  # fmt: skip
    probe = None
    stall_probe = hoststall.start()
    shell_cpu: dict[str, float] = {}
    try:
        deadline = time.monotonic() + 120
        while not (run / "pids.json").exists():
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"sitl up did not start; see {work / f'run{n}.out'}")
            time.sleep(0.2)
        probe = Probe(cfg.swarm.name, cfg.network.router_endpoint)
        pids = json.loads((run / "pids.json").read_text())
        # CPU of the SITL and the router over formation flight (the companions report theirs).
        mark: tuple[float, dict[str, int | None]] | None = None
        deadline = time.monotonic() + 600
        while proc.poll() is None and time.monotonic() < deadline:
            kinds = _leader_events(run)
            if mark is None and "flying" in kinds:
                mark = (time.monotonic(), {k: _cpu_ticks(pids[k]) for k in ("sitl", "router")})
            if mark is not None and ("landing" in kinds or "failed" in kinds):
                wall = time.monotonic() - mark[0]
                hz = os.sysconf("SC_CLK_TCK")
                for k, c0 in mark[1].items():
                    c1 = _cpu_ticks(pids[k])
                    if c0 is not None and c1 is not None and wall > 0:
                        shell_cpu[k] = 100.0 * (c1 - c0) / hz / wall
                break
            time.sleep(0.2)
        proc.wait(timeout=max(1.0, deadline - time.monotonic()))
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        out.close()
        if probe is not None:
            probe.close()
        host = hoststall.stop(stall_probe)
    wall = time.monotonic() - t0
    metrics = (
        json.loads((run / "metrics.json").read_text()) if (run / "metrics.json").exists() else {}
    )
    summaries = [
        json.loads(series_path(run / "vehicles", i, "json").read_text()) for i in range(n + 1)
    ]
    ticks = sum(int(s["loop"]["ticks"]) for s in summaries[1:])
    misses = sum(int(s["loop"]["deadline_misses"]) for s in summaries[1:])
    series = [read_series(series_path(run / "vehicles", i, "f64")) for i in range(1, n + 1)]
    counted = [flight_misses(s, cfg.swarm.dt_s, host["stalls"]) for s in series]
    quiet_misses = sum(m - m_met for _, m, m_met, _ in counted)
    quiet_ticks = sum(t - t_met for t, _, _, t_met in counted)
    rows = np.concatenate([s[s[:, COL["phase"]] == Phase.FLYING.code] for s in series])
    late = rows[:, COL["lateness"]]
    stalled = hoststall.overlapping(
        rows[:, COL["t"]] - late, rows[:, COL["t"]], host["stalls"], STALL_MARGIN_S
    )
    quiet = late[~stalled]
    if rows.size:
        t_lo, t_hi = float(rows[:, COL["t"]].min()), float(rows[:, COL["t"]].max())
        stall_s = sum(max(0.0, min(b, t_hi) - max(a, t_lo)) for a, b in host["stalls"])
        stolen_s = sum(s for a, b, s in host["steals"] if t_lo <= b and a <= t_hi)
    else:
        stall_s = stolen_s = 0.0
    cpu = [s["cpu"]["flight_pct"] for s in summaries if "cpu" in s]
    tick_cpu = [[s["loop"][f"cpu_p{q}_ms"] for s in summaries[1:]] for q in (50, 99)]
    lat = np.asarray(probe.latency if probe is not None else [], dtype=np.float64)
    age = [s["leader_latency_ms"]["p50"] for s in summaries[1:] if s["leader_latency_ms"]["p50"]]
    p99_late = float(np.percentile(late, 99) * 1e3) if late.size else math.inf
    miss_ratio = misses / ticks if ticks else 1.0
    result = {
        "followers": n,
        "reached_goal": bool(metrics.get("reached_goal")),
        "collisions": metrics.get("collisions"),
        "follower_ticks": ticks,
        "deadline_miss_ratio": miss_ratio,
        "tick_lateness_p50_ms": float(np.percentile(late, 50) * 1e3) if late.size else None,
        "tick_lateness_p99_ms": p99_late,
        # Not the criterion: the same ticks without those that met a probe stall.
        "tick_lateness_p99_ms_without_stalls": (
            float(np.percentile(quiet, 99) * 1e3) if quiet.size else None
        ),
        # Not the criterion: formation-flight misses (from the series) that met no stall, over
        # the ticks that met none.
        "deadline_miss_ratio_without_stalls": quiet_misses / quiet_ticks if quiet_ticks else None,
        "ticks_meeting_stalls_pct": 100.0 * float(stalled.mean()) if stalled.size else None,
        "stall_s_during_flight": stall_s,
        "cpu_stolen_s_during_flight": stolen_s,  # by the hypervisor, from our virtual CPUs
        # What the followers' control loops ran at (`companion.sched`), e.g. "SCHED_FIFO 10".
        "follower_scheduling": sorted(
            {f"{s.get('scheduling')}, {s.get('time_slice')}" for s in summaries[1:]}
        ),
        "probe_wakeup_p50_ms": None if host["p50"] is None else 1e3 * host["p50"],
        "probe_wakeup_p99_ms": None if host["p99"] is None else 1e3 * host["p99"],
        "cpu_per_companion_pct": float(np.mean(cpu)) if cpu else None,
        # What a follower tick costs on its own (CPU time of the loop's thread, every tick of
        # the run), the median over followers: how much of the lateness is the work itself.
        "tick_cpu_p50_ms": float(np.median(tick_cpu[0])),
        "tick_cpu_p99_ms": float(np.median(tick_cpu[1])),
        "cpu_leader_pct": summaries[0].get("cpu", {}).get("flight_pct"),
        "cpu_sitl_pct": shell_cpu.get("sitl"),
        "cpu_router_pct": shell_cpu.get("router"),
        "s_latency_p50_ms": float(np.percentile(lat, 50) * 1e3) if lat.size else None,
        "s_latency_p99_ms": float(np.percentile(lat, 99) * 1e3) if lat.size else None,
        "s_latency_samples": int(lat.size),
        "s_age_at_use_p50_ms": float(np.median(age)) if age else None,
        "wall_s": wall,
    }
    result["realtime"] = bool(
        result["reached_goal"] and miss_ratio < MISS_RATIO_MAX and p99_late <= LATENESS_P99_MAX_MS
    )
    # Not the criterion: the same test on the ticks (and misses) that met no stall.
    quiet_p99 = result["tick_lateness_p99_ms_without_stalls"]
    quiet_ratio = result["deadline_miss_ratio_without_stalls"]
    result["realtime_without_stalls"] = bool(
        result["reached_goal"]
        and quiet_ratio is not None
        and quiet_ratio < MISS_RATIO_MAX
        and quiet_p99 is not None
        and quiet_p99 <= LATENESS_P99_MAX_MS
    )
    return result


def baseline_lateness_ms(seconds: float = 10.0) -> dict[str, float]:
    """Tick lateness of an empty 20 Hz loop (`companion.clock.run_every`) in a process of its
    own, before the swarm runs: what this machine's load alone costs the real-time criterion."""
    code = (
        "import asyncio, json\n"
        "from companion.clock import LoopStats, WallClock, run_every\n"
        "async def main():\n"
        "    st = LoopStats(0.05)\n"
        "    task = asyncio.ensure_future(run_every(0.05, WallClock(), lambda t: None, stats=st))\n"
        f"    await asyncio.sleep({seconds})\n"
        "    task.cancel()\n"
        "    print(json.dumps(st.summary()))\n"
        "asyncio.run(main())\n"
    )
    res = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=seconds + 60
    )
    s = json.loads(res.stdout.strip().splitlines()[-1])
    return {"p50_ms": s["lateness_p50_ms"], "p99_ms": s["lateness_p99_ms"]}


def _pct(ratio: float | None) -> str:
    return "n/a" if ratio is None else f"{100 * ratio:.2f}"


def _f(x: float | None, spec: str = ".2f") -> str:
    return "n/a" if x is None or not math.isfinite(x) else format(x, spec)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default=",".join(map(str, SIZES)), help="follower counts to try")
    ap.add_argument("--keep", type=Path, help="keep the run folders here")
    ap.add_argument("--all", action="store_true", help="run every size, even after a failure")
    ap.add_argument(
        "--slice-ms",
        type=slice_ms,
        default=0.0,
        help="the companions' time slice (`sitl up --slice-ms`; default 0: the kernel's)",
    )
    args = ap.parse_args()
    sizes = [int(v) for v in args.sizes.split(",") if v.strip()]
    baseline = baseline_lateness_ms()
    print(
        f"machine baseline (empty 20 Hz loop): lateness p50/p99 {baseline['p50_ms']:.2f}/"
        f"{baseline['p99_ms']:.2f} ms, load average {os.getloadavg()[0]:.2f}",
        flush=True,
    )
    results: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="bench-swarm-") as tmp:
        work = args.keep if args.keep is not None else Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        for n in sizes:
            r = run_size(n, work, args.slice_ms)
            results.append(r)
            print(
                f"N={n:3d}  real time {'yes' if r['realtime'] else 'NO '} "
                f"(without stalls {'yes' if r['realtime_without_stalls'] else 'no'})  misses "
                f"{100 * r['deadline_miss_ratio']:.2f} %  lateness p50/p99 "
                f"{_f(r['tick_lateness_p50_ms'])}/{_f(r['tick_lateness_p99_ms'])} ms  "
                f"CPU/companion {_f(r['cpu_per_companion_pct'], '.1f')} %  tick CPU p50/p99 "
                f"{_f(r['tick_cpu_p50_ms'])}/{_f(r['tick_cpu_p99_ms'])} ms  s latency p50/p99 "
                f"{_f(r['s_latency_p50_ms'])}/{_f(r['s_latency_p99_ms'])} ms  "
                f"SITL/router CPU {_f(r['cpu_sitl_pct'], '.0f')}/"
                f"{_f(r['cpu_router_pct'], '.0f')} %  "
                f"goal {r['reached_goal']}  ({r['wall_s']:.0f} s)",
                flush=True,
            )
            print(
                f"        stalls (probe off the CPU > 2 ms) {r['stall_s_during_flight']:.2f} s of "
                f"the flight, met by {_f(r['ticks_meeting_stalls_pct'], '.1f')} % of ticks; "
                f"without those ticks lateness p99 {_f(r['tick_lateness_p99_ms_without_stalls'])}"
                f" ms, misses {_pct(r['deadline_miss_ratio_without_stalls'])} % (not the "
                f"criterion); probe wake-up p50/p99 "
                f"{_f(r['probe_wakeup_p50_ms'])}/{_f(r['probe_wakeup_p99_ms'])} ms; follower "
                f"loops at {', '.join(r['follower_scheduling'])}",
                flush=True,
            )
            # A size that fails even without the stalls' ticks fails on its own cost: so would
            # every larger one.
            if not r["realtime_without_stalls"] and not r["realtime"] and not args.all:
                break
    ok = [r["followers"] for r in results if r["realtime"]]
    ok_quiet = [r["followers"] for r in results if r["realtime_without_stalls"]]
    last = results[-1]
    best = next((r for r in results if r["followers"] == max(ok)), last) if ok else last
    print(
        json.dumps(
            {
                "max_realtime_followers": max(ok) if ok else 0,
                # Not the criterion: the largest N real time on the ticks that met no stall.
                "max_realtime_followers_without_stalls": max(ok_quiet) if ok_quiet else 0,
                "cpu_per_companion_pct": best["cpu_per_companion_pct"],
                "tick_cpu_p50_ms": best["tick_cpu_p50_ms"],
                "s_latency_p50_ms": best["s_latency_p50_ms"],
                "s_latency_p99_ms": best["s_latency_p99_ms"],
                "tick_lateness_p99_ms": best["tick_lateness_p99_ms"],
                # Not the criterion: without the ticks that met a stall of the whole machine.
                "tick_lateness_p99_ms_without_stalls": best["tick_lateness_p99_ms_without_stalls"],
                "baseline_lateness_ms": baseline,
                "criteria": {
                    "deadline_miss_ratio_max": MISS_RATIO_MAX,
                    "tick_lateness_p99_max_ms": LATENESS_P99_MAX_MS,
                },
                "runs": results,
            }
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
