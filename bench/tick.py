"""Benchmark: what one follower control tick costs, apart from the machine it runs on.

`bench.swarm` reports a follower tick's CPU time inside a flying swarm (``tick_cpu_p50_ms``,
~1.2 ms on the 2-core test VM), which mixes what the code does with what the machine charges for
it. Here one follower `companion.node.Companion` of the 24-follower benchmark scenario ticks in
this process, alone, on its real estimator, reference, tracker, wire format and logs; its
network is the in-memory `companion.transport.LoopbackNetwork` (its leader and its in-neighbour
publish every tick) and its vehicle a `FakeVehicle` that integrates the commanded velocity, so no
socket is involved. The follower is put into formation flight directly and its control tick
(`Companion._tick`, what `companion.clock.run_every` calls) is called by hand. The tick runs twice:

1. **warm**: tick after tick, back to back: the code's own cost;
2. **paced**: one tick per control period, sleeping in between as the control loop does:
   the same code after the process slept, when its caches and TLB entries have gone cold (other
   work ran, here or in other guests of the host, or an idle core slept deeply);
   ``paced_over_warm`` says how much that costs on this machine.

Alongside, the first UDP syscalls a tick makes (a receive, the receive that finds the socket
empty, a send; what `companion.link_pymavlink` does for telemetry and the setpoint) are timed the
same two ways (``udp_syscalls_us_*``): the kernel's code goes cold too.

The last line of output is one JSON object with ``tick_cpu_p50_ms_warm``,
``tick_cpu_p99_ms_warm``, ``tick_cpu_p50_ms_paced``, ``tick_cpu_p99_ms_paced``,
``paced_over_warm`` (ratio of the p50s), ``udp_syscalls_us_warm`` and ``udp_syscalls_us_paced``
(medians).

    .venv/bin/python -m bench.tick [--ticks 3000] [--paced-ticks 400]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import socket
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.swarm import scenario  # noqa: E402
from companion.cli_common import limit_math_threads  # noqa: E402
from companion.clock import ManualClock  # noqa: E402
from companion.config import ScenarioConfig, parse, spawn_positions  # noqa: E402
from companion.frames import vehicle_frame  # noqa: E402
from companion.lifecycle import Phase, Supervisor, initial_estimate  # noqa: E402
from companion.node import Companion, TransportNet  # noqa: E402
from companion.params import Layout  # noqa: E402
from companion.reference import signal_size  # noqa: E402
from companion.transport import LoopbackNetwork  # noqa: E402
from companion.vehicle_link import (  # noqa: E402
    Autopilot,
    LandedState,
    SystemStatus,
    VehicleTelemetry,
)
from companion.wire import Rules, StatusReport  # noqa: E402

N_FOLLOWERS = 24
# A follower of the chain; it hears its in-neighbour and the leader (the in-memory network does
# not gate by topology: the tick mixes two inputs, as at a follower with leader access).
VEHICLE = 5
STATUS_EVERY = 5  # ticks between the leader's statuses (4 Hz at 20 Hz, as companions send)


class FakeVehicle:
    """The two calls a flying tick makes on its `VehicleLink`: telemetry of a vehicle that
    flies the commanded velocity exactly (p' = v), and the setpoint that commands it."""

    def __init__(self, clock: ManualClock, position_ned: NDArray[np.float64]) -> None:
        self.clock = clock
        self.pos = np.array(position_ned, dtype=np.float64)
        self.vel = np.zeros(3)
        self.t = clock.now()

    def telemetry(self) -> VehicleTelemetry:
        now = self.clock.now()
        self.pos = self.pos + self.vel * (now - self.t)
        self.t = now
        return VehicleTelemetry(
            t=now,
            system_id=VEHICLE + 1,
            autopilot=Autopilot.PX4,
            position_ned=self.pos,
            velocity_ned=self.vel,
            position_age_s=0.01,
            attitude=np.array([1.0, 0.0, 0.0, 0.0]),
            angular_velocity_frd=np.zeros(3),
            armed=True,
            flight_mode="OFFBOARD",
            custom_mode=0,
            landed_state=LandedState.IN_AIR,
            system_status=SystemStatus.ACTIVE,
            heartbeat_age_s=0.1,
            global_position=np.full(3, np.nan),
            home=np.full(3, np.nan),
            statustext=(),
            messages_received=1,
            malformed=0,
        )

    def set_setpoint(
        self,
        pos: NDArray[np.float64] | None = None,
        vel: NDArray[np.float64] | None = None,
        acc: NDArray[np.float64] | None = None,
        yaw: float | None = None,
        yaw_rate: float | None = None,
    ) -> None:
        if vel is not None:
            self.vel = np.array(vel, dtype=np.float64)


class Bench:
    """A follower in formation flight and the two peers it hears, on a manual clock."""

    def __init__(self, cfg: ScenarioConfig, out_dir: Path) -> None:
        layout = Layout(
            cfg.planner.segments, cfg.planner.degree, cfg.swarm.dim, cfg.formation.size_model
        )
        rules = Rules.for_data(
            cfg.network, cfg.n_followers + 1, signal_size(cfg.estimator.mode, layout)
        )
        self.clock = ManualClock(1.8e9)  # a wall-clock-like time base
        self.net = LoopbackNetwork(cfg.n_followers + 1)

        def attach(v: int) -> TransportNet:
            return TransportNet(self.net.attach(v, rules), self.net.statuses)

        self.dt = cfg.swarm.dt_s
        start = self.clock.now()
        self.peers = {v: attach(v) for v in (0, VEHICLE - 1)}
        spawn = vehicle_frame(cfg, VEHICLE).to_local(spawn_positions(cfg)[VEHICLE])
        vehicle = FakeVehicle(self.clock, spawn)
        # FakeVehicle has the two calls of VehicleLink a flying tick makes.
        node = Companion(cfg, VEHICLE, vehicle, attach(VEHICLE), clock=self.clock, out_dir=out_dir)
        node.start_time = start
        node.sup = Supervisor(Phase.FLYING, start)
        node._begin_formation()
        self.node = node
        self.signal = initial_estimate(
            cfg, layout, cfg.estimator.mode, start, np.random.default_rng(0)
        )
        self.leader_status = StatusReport(phase=Phase.FLYING.code, start_time_s=start)
        self.k = 0

    def tick(self) -> float:
        """Advance one period: the peers publish, the follower ticks; its tick's CPU time, s."""
        self.clock.advance(self.dt)
        now = self.clock.now()
        for peer in self.peers.values():
            peer.publish(self.signal, now - 0.002)
        if self.k % STATUS_EVERY == 0:
            self.peers[0].publish_status(self.leader_status, now - 0.002)
        self.k += 1
        c0 = time.thread_time()
        self.node._tick(now)
        cpu = time.thread_time() - c0
        if self.node.sup.phase is not Phase.FLYING:
            raise RuntimeError(f"the benchmark follower left formation flight: {self.node.sup}")
        return cpu


def udp_syscalls_s(rx: socket.socket, tx: socket.socket, sink: socket.socket) -> float:
    """One receive of a waiting datagram, one that finds the socket empty, one send: wall s."""
    tx.sendto(b"\0" * 40, rx.getsockname())
    t0 = time.perf_counter()
    rx.recv(512)
    with contextlib.suppress(BlockingIOError):
        rx.recv(512)
    tx.sendto(b"\0" * 60, sink.getsockname())
    elapsed = time.perf_counter() - t0
    sink.recv(512)
    return elapsed


def paced(fn: Callable[[], float], n: int, period: float) -> list[float]:
    """fn() once per period, sleeping to the next period's start in between."""
    out = []
    t_next = time.perf_counter()
    for _ in range(n):
        t_next += period
        time.sleep(max(0.0, t_next - time.perf_counter()))
        out.append(fn())
    return out


def pct(x: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(x), q))


