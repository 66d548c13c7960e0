"""The companion process of one vehicle: the leader and follower loops (paper Sections 3 and 5).

One `Companion` flies one vehicle through its `VehicleLink` and talks to the swarm through a
`SwarmNet` (Zenoh in production, `companion.transport`). It is one `asyncio.TaskGroup`:

- **lifecycle**: connect (heartbeat, retries), wait for a position estimate, arm, take off to the
  scenario altitude, pre-stream a hover setpoint and switch to offboard control, wait for the
  swarm's start time, fly, land at the end (or on a failsafe), disarm (`companion.lifecycle`
  decides, this module awaits);
- **control loop** every ``swarm.dt_s`` (`companion.clock.run_every`):
  leader — the active plan's p_r^(j)(t), d_r(t) (eq. 15, Section 3.2), the Section 5 law or
  feed-forward setpoints, the mission's end; follower — the fresh messages (no older than
  d_bar + the skew tolerance), the estimator step (17)-(18), the reconstruction (21), the
  tracker, its setpoint, and ŝ_i published. Velocity-law setpoints carry the law's time
  derivative as acceleration feedforward (`companion.lifecycle.tracking_setpoint`) so that the
  autopilot's velocity loop does not add its own lag to the Section 5 single integrator (a
  backend without velocity + acceleration targets flies without it);
- **leader replanner**: every ``planner.replan_period_s`` a new plan from the reference state at
  the next replan time, computed in a worker thread ahead of that time (eq. 12-16; on
  `PlanningError` the last plan stays, DESIGN.md section 5);
- **leader publisher**: s(t) (or, in estimation mode ``point``, the reference point the estimator
  expects, `companion.reference.leader_signal`) at ``network.publish_rate_hz``;
- **status**: the visible lifecycle state and counters (`companion.wire.StatusReport`) on
  ``swarm/<name>/status/<id>`` four times a second (a follower in formation flight twice;
  from the control ticks once they run, so it never delays one); the leader's carries the swarm
  start time (chosen once every follower is ready, aligned with the router's topology cycle) and,
  by its phase, the end of the mission, which every follower follows.

Frames: the scenario frame (NED) inside, each autopilot's local NED frame at the link (a
translation by the spawn origin, `companion.frames`). Time: the shared wall clock.

Per-vehicle logs go to the run folder (`out_dir`): ``vehicle-<id>.f64`` (float64 rows of
`SERIES_COLUMNS`, flushed every second so a killed process loses at most a second),
``vehicle-<id>.events.jsonl``, the leader's ``vehicle-0.replans.jsonl`` (`ReplanRecord` JSON) and
``vehicle-<id>.json`` (summary written at exit: loop timing, message counters, latencies).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import gc
import json
import logging
import math
import signal
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Protocol

import numpy as np
from numpy.typing import NDArray

from companion.clock import Clock, LoopStats, WallClock, phased_start, run_every
from companion.config import ScenarioConfig, spawn_positions
from companion.errors import CompanionError, ConfigError, LinkError, PlanningError
from companion.estimator import EstimatorGains
from companion.formation import formation_directions
from companion.frames import VehicleFrame, vehicle_frame
from companion.lifecycle import (
    Failsafe,
    LeaderMission,
    MissionState,
    Phase,
    Setpoint,
    Supervisor,
    TickInputs,
    Tracking,
    align_start,
    choose_start_time,
    estimator_tick,
    fresh_mask,
    hold_setpoint,
    initial_estimate,
    lift,
    role_of,
    supervise,
    tracking_setpoint,
)
from companion.obstacles import obstacles_from_config
from companion.params import Layout, reference_derivatives
from companion.reference import leader_signal, reconstruct, signal_size
from companion.sched import (
    DEFAULT_SLICE,
    check_rt_priority,
    check_slice,
    realtime,
    time_slice,
)
from companion.topology import Schedule
from companion.tracker import RepulsionField, obstacle_repulsion
from companion.transport import StatusSample, Transport
from companion.vehicle_link import VehicleLink, VehicleTelemetry
from companion.wire import Message, StatusReport

log = logging.getLogger(__name__)

__all__ = [
    "SERIES_COLUMNS",
    "Companion",
    "SwarmNet",
    "TransportNet",
    "open_swarm_net",
    "run_companion",
    "series_path",
]

# One row per control tick, scenario frame NED, SI units; NaN = not defined in that phase.
# leader: r = i = p_r (its reference), d = d_r; follower: r = p_hat_r, d = d_hat_r,
# i = p_hat_r,i (eq. 21, the reference it flies). mu = a fresh leader message was held,
# n_fresh = fresh inputs (leader + neighbours), info_age = age of the newest leader information.
SERIES_COLUMNS = (
    "t", "phase", "px", "py", "pz", "vx", "vy", "vz", "rx", "ry", "rz", "d",
    "ix", "iy", "iz", "mu", "n_fresh", "info_age", "lateness",
)  # fmt: skip
STATUS_PERIOD_S = 0.25
# A follower's own status in formation flight: only the leader (its router watch: 8 Hz or more
# from 4+ followers) and the launcher's view read it, and every status reaches every companion
# (N^2 deliveries, each a wake-up of a Zenoh thread), so it goes out at half the rate then.
FOLLOWER_FLIGHT_STATUS_PERIOD_S = 0.5
FLUSH_PERIOD_S = 1.0
# After a tick that started over T_stale / 2 late, the leader waits this long before it judges
# the followers silent: one follower status period in flight plus one refresh of its cache.
STATUS_GRACE_S = FOLLOWER_FLIGHT_STATUS_PERIOD_S + STATUS_PERIOD_S
CONNECT_TIMEOUT_S = 10.0
CONNECT_RETRIES = 3
POSITION_TIMEOUT_S = 90.0
ARM_TIMEOUT_S = 60.0
TAKEOFF_TIMEOUT_S = 45.0
LAND_TIMEOUT_S = 60.0
PLAN_AHEAD_S = 0.4  # a replan is computed this long before it takes effect
EXIT_OK, EXIT_FAILURE, EXIT_STOPPED = 0, 1, 130


def series_path(out_dir: Path, vehicle_id: int, suffix: str) -> Path:
    """Where vehicle `vehicle_id`'s `suffix` log lives in a run folder (f64, json, events.jsonl,
    replans.jsonl)."""
    return Path(out_dir) / f"vehicle-{vehicle_id}.{suffix}"


# --- what the node needs from the network ------------------------------------------------------


class SwarmNet(Protocol):
    """The swarm network as a companion uses it: its own data channel (`companion.transport`)
    plus everyone's status (`companion.transport.SwarmMonitor`, or a `LoopbackNetwork`)."""

    def publish(self, payload: NDArray[np.float64], stamp: float) -> int: ...

    def latest(self, now: float) -> Mapping[int, Message]: ...

    def publish_status(self, report: StatusReport, stamp: float) -> None: ...

    def statuses(self) -> Mapping[int, StatusSample]: ...

    def counters(self) -> dict[str, Any]: ...

    def net_stats(self) -> Mapping[str, Any] | None: ...

    def close(self) -> None: ...


