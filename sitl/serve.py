"""`sitl serve`: the scenario's simulated vehicles in (scaled) real time, one MAVLink endpoint each.

A `SitlServer` owns a `sitl.autopilot.Fleet` (physics + PX4-like flight controller) and one
`sitl.mavlink_server.VehicleEndpoint` per vehicle, and runs them in one thread: step the
physics to keep up with the wall clock times the speed factor, drain the UDP sockets between
chunks of steps (so setpoints are time-stamped to a rate-loop period), send the due
telemetry, sample the ground truth, record events. `serve()` is the CLI entry: it blocks until
SIGINT/SIGTERM and returns 0 after a clean stop.

Run folder (when `out_dir` is given): ``vehicle{i}.tlog`` (MAVLink of the offboard link,
readable by pymavlink's ``mavlogdump.py``), ``vehicle{i}_truth.csv`` (ground truth in the
scenario frame at ``sitl.truth_rate_hz``, simulation and wall-clock time, flushed every
second), ``events.jsonl`` (mode changes, arming, failsafes, collisions, ...; simulation time),
``sitl_stats.json`` (per-endpoint counters, rejected inputs by reason; written on stop).

For the launcher: `SitlServer(cfg, ...).start()` runs it in a background thread;
`snapshot()` and `events()` are safe to call from other threads; `stop()` ends it.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import selectors
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from types import FrameType, TracebackType
from typing import IO, Any

import numpy as np
from numpy.typing import NDArray

from companion.errors import ConfigError
from sitl.autopilot import Fleet
from sitl.mavlink_server import (
    DEFAULT_GCS_RATES_HZ,
    DEFAULT_ONBOARD_RATES_HZ,
    Link,
    VehicleEndpoint,
    open_tlog,
    open_udp,
)
from sitl.runlog import Event

__all__ = ["FleetSnapshot", "SitlServer", "TRUTH_COLUMNS", "read_truth", "serve"]

log = logging.getLogger(__name__)

TRUTH_COLUMNS = (
    "t",  # simulation time, s
    "wall",  # wall-clock time of the sample, s since the epoch (the swarm's shared clock)
    "x",
    "y",
    "z",
    "vx",
    "vy",
    "vz",
    "qw",
    "qx",
    "qy",
    "qz",
    "p",
    "q",
    "r",
    "armed",
    "crashed",
    "mode",
)
_MAX_LAG_S = 0.25  # further behind the wall clock than this: re-anchor instead of racing
_MAX_DATAGRAMS_PER_POLL = 256  # per socket, so a flood cannot starve the physics
_NOTABLE = {
    "mode",
    "arm",
    "disarm",
    "failsafe_hold",
    "failsafe_action",
    "collision",
    "crash",
    "vehicle_contact",
}


@dataclass(frozen=True, slots=True, eq=False)
class FleetSnapshot:
    """Ground truth of every vehicle at one instant (scenario frame, NED)."""

    t: float  # s, simulation time
    position: NDArray[np.float64]  # (N, 3), m
    velocity: NDArray[np.float64]  # (N, 3), m/s
    quaternion: NDArray[np.float64]  # (N, 4), (w, x, y, z)
    armed: NDArray[np.bool_]  # (N,)
    crashed: NDArray[np.bool_]  # (N,)
    modes: tuple[str, ...]  # PX4 mode names


class _TruthWriter:
    """Per-vehicle ground-truth CSV files, flushed about once a second."""

    def __init__(self, out_dir: Path, n: int) -> None:
        out_dir.mkdir(parents=True, exist_ok=True)
        self._files: list[IO[str]] = [
            open(out_dir / f"vehicle{i}_truth.csv", "w", newline="", encoding="utf-8")  # noqa: SIM115
            for i in range(n)
        ]
        self._writers = [csv.writer(f) for f in self._files]
        for w in self._writers:
            w.writerow(TRUTH_COLUMNS)
        self._last_flush = time.monotonic()

    def write(self, fleet: Fleet) -> None:
        rows = fleet.truth_row()
        wall = f"{time.time():.4f}"
        for i, w in enumerate(self._writers):
            r = rows[i]
            c = fleet.commanders[i]
            w.writerow(
                [f"{fleet.t:.4f}", wall]
                + [f"{v:.6g}" for v in r[:13]]
                + [int(c.armed), int(fleet.crashed(i)), c.mode.label]
            )
        now = time.monotonic()
        if now - self._last_flush >= 1.0:
            self.flush()
            self._last_flush = now

    def flush(self) -> None:
        for f in self._files:
            f.flush()

    def close(self) -> None:
        for f in self._files:
            f.close()


def read_truth(out_dir: Path, index: int) -> dict[str, NDArray[Any]]:
    """Load `vehicle{index}_truth.csv` of a run folder as columns (floats; `mode` as str)."""
    path = Path(out_dir) / f"vehicle{index}_truth.csv"
    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.reader(f))
    header, body = rows[0], rows[1:]
    cols: dict[str, NDArray[Any]] = {}
    for k, name in enumerate(header):
        values = [r[k] for r in body if len(r) == len(header)]
        cols[name] = np.array(values) if name == "mode" else np.array(values, dtype=np.float64)
    return cols


class SitlServer:
    """The fleet of a scenario served over UDP MAVLink in (scaled) real time.

    speed: simulated seconds per wall-clock second. Ports default to `[sitl]`
    (`mavlink_base_port` 14540 + i as the destination, `mavlink_bind_base_port` 14580 + i
    local, 0 = any free port); tests pass their own. gcs: also stream to `gcs_port`.
    """

    def __init__(
        self,
        cfg: Any,
        *,
        speed: float = 1.0,
        out_dir: Path | None = None,
        gcs: bool = False,
        fleet: Fleet | None = None,
        remote_ports: list[int] | None = None,
        bind_ports: list[int] | None = None,
        host: str = "127.0.0.1",
    ) -> None:
        if not (math.isfinite(speed) and speed > 0):
            raise ConfigError(f"--speed: expected a number > 0, got {speed!r}")
        s = cfg.sitl
        self.cfg = cfg
        self.speed = float(speed)
        self.fleet = fleet if fleet is not None else Fleet.from_config(cfg)
        n = self.fleet.n
        self.out_dir = Path(out_dir) if out_dir is not None else None
        remote = (
            remote_ports
            if remote_ports is not None
            else [s.mavlink_base_port + i for i in range(n)]
        )
        if bind_ports is not None:
            bind = bind_ports
        else:
            bind = [
                0 if s.mavlink_bind_base_port == 0 else s.mavlink_bind_base_port + i
                for i in range(n)
            ]
        if len(remote) != n or len(bind) != n:
            raise ConfigError(
                f"SitlServer: expected {n} remote and bind ports, got {len(remote)} and {len(bind)}"
            )
        self.endpoints: list[VehicleEndpoint] = []
        try:
            for i in range(n):
                links = [
                    Link(
                        "offboard",
                        open_udp(bind[i], host),
                        (host, remote[i]),
                        i + 1,
                        self._onboard_rates(),
                    )
                ]
                if gcs:
                    gport = 0 if s.gcs_bind_base_port == 0 else s.gcs_bind_base_port + i
                    links.append(
                        Link(
                            "gcs",
                            open_udp(gport, host),
                            (host, s.gcs_port),
                            i + 1,
                            dict(DEFAULT_GCS_RATES_HZ),
                        )
                    )
                tlog = open_tlog(self.out_dir, i) if self.out_dir is not None else None
                self.endpoints.append(VehicleEndpoint(self.fleet, i, links, tlog))
        except Exception:
            for ep in self.endpoints:
                ep.close()
            raise
        self._truth = _TruthWriter(self.out_dir, n) if self.out_dir is not None else None
        self._events_file: IO[str] | None = None
        if self.out_dir is not None:
            self._events_file = open(self.out_dir / "events.jsonl", "a", encoding="utf-8")  # noqa: SIM115
        self._events: list[Event] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._closed = False
        self._truth_period = 1.0 / s.truth_rate_hz
        self._next_truth = 0.0
        self.overruns = 0

    def _onboard_rates(self) -> dict[int, float]:
        rates = dict(DEFAULT_ONBOARD_RATES_HZ)
        rates[M_HIL] = self.cfg.sitl.hil_state_rate_hz
        return rates

    # -- addresses -----------------------------------------------------------------------------

    @property
    def ports(self) -> list[int]:
        """Local UDP port of each vehicle's offboard link (where it takes commands)."""
        return [ep.links[0].local_port for ep in self.endpoints]

    def describe(self) -> list[str]:
        lines = []
        for ep in self.endpoints:
            for link in ep.links:
                here = f"{link.sock.getsockname()[0]}:{link.local_port}"
                there = f"{link.remote[0]}:{link.remote[1]}"
                lines.append(
                    f"vehicle {ep.index} (system {ep.sys_id}) {link.name}: {here} -> {there}"
                )
        return lines

    # -- running -------------------------------------------------------------------------------

    def run(self, stop: threading.Event | None = None) -> None:
        """Serve until `stop` (or `self.stop()`) is set."""
        stop = stop if stop is not None else self._stop
        fleet = self.fleet
        dt = fleet.dt
        chunk = fleet.rate_every
        sel = selectors.DefaultSelector()
        for ep in self.endpoints:
            for link in ep.links:
                sel.register(link.sock, selectors.EVENT_READ, (ep, link))
        wall0 = time.monotonic()
        sim0 = fleet.t
        last_warn = -math.inf
        try:
            while not stop.is_set() and not self._stop.is_set():
                with self._lock:
                    now = time.monotonic()
                    behind = sim0 + (now - wall0) * self.speed - fleet.t
                    if behind > _MAX_LAG_S * max(1.0, self.speed):
                        # Cannot keep up: slow the simulation down rather than race to catch up.
                        self.overruns += 1
                        if now - last_warn > 10.0:
                            log.warning(
                                "simulation behind real time by %.2f s; slowing down", behind
                            )
                            last_warn = now
                        wall0, sim0 = now, fleet.t
                        behind = chunk * dt
                    steps = int(behind / dt + 1e-9)
                    while steps > 0:
                        k = min(steps, chunk)
                        fleet.step(k)
                        steps -= k
                        self._poll(sel)
                    self._poll(sel)
                    for ep in self.endpoints:
                        ep.service(fleet.t)
                    if self._truth is not None and fleet.t >= self._next_truth:
                        self._truth.write(fleet)
                        self._next_truth = fleet.t + self._truth_period
                    self._record_events()
                    wait = (fleet.t + chunk * dt - sim0) / self.speed + wall0 - time.monotonic()
                # A plain sleep, not a select on the sockets: they are read after every chunk
                # anyway, and a datagram would wake this thread for nothing (on a VM each wake-up
                # costs ~0.1 ms of CPU here and in the sender, x 25 vehicles x 20 Hz setpoints).
                if wait > 0.0:
                    time.sleep(min(wait, 0.01))
        finally:
            sel.close()

    def _poll(self, sel: selectors.BaseSelector) -> None:
        for key, _ in sel.select(0):
            ep, link = key.data
            for _ in range(_MAX_DATAGRAMS_PER_POLL):
                try:
                    data = link.sock.recv(65535)
                except BlockingIOError:
                    break
                except OSError:  # e.g. ICMP port unreachable reported on the socket
                    ep.stats.tx_errors += 1
                    break
                ep.receive(link, data)

    def _record_events(self) -> None:
        events = self.fleet.drain_events()
        if not events:
            return
        self._events.extend(events)
        for e in events:
            if e.kind in _NOTABLE:
                log.info("t=%.2f vehicle %d %s %s", e.t, e.vehicle, e.kind, e.detail)
            if self._events_file is not None:
                self._events_file.write(json.dumps(e.to_json()) + "\n")
        if self._events_file is not None:
            self._events_file.flush()

    def start(self) -> SitlServer:
        """Run in a background thread (daemon); returns self."""
        if self._thread is not None:
            raise RuntimeError("SitlServer already started")
        self._thread = threading.Thread(target=self.run, name="sitl-server", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the loop (and its thread), flush and close everything."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
        self.close()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        with self._lock:
            self._record_events()
            if self.out_dir is not None:
                stats = {
                    "t": self.fleet.t,
                    "overruns": self.overruns,
                    "vehicles": [
                        {
                            "vehicle": ep.index,
                            "system_id": ep.sys_id,
                            "ports": [link.local_port for link in ep.links],
                            "mavlink": ep.stats.to_json(),
                            "setpoints_rejected": dict(self.fleet.rejects(ep.index)),
                        }
                        for ep in self.endpoints
                    ],
                }
                (self.out_dir / "sitl_stats.json").write_text(
                    json.dumps(stats, indent=2), encoding="utf-8"
                )
            for ep in self.endpoints:
                ep.close()
            if self._truth is not None:
                self._truth.close()
            if self._events_file is not None:
                self._events_file.close()

    def __enter__(self) -> SitlServer:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    # -- observation (thread-safe) -----------------------------------------------------------

    def snapshot(self) -> FleetSnapshot:
        with self._lock:
            f = self.fleet
            st = f.state
            return FleetSnapshot(
                t=f.t,
                position=f.positions_scenario(),
                velocity=np.array(st.velocity),
                quaternion=np.array(st.quaternion),
                armed=np.array([c.armed for c in f.commanders]),
                crashed=np.array([f.crashed(i) for i in range(f.n)]),
                modes=tuple(c.mode.label for c in f.commanders),
            )

    def events(self) -> list[Event]:
        """Every event so far (mode changes, arming, failsafes, collisions, ...)."""
        with self._lock:
            self._record_events()
            return list(self._events)

    def call(self, fn: Any, *args: Any) -> Any:
        """Run fn(fleet, *args) under the server's lock (tests, the launcher)."""
        with self._lock:
            return fn(self.fleet, *args)


M_HIL = 115  # MAVLINK_MSG_ID_HIL_STATE_QUATERNION


def serve(cfg: Any, *, speed: float, out_dir: Path | None, gcs: bool) -> int:
    """`sitl serve`: run the scenario's vehicles until SIGINT/SIGTERM; 0 after a clean stop."""
    server = SitlServer(cfg, speed=speed, out_dir=out_dir, gcs=gcs)
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        for line in server.describe():
            log.info("%s", line)
        if out_dir is not None:
            log.info("writing telemetry logs and ground truth to %s", out_dir)
        print(
            f"sitl serve: {server.fleet.n} vehicles at speed x{speed:g}; Ctrl-C stops", flush=True
        )
        server.run(stop)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        server.close()
    print(f"sitl serve: stopped at t = {server.fleet.t:.1f} s", flush=True)
    return 0
