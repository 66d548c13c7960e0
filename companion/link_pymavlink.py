"""The pymavlink vehicle link: PX4 (OFFBOARD) and ArduPilot (GUIDED) over any pymavlink URL.

Implements `companion.vehicle_link.VehicleLink` (DESIGN.md §4 "PX4 behaviour", "Real autopilots
differ from our SITL", §5 failure behaviour). `mavutil.mavlink_connection` opens the link (its URL
forms and serial support are what users know) with MAVLink 2 forced; nothing else of mavutil's
global state is used. UDP links are read on the event loop: the socket is watched while a wait
needs it, otherwise every `telemetry()` call (the control tick) reads what arrived, so a 50 Hz
stream costs no wake-ups. Other links (TCP, serial) have a reader thread that pulls frames off
the link (never blocking the loop) and hands them over in batches (streamed telemetry waits for
the next `telemetry()` call unless a wait needs it). Everything else runs on the loop:

- COMMAND_LONG with retries when no COMMAND_ACK comes, IN_PROGRESS acks waited out, refusals
  reported with the STATUSTEXT lines the autopilot sent around them;
- telemetry requested with MAV_CMD_SET_MESSAGE_INTERVAL, never relying on default streams, and
  the default streams it does not use switched off;
- modes set only when HEARTBEAT.system_status is STANDBY or ACTIVE, and confirmed by HEARTBEAT;
- arming only once the vehicle is armable (fresh position estimate, STANDBY, pre-arm checks);
- a 1 Hz companion HEARTBEAT and a setpoint keep-alive (PX4 leaves OFFBOARD when the stream stops).

Malformed input (bad CRC, garbage bytes) is dropped and counted in `telemetry().malformed`.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import math
import os
import struct
import threading
from collections.abc import Callable, Sequence
from typing import IO, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

# Force MAVLink 2 before pymavlink picks its wire protocol (it reads the variable at import).
os.environ["MAVLINK20"] = "1"

from pymavlink import mavutil  # noqa: E402 - needs MAVLINK20 set first

from companion import so3  # noqa: E402
from companion.clock import Clock, WallClock  # noqa: E402
from companion.errors import LinkError  # noqa: E402
from companion.mavlink_url import MavlinkUrl, parse_mavlink_url  # noqa: E402
from companion.vehicle_link import (  # noqa: E402
    MAV_AUTOPILOT_INVALID,
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    MAV_MODE_FLAG_SAFETY_ARMED,
    Autopilot,
    HeartbeatAttempts,
    LandedState,
    MavResult,
    StatusText,
    SystemStatus,
    VehicleTelemetry,
    ardupilot_mode_number,
    finite_or_none,
    flight_mode_name,
    is_vehicle_heartbeat,
    position_target_type_mask,
    px4_custom_mode,
    px4_mode_name,
    reasons_since,
    vector3,
    wait_until,
)

__all__ = ["PymavlinkLink"]

log = logging.getLogger(__name__)


def _mavlink() -> Any:
    """The v2 dialect module mavutil uses (switching to v2 if someone loaded v1 before us)."""
    if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":
        mavutil.set_dialect(mavutil.current_dialect)
    return mavutil.mavlink


ml = _mavlink()

_COMPANION_SYSTEM_ID = 255  # GCS-range id: ArduPilot's SYSID_MYGCS default, PX4 accepts any
_COMPANION_COMPONENT_ID = ml.MAV_COMP_ID_ONBOARD_COMPUTER
_POSITION_FRESH_S = 1.0  # a LOCAL_POSITION_NED older than this is no estimate
_HEARTBEAT_LOST_S = 3.0  # PX4 and QGC call a link lost after ~3 missed 1 Hz heartbeats
_SETTLED_MPS = 0.3  # takeoff is over once the climb rate is below this near the altitude
_REFUSAL_GRACE_S = 0.3  # STATUSTEXT reasons may trail the COMMAND_ACK a little
_EKF_POSITION_FLAGS = ml.EKF_VELOCITY_HORIZ | ml.EKF_POS_HORIZ_ABS | ml.EKF_POS_VERT_ABS
# type_mask, position, velocity, acceleration (local NED), yaw, yaw rate
_Setpoint = tuple[int, NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], float, float]
_MALFORMED_ERRORS = (ml.MAVError, struct.error, ValueError, IndexError, UnicodeDecodeError)
_MAX_FRAMES_PER_PUMP = 1000
_KEEPALIVE_PERIODS = 1.5  # an idle stream still runs at 2/3 of stream_hz, far above PX4's 2 Hz
# Streams that nobody awaits between control ticks: they do not wake the event loop (see _post).
_QUIET_TYPES = frozenset(
    {
        "LOCAL_POSITION_NED",
        "ATTITUDE_QUATERNION",
        "ATTITUDE",
        "GLOBAL_POSITION_INT",
        "SYS_STATUS",
        "EXTENDED_SYS_STATE",
        "HOME_POSITION",
        "EKF_STATUS_REPORT",
    }
)


def _no_type() -> str:
    return ""


class PymavlinkLink:
    """`VehicleLink` over pymavlink; see the module docstring for what it guarantees.

    `url` is any form `companion.mavlink_url` accepts; `system_id` (vehicle id + 1 here) ignores
    other systems sharing the link; `clock` stamps telemetry (default: the shared wall clock);
    `tlog_path` records every frame received and sent as a pymavlink-readable ``.tlog``.
    """

    def __init__(
        self,
        url: MavlinkUrl | str,
        *,
        system_id: int | None = None,
        clock: Clock | None = None,
        tlog_path: str | os.PathLike[str] | None = None,
        telemetry_hz: float = 50.0,
        attitude_hz: float = 10.0,
        stream_hz: float = 20.0,
        command_timeout_s: float = 1.0,
        command_retries: int = 3,
    ) -> None:
        self._url = url if isinstance(url, MavlinkUrl) else parse_mavlink_url(url)
        self.url = str(self._url)
        if system_id is not None and not 1 <= system_id <= 255:
            raise ValueError(f"system_id: expected 1..255, got {system_id}")
        if not telemetry_hz > 0 or not attitude_hz > 0 or not stream_hz >= 2.0 * _KEEPALIVE_PERIODS:
            raise ValueError(
                "telemetry_hz and attitude_hz must be > 0 and stream_hz >= 3 (the keep-alive, "
                "at 2/3 of it, must stay above PX4's offboard minimum of 2 Hz)"
            )
        self._want_sysid = system_id
        self._clock: Clock = clock if clock is not None else WallClock()
        self._tlog_path = tlog_path
        self._telemetry_hz = telemetry_hz
        self._attitude_hz = attitude_hz
        self._stream_period_s = 1.0 / stream_hz
        self._cmd_timeout_s = command_timeout_s
        self._cmd_retries = command_retries

        self._conn: Any = None
        self._tlog: IO[bytes] | None = None
        self._io_lock = threading.Lock()  # serialises recv_msg and sends on the mavfile
        self._stop = threading.Event()
        self._reader: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._inbox: collections.deque[tuple[float, Any]] = collections.deque()
        self._inbox_lock = threading.Lock()
        self._wake_pending = False
        self._waiting = 0  # waits in progress: while > 0 every message wakes the loop
        self._fd: int | None = None  # the UDP socket read on the loop (else the reader thread)
        self._watching = False  # the loop wakes for each datagram (while waits need it)
        self._keepalive: asyncio.TimerHandle | None = None
        self._link_error: LinkError | None = None  # a keep-alive send failed
        self._changed = asyncio.Event()
        self._service: asyncio.Task[None] | None = None
        self._cmd_lock = asyncio.Lock()
        self._acks: dict[int, asyncio.Queue[int]] = {}
        self._t0 = self._clock.now()

        # Vehicle state, written only on the event loop.
        self._sysid = 0
        self._compid = 0
        self._autopilot = Autopilot.OTHER
        self._base_mode = 0
        self._custom_mode = 0
        self._system_status = SystemStatus.UNINIT
        self._t_heartbeat = -math.inf
        self._heartbeat_lost = False
        self._pos = np.full(3, np.nan)
        self._vel = np.full(3, np.nan)
        self._t_pos = -math.inf
        self._att = np.full(4, np.nan)
        self._rates = np.full(3, np.nan)
        self._landed = LandedState.UNDEFINED
        self._global = np.full(3, np.nan)
        self._home = np.full(3, np.nan)
        self._home_from_global = math.nan  # GLOBAL_POSITION_INT alt - relative_alt
        self._sensors: tuple[int, int, int] | None = None  # SYS_STATUS present, enabled, health
        self._ekf_flags: int | None = None
        self._texts: collections.deque[StatusText] = collections.deque(maxlen=64)
        self._text_chunks: dict[int, list[str]] = {}
        self._received = 0
        self._malformed = 0
        self._params: dict[str, float] = {}

        # Offboard streaming (written on the loop).
        self._setpoint: _Setpoint | None = None
        self._streaming = False

    # --- context manager --------------------------------------------------------------------

    async def __aenter__(self) -> PymavlinkLink:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    # --- opening, reading -------------------------------------------------------------------

    def _open(self) -> None:
        device, baud = self._url.pymavlink()
        kwargs: dict[str, Any] = {
            "source_system": _COMPANION_SYSTEM_ID,
            "source_component": _COMPANION_COMPONENT_ID,
            "autoreconnect": self._url.kind == "tcpout",
        }
        if baud:
            kwargs["baud"] = baud
        try:
            conn = mavutil.mavlink_connection(device, **kwargs)
        except ModuleNotFoundError as exc:  # pyserial is optional in pymavlink
            raise LinkError(f"cannot open {self.url}: {exc.name} is not installed") from exc
        except OSError as exc:
            raise LinkError(f"cannot open {self.url}: {exc.strerror or exc}") from exc
        conn.robust_parsing = True
        conn.mav.robust_parsing = True
        self._conn = conn

    def _start_reader(self) -> None:
        self._loop = asyncio.get_running_loop()
        if isinstance(self._conn, mavutil.mavudp):
            # UDP: read on the loop, no thread. The socket is watched only while a wait needs
            # it; otherwise each `telemetry()` call (the control tick) reads what arrived. On a
            # VM every wake-up of a sleeping process costs ~0.1 ms of CPU (the sender's too),
            # so a 50 Hz stream would otherwise cost ~100 wake-ups a second per vehicle.
            self._fd = self._conn.port.fileno()
            return
        self._stop.clear()
        self._reader = threading.Thread(
            target=self._read_forever, name=f"mavlink-rx {self.url}", daemon=True
        )
        self._reader.start()

    def _watch(self, on: bool) -> None:
        """Start or stop waking the loop for every datagram (loop reading only)."""
        if self._fd is None or self._loop is None or on == self._watching:
            return
        if on:
            self._loop.add_reader(self._fd, self._pump)
        else:
            self._loop.remove_reader(self._fd)
        self._watching = on

    def _begin_wait(self) -> None:
        self._waiting += 1
        self._watch(True)
        self._drain()  # what arrived before the wait began

    def _end_wait(self) -> None:
        self._waiting -= 1
        if self._waiting == 0:
            self._watch(False)

    def _pump(self) -> None:
        """Loop reading: decode every frame waiting on the socket and handle it."""
        conn = self._conn
        if conn is None:
            return
        handled = 0
        for _ in range(_MAX_FRAMES_PER_PUMP):  # a flood must not hold the loop forever
            try:
                with self._io_lock:
                    msg = conn.recv_msg()
            except _MALFORMED_ERRORS:
                self._malformed += 1
                continue
            except OSError as exc:
                log.debug("read error on %s: %s", self.url, exc)
                break
            if msg is None:
                break
            self._handle(self._clock.now(), msg)
            handled += 1
        if handled:
            self._changed.set()

    def _read_forever(self) -> None:
        """Reader thread: decode frames, stamp them, hand them to the loop. Never touches state."""
        conn = self._conn
        while not self._stop.is_set():
            try:
                with self._io_lock:
                    msg = conn.recv_msg()
            except _MALFORMED_ERRORS as exc:
                self._post(self._clock.now(), exc)
                continue
            except OSError as exc:
                if self._stop.is_set():
                    return
                log.debug("read error on %s: %s", self.url, exc)
                self._stop.wait(0.1)
                continue
            if msg is None:
                conn.select(0.1)  # outside the lock, so senders are never held up
                continue
            self._post(self._clock.now(), msg)

    def _post(self, stamp: float, item: Any) -> None:
        # Streamed telemetry only wakes the loop when a wait needs it; otherwise the next
        # `telemetry()` (the control tick) takes it with everything else that arrived: one
        # loop wake-up per tick instead of one per datagram.
        quiet = not self._waiting and getattr(item, "get_type", _no_type)() in _QUIET_TYPES
        with self._inbox_lock:
            self._inbox.append((stamp, item))
            if self._wake_pending or quiet:
                return
            self._wake_pending = True
        loop = self._loop
        if loop is None or loop.is_closed():
            return
        try:
            loop.call_soon_threadsafe(self._drain)
        except RuntimeError:  # the loop closed between the check and the call
            return

    def _drain(self) -> None:
        if self._fd is not None:
            self._pump()
            return
        with self._inbox_lock:
            if not self._inbox:
                self._wake_pending = False
                return
            batch = list(self._inbox)
            self._inbox.clear()
            self._wake_pending = False
        for stamp, item in batch:
            if isinstance(item, Exception):
                self._malformed += 1
                continue
            self._handle(stamp, item)
        self._changed.set()

    # --- message handling (event loop) --------------------------------------------------------

    def _handle(self, stamp: float, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self._malformed += 1
            return
        self._received += 1
        if self._tlog is not None:
            self._tlog.write(struct.pack(">Q", int(stamp * 1e6) & ~3) + bytes(msg.get_msgbuf()))
        src = msg.get_srcSystem()
        if kind == "HEARTBEAT":
            self._on_heartbeat(stamp, msg)
            return
        if self._sysid == 0 or src != self._sysid:
            return  # not (yet) our vehicle
        handler = self._HANDLERS.get(kind)
        if handler is not None:
            handler(self, stamp, msg)

    def _on_heartbeat(self, stamp: float, msg: Any) -> None:
        if not is_vehicle_heartbeat(msg.type, msg.autopilot):
            return
        src, comp = msg.get_srcSystem(), msg.get_srcComponent()
        if self._sysid == 0:
            if self._want_sysid is not None and src != self._want_sysid:
                return
            self._sysid, self._compid = src, comp
            self._autopilot = Autopilot.from_heartbeat(msg.autopilot)
        elif src != self._sysid or comp != self._compid:
            return
        previous = self.flight_mode if self._t_heartbeat > -math.inf else None
        was_armed = bool(self._base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
        self._base_mode, self._custom_mode = msg.base_mode, msg.custom_mode
        self._system_status = SystemStatus.of(msg.system_status)
        self._t_heartbeat = stamp
        if self._heartbeat_lost:
            self._heartbeat_lost = False
            log.warning("heartbeat from system %d on %s is back", self._sysid, self.url)
        mode = self.flight_mode
        if previous is not None and mode != previous:
            log.info("vehicle mode %s -> %s", previous, mode)
        armed = bool(self._base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
        if previous is not None and armed != was_armed:
            log.info("vehicle %s", "armed" if armed else "disarmed")

    def _on_local_position(self, stamp: float, msg: Any) -> None:
        self._pos = np.array([msg.x, msg.y, msg.z], dtype=np.float64)
        self._vel = np.array([msg.vx, msg.vy, msg.vz], dtype=np.float64)
        self._t_pos = stamp

    def _on_attitude_quaternion(self, stamp: float, msg: Any) -> None:
        self._att = np.array([msg.q1, msg.q2, msg.q3, msg.q4], dtype=np.float64)
        self._rates = np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed], dtype=np.float64)

    def _on_attitude(self, stamp: float, msg: Any) -> None:
        # Fallback for autopilots that only stream Euler angles.
        self._att = so3.euler_to_quat(msg.roll, msg.pitch, msg.yaw)
        self._rates = np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed], dtype=np.float64)

    def _on_extended_sys_state(self, stamp: float, msg: Any) -> None:
        try:
            state = LandedState(msg.landed_state)
        except ValueError:
            state = LandedState.UNDEFINED
        if state != self._landed:
            log.info("landed state %s -> %s", self._landed.name, state.name)
        self._landed = state

    def _on_global_position(self, stamp: float, msg: Any) -> None:
        self._global = np.array([msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3])
        self._home_from_global = (msg.alt - msg.relative_alt) * 1e-3

    def _on_home_position(self, stamp: float, msg: Any) -> None:
        self._home = np.array([msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3])

    def _on_sys_status(self, stamp: float, msg: Any) -> None:
        self._sensors = (
            msg.onboard_control_sensors_present,
            msg.onboard_control_sensors_enabled,
            msg.onboard_control_sensors_health,
        )

    def _on_ekf_status(self, stamp: float, msg: Any) -> None:
        self._ekf_flags = msg.flags

    def _on_statustext(self, stamp: float, msg: Any) -> None:
        text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode("ascii", "replace")
        chunk_id = getattr(msg, "id", 0)
        if chunk_id:
            # MAVLink 2 splits long texts into 50-byte chunks sharing an id; the last is shorter.
            parts = self._text_chunks.setdefault(chunk_id, [])
            parts.append(text)
            if len(text) >= 50 and len(parts) < 32:
                return
            text = "".join(self._text_chunks.pop(chunk_id))
        entry = StatusText(stamp, int(msg.severity), text.rstrip("\x00").strip())
        self._texts.append(entry)
        level = logging.WARNING if entry.severity <= ml.MAV_SEVERITY_WARNING else logging.INFO
        log.log(level, "vehicle says: %s", entry.text)

    def _on_command_ack(self, stamp: float, msg: Any) -> None:
        target = getattr(msg, "target_system", 0)
        if target not in (0, _COMPANION_SYSTEM_ID):
            return  # an ack for another GCS on the same link
        queue = self._acks.get(msg.command)
        if queue is not None:
            queue.put_nowait(int(msg.result))

    def _on_param_value(self, stamp: float, msg: Any) -> None:
        name = (
            msg.param_id
            if isinstance(msg.param_id, str)
            else msg.param_id.decode("ascii", "replace")
        )
        self._params[name.rstrip("\x00")] = float(msg.param_value)

    _HANDLERS: dict[str, Callable[[PymavlinkLink, float, Any], None]] = {
        "LOCAL_POSITION_NED": _on_local_position,
        "ATTITUDE_QUATERNION": _on_attitude_quaternion,
        "ATTITUDE": _on_attitude,
        "EXTENDED_SYS_STATE": _on_extended_sys_state,
        "GLOBAL_POSITION_INT": _on_global_position,
        "HOME_POSITION": _on_home_position,
        "SYS_STATUS": _on_sys_status,
        "EKF_STATUS_REPORT": _on_ekf_status,
        "STATUSTEXT": _on_statustext,
        "COMMAND_ACK": _on_command_ack,
        "PARAM_VALUE": _on_param_value,
    }

    # --- derived state ------------------------------------------------------------------------

    @property
    def autopilot(self) -> Autopilot:
        return self._autopilot

    @property
    def flight_mode(self) -> str:
        return flight_mode_name(self._autopilot, self._base_mode, self._custom_mode)

    @property
    def armed(self) -> bool:
        return bool(self._base_mode & MAV_MODE_FLAG_SAFETY_ARMED)

    def _position_ok(self) -> bool:
        if (
            not np.all(np.isfinite(self._pos))
            or self._clock.now() - self._t_pos > _POSITION_FRESH_S
        ):
            return False
        if self._ekf_flags is not None:  # ArduPilot says when its EKF has an absolute position
            flags = self._ekf_flags
            if flags & ml.EKF_UNINITIALIZED or flags & _EKF_POSITION_FLAGS != _EKF_POSITION_FLAGS:
                return False
        return True

    def _not_armable_because(self) -> str | None:
        """Why the vehicle cannot be armed now, or None when it can."""
        if self._clock.now() - self._t_heartbeat > _HEARTBEAT_LOST_S:
            return "no recent heartbeat"
        if not self._position_ok():
            return "no position estimate yet"
        if self._system_status != SystemStatus.STANDBY:
            return f"system_status is {self._system_status.name}, not STANDBY"
        if self._sensors is not None:
            present, enabled, health = self._sensors
            bit = ml.MAV_SYS_STATUS_PREARM_CHECK
            if present & bit and enabled & bit and not health & bit:
                return "pre-arm checks failing"
        return None

    def telemetry(self) -> VehicleTelemetry:
        self._check_service()
        self._drain()  # the streamed telemetry that arrived since the last call
        now = self._clock.now()
        return VehicleTelemetry(
            t=now,
            system_id=self._sysid,
            autopilot=self._autopilot,
            position_ned=self._pos,
            velocity_ned=self._vel,
            position_age_s=now - self._t_pos,
            attitude=self._att,
            angular_velocity_frd=self._rates,
            armed=self.armed,
            flight_mode=self.flight_mode if self._t_heartbeat > -math.inf else "",
            custom_mode=self._custom_mode,
            landed_state=self._landed,
            system_status=self._system_status,
            heartbeat_age_s=now - self._t_heartbeat,
            global_position=self._global,
            home=self._home,
            statustext=tuple(self._texts),
            messages_received=self._received,
            malformed=self._malformed,
        )

    # --- waiting ------------------------------------------------------------------------------

    async def _wait_until(
        self,
        ready: Callable[[], bool],
        timeout_s: float,
        what: str,
        why_not: Callable[[], str | None] | None = None,
    ) -> None:
        self._begin_wait()
        try:
            await wait_until(
                self._changed, ready, timeout_s, what, self.url, why_not, self._check_service
            )
        finally:
            self._end_wait()

    # --- connect ------------------------------------------------------------------------------

    async def connect(self, timeout_s: float = 10.0, retries: int = 3) -> None:
        """Wait for the vehicle's HEARTBEAT, then request telemetry; LinkError naming the URL."""
        tries = HeartbeatAttempts(self.url, self._want_sysid, timeout_s, retries, log)
        loop = asyncio.get_running_loop()
        for attempt in tries:
            if self._conn is None:
                try:
                    await loop.run_in_executor(None, self._open)  # tcp/serial opens block
                except LinkError as exc:
                    if self._url.kind != "tcpout" or attempt == tries.attempts:
                        raise
                    log.warning("%s; retrying (attempt %d/%d)", exc, attempt, tries.attempts)
                    await asyncio.sleep(timeout_s)
                    continue
                if self._tlog_path is not None and self._tlog is None:
                    self._tlog = open(self._tlog_path, "ab")  # noqa: SIM115 - closed in close()
                self._start_reader()
                self._ensure_service()
            deadline = loop.time() + timeout_s
            self._begin_wait()
            try:
                await self._await_heartbeat(deadline, attempt, tries)
            finally:
                self._end_wait()
            if self._t_heartbeat > -math.inf:
                break
            tries.missed(attempt)
        else:
            raise tries.failed()
        self._connected_log()
        await self._request_streams()

    async def _await_heartbeat(
        self, deadline: float, attempt: int, tries: HeartbeatAttempts
    ) -> None:
        loop = asyncio.get_running_loop()
        while self._t_heartbeat == -math.inf:
            left = deadline - loop.time()
            if left <= 0:
                return
            tries.waiting(left, attempt)
            self._send_heartbeat()  # udpout/tcp peers only learn about us from our traffic
            self._changed.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._changed.wait(), min(left, 1.0))

    def _connected_log(self) -> None:
        log.info(
            "connected to %s system %d (component %d) on %s, mode %s, %s",
            self._autopilot.name,
            self._sysid,
            self._compid,
            self.url,
            self.flight_mode,
            self._system_status.name,
        )
        if self._autopilot is Autopilot.OTHER:
            log.warning("autopilot is neither PX4 nor ArduPilot: modes and setpoints may not work")

    async def _request_streams(self) -> None:
        """Ask for the telemetry the companion uses, at the rate it uses it, and switch off the
        autopilot's default streams it does not: every message costs the autopilot an encode and
        a send and this process a wake-up and a decode (25 links share two cores in `sitl up`).

        The position drives the control loop (`telemetry_hz`); the attitude only gives the yaw
        to hold at (`attitude_hz`). ATTITUDE (Euler) is a fallback for autopilots that refuse
        ATTITUDE_QUATERNION, so it is switched off only once the quaternion stream is on."""
        fast, att = self._telemetry_hz, self._attitude_hz
        streams = [
            (ml.MAVLINK_MSG_ID_LOCAL_POSITION_NED, fast),
            (ml.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, att),
            (ml.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 5.0),
            (ml.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 5.0),
            (ml.MAVLINK_MSG_ID_SYS_STATUS, 2.0),
            (ml.MAVLINK_MSG_ID_HOME_POSITION, 0.5),
        ]
        if self._autopilot is Autopilot.ARDUPILOT:
            streams.append((ml.MAVLINK_MSG_ID_EKF_STATUS_REPORT, 2.0))
        accepted = {msg_id for msg_id, rate in streams if await self._set_interval(msg_id, rate)}
        unused = [ml.MAVLINK_MSG_ID_ALTITUDE]
        if ml.MAVLINK_MSG_ID_ATTITUDE_QUATERNION in accepted:
            unused.append(ml.MAVLINK_MSG_ID_ATTITUDE)
        else:
            await self._set_interval(ml.MAVLINK_MSG_ID_ATTITUDE, att)
        for msg_id in unused:
            # Best effort: an autopilot that keeps streaming it costs CPU, nothing else.
            await self._set_interval(msg_id, None, quiet=True)

    async def _set_interval(self, msg_id: int, rate_hz: float | None, quiet: bool = False) -> bool:
        """MAV_CMD_SET_MESSAGE_INTERVAL for one message (None = off); True when accepted."""
        name = ml.mavlink_map[msg_id].msgname if msg_id in ml.mavlink_map else str(msg_id)
        interval_us = -1.0 if rate_hz is None else 1e6 / rate_hz
        what = f"stream {name} " + ("off" if rate_hz is None else f"at {rate_hz:g} Hz")
        try:
            await self.command(ml.MAV_CMD_SET_MESSAGE_INTERVAL, (msg_id, interval_us), what=what)
        except LinkError as exc:
            # Not fatal here: waits on that telemetry will fail with a clear message instead.
            log.log(logging.DEBUG if quiet else logging.WARNING, "%s", exc)
            return False
        return True

    # --- sending --------------------------------------------------------------------------------

    def _send(self, make: Callable[[Any], Any]) -> None:
        """Encode with the link's MAVLink object and send; `make(mav)` returns the message."""
        conn = self._conn
        if conn is None:
            raise LinkError(f"link {self.url} is not open")
        with self._io_lock:
            msg = make(conn.mav)
            try:
                conn.mav.send(msg)
            except OSError as exc:
                raise LinkError(f"cannot send on {self.url}: {exc}") from exc
        if self._tlog is not None:
            self._tlog.write(
                struct.pack(">Q", int(self._clock.now() * 1e6) & ~3) + bytes(msg.get_msgbuf())
            )

    def _send_heartbeat(self) -> None:
        self._send(
            lambda mav: mav.heartbeat_encode(
                ml.MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, 0, 0, ml.MAV_STATE_ACTIVE
            )
        )

    def _reasons_since(self, t: float) -> str:
        return reasons_since(self._texts, t)

    async def command(
        self,
        command: int,
        params: Sequence[float] = (),
        *,
        what: str,
        timeout_s: float | None = None,
        retries: int | None = None,
        in_progress_timeout_s: float = 30.0,
    ) -> None:
        """COMMAND_LONG to the vehicle, resent when no COMMAND_ACK comes (confirmation counts up).

        IN_PROGRESS acks extend the wait (up to `in_progress_timeout_s`) without resending;
        TEMPORARILY_REJECTED is retried; DENIED / FAILED / UNSUPPORTED / CANCELLED raise LinkError
        with the autopilot's STATUSTEXT reasons.
        """
        if len(params) > 7:
            raise ValueError(f"COMMAND_LONG has 7 params, got {len(params)}")
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        timeout_s = self._cmd_timeout_s if timeout_s is None else timeout_s
        retries = self._cmd_retries if retries is None else retries
        loop = asyncio.get_running_loop()
        async with self._cmd_lock:
            queue: asyncio.Queue[int] = asyncio.Queue()
            self._acks[command] = queue
            t_first = self._clock.now()
            self._begin_wait()
            try:
                for attempt in range(retries + 1):
                    self._send(
                        lambda mav, a=attempt: mav.command_long_encode(
                            self._sysid, self._compid, command, min(a, 255), *p
                        )
                    )
                    deadline = loop.time() + timeout_s
                    result: int | None = None
                    while True:
                        try:
                            result = await asyncio.wait_for(
                                queue.get(), max(0.0, deadline - loop.time())
                            )
                        except TimeoutError:
                            result = None
                            break
                        if result != MavResult.IN_PROGRESS:
                            break
                        deadline = loop.time() + in_progress_timeout_s  # progress: keep waiting
                    if result is None:
                        if attempt < retries:
                            log.info(
                                "%s: no COMMAND_ACK, resending (%d/%d)", what, attempt + 1, retries
                            )
                        continue
                    if result == MavResult.ACCEPTED:
                        return
                    if result == MavResult.TEMPORARILY_REJECTED and attempt < retries:
                        log.info("%s: temporarily rejected, retrying", what)
                        await asyncio.sleep(0.5)
                        continue
                    await asyncio.sleep(_REFUSAL_GRACE_S)  # collect the reasons sent with it
                    raise LinkError(
                        f"{what} refused by the vehicle on {self.url} "
                        f"({MavResult.name_of(result)}): {self._reasons_since(t_first - 0.1)}"
                    )
                raise LinkError(
                    f"{what}: no COMMAND_ACK from system {self._sysid} on {self.url} after "
                    f"{retries + 1} attempt(s) of {timeout_s:g} s"
                )
            finally:
                self._end_wait()
                self._acks.pop(command, None)

    async def set_param(
        self, name: str, value: float, timeout_s: float = 1.0, retries: int = 3
    ) -> None:
        """PARAM_SET a REAL32 parameter and wait for the PARAM_VALUE echo."""
        if len(name) > 16:
            raise ValueError(f"parameter names have at most 16 characters, got {name!r}")
        self._params.pop(name, None)
        for _ in range(retries + 1):
            self._send(
                lambda mav: mav.param_set_encode(
                    self._sysid,
                    self._compid,
                    name.encode("ascii"),
                    float(value),
                    ml.MAV_PARAM_TYPE_REAL32,
                )
            )
            try:
                await self._wait_until(lambda: name in self._params, timeout_s, f"set {name}")
            except LinkError:
                continue
            if not math.isclose(self._params[name], value, rel_tol=1e-6, abs_tol=1e-6):
                raise LinkError(
                    f"set {name} = {value:g} on {self.url}: vehicle kept {self._params[name]:g}"
                )
            return
        raise LinkError(f"set {name}: no PARAM_VALUE from system {self._sysid} on {self.url}")

    # --- service task: heartbeat, keep-alive, link watch ------------------------------------------

    def _ensure_service(self) -> None:
        if self._service is None:
            self._service = asyncio.get_running_loop().create_task(
                self._serve(), name=f"mavlink-svc {self.url}"
            )

    def _check_service(self) -> None:
        task = self._service
        if (
            task is not None
            and task.done()
            and not task.cancelled()
            and task.exception() is not None
        ):
            raise LinkError(f"link {self.url} failed: {task.exception()}") from task.exception()
        if self._link_error is not None:
            raise self._link_error

    async def _serve(self) -> None:
        """1 Hz: the companion HEARTBEAT, the link watch and the tlog flush. The setpoint
        keep-alive is a timer that every send re-arms (`_send_setpoint`), so a control loop that
        streams by itself costs no extra wake-ups."""
        while True:
            self._drain()  # bounds what waits unread when nobody asks for telemetry
            self._send_heartbeat()
            if self._tlog is not None:
                self._tlog.flush()
            age = self._clock.now() - self._t_heartbeat
            if self._sysid and age > _HEARTBEAT_LOST_S and not self._heartbeat_lost:
                self._heartbeat_lost = True
                log.error(
                    "heartbeat from system %d on %s lost (%.1f s)", self._sysid, self.url, age
                )
            await asyncio.sleep(1.0)

    def _arm_keepalive(self) -> None:
        """Re-send the setpoint once `_KEEPALIVE_PERIODS` stream periods pass without a send: a
        control loop at the stream rate always comes first (no duplicate, no extra wake-up)."""
        if self._keepalive is not None:
            self._keepalive.cancel()
            self._keepalive = None
        if self._streaming:
            loop = asyncio.get_running_loop()
            delay = _KEEPALIVE_PERIODS * self._stream_period_s
            self._keepalive = loop.call_later(delay, self._keepalive_due)

    def _keepalive_due(self) -> None:
        self._keepalive = None
        if not self._streaming or self._setpoint is None:
            return
        try:
            self._send_setpoint()
        except LinkError as exc:
            self._link_error = exc  # raised by the next call on the link (`_check_service`)

    # --- modes --------------------------------------------------------------------------------

    def _in_mode(self, name: str) -> bool:
        if self._autopilot is Autopilot.PX4:
            return px4_mode_name(self._custom_mode) == name.upper()
        if self._autopilot is Autopilot.ARDUPILOT:
            return bool(self._base_mode & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED) and (
                self._custom_mode == ardupilot_mode_number(name)
            )
        return False

    async def set_mode(
        self, name: str, timeout_s: float = 15.0, require_ready: bool = True
    ) -> None:
        """Switch flight mode by name (PX4 "OFFBOARD", "AUTO.LOITER", ...; ArduCopter "GUIDED", ...)
        with MAV_CMD_DO_SET_MODE, then wait until HEARTBEAT shows it.

        With `require_ready` it first waits for system_status STANDBY or ACTIVE (an autopilot still
        booting or calibrating ignores or refuses mode changes); safety modes skip that.
        """
        self._check_service()
        if self._autopilot is Autopilot.PX4:
            main, sub = px4_custom_mode(name)
            params: tuple[float, ...] = (MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)
        elif self._autopilot is Autopilot.ARDUPILOT:
            params = (MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, ardupilot_mode_number(name))
        else:
            raise LinkError(
                f"set mode {name}: unknown autopilot on {self.url} (neither PX4 nor ArduPilot)"
            )
        if self._in_mode(name):
            return
        if require_ready:
            await self._wait_until(
                lambda: self._system_status in (SystemStatus.STANDBY, SystemStatus.ACTIVE),
                timeout_s,
                f"set mode {name}: waiting for the vehicle to be ready",
                lambda: f"system_status {self._system_status.name}",
            )
        t_sent = self._clock.now()
        await self.command(ml.MAV_CMD_DO_SET_MODE, params, what=f"set mode {name}")
        try:
            await self._wait_until(lambda: self._in_mode(name), 3.0, f"mode {name} after its ACK")
        except LinkError as exc:
            raise LinkError(
                f"{exc}; still {self.flight_mode}: {self._reasons_since(t_sent - 0.1)}"
            ) from None

    # --- the VehicleLink lifecycle ----------------------------------------------------------------

    def _require_connected(self, what: str) -> None:
        if self._sysid == 0:
            raise LinkError(
                f"{what}: not connected to a vehicle on {self.url} (call connect first)"
            )

    async def wait_position_estimate(self, timeout_s: float = 60.0) -> VehicleTelemetry:
        self._require_connected("wait for a position estimate")

        def why_not() -> str:
            if self._t_pos == -math.inf:
                return "no LOCAL_POSITION_NED received"
            if self._ekf_flags is not None:
                return f"EKF flags 0x{self._ekf_flags:x}"
            return f"last LOCAL_POSITION_NED {self._clock.now() - self._t_pos:.1f} s old"

        await self._wait_until(
            self._position_ok, timeout_s, "wait for a position estimate", why_not
        )
        log.info("position estimate ok: local NED %s", np.round(self._pos, 2).tolist())
        return self.telemetry()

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
        if self._autopilot is Autopilot.ARDUPILOT:
            await self.set_mode("GUIDED")  # takeoff and position targets need GUIDED
        t_sent = self._clock.now()
        await self.command(ml.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,), what="arm")
        try:
            await self._wait_until(lambda: self.armed, 3.0, "armed state after the ACK")
        except LinkError as exc:
            raise LinkError(f"{exc}: {self._reasons_since(t_sent - 0.1)}") from None

    def _home_amsl_m(self) -> float:
        if math.isfinite(self._home[2]):
            return float(self._home[2])
        return self._home_from_global

    async def takeoff(self, alt_m: float, timeout_s: float = 30.0) -> None:
        self._require_connected("takeoff")
        if not (math.isfinite(alt_m) and alt_m > 0):
            raise ValueError(f"takeoff: expected an altitude > 0 m, got {alt_m!r}")
        if not self.armed:
            raise LinkError(f"takeoff: the vehicle on {self.url} is not armed (call arm first)")
        nan = math.nan
        if self._autopilot is Autopilot.PX4:
            # PX4 climbs to at least MIS_TAKEOFF_ALT whatever param7 says ("Using minimum
            # takeoff altitude"), so lower it to ours first; param7 is AMSL, NaN = MIS_TAKEOFF_ALT.
            try:
                await self.set_param("MIS_TAKEOFF_ALT", alt_m)
            except LinkError as exc:
                log.warning("%s; PX4 may climb to its own MIS_TAKEOFF_ALT", exc)
            home = self._home_amsl_m()
            target = home + alt_m if math.isfinite(home) else nan
            params = (nan, 0.0, 0.0, nan, nan, nan, target)
        elif self._autopilot is Autopilot.ARDUPILOT:
            await self.set_mode("GUIDED")
            params = (0.0, 0.0, 0.0, nan, 0.0, 0.0, alt_m)  # ArduCopter: param7 above home
        else:
            raise LinkError(f"takeoff: unknown autopilot on {self.url} (neither PX4 nor ArduPilot)")
        await self.command(ml.MAV_CMD_NAV_TAKEOFF, params, what=f"takeoff to {alt_m:g} m")
        reached = alt_m - max(0.1, 0.05 * alt_m)
        await self._wait_until(
            lambda: (
                self._position_ok()
                and -self._pos[2] >= reached
                and abs(self._vel[2]) < _SETTLED_MPS
            ),
            timeout_s,
            f"climb to {alt_m:g} m",
            lambda: f"at {-self._pos[2]:.2f} m, mode {self.flight_mode}",
        )
        log.info("took off: %.2f m above the local origin", -self._pos[2])

    def _current_hold_setpoint(self) -> None:
        self._drain()
        if not self._position_ok():
            raise LinkError(f"no position estimate from the vehicle on {self.url} to hold at")
        yaw = self.telemetry().yaw
        self._store_setpoint(
            self._pos.copy(), None, None, yaw if math.isfinite(yaw) else None, None
        )

    async def start_offboard(self, prestream_s: float = 1.5) -> None:
        """Stream setpoints for `prestream_s` (> 1 s: PX4's precondition), then OFFBOARD/GUIDED."""
        self._require_connected("start offboard")
        if self._setpoint is None:
            self._current_hold_setpoint()
        self._streaming = True
        self._send_setpoint()
        if self._autopilot is Autopilot.PX4:
            if self._in_mode("OFFBOARD"):
                return
            await asyncio.sleep(prestream_s)  # the service task keeps the stream going meanwhile
            await self.set_mode("OFFBOARD")
        elif self._autopilot is Autopilot.ARDUPILOT:
            await self.set_mode("GUIDED")
        else:
            raise LinkError(f"start offboard: unknown autopilot on {self.url}")
        log.info("offboard control active (%s)", self.flight_mode)

    def _store_setpoint(
        self,
        pos: NDArray[np.float64] | None,
        vel: NDArray[np.float64] | None,
        acc: NDArray[np.float64] | None,
        yaw: float | None,
        yaw_rate: float | None,
    ) -> None:
        mask = position_target_type_mask(
            pos is not None,
            vel is not None,
            acc is not None,
            yaw is not None,
            yaw_rate is not None,
            self._autopilot,
        )
        zero = np.zeros(3)
        self._setpoint = (
            mask,
            pos if pos is not None else zero,
            vel if vel is not None else zero,
            acc if acc is not None else zero,
            0.0 if yaw is None else yaw,
            0.0 if yaw_rate is None else yaw_rate,
        )

    def _send_setpoint(self) -> None:
        if self._setpoint is None:
            return
        mask, p, v, a, yaw, yaw_rate = self._setpoint
        boot_ms = int(1e3 * (self._clock.now() - self._t0)) & 0xFFFFFFFF
        self._send(
            lambda mav: mav.set_position_target_local_ned_encode(
                boot_ms,
                self._sysid,
                self._compid,
                ml.MAV_FRAME_LOCAL_NED,
                mask,
                *p,
                *v,
                *a,
                yaw,
                yaw_rate,
            )
        )
        self._arm_keepalive()

    def set_setpoint(
        self,
        pos: ArrayLike | None = None,
        vel: ArrayLike | None = None,
        acc: ArrayLike | None = None,
        yaw: float | None = None,
        yaw_rate: float | None = None,
    ) -> None:
        """Send a local-NED target now and keep re-sending it (at 2/3 of the stream rate) until
        replaced."""
        self._check_service()
        self._require_connected("set setpoint")
        self._store_setpoint(
            vector3(pos, "pos"),
            vector3(vel, "vel"),
            vector3(acc, "acc"),
            finite_or_none(yaw, "yaw"),
            finite_or_none(yaw_rate, "yaw_rate"),
        )
        self._send_setpoint()

    async def hold(self) -> None:
        """PX4: AUTO.LOITER (stream stops). ArduPilot: GUIDED position target at the current
        position (position targets never time out there, velocity ones do after 3 s)."""
        self._require_connected("hold")
        if self._autopilot is Autopilot.ARDUPILOT:
            self._current_hold_setpoint()
            self._streaming = True
            self._send_setpoint()
            await self.set_mode("GUIDED", require_ready=False)
            return
        await self.set_mode("AUTO.LOITER", require_ready=False)
        self._streaming = False
        self._setpoint = None

    async def land(self, timeout_s: float = 60.0) -> None:
        self._require_connected("land")
        if self._autopilot is Autopilot.ARDUPILOT:
            await self.set_mode("LAND", require_ready=False)
        else:
            nan = math.nan
            await self.command(
                ml.MAV_CMD_NAV_LAND, (0.0, 0.0, 0.0, nan, nan, nan, nan), what="land"
            )
        self._streaming = False
        self._setpoint = None
        await self._wait_until(
            lambda: not self.armed or self._landed == LandedState.ON_GROUND,
            timeout_s,
            "landing",
            lambda: f"at {-self._pos[2]:.2f} m, landed state {self._landed.name}",
        )
        log.info("landed")

    async def disarm(self) -> None:
        self._require_connected("disarm")
        if not self.armed:
            return
        t_sent = self._clock.now()
        await self.command(ml.MAV_CMD_COMPONENT_ARM_DISARM, (0.0,), what="disarm")
        try:
            await self._wait_until(lambda: not self.armed, 3.0, "disarmed state after the ACK")
        except LinkError as exc:
            raise LinkError(f"{exc}: {self._reasons_since(t_sent - 0.1)}") from None

    async def close(self) -> None:
        self._streaming = False
        if self._keepalive is not None:
            self._keepalive.cancel()
            self._keepalive = None
        self._watch(False)
        if self._service is not None:
            self._service.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._service
            self._service = None
        self._stop.set()
        if self._reader is not None:
            reader = self._reader
            await asyncio.get_running_loop().run_in_executor(None, reader.join, 2.0)
            self._reader = None
        if self._conn is not None:
            with self._io_lock:
                self._conn.close()
            self._conn = None
        if self._tlog is not None:
            self._tlog.close()
            self._tlog = None