def main() -> int:
    ap = argparse.ArgumentParser(description="CPU cost of one follower control tick.")
    ap.add_argument("--ticks", type=int, default=3000, help="warm ticks (back to back)")
    ap.add_argument("--paced-ticks", type=int, default=400, help="ticks at the control period")
    args = ap.parse_args()
    if args.ticks < 100 or args.paced_ticks < 100:
        ap.error("--ticks and --paced-ticks: expected at least 100 each")
    limit_math_threads()
    cfg = parse(scenario(N_FOLLOWERS))
    with tempfile.TemporaryDirectory(prefix="bench-tick-") as tmp:
        bench = Bench(cfg, Path(tmp))
        for _ in range(200):  # past the estimator's transient, caches filled
            bench.tick()
        warm = [bench.tick() for _ in range(args.ticks)]
        cold = paced(bench.tick, args.paced_ticks, bench.dt)
        bench.node.logs.close()

    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(3)]
    rx, tx, sink = socks
    for s in (rx, sink):
        s.bind(("127.0.0.1", 0))
    rx.setblocking(False)
    try:
        udp_warm = [udp_syscalls_s(rx, tx, sink) for _ in range(args.ticks)]
        udp_cold = paced(lambda: udp_syscalls_s(rx, tx, sink), args.paced_ticks // 2, bench.dt)
    finally:
        for s in socks:
            s.close()

    result = {
        "tick_cpu_p50_ms_warm": 1e3 * pct(warm, 50),
        "tick_cpu_p99_ms_warm": 1e3 * pct(warm, 99),
        "tick_cpu_p50_ms_paced": 1e3 * pct(cold, 50),
        "tick_cpu_p99_ms_paced": 1e3 * pct(cold, 99),
        "paced_over_warm": pct(cold, 50) / pct(warm, 50),
        "udp_syscalls_us_warm": 1e6 * pct(udp_warm, 50),
        "udp_syscalls_us_paced": 1e6 * pct(udp_cold, 50),
        "period_ms": 1e3 * bench.dt,
        "followers": N_FOLLOWERS,
    }
    print(
        f"follower tick ({N_FOLLOWERS}-follower scenario, in memory): CPU p50/p99 "
        f"{result['tick_cpu_p50_ms_warm']:.3f}/{result['tick_cpu_p99_ms_warm']:.3f} ms back to "
        f"back, {result['tick_cpu_p50_ms_paced']:.3f}/{result['tick_cpu_p99_ms_paced']:.3f} ms "
        f"at one tick per {result['period_ms']:.0f} ms ({result['paced_over_warm']:.1f}x)"
    )
    print(
        f"UDP receive + empty receive + send: {result['udp_syscalls_us_warm']:.1f} us back to "
        f"back, {result['udp_syscalls_us_paced']:.1f} us after sleeping a period (medians)"
    )
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