class TransportNet:
    """`SwarmNet` from a `companion.transport.Transport` and a source of statuses."""

    def __init__(
        self,
        transport: Transport,
        statuses: Callable[[], Mapping[int, StatusSample]],
        closers: Sequence[Callable[[], None]] = (),
        net_stats: Callable[[], Mapping[str, Any] | None] | None = None,
    ) -> None:
        self.transport = transport
        self._statuses = statuses
        self._closers = closers
        self._net_stats = net_stats

    def publish(self, payload: NDArray[np.float64], stamp: float) -> int:
        return self.transport.publish(payload, stamp)

    def latest(self, now: float) -> Mapping[int, Message]:
        return self.transport.latest(now)

    def publish_status(self, report: StatusReport, stamp: float) -> None:
        self.transport.publish_status(report, stamp)

    def statuses(self) -> Mapping[int, StatusSample]:
        return self._statuses()

    def counters(self) -> dict[str, Any]:
        return self.transport.stats().as_messages()

    def net_stats(self) -> Mapping[str, Any] | None:
        """The router's newest statistics (its schedule epoch), None without a router."""
        return self._net_stats() if self._net_stats is not None else None

    def close(self) -> None:
        for close in self._closers:  # first: they may borrow the transport's session
            close()
        self.transport.close()


# --- logs ----------------------------------------------------------------------------------------


class _Logs:
    """The per-vehicle files of a run folder (None = no logging)."""

    def __init__(self, out_dir: Path | None, vehicle_id: int) -> None:
        self.out_dir = out_dir
        self.vehicle_id = vehicle_id
        self._rows: list[NDArray[np.float64]] = []
        self._series: IO[bytes] | None = None
        self._events: IO[str] | None = None
        self._replans: IO[str] | None = None
        if out_dir is not None:
            out_dir.mkdir(parents=True, exist_ok=True)
            # Append-only raw float64 rows: a killed process leaves at most a partial last row.
            self._series = series_path(out_dir, vehicle_id, "f64").open("wb")
            self._events = series_path(out_dir, vehicle_id, "events.jsonl").open("w")
            if vehicle_id == 0:
                self._replans = series_path(out_dir, vehicle_id, "replans.jsonl").open("w")

    def row(self, values: NDArray[np.float64]) -> None:
        if self._series is not None:
            self._rows.append(values)

    def event(self, t: float, kind: str, detail: str = "") -> None:
        if self._events is not None:
            rec = {"t": t, "vehicle": self.vehicle_id, "kind": kind, "detail": detail}
            self._events.write(json.dumps(rec) + "\n")
            self._events.flush()

    def replan(self, record: Mapping[str, Any]) -> None:
        if self._replans is not None:
            self._replans.write(json.dumps(record) + "\n")
            self._replans.flush()

    def flush(self) -> None:
        if self._series is not None and self._rows:
            self._series.write(np.concatenate(self._rows).astype("<f8").tobytes())
            self._series.flush()
            self._rows.clear()

    def summary(self, data: Mapping[str, Any]) -> None:
        if self.out_dir is not None:
            path = series_path(self.out_dir, self.vehicle_id, "json")
            path.write_text(json.dumps(data, indent=2, default=_json_default) + "\n")

    def close(self) -> None:
        self.flush()
        for fh in (self._series, self._events, self._replans):
            if fh is not None:
                fh.close()
        self._series = self._events = self._replans = None


def _json_default(x: Any) -> Any:
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _vec(x: NDArray[np.float64] | None) -> list[float] | None:
    if x is None or not np.all(np.isfinite(x)):
        return None
    return [round(float(v), 4) for v in x]


def _replan_json(t: float, plan: Any) -> dict[str, Any]:
    """The `sitl.runlog.ReplanRecord` JSON of an adopted plan (the companion never imports sitl)."""
    return {
        "t": t,
        "replan": plan.params.replan,
        "d_k": plan.d_k,
        "status": "ok",
        "total_ms": plan.stats.total_ms,
        "path": np.asarray(plan.path).tolist(),
        "polytopes": [{"A": P.A.tolist(), "b": P.b.tolist()} for P in plan.corridor.polytopes],
    }


def _failed_replan_json(t: float, replan: int, reason: str, dim: int) -> dict[str, Any]:
    return {
        "t": t,
        "replan": replan,
        "d_k": None,
        "status": f"failed: {reason}",
        "total_ms": None,
        "path": np.zeros((0, dim)).tolist(),
        "polytopes": [],
    }


# --- the node -------------------------------------------------------------------------------------


@dataclass
class _LeaderState:
    planner: Any  # companion.planner.Planner (imported lazily: osqp is a leader-only dependency)
    layout: Layout
    mission: LeaderMission | None = None
    plan: Any = None  # the active Plan
    s: NDArray[np.float64] | None = None  # its vector
    pending: deque[Any] = field(default_factory=deque)  # computed plans waiting for their t0
    replan: int = 0
    waiting_since: float | None = None
    plan_error: str | None = None
    last_ref: NDArray[np.float64] | None = None  # (3,) last p_r flown, scenario frame


