"""The MAVSDK vehicle link: PX4 through MAVSDK 4's Action, Offboard and Telemetry plugins.

Implements `companion.vehicle_link.VehicleLink` with the native MAVSDK binding (ctypes over
libcmavsdk, no gRPC server). MAVSDK does the protocol work itself: command retries and acks,
SET_MESSAGE_INTERVAL behind `Telemetry.set_rate_*`, and a 20 Hz re-send of the last offboard
setpoint. This module adds what the companion needs on top (DESIGN.md §4):

- a heartbeat wait with a visible countdown and a `LinkError` naming the URL;
- HEARTBEAT (system_status, custom_mode) and SYS_STATUS (pre-arm bit) through `MavlinkDirect`,
  so that modes and arming wait for a ready vehicle exactly as the pymavlink backend does;
- refusals reported with the autopilot's own STATUSTEXT reasons.

MAVSDK calls back on its own threads: callbacks only store values and wake the event loop.
Blocking MAVSDK calls run in the loop's default executor.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import threading
from collections import deque
from collections.abc import Callable
from typing import Any

from mavsdk import ComponentType, Configuration, LogLevel, log_subscribe
from mavsdk.asyncio import Mavsdk, MavsdkConnectionError
from mavsdk.asyncio import System as AsyncSystem
from mavsdk.plugins.action import Action, ActionError
from mavsdk.plugins.mavlink_direct import MavlinkDirect
from mavsdk.plugins.offboard import (
    AccelerationNed,
    Offboard,
    OffboardError,
    PositionNedYaw,
    VelocityNedYaw,
)
from mavsdk.plugins.telemetry import FlightMode, Telemetry, TelemetryError
from numpy.typing import ArrayLike

from companion.clock import Clock, WallClock
from companion.errors import LinkError
from companion.mavlink_url import MavlinkUrl, parse_mavlink_url
from companion.vehicle_link import (
    MAV_MODE_FLAG_SAFETY_ARMED,
    Autopilot,
    HeartbeatAttempts,
    LandedState,
    StatusText,
    SystemStatus,
    VehicleTelemetry,
    finite_or_none,
    flight_mode_name,
    is_vehicle_heartbeat,
    reasons_since,
    vector3,
    wait_until,
)

__all__ = ["MavsdkLink"]

log = logging.getLogger(__name__)
_mavsdk_log = logging.getLogger("mavsdk")

_POSITION_FRESH_S = 1.0
_HEARTBEAT_LOST_S = 3.0
_SETTLED_MPS = 0.3  # takeoff is over once the climb rate is below this near the altitude
_PREARM_CHECK = 0x10000000  # MAV_SYS_STATUS_PREARM_CHECK
# MAVSDK's StatusTextType counts up from DEBUG; MAV_SEVERITY counts up from EMERGENCY.
_SEVERITY = {0: 7, 1: 6, 2: 5, 3: 4, 4: 3, 5: 2, 6: 1, 7: 0}
# MAVSDK FlightMode -> PX4 mode names, used until a HEARTBEAT has been decoded.
_FLIGHT_MODES = {
    FlightMode.READY: "AUTO.READY",
    FlightMode.TAKEOFF: "AUTO.TAKEOFF",
    FlightMode.HOLD: "AUTO.LOITER",
    FlightMode.MISSION: "AUTO.MISSION",
    FlightMode.RETURN_TO_LAUNCH: "AUTO.RTL",
    FlightMode.LAND: "AUTO.LAND",
    FlightMode.OFFBOARD: "OFFBOARD",
    FlightMode.FOLLOW_ME: "AUTO.FOLLOW_TARGET",
    FlightMode.MANUAL: "MANUAL",
    FlightMode.ALTCTL: "ALTCTL",
    FlightMode.POSCTL: "POSCTL",
    FlightMode.ACRO: "ACRO",
    FlightMode.STABILIZED: "STABILIZED",
    FlightMode.RATTITUDE: "RATTITUDE",
}
_LOG_LEVELS = {
    LogLevel.DEBUG: logging.DEBUG,
    LogLevel.INFO: logging.DEBUG,  # MAVSDK is chatty at INFO; our own log says what matters
    LogLevel.WARN: logging.WARNING,
    LogLevel.ERROR: logging.ERROR,
}
_log_hook_lock = threading.Lock()
_log_hooked = False


def _route_mavsdk_log() -> None:
    """Send MAVSDK's own log lines to Python logging (once per process) instead of stdout."""
    global _log_hooked
    with _log_hook_lock:
        if _log_hooked:
            return

        def forward(level: LogLevel, message: str, file: str | None, line: int) -> bool:
            _mavsdk_log.log(_LOG_LEVELS.get(level, logging.INFO), "%s", message)
            return True  # handled: MAVSDK prints nothing itself

        log_subscribe(forward)
        _log_hooked = True