@dataclass
class _FollowerState:
    layout: Layout
    direction: NDArray[np.float64]  # c_i, (dim,)
    estimate: NDArray[np.float64] | None = None
    t_prev: float = math.nan
    last_input: float = -math.inf  # stamp of the newest fresh input used
    last_ref: NDArray[np.float64] | None = None  # (3,) last implemented reference, scenario frame
    leader_seq: int = -1
    latency_s: deque[float] = field(default_factory=lambda: deque(maxlen=20000))
    mission_over: bool = False


class Companion:
    """One vehicle's companion: leader (vehicle 0) or follower (1..N) by config.

    `run()` returns the exit code: 0 mission complete and landed, 1 failure (link lost, landed by
    a failsafe, refused command), 130 stopped by SIGINT/SIGTERM (landed, logs flushed)."""

    def __init__(
        self,
        cfg: ScenarioConfig,
        vehicle_id: int,
        link: VehicleLink,
        net: SwarmNet,
        *,
        clock: Clock | None = None,
        out_dir: Path | None = None,
        rt_priority: int | None = None,
        time_slice: str = DEFAULT_SLICE,
    ) -> None:
        n = cfg.n_followers
        if not 0 <= vehicle_id <= n:
            raise ConfigError(f"--vehicle: expected a vehicle id in 0..{n}, got {vehicle_id}")
        if rt_priority is not None:
            try:
                check_rt_priority(rt_priority)
            except ValueError as exc:
                raise ConfigError(f"--rt-priority: {exc}") from None
        self.cfg = cfg
        self.id = vehicle_id
        self.rt_priority = rt_priority
        self.scheduling = "normal"  # what the control loop ran at (`companion.sched.realtime`)
        self.time_slice = time_slice  # what the process asked for and got (`sched.time_slice`)
        self.role = role_of(vehicle_id)
        self.link = link
        self.net = net
        self.clock: Clock = clock if clock is not None else WallClock()
        self.frame: VehicleFrame = vehicle_frame(cfg, vehicle_id)
        self.dim = cfg.swarm.dim
        self.spawn = spawn_positions(cfg)[vehicle_id]  # scenario frame, at the flight altitude
        self.z_ref = -cfg.swarm.altitude_m if self.dim == 2 else None
        self.failsafe = Failsafe.from_config(cfg)
        if vehicle_id == 0:
            # The leader's reference runs on while it holds: it lands rather than resumes.
            self.failsafe = dataclasses.replace(self.failsafe, resume=False)
        self.law = Tracking.from_config(cfg, vehicle_id)
        self.gains = EstimatorGains.from_config(cfg.estimator)
        self.mode = cfg.estimator.mode
        # Fresh = no older than the validator's stale limit: d_bar plus the clock-skew tolerance
        # (wire.Rules.for_data), so a value delivered with the largest delay stays usable.
        self.fresh_s = cfg.network.delay_max_s + cfg.network.skew_tolerance_s
        self.predict = self.mode == "point" and cfg.estimator.predict
        self.plan_aware = self.mode == "params" and cfg.estimator.plan_aware
        self.repulsion = RepulsionField.of(obstacles_from_config(cfg))
        self.sup = Supervisor(Phase.CONNECTING, self.clock.now())
        self.loop_stats = LoopStats(period_s=cfg.swarm.dt_s)
        self.logs = _Logs(out_dir, vehicle_id)
        self.start_time: float | None = None
        self.stop_requested = False
        self.exit_code = EXIT_OK
        self._finished = asyncio.Event()
        self._landing: asyncio.Task[None] | None = None
        self._landed = False
        self._tg: asyncio.TaskGroup | None = None
        self._flying_setpoint: Setpoint | None = None
        self._feedforward_ok = True  # the link takes velocity + acceleration setpoints
        self._leader_seen = -math.inf  # stamp of the leader's newest status (followers)
        # Set while no control tick runs: the status loop does the status work only then.
        self._control_idle = asyncio.Event()
        self._control_idle.set()
        # CPU of this process (all threads) during formation flight, for the benchmark.
        self._cpu_mark: tuple[float, float] | None = None
        self._cpu_flight: tuple[float, float] | None = None
        self._ticks = 0
        self._status_every = max(1, round(STATUS_PERIOD_S / cfg.swarm.dt_s))
        # The leader's router watch needs some follower's status well within T_stale.
        flight_status_s = min(FOLLOWER_FLIGHT_STATUS_PERIOD_S, 0.5 * self.failsafe.stale_s)
        self._flight_status_every = max(1, round(flight_status_s / cfg.swarm.dt_s))
        if cfg.n_followers < 4:  # a few followers, one of them lost: keep the full rate
            self._flight_status_every = self._status_every
        self._next_flush = self.clock.now() + FLUSH_PERIOD_S
        # Everyone's status, refreshed by the status loop (4 Hz is plenty for a start time and
        # the mission state; validating every status each tick would cost the tick budget).
        self._statuses: Mapping[int, StatusSample] = {}
        self._stalled_at = -math.inf  # the leader's last tick that started > T_stale / 2 late
        self._row = np.full(len(SERIES_COLUMNS), np.nan)
        layout = Layout(
            cfg.planner.segments, cfg.planner.degree, self.dim, cfg.formation.size_model
        )
        self.leader: _LeaderState | None = None
        self.follower: _FollowerState | None = None
        if vehicle_id == 0:
            from companion.planner import Planner  # noqa: PLC0415 - osqp only on the leader

            self.leader = _LeaderState(Planner(cfg), layout)
        else:
            c = formation_directions(cfg.formation.angles_deg, self.dim, cfg.formation.azimuth_deg)
            self.follower = _FollowerState(layout, c[vehicle_id - 1])
        self.signal_size = signal_size(self.mode, layout)
        schedule = Schedule.from_config(cfg.network, n, np.random.default_rng(cfg.swarm.seed))
        self._period = schedule.period if schedule.kind == "periodic" else None

    # --- phases --------------------------------------------------------------------------------

    def _enter(self, phase: Phase, reason: str = "") -> None:
        if phase is self.sup.phase:
            return
        t = self.clock.now()
        note = f" ({reason})" if reason else ""
        level = logging.ERROR if phase is Phase.FAILED else logging.INFO
        log.log(level, "%s -> %s%s", self.sup.phase.value, phase.value, note)
        self.logs.event(t, phase.value, reason)
        self.sup = Supervisor(phase, t, reason)

    def request_stop(self) -> None:
        """SIGINT/SIGTERM: land (or abort the pre-flight), flush the logs, exit."""
        if not self.stop_requested:
            log.warning("stop requested: landing")
            self.stop_requested = True
            self.logs.event(self.clock.now(), "stop_requested")

    # --- the process ------------------------------------------------------------------------------

    async def run(self) -> int:
        """Fly the mission and return the exit code; a `CompanionError` (the vehicle refused or
        went silent) is re-raised after the logs and the summary are written."""
        failure: CompanionError | None = None
        try:
            async with asyncio.TaskGroup() as tg:
                self._tg = tg
                status = tg.create_task(self._status_loop(), name="status")
                try:
                    await self._mission(tg)
                finally:
                    status.cancel()
        except* CompanionError as group:
            failure = group.exceptions[0]  # type: ignore[assignment]
        finally:
            gc.unfreeze()  # frozen for the flight (`_mission`); collectable again after it
        if failure is not None:
            self._enter(Phase.FAILED, str(failure))
            self.exit_code = EXIT_FAILURE
            self._publish_status()
        self._write_summary()
        with contextlib.suppress(CompanionError):
            await self.link.close()
        if failure is not None:
            raise failure
        return self.exit_code

    async def _mission(self, tg: asyncio.TaskGroup) -> None:
        warm: asyncio.Task[None] | None = None
        if self.leader is not None:
            # The roadmap and cost-to-go take a while: build them while the vehicle gets ready.
            warm = tg.create_task(asyncio.to_thread(self._warm_planner), name="planner-warmup")
        preflight = tg.create_task(self._preflight(), name="preflight")
        while not preflight.done():
            if self.stop_requested:
                preflight.cancel()
                break
            await asyncio.wait({preflight}, timeout=0.1)
        if preflight.cancelled() or self.stop_requested:
            with contextlib.suppress(asyncio.CancelledError):
                await preflight
            if warm is not None:
                await warm
            await self._abort_preflight()
            return
        preflight.result()  # re-raises a LinkError
        helpers: list[asyncio.Task[Any]] = []
        if warm is not None:
            await warm
        # A full collection walks every object of the process (zenoh, pymavlink's dialect,
        # numpy, the planner): 10-60 ms on this VM, a late tick whenever one runs. Everything
        # alive now lives as long as the process: leave it out of the collector's walks.
        gc.collect()
        gc.freeze()
        if self.leader is not None:
            helpers.append(tg.create_task(self._replanner(), name="replanner"))
            helpers.append(tg.create_task(self._publisher(), name="publisher"))
        dt = self.cfg.swarm.dt_s
        start = phased_start(self.clock.now(), dt, self._phase(0.0))
        # The loop's thread is real-time while it flies (`companion.sched`): the control tick,
        # the leader's publisher and the link reads run on it; the planner does not.
        with realtime(self.rt_priority) as self.scheduling:
            helpers.append(
                tg.create_task(
                    run_every(dt, self.clock, self._tick, stats=self.loop_stats, start=start),
                    name="control",
                )
            )
            await self._finished.wait()
        self._control_idle.set()
        for task in helpers:
            task.cancel()
        if self._landing is not None and not self._landing.done():
            with contextlib.suppress(asyncio.CancelledError):
                await self._landing
        if self.sup.phase is Phase.LANDED:
            try:
                await self.link.disarm()
            except LinkError as exc:
                log.warning("disarm: %s", exc)

    def _phase(self, shift: float) -> float:
        """This vehicle's share of a period, (id + shift) / (N + 1) in [0, 1): the companions on
        one machine tick in turn (`companion.clock.phased_start`)."""
        return ((self.id + shift) / (self.cfg.n_followers + 1)) % 1.0

    def _warm_planner(self) -> None:
        assert self.leader is not None
        self.leader.planner.warm_up()  # roadmap, cost-to-go and OSQP set-ups, before flight

    async def _preflight(self) -> None:
        link = self.link
        self._enter(Phase.CONNECTING, link.url)
        await link.connect(CONNECT_TIMEOUT_S, CONNECT_RETRIES)
        self._enter(Phase.WAIT_POSITION)
        tel = await link.wait_position_estimate(POSITION_TIMEOUT_S)
        here = self.frame.to_scenario(tel.position_ned)
        offset = float(np.linalg.norm((here - self.spawn)[:2]))
        if offset > 1.0:
            log.warning(
                "vehicle is %.2f m from its spawn point %s (scenario frame): are the spawn "
                "offsets right?",
                offset,
                np.round(self.spawn, 2).tolist(),
            )
        self._enter(Phase.ARMING)
        await link.arm(ARM_TIMEOUT_S)
        altitude = float(self.frame.origin[2] - self.spawn[2])
        self._enter(Phase.TAKEOFF, f"{altitude:.2f} m")
        await link.takeoff(altitude, TAKEOFF_TIMEOUT_S)
        self._enter(Phase.OFFBOARD)
        self._send(hold_setpoint(self.spawn))
        await link.start_offboard()
        self._enter(Phase.WAIT_START)
        if self.leader is not None:
            self.leader.waiting_since = self.clock.now()

    async def _abort_preflight(self) -> None:
        """A stop during the pre-flight: land if the vehicle got into the air, then disarm."""
        tel = self._telemetry()
        if tel is not None and tel.in_air:
            self._enter(Phase.LANDING, "stop requested")
            await self.link.land(LAND_TIMEOUT_S)
        if tel is not None and tel.armed:
            await self.link.disarm()
        self._enter(Phase.LANDED, "stopped before the flight")
        self.exit_code = EXIT_STOPPED

    def _telemetry(self) -> VehicleTelemetry | None:
        try:
            return self.link.telemetry()
        except LinkError:
            return None

    # --- the control tick ----------------------------------------------------------------------

    def _tick(self, t_tick: float) -> None:
        now = self.clock.now()
        tel = self.link.telemetry()
        p = self.frame.to_scenario(tel.position_ned)
        row = self._row
        row.fill(np.nan)
        row[0] = now
        row[2:5] = p
        row[5:8] = tel.velocity_ned
        row[18] = now - t_tick
        if self.leader is not None:
            inputs = self._leader_tick(now, p, tel)
        else:
            inputs = self._follower_tick(now, p, tel)
        before = self.sup.phase
        nxt = supervise(self.sup, inputs, self.failsafe)
        if nxt.phase is not before:
            self._enter(nxt.phase, nxt.reason)
            self._on_transition(before, nxt.phase)
            if nxt.phase is Phase.FLYING and before is Phase.WAIT_START:
                # The first formation tick flies already (reference, setpoint, the row).
                if self.leader is not None:
                    self._leader_flight(now, p, tel)
                elif self.follower is not None and self.follower.estimate is not None:
                    self._follower_flight(now, p, tel)
        row[1] = self.sup.phase.code
        self._command(p)
        self.logs.row(row.copy())
        self._control_idle.clear()
        self._ticks += 1
        if self._ticks % self._status_every == 0:
            quiet = self.follower is not None and self.sup.phase in _FORMATION
            self._status_work(publish=not quiet or self._ticks % self._flight_status_every == 0)

    def _common_inputs(self, now: float, tel: VehicleTelemetry) -> dict[str, Any]:
        return {
            "t": now,
            "heartbeat_age_s": tel.heartbeat_age_s,
            "start_time": self.start_time,
            "stop_requested": self.stop_requested,
            "landed": self._landed,
        }

    def _on_transition(self, before: Phase, after: Phase) -> None:
        if after is Phase.FLYING and before is Phase.WAIT_START:
            self._begin_formation()
            self._cpu_mark = (time.monotonic(), time.process_time())
        mark = self._cpu_mark
        if after in (Phase.LANDING, Phase.FAILED) and self._cpu_flight is None and mark is not None:
            self._cpu_flight = (time.monotonic() - mark[0], time.process_time() - mark[1])
        if after is Phase.HOLD:
            self.logs.event(self.clock.now(), "failsafe_hold", self.sup.reason)
        if after is Phase.FLYING and before is Phase.HOLD:
            self.logs.event(self.clock.now(), "resume", self.sup.reason)
        if after is Phase.LANDING and self._tg is not None:
            self.exit_code = self._landing_outcome()
            self._landing = self._tg.create_task(self._land(), name="landing")
        if after is Phase.FAILED:
            self.exit_code = EXIT_FAILURE
            self._finished.set()
        if after is Phase.LANDED:
            self._finished.set()

    async def _land(self) -> None:
        try:
            await self.link.land(LAND_TIMEOUT_S)
        except LinkError as exc:
            self.logs.event(self.clock.now(), "land_failed", str(exc))
            self.exit_code = EXIT_FAILURE
            self._enter(Phase.FAILED, f"landing: {exc}")
            self._finished.set()
            return
        self._landed = True

    def _landing_outcome(self) -> int:
        """The exit code a landing that starts now stands for: 0 when the mission is over (the
        leader: it completed), 130 for a requested stop, 1 for a failsafe or a timeout."""
        if self.stop_requested:
            return EXIT_STOPPED
        if self.leader is not None:
            m = self.leader.mission
            return EXIT_OK if m is not None and m.state is MissionState.COMPLETE else EXIT_FAILURE
        assert self.follower is not None
        return EXIT_OK if self.follower.mission_over else EXIT_FAILURE

    def _command(self, p: NDArray[np.float64]) -> None:
        phase = self.sup.phase
        if phase in (Phase.OFFBOARD, Phase.WAIT_START):
            self._send(hold_setpoint(self.spawn))
        elif phase is Phase.HOLD:
            holder = self.follower if self.follower is not None else self.leader
            last = holder.last_ref if holder is not None else None
            self._send(hold_setpoint(last if last is not None else p))
        elif phase is Phase.FLYING and self._flying_setpoint is not None:
            self._send(self._flying_setpoint)

    def _send(self, sp: Setpoint) -> None:
        acc = sp.acc if self._feedforward_ok or sp.vel is None or sp.pos is not None else None
        try:
            self.link.set_setpoint(
                pos=None if sp.pos is None else self.frame.to_local(sp.pos),
                vel=sp.vel,
                acc=acc,
                yaw=sp.yaw,
            )
        except ValueError as exc:
            if acc is None or sp.vel is None:
                raise
            # A backend without velocity + acceleration targets (MAVSDK's Offboard): fly the
            # velocity law without its acceleration feedforward.
            log.info("acceleration feedforward off: %s", exc)
            self._feedforward_ok = False
            self.link.set_setpoint(vel=sp.vel, yaw=sp.yaw)

    # --- leader -------------------------------------------------------------------------------

    def _leader_tick(self, now: float, p: NDArray[np.float64], tel: VehicleTelemetry) -> TickInputs:
        L = self.leader
        assert L is not None
        if self.start_time is None and self.sup.phase is Phase.WAIT_START:
            self._maybe_start(now, L)
        self._flying_setpoint = None
        if self.sup.phase in (Phase.FLYING, Phase.LANDING):
            self._leader_flight(now, p, tel)
        over = L.mission is not None and L.mission.over
        if L.plan_error is not None:
            over = True  # the very first plan failed: there is nothing to fly
        info_age = 0.0
        if self.start_time is not None and self.cfg.n_followers and self.sup.phase in _FORMATION:
            info_age = self._followers_silent_for(now)
            if info_age > self.failsafe.stale_s:
                # The cache is refreshed at the status rate: look at the newest before holding.
                self._refresh_statuses()
                info_age = self._followers_silent_for(now)
            if self._row[18] > self.failsafe.stale_s / 2:
                # This tick starts more than T_stale / 2 late: this process (or the whole host)
                # was kept off the CPU, and the followers' statuses sent meanwhile may still be
                # on their way. A leader that holds does not resume, and the followers fly on
                # around it, so judge silence only once the statuses had time to come in.
                self._stalled_at = now
            if now - self._stalled_at < STATUS_GRACE_S:
                info_age = 0.0
        return TickInputs(info_age_s=info_age, mission_over=over, **self._common_inputs(now, tel))

    def _followers_silent_for(self, now: float) -> float:
        """How long no status came from any follower in formation (since the start): when the
        swarm network is gone (the router died) the followers are holding, and flying on would
        run the leader into the ones ahead of it."""
        assert self.start_time is not None
        others = [st for v, st in self._statuses.items() if v != 0]
        # Followers that said they are landing, landed or failed are out of the way.
        if others and all(st.report.phase in _OUT_OF_FORMATION for st in others):
            return 0.0
        heard = max((st.stamp for st in others), default=-math.inf)
        return now - max(heard, self.start_time)

    def _leader_flight(self, now: float, p: NDArray[np.float64], tel: VehicleTelemetry) -> None:
        """The leader's p_r(t), d_r(t) from the plan in effect, its setpoint, the mission's end."""
        L = self.leader
        assert L is not None
        row = self._row
        s = self._active_plan(now)
        if s is None:
            return
        pr, dr = reference_derivatives(s, L.layout, now, 2)
        ref3 = lift(pr[0], self.z_ref if self.z_ref is not None else 0.0)
        row[8:11] = ref3
        row[11] = dr[0]
        row[12:15] = ref3
        if self.sup.phase is Phase.FLYING:
            self._flying_setpoint = tracking_setpoint(
                self.law, p, pr, self.z_ref, velocity=tel.velocity_ned
            )
            L.last_ref = ref3
        if L.mission is not None and not L.mission.over:
            L.mission = L.mission.update(now, p, bool(L.plan.final), L.plan.params.t_end)
            if L.mission.over:
                self.logs.event(now, "mission_" + L.mission.state.value)
                log.info("mission %s", L.mission.state.value)

    def _maybe_start(self, now: float, L: _LeaderState) -> None:
        ready = {
            vid
            for vid, st in self._statuses.items()
            if vid != 0 and st.report.phase in (Phase.WAIT_START.code, Phase.FLYING.code)
        }
        since = L.waiting_since if L.waiting_since is not None else now
        start = choose_start_time(now, ready, self.cfg.n_followers, since)
        if start is None:
            return
        stats = self.net.net_stats()
        epoch = stats.get("epoch") if stats is not None else None
        start = align_start(start, epoch if isinstance(epoch, int | float) else None, self._period)
        self.start_time = start
        sw = self.cfg.swarm
        L.mission = LeaderMission(start, sw.t_end_s, sw.goal, sw.goal_tolerance_m)
        log.info(
            "swarm start time in %.1f s (%d/%d followers ready)",
            start - now,
            len(ready),
            self.cfg.n_followers,
        )
        self.logs.event(now, "start_time", f"{start:.3f}")
        self._publish_status()  # tell everyone at once rather than at the next status tick

    def _active_plan(self, t: float) -> NDArray[np.float64] | None:
        """The vector of the plan in effect at t, adopting a computed plan once its t0 comes."""
        L = self.leader
        assert L is not None
        while L.pending and L.pending[0].params.t0 <= t:
            plan = L.pending.popleft()
            L.plan, L.s = plan, plan.params.to_vector()
            self.logs.replan(_replan_json(plan.params.t0, plan))
            log.info(
                "replan %d adopted: d_k %.3f m, %.1f ms%s",
                plan.params.replan,
                plan.d_k,
                plan.stats.total_ms,
                ", final" if plan.final else "",
            )
        return L.s

    async def _replanner(self) -> None:
        """Plans every T_replan from the reference state [p, v, a] at the next replan time, in a
        worker thread PLAN_AHEAD_S early so the plan is there when its time comes."""
        L = self.leader
        assert L is not None
        while self.start_time is None:
            await asyncio.sleep(0.05)
        t_start = self.start_time
        start = np.zeros((3, self.dim))
        start[0] = self.cfg.swarm.start
        try:
            first = await asyncio.to_thread(L.planner.plan, t_start, start, None, 0)
        except PlanningError as exc:
            log.error("the first plan failed: %s", exc)
            L.plan_error = str(exc)
            self.logs.replan(_failed_replan_json(t_start, 0, str(exc), self.dim))
            self.logs.event(self.clock.now(), "replan_failed", str(exc))
            return
        L.pending.append(first)
        period = self.cfg.planner.replan_period_s
        k = 1
        while L.mission is None or not L.mission.over:
            t_k = t_start + k * period
            await self.clock.sleep_until(t_k - PLAN_AHEAD_S)
            if L.mission is not None and L.mission.over:
                return
            base = L.pending[-1] if L.pending else L.plan
            state, _ = reference_derivatives(base.params.to_vector(), L.layout, t_k, 2)
            index = L.replan + 1
            try:
                plan = await asyncio.to_thread(L.planner.plan, t_k, state, base.params.size, index)
            except PlanningError as exc:
                log.warning("replan %d failed, keeping the last plan: %s", index, exc)
                self.logs.replan(_failed_replan_json(t_k, index, str(exc), self.dim))
                self.logs.event(self.clock.now(), "replan_failed", str(exc))
            else:
                L.replan = index
                late = self.clock.now() - t_k
                if late > 0:
                    log.warning("replan %d ready %.0f ms after its start time", index, 1e3 * late)
                L.pending.append(plan)
            k += 1

    async def _publisher(self) -> None:
        """s(t) (or the reference point) at network.publish_rate_hz once a plan is in effect."""
        L = self.leader
        assert L is not None

        def publish(_t: float) -> None:
            now = self.clock.now()
            s = self._active_plan(now)
            if s is None or self.sup.phase is not Phase.FLYING:
                return
            self.net.publish(leader_signal(self.mode, s, L.layout, now), now)

        period = 1.0 / self.cfg.network.publish_rate_hz
        # Half a slot after the leader's own control tick, so the two do not delay each other.
        start = phased_start(self.clock.now(), period, self._phase(0.5))
        await run_every(period, self.clock, publish, start=start)

    # --- follower -----------------------------------------------------------------------------

    def _begin_formation(self) -> None:
        F = self.follower
        if F is None or self.start_time is None:
            return
        rng = np.random.default_rng([self.cfg.swarm.seed, self.id])
        F.estimate = initial_estimate(self.cfg, F.layout, self.mode, self.start_time, rng)
        F.t_prev = max(self.start_time, self.clock.now())
        # The initial estimate is what the config says about t_start: fresh as of then.
        F.last_input = self.start_time

    def _follower_tick(
        self, now: float, p: NDArray[np.float64], tel: VehicleTelemetry
    ) -> TickInputs:
        F = self.follower
        assert F is not None
        row = self._row
        lead = self._statuses.get(0)
        leader_seen = -math.inf
        if lead is not None:
            leader_seen = lead.stamp
            st = lead.report.start_time_s
            if self.start_time is None and st > 0:
                self.start_time = float(st)
                log.info("swarm start time in %.1f s", self.start_time - now)
                self.logs.event(now, "start_time", f"{self.start_time:.3f}")
            if lead.report.phase in _LEADER_DONE and not F.mission_over:
                F.mission_over = True
                self.logs.event(now, "mission_over", f"leader {_PHASE_NAMES[lead.report.phase]}")
        self._flying_setpoint = None
        self._leader_seen = leader_seen
        info_age = 0.0
        if F.estimate is not None and self.sup.phase in (Phase.FLYING, Phase.HOLD):
            info_age = self._follower_flight(now, p, tel)
        row[17] = info_age
        return TickInputs(
            info_age_s=info_age, mission_over=F.mission_over, **self._common_inputs(now, tel)
        )

    def _follower_flight(self, now: float, p: NDArray[np.float64], tel: VehicleTelemetry) -> float:
        """Estimator step, reconstruction (21), setpoint; returns the leader information age."""
        F = self.follower
        assert F is not None and F.estimate is not None
        row = self._row
        self._estimate(now, F)
        # Leader information is gone when neither fresh inputs nor the leader's own status
        # arrive (the leader died, or the network did): either one going stale counts.
        start = self.start_time if self.start_time is not None else now
        info_age = max(now - F.last_input, now - max(self._leader_seen, start))
        p_hat, d_hat, ref = reconstruct(
            self.mode, F.estimate[None, :], now, F.layout, F.direction[None, :]
        )
        zf = self.z_ref if self.z_ref is not None else 0.0
        row[8:11] = lift(p_hat[0, 0], zf)
        row[11] = d_hat[0, 0]
        ref3 = lift(ref[0, 0], zf)
        row[12:15] = ref3
        if self.sup.phase is Phase.FLYING:
            fc = self.cfg.followers
            rep = obstacle_repulsion(
                p[None, : self.dim], self.repulsion, fc.repulsion_radius_m, fc.repulsion_gain
            )[0]
            self._flying_setpoint = tracking_setpoint(
                self.law, p, ref[0], self.z_ref, rep, velocity=tel.velocity_ned
            )
            F.last_ref = ref3
        row[17] = info_age
        return info_age

    def _estimate(self, now: float, F: _FollowerState) -> None:
        """Estimator step (17)-(18) over the fresh inputs, then publish ŝ_i."""
        n = self.cfg.n_followers
        stamps = np.full(n + 1, np.nan)
        values = np.zeros((n + 1, self.signal_size))
        for sender, msg in self.net.latest(now).items():
            if not 0 <= sender <= n or sender == self.id:
                continue
            stamps[sender] = msg.stamp
            values[sender] = msg.payload
            if sender == 0 and msg.seq != F.leader_seq:
                F.leader_seq = msg.seq
                F.latency_s.append(now - msg.stamp)
        mask = fresh_mask(now, stamps, self.fresh_s)
        assert F.estimate is not None
        dt = now - F.t_prev if math.isfinite(F.t_prev) else 0.0
        if self.predict:
            F.estimate = estimator_tick(
                F.estimate, dt, mask, values, self.gains, ages=now - stamps, dim=self.dim
            )
        else:
            F.estimate = estimator_tick(
                F.estimate, dt, mask, values, self.gains, plan_aware=self.plan_aware
            )
        F.t_prev = now
        if mask.any():
            F.last_input = max(F.last_input, float(np.nanmax(np.where(mask, stamps, np.nan))))
        self._row[15] = float(mask[0])
        self._row[16] = float(mask.sum())
        self.net.publish(F.estimate, now)

    # --- status ---------------------------------------------------------------------------------

    def report(self) -> StatusReport:
        """This companion's `StatusReport` (the launcher's and the other companions' view)."""
        c = self.net.counters()
        p = self._row[2:5]
        x, y, z = (float(v) for v in p) if np.all(np.isfinite(p)) else (0.0, 0.0, 0.0)
        return StatusReport(
            phase=self.sup.phase.code,
            error=1 if self.sup.phase is Phase.FAILED else 0,
            sent=int(c.get("sent", 0)),
            accepted=int(c.get("delivered", 0)),
            rejected=int(sum(c.get("rejected", {}).values())),
            deadline_misses=self.loop_stats.deadline_misses,
            replans=self.leader.replan if self.leader is not None else 0,
            x_m=x,
            y_m=y,
            z_m=z,
            start_time_s=self.start_time or 0.0,
        )

    def _publish_status(self) -> None:
        try:
            self.net.publish_status(self.report(), self.clock.now())
        except CompanionError as exc:
            log.debug("status not published: %s", exc)

    def _refresh_statuses(self) -> None:
        try:
            self._statuses = self.net.statuses()
        except (CompanionError, ValueError) as exc:
            log.debug("statuses: %s", exc)

    def _status_work(self, publish: bool = True) -> None:
        """Refresh everyone's status, publish this one, flush the logs once a second."""
        self._refresh_statuses()
        if publish:
            self._publish_status()
        now = self.clock.now()
        if now >= self._next_flush:
            self.logs.flush()
            self._next_flush = now + FLUSH_PERIOD_S

    async def _status_loop(self) -> None:
        """Status until the control loop runs; then its ticks do it, right after their own work,
        so that it never delays a tick (tick lateness is what the followers' timing is judged by).
        Meanwhile this loop sleeps on `_control_idle` rather than waking 4 times a second for
        nothing: on the 2-core test VM every wake-up of an idle event loop costs ~0.25 ms of CPU
        (a process that slept runs cold, `bench.tick`), 25 companions at once in `sitl up`.
        """
        while True:
            await self._control_idle.wait()
            self._status_work()
            await asyncio.sleep(STATUS_PERIOD_S)

    def _write_summary(self) -> None:
        lat = np.array(self.follower.latency_s) if self.follower is not None else np.zeros(0)
        summary: dict[str, Any] = {
            "vehicle": self.id,
            "role": self.role,
            "exit_code": self.exit_code,
            "phase": self.sup.phase.value,
            "reason": self.sup.reason,
            "start_time": self.start_time,
            "loop": self.loop_stats.summary(),
            "scheduling": self.scheduling,
            "time_slice": self.time_slice,
            "messages": self.net.counters(),
            "columns": list(SERIES_COLUMNS),
            # Age of each new leader message when this follower's tick first used it (s(t)
            # latency leader -> follower, including the wait for the tick).
            "leader_latency_ms": {
                "count": int(lat.size),
                "p50": float(np.percentile(lat, 50) * 1e3) if lat.size else None,
                "p99": float(np.percentile(lat, 99) * 1e3) if lat.size else None,
                "max": float(lat.max() * 1e3) if lat.size else None,
            },
        }
        if self._cpu_flight is not None and self._cpu_flight[0] > 0:
            wall, cpu = self._cpu_flight
            summary["cpu"] = {"flight_s": wall, "flight_cpu_s": cpu, "flight_pct": 100 * cpu / wall}
        if self.leader is not None and self.leader.mission is not None:
            m = self.leader.mission
            summary["mission"] = {"state": m.state.value, "t_start": m.t_start, "t_over": m.t_over}
        self.logs.summary(summary)
        self.logs.close()