class MavsdkLink:
    """`VehicleLink` over MAVSDK (PX4 only: MAVSDK's Offboard plugin is PX4's offboard API)."""

    def __init__(
        self,
        url: MavlinkUrl | str,
        *,
        system_id: int | None = None,
        clock: Clock | None = None,
        telemetry_hz: float = 50.0,
    ) -> None:
        self._url = url if isinstance(url, MavlinkUrl) else parse_mavlink_url(url)
        self.url = str(self._url)
        if system_id is not None and not 1 <= system_id <= 255:
            raise ValueError(f"system_id: expected 1..255, got {system_id}")
        if not telemetry_hz > 0:
            raise ValueError(f"telemetry_hz: expected > 0, got {telemetry_hz}")
        self._want_sysid = system_id
        self._clock: Clock = clock if clock is not None else WallClock()
        self._telemetry_hz = telemetry_hz
        self._mavsdk: Mavsdk | None = None
        self._system: AsyncSystem | None = None
        self._action: Action | None = None
        self._offboard: Offboard | None = None
        self._telemetry: Telemetry | None = None
        self._direct: MavlinkDirect | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._changed = asyncio.Event()
        self._wake_lock = threading.Lock()
        self._wake_pending = False

        # Written by MAVSDK callback threads as whole values (atomic under the GIL).
        self._sysid = 0
        self._compid = 0
        self._pos_vel: tuple[float, tuple[float, ...], tuple[float, ...]] = (
            -math.inf,
            (math.nan,) * 3,
            (math.nan,) * 3,
        )
        self._att: tuple[float, ...] = (math.nan,) * 4
        self._rates: tuple[float, ...] = (math.nan,) * 3
        self._armed = False
        self._mavsdk_mode = ""
        self._landed = LandedState.UNDEFINED
        self._local_position_ok = False
        self._global: tuple[float, ...] = (math.nan,) * 3
        self._home: tuple[float, ...] = (math.nan,) * 3
        self._heartbeat: tuple[float, int, int, int] = (
            -math.inf,
            0,
            0,
            0,
        )  # t, base, custom, status
        self._sensors: tuple[int, int, int] | None = None
        self._texts: deque[StatusText] = deque(maxlen=64)
        self._received = 0
        self._offboard_on = False
        self._setpoint_given = False  # set_setpoint since the last hold/land: start with it
        self._heartbeat_lost = False

    async def __aenter__(self) -> MavsdkLink:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    # --- callbacks (MAVSDK threads) -----------------------------------------------------------

    def _wake(self) -> None:
        with self._wake_lock:
            self._received += 1
            if self._wake_pending:
                return
            self._wake_pending = True
        loop = self._loop
        if loop is None or loop.is_closed():
            return
        try:
            loop.call_soon_threadsafe(self._woken)
        except RuntimeError:  # loop closed meanwhile
            return

    def _woken(self) -> None:
        with self._wake_lock:
            self._wake_pending = False
        self._changed.set()

    def _subscribe(self) -> None:
        tel, direct = self._telemetry, self._direct
        assert tel is not None and direct is not None
        now = self._clock.now

        def pos_vel(d: Any, _: Any) -> None:
            p, v = d.position, d.velocity
            self._pos_vel = (
                now(),
                (p.north_m, p.east_m, p.down_m),
                (v.north_m_s, v.east_m_s, v.down_m_s),
            )
            self._wake()

        def attitude(q: Any, _: Any) -> None:
            self._att = (q.w, q.x, q.y, q.z)
            self._wake()

        def rates(w: Any, _: Any) -> None:
            self._rates = (w.roll_rad_s, w.pitch_rad_s, w.yaw_rad_s)
            self._wake()

        def armed(a: bool, _: Any) -> None:
            if a != self._armed:
                log.info("vehicle %s", "armed" if a else "disarmed")
            self._armed = bool(a)
            self._wake()

        def flight_mode(m: Any, _: Any) -> None:
            self._mavsdk_mode = _FLIGHT_MODES.get(m, m.name)
            self._wake()

        def landed(s: Any, _: Any) -> None:
            state = (
                LandedState(int(s))
                if int(s) in LandedState._value2member_map_
                else LandedState.UNDEFINED
            )
            if state != self._landed:
                log.info("landed state %s -> %s", self._landed.name, state.name)
            self._landed = state
            self._wake()

        def health(h: Any, _: Any) -> None:
            self._local_position_ok = bool(h.is_local_position_ok)
            self._wake()

        def position(p: Any, _: Any) -> None:
            self._global = (p.latitude_deg, p.longitude_deg, p.absolute_altitude_m)

        def home(p: Any, _: Any) -> None:
            self._home = (p.latitude_deg, p.longitude_deg, p.absolute_altitude_m)

        def status_text(s: Any, _: Any) -> None:
            entry = StatusText(now(), _SEVERITY.get(int(s.type), 6), s.text.strip())
            self._texts.append(entry)
            log.log(
                logging.WARNING if entry.severity <= 4 else logging.INFO,
                "vehicle says: %s",
                entry.text,
            )
            self._wake()

        def heartbeat(m: Any, _: Any) -> None:
            f = json.loads(m.fields_json)
            if not is_vehicle_heartbeat(int(f["type"]), int(f["autopilot"])):
                return
            if m.system_id != self._sysid:
                return
            if self._compid == 0:
                self._compid = m.component_id  # the autopilot; others (cameras, ...) are ignored
            elif m.component_id != self._compid:
                return
            self._heartbeat = (
                now(),
                int(f["base_mode"]),
                int(f["custom_mode"]),
                int(f["system_status"]),
            )
            self._wake()

        def sys_status(m: Any, _: Any) -> None:
            if m.system_id != self._sysid or m.component_id != self._compid:
                return
            f = json.loads(m.fields_json)
            self._sensors = (
                int(f["onboard_control_sensors_present"]),
                int(f["onboard_control_sensors_enabled"]),
                int(f["onboard_control_sensors_health"]),
            )

        tel.subscribe_position_velocity_ned(pos_vel)
        tel.subscribe_attitude_quaternion(attitude)
        tel.subscribe_attitude_angular_velocity_body(rates)
        tel.subscribe_armed(armed)
        tel.subscribe_flight_mode(flight_mode)
        tel.subscribe_landed_state(landed)
        tel.subscribe_health(health)
        tel.subscribe_position(position)
        tel.subscribe_home(home)
        tel.subscribe_status_text(status_text)
        direct.subscribe_message("HEARTBEAT", heartbeat)
        direct.subscribe_message("SYS_STATUS", sys_status)

    # --- state --------------------------------------------------------------------------------

    @property
    def armed(self) -> bool:
        t, base, _, _ = self._heartbeat
        if t > -math.inf:
            return bool(base & MAV_MODE_FLAG_SAFETY_ARMED)
        return self._armed

    @property
    def flight_mode(self) -> str:
        t, base, custom, _ = self._heartbeat
        if t > -math.inf:
            return flight_mode_name(Autopilot.PX4, base, custom)
        return self._mavsdk_mode

    @property
    def _status(self) -> SystemStatus:
        return SystemStatus.of(self._heartbeat[3])

    def _position_ok(self) -> bool:
        t, p, _ = self._pos_vel
        return (
            self._local_position_ok
            and all(math.isfinite(v) for v in p)
            and self._clock.now() - t <= _POSITION_FRESH_S
        )

    def _not_armable_because(self) -> str | None:
        if self._clock.now() - self._heartbeat[0] > _HEARTBEAT_LOST_S:
            return "no recent heartbeat"
        if not self._position_ok():
            return "no position estimate yet"
        if self._status != SystemStatus.STANDBY:
            return f"system_status is {self._status.name}, not STANDBY"
        if self._sensors is not None:
            present, enabled, health = self._sensors
            if present & _PREARM_CHECK and enabled & _PREARM_CHECK and not health & _PREARM_CHECK:
                return "pre-arm checks failing"
        return None

    def telemetry(self) -> VehicleTelemetry:
        now = self._clock.now()
        t_pos, p, v = self._pos_vel
        t_hb, _, custom, status = self._heartbeat
        age = now - t_hb
        if math.isfinite(age) and age > _HEARTBEAT_LOST_S and not self._heartbeat_lost:
            self._heartbeat_lost = True
            log.error("heartbeat from system %d on %s lost (%.1f s)", self._sysid, self.url, age)
        elif self._heartbeat_lost and age <= _HEARTBEAT_LOST_S:
            self._heartbeat_lost = False
            log.warning("heartbeat from system %d on %s is back", self._sysid, self.url)
        return VehicleTelemetry(
            t=now,
            system_id=self._sysid,
            autopilot=Autopilot.PX4 if self._sysid else Autopilot.OTHER,
            position_ned=p,
            velocity_ned=v,
            position_age_s=now - t_pos,
            attitude=self._att,
            angular_velocity_frd=self._rates,
            armed=self.armed,
            flight_mode=self.flight_mode,
            custom_mode=custom,
            landed_state=self._landed,
            system_status=SystemStatus.of(status),
            heartbeat_age_s=age,
            global_position=self._global,
            home=self._home,
            statustext=tuple(self._texts),
            messages_received=self._received,
            malformed=0,  # MAVSDK drops undecodable frames without counting them for us
        )

    async def _wait_until(
        self,
        ready: Callable[[], bool],
        timeout_s: float,
        what: str,
        why_not: Callable[[], str | None] | None = None,
    ) -> None:
        await wait_until(self._changed, ready, timeout_s, what, self.url, why_not)

    def _require_connected(self, what: str) -> None:
        if self._action is None:
            raise LinkError(
                f"{what}: not connected to a vehicle on {self.url} (call connect first)"
            )

    async def _call(self, what: str, fn: Callable[[], Any]) -> Any:
        """Run a blocking MAVSDK call off the loop; its error becomes a LinkError with reasons."""
        t_sent = self._clock.now()
        try:
            return await asyncio.get_running_loop().run_in_executor(None, fn)
        except (ActionError, OffboardError, TelemetryError) as exc:
            await asyncio.sleep(0.3)  # STATUSTEXT reasons may trail the refusal
            raise LinkError(
                f"{what} refused by the vehicle on {self.url} ({exc.result.name}): "
                f"{reasons_since(self._texts, t_sent - 0.1)}"
            ) from exc

    # --- lifecycle ----------------------------------------------------------------------------

    async def connect(self, timeout_s: float = 10.0, retries: int = 3) -> None:
        tries = HeartbeatAttempts(self.url, self._want_sysid, timeout_s, retries, log)
        _route_mavsdk_log()
        self._loop = asyncio.get_running_loop()
        if self._mavsdk is None:
            self._mavsdk = Mavsdk(
                Configuration.create_with_component_type(ComponentType.GROUND_STATION)
            )
            try:
                await self._mavsdk.add_any_connection(self._url.mavsdk())
            except MavsdkConnectionError as exc:
                raise LinkError(f"cannot open {self.url} with MAVSDK: {exc}") from exc
        system: AsyncSystem | None = None
        for attempt in tries:
            deadline = self._loop.time() + timeout_s
            while system is None and (left := deadline - self._loop.time()) > 0:
                tries.waiting(left, attempt)
                system = await self._find_system(min(left, 1.0))
            if system is not None:
                break
            tries.missed(attempt)
        if system is None:
            raise tries.failed()
        self._system = system
        self._sysid = await system.get_system_id()
        autopilot = await system.autopilot_type()
        raw = system._system  # the plugins take the binding's own System
        self._action = Action(raw)
        self._offboard = Offboard(raw)
        self._telemetry = Telemetry(raw)
        self._direct = MavlinkDirect(raw)
        self._subscribe()
        log.info("connected to %s system %d on %s (MAVSDK)", autopilot.name, self._sysid, self.url)
        if autopilot.name != "PX4":
            log.warning(
                "the MAVSDK backend drives PX4; for %s use --backend pymavlink", autopilot.name
            )
        await self._request_rates()

    async def _find_system(self, wait_s: float) -> AsyncSystem | None:
        assert self._mavsdk is not None
        loop = asyncio.get_running_loop()
        end = loop.time() + wait_s
        while True:
            for s in await self._mavsdk.get_systems():
                if not (await s.has_autopilot() and await s.is_connected()):
                    continue
                if self._want_sysid is None or await s.get_system_id() == self._want_sysid:
                    return s
            if loop.time() >= end:
                return None
            await asyncio.sleep(0.1)

    async def _request_rates(self) -> None:
        tel = self._telemetry
        assert tel is not None
        fast = self._telemetry_hz
        for name, rate in (
            ("position_velocity_ned", fast),
            ("attitude_quaternion", fast),
            ("landed_state", 5.0),
            ("position", 5.0),
            ("home", 0.5),
            ("health", 2.0),
        ):
            setter = getattr(tel, f"set_rate_{name}")
            try:
                await self._call(f"stream {name} at {rate:g} Hz", lambda s=setter, r=rate: s(r))
            except LinkError as exc:
                log.warning("%s", exc)

    async def wait_position_estimate(self, timeout_s: float = 60.0) -> VehicleTelemetry:
        self._require_connected("wait for a position estimate")

        def why_not() -> str:
            if not self._local_position_ok:
                return "autopilot reports no local position"
            return f"last position {self._clock.now() - self._pos_vel[0]:.1f} s old"

        await self._wait_until(
            self._position_ok, timeout_s, "wait for a position estimate", why_not
        )
        return self.telemetry()

    async def _wait_ready(self, what: str, timeout_s: float = 15.0) -> None:
        await self._wait_until(
            lambda: self._status in (SystemStatus.STANDBY, SystemStatus.ACTIVE),
            timeout_s,
            f"{what}: waiting for the vehicle to be ready",
            lambda: f"system_status {self._status.name}",
        )

    async def arm(self, timeout_s: float = 60.0) -> None:
        self._require_connected("arm")
        if self.armed:
            return
        await self._wait_until(
            lambda: self._not_armable_because() is None,
            timeout_s,
            "wait until armable",
            self._not_armable_because,
        )
        assert self._action is not None
        await self._call("arm", self._action.arm)
        await self._wait_until(lambda: self.armed, 3.0, "armed state after arming")

    async def takeoff(self, alt_m: float, timeout_s: float = 30.0) -> None:
        self._require_connected("takeoff")
        if not (math.isfinite(alt_m) and alt_m > 0):
            raise ValueError(f"takeoff: expected an altitude > 0 m, got {alt_m!r}")
        if not self.armed:
            raise LinkError(f"takeoff: the vehicle on {self.url} is not armed (call arm first)")
        action = self._action
        assert action is not None
        await self._call(
            f"set takeoff altitude {alt_m:g} m", lambda: action.set_takeoff_altitude(alt_m)
        )
        await self._call(f"takeoff to {alt_m:g} m", action.takeoff)
        reached = alt_m - max(0.1, 0.05 * alt_m)
        await self._wait_until(
            lambda: (
                self._position_ok()
                and -self._pos_vel[1][2] >= reached
                and abs(self._pos_vel[2][2]) < _SETTLED_MPS
            ),
            timeout_s,
            f"climb to {alt_m:g} m",
            lambda: f"at {-self._pos_vel[1][2]:.2f} m, mode {self.flight_mode}",
        )
        log.info("took off: %.2f m above the local origin", -self._pos_vel[1][2])

    def _yaw_deg(self) -> float:
        w, x, y, z = self._att
        yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        return math.degrees(yaw) if math.isfinite(yaw) else 0.0

    async def start_offboard(self, prestream_s: float = 1.5) -> None:
        """Give MAVSDK a setpoint (it streams it at 20 Hz), wait > 1 s, then Offboard.start()."""
        self._require_connected("start offboard")
        offboard = self._offboard
        assert offboard is not None
        if not self._offboard_on and not self._setpoint_given:
            if not self._position_ok():
                raise LinkError(f"no position estimate from the vehicle on {self.url} to hold at")
            _, p, _ = self._pos_vel
            offboard.set_position_ned(PositionNedYaw(p[0], p[1], p[2], self._yaw_deg()))
        if self.flight_mode == "OFFBOARD":
            self._offboard_on = True
            return
        await self._wait_ready("start offboard")
        await asyncio.sleep(prestream_s)
        await self._call("start offboard", offboard.start)
        self._offboard_on = True
        await self._wait_until(
            lambda: self.flight_mode == "OFFBOARD", 3.0, "mode OFFBOARD after start"
        )
        log.info("offboard control active (%s)", self.flight_mode)

    def set_setpoint(
        self,
        pos: ArrayLike | None = None,
        vel: ArrayLike | None = None,
        acc: ArrayLike | None = None,
        yaw: float | None = None,
        yaw_rate: float | None = None,
    ) -> None:
        """Local-NED target through MAVSDK's Offboard setters (it re-sends the last at 20 Hz).

        MAVSDK has setters for position, velocity, acceleration, position+velocity and all three;
        other combinations and yaw rate raise ValueError (use the pymavlink backend for them).
        """
        self._require_connected("set setpoint")
        p, v, a = vector3(pos, "pos"), vector3(vel, "vel"), vector3(acc, "acc")
        yaw = finite_or_none(yaw, "yaw")
        if yaw_rate is not None:
            raise ValueError("the MAVSDK backend cannot send a yaw rate with NED setpoints")
        yaw_deg = math.degrees(yaw) if yaw is not None else self._yaw_deg()
        off = self._offboard
        assert off is not None
        try:
            match (p is not None, v is not None, a is not None):
                case (True, False, False):
                    off.set_position_ned(PositionNedYaw(*map(float, p), yaw_deg))
                case (False, True, False):
                    off.set_velocity_ned(VelocityNedYaw(*map(float, v), yaw_deg))
                case (False, False, True):
                    off.set_acceleration_ned(AccelerationNed(*map(float, a)))
                case (True, True, False):
                    off.set_position_velocity_ned(
                        PositionNedYaw(*map(float, p), yaw_deg),
                        VelocityNedYaw(*map(float, v), yaw_deg),
                    )
                case (True, True, True):
                    off.set_position_velocity_acceleration_ned(
                        PositionNedYaw(*map(float, p), yaw_deg),
                        VelocityNedYaw(*map(float, v), yaw_deg),
                        AccelerationNed(*map(float, a)),
                    )
                case (False, False, False):
                    raise ValueError(
                        "a setpoint needs at least one of position, velocity, acceleration"
                    )
                case _:
                    raise ValueError(
                        "MAVSDK Offboard takes position, velocity, acceleration, position+velocity "
                        "or all three; use the pymavlink backend for other combinations"
                    )
        except OffboardError as exc:
            raise LinkError(f"setpoint refused by MAVSDK on {self.url}: {exc.result.name}") from exc
        self._setpoint_given = True

    async def hold(self) -> None:
        """PX4 Hold (AUTO.LOITER): Offboard.stop() when offboard, else Action.hold()."""
        self._require_connected("hold")
        assert self._offboard is not None and self._action is not None
        self._setpoint_given = False
        if self._offboard_on:
            self._offboard_on = False
            await self._call("stop offboard", self._offboard.stop)
        else:
            await self._call("hold", self._action.hold)
        await self._wait_until(
            lambda: self.flight_mode == "AUTO.LOITER", 3.0, "mode AUTO.LOITER after hold"
        )

    async def land(self, timeout_s: float = 60.0) -> None:
        self._require_connected("land")
        assert self._action is not None
        self._offboard_on = self._setpoint_given = False
        await self._call("land", self._action.land)
        await self._wait_until(
            lambda: not self.armed or self._landed == LandedState.ON_GROUND,
            timeout_s,
            "landing",
            lambda: f"at {-self._pos_vel[1][2]:.2f} m, landed state {self._landed.name}",
        )
        log.info("landed")

    async def disarm(self) -> None:
        self._require_connected("disarm")
        if not self.armed:
            return
        assert self._action is not None
        await self._call("disarm", self._action.disarm)
        await self._wait_until(lambda: not self.armed, 3.0, "disarmed state after disarming")

    async def close(self) -> None:
        self._offboard_on = False
        self._action = self._offboard = self._telemetry = self._direct = None
        self._system = None
        if self._mavsdk is not None:
            mavsdk, self._mavsdk = self._mavsdk, None
            # destroy() joins MAVSDK's threads and unsubscribes callbacks: keep it off the loop.
            await asyncio.get_running_loop().run_in_executor(None, mavsdk.destroy)
        self._loop = None