_LEADER_DONE = frozenset({Phase.LANDING.code, Phase.LANDED.code})
_FORMATION = frozenset({Phase.FLYING, Phase.HOLD})
_OUT_OF_FORMATION = frozenset({Phase.LANDING.code, Phase.LANDED.code, Phase.FAILED.code})
_PHASE_NAMES = {p.code: p.value for p in Phase}


# --- the process entry point ------------------------------------------------------------------


def open_swarm_net(
    cfg: ScenarioConfig, vehicle_id: int, endpoint: str | None, clock: Clock
) -> TransportNet:
    """The Zenoh swarm network of one companion on one session: its data channel, and the
    statuses it reads (the leader everyone's and the router's statistics, a follower only the
    leader's)."""
    from companion.transport import SwarmMonitor, ZenohTransport  # noqa: PLC0415 - loads zenoh

    layout = Layout(
        cfg.planner.segments, cfg.planner.degree, cfg.swarm.dim, cfg.formation.size_model
    )
    size = signal_size(cfg.estimator.mode, layout)
    endpoint = endpoint or cfg.network.router_endpoint
    transport = ZenohTransport.from_config(
        cfg, vehicle_id, size, endpoint=endpoint, clock=clock.now
    )
    try:
        leader = vehicle_id == 0
        monitor = SwarmMonitor(
            cfg.swarm.name,
            cfg.n_followers + 1,
            session=transport.session,
            vehicles=None if leader else (0,),
            net_stats=leader,
            clock=clock.now,
            skew_tolerance_s=cfg.network.skew_tolerance_s,
        )
    except CompanionError:
        transport.close()
        raise
    return TransportNet(transport, monitor.statuses, (monitor.close,), monitor.net_stats)


async def run_companion(
    cfg: ScenarioConfig,
    vehicle_id: int,
    *,
    mavlink_url: str,
    zenoh_endpoint: str | None = None,
    backend: str = "pymavlink",
    out_dir: Path | None = None,
    clock: Clock | None = None,
    rt_priority: int | None = None,
    slice_s: float = 0.0,
) -> int:
    """`companion run`: open the vehicle link and the swarm network, fly, return the exit code.

    SIGINT/SIGTERM request a clean stop (land, flush the logs, exit 130). ``rt_priority`` runs
    the control loop under SCHED_FIFO at that priority while it flies; ``slice_s`` (0: the
    kernel's default) is the time slice asked for the whole process, before any of its threads
    starts, so that they all inherit it (`companion.sched`)."""
    from companion.vehicle_link import open_link  # noqa: PLC0415

    clock = clock if clock is not None else WallClock()
    if not 0 <= vehicle_id <= cfg.n_followers:
        raise ConfigError(
            f"--vehicle: expected a vehicle id in 0..{cfg.n_followers}, got {vehicle_id}"
        )
    try:
        check_slice(slice_s)
    except ValueError as exc:
        raise ConfigError(f"--slice-ms: {exc}") from None
    slicing = time_slice(slice_s) if slice_s else DEFAULT_SLICE
    tlog = None
    if out_dir is not None and backend == "pymavlink":
        out_dir.mkdir(parents=True, exist_ok=True)
        tlog = str(series_path(out_dir, vehicle_id, "tlog"))
    link = open_link(backend, mavlink_url, system_id=vehicle_id + 1, clock=clock, tlog_path=tlog)  # type: ignore[arg-type]
    net = open_swarm_net(cfg, vehicle_id, zenoh_endpoint, clock)
    loop = asyncio.get_running_loop()
    try:
        node = Companion(
            cfg,
            vehicle_id,
            link,
            net,
            clock=clock,
            out_dir=out_dir,
            rt_priority=rt_priority,
            time_slice=slicing,
        )
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, node.request_stop)
        return await node.run()
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)
        net.close()
