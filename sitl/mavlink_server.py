"""One PX4-compatible MAVLink endpoint per simulated vehicle (UDP, MAVLink 2, pymavlink codec).

PX4 multi-vehicle SITL is the model (DESIGN.md §4): vehicle i is system i+1, component 1
(MAV_COMP_ID_AUTOPILOT1), autopilot MAV_AUTOPILOT_PX4, type MAV_TYPE_QUADROTOR. Its
offboard-API link sends to 127.0.0.1:14540+i from local port 14580+i and takes commands on
that link; an optional GCS link sends to 127.0.0.1:14550. Each link has its own stream
rates (SET_MESSAGE_INTERVAL applies to the link it came on, as in PX4).

Out: HEARTBEAT (1 Hz, PX4 custom_mode), SYS_STATUS (PREARM_CHECK health bit when armable),
EXTENDED_SYS_STATE, ATTITUDE, ATTITUDE_QUATERNION, LOCAL_POSITION_NED and GLOBAL_POSITION_INT
(once the position estimate is valid), ALTITUDE, BATTERY_STATUS, HOME_POSITION, STATUSTEXT,
optional HIL_STATE_QUATERNION ground truth. In: COMMAND_LONG / COMMAND_INT (each answered
by COMMAND_ACK; a retransmission, confirmation > 0 with the same parameters, gets the first
answer again without running the command twice), SET_POSITION_TARGET_LOCAL_NED,
SET_ATTITUDE_TARGET, the parameter protocol (INT32 values byte-wise, as PX4), TIMESYNC,
MISSION_REQUEST_LIST (an empty mission). Malformed datagrams, bad CRCs and unknown messages
are dropped and counted; no input stops the endpoint.

pymavlink is only the codec here (STYLE.md §4): ``pymavlink.dialects.v20.common``, one
``MAVLink(None, ...)`` per link to parse and one to encode; datagrams carry bytes.
"""

from __future__ import annotations

import logging
import math
import os
import socket
import struct
import time
from collections import Counter, OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

os.environ.setdefault("MAVLINK20", "1")  # pymavlink tools opened on our logs speak MAVLink 2

from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from companion.errors import LinkError  # noqa: E402
from sitl.autopilot import Fleet, Telemetry  # noqa: E402
from sitl.px4_modes import MavResult, ParamType, Severity  # noqa: E402

__all__ = [
    "DEFAULT_GCS_RATES_HZ",
    "DEFAULT_ONBOARD_RATES_HZ",
    "Link",
    "VehicleEndpoint",
    "open_udp",
]

log = logging.getLogger(__name__)

M = mavlink
COMPONENT_ID = M.MAV_COMP_ID_AUTOPILOT1
# Stream defaults (Hz) in the spirit of PX4's "onboard" and "normal" MAVLink modes.
DEFAULT_ONBOARD_RATES_HZ: dict[int, float] = {
    M.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    M.MAVLINK_MSG_ID_SYS_STATUS: 5.0,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
    M.MAVLINK_MSG_ID_ATTITUDE: 50.0,
    M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 50.0,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 30.0,
    M.MAVLINK_MSG_ID_ALTITUDE: 10.0,
    M.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0,
    M.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    M.MAVLINK_MSG_ID_HIL_STATE_QUATERNION: 0.0,
}
DEFAULT_GCS_RATES_HZ: dict[int, float] = {
    M.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    M.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    M.MAVLINK_MSG_ID_ATTITUDE: 10.0,
    M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 0.0,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 5.0,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 5.0,
    M.MAVLINK_MSG_ID_ALTITUDE: 1.0,
    M.MAVLINK_MSG_ID_BATTERY_STATUS: 0.5,
    M.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    M.MAVLINK_MSG_ID_HIL_STATE_QUATERNION: 0.0,
}
_MAX_RATE_HZ = 500.0  # SET_MESSAGE_INTERVAL cannot ask for more than this
_MAX_DATAGRAM_BYTES = 1400  # frames sent together stay in one Ethernet MTU
_ACK_CACHE = 64  # remembered (source, command) answers for retransmissions
_RETRANSMIT_WINDOW_S = 3.0
# PX4's flight_sw_version encoding: major << 24 | minor << 16 | patch << 8 | type (255 release).
_FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255
_CAPABILITIES = (
    M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)
# SYS_STATUS sensor bits PX4 reports for a healthy multicopter.
_SENSORS = (
    M.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | M.MAV_SYS_STATUS_SENSOR_3D_MAG
    | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | M.MAV_SYS_STATUS_SENSOR_GPS
    | M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | M.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | M.MAV_SYS_STATUS_AHRS
    | M.MAV_SYS_STATUS_SENSOR_BATTERY
)
_INT_TYPES = {
    M.MAV_PARAM_TYPE_UINT8: "<B",
    M.MAV_PARAM_TYPE_INT8: "<b",
    M.MAV_PARAM_TYPE_UINT16: "<H",
    M.MAV_PARAM_TYPE_INT16: "<h",
    M.MAV_PARAM_TYPE_UINT32: "<I",
    M.MAV_PARAM_TYPE_INT32: "<i",
}
_UINT16_MAX = 65535


def open_udp(port: int, host: str = "127.0.0.1", rcvbuf: int = 4 << 20) -> socket.socket:
    """A non-blocking UDP socket bound to host:port (0 = any free port)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        # A fuzzer or a burst of setpoints must not overflow the kernel buffer between polls.
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise LinkError(f"cannot bind UDP {host}:{port} ({exc.strerror})") from exc
    sock.setblocking(False)
    return sock


def _parser(sys_id: int) -> mavlink.MAVLink:
    p = mavlink.MAVLink(None, srcSystem=sys_id, srcComponent=COMPONENT_ID)
    p.robust_parsing = True  # bad data becomes MAVLink_bad_data instead of an exception
    return p


@dataclass
class Link:
    """One PX4 MAVLink instance: a socket, the address it streams to, its stream rates."""

    name: str  # "offboard" or "gcs"
    sock: socket.socket
    remote: tuple[str, int]
    sys_id: int
    default_rates: dict[int, float]
    intervals: dict[int, float] = field(default_factory=dict)  # msg id -> s, only active ones
    next_due: dict[int, float] = field(default_factory=dict)
    earliest_due: float = math.inf  # min(next_due): `service` skips the link until then
    outbox: list[bytes] | None = None  # frames of the datagram being assembled, if any
    parser: Any = None
    encoder: Any = None

    def __post_init__(self) -> None:
        self.parser = _parser(self.sys_id)
        self.encoder = mavlink.MAVLink(None, srcSystem=self.sys_id, srcComponent=COMPONENT_ID)
        for msg_id, hz in self.default_rates.items():
            self.set_rate(msg_id, hz, 0.0)

    @property
    def local_port(self) -> int:
        return int(self.sock.getsockname()[1])

    def set_rate(self, msg_id: int, hz: float, t: float) -> None:
        if hz <= 0.0:
            self.intervals.pop(msg_id, None)
            self.next_due.pop(msg_id, None)
            return
        interval = 1.0 / min(hz, _MAX_RATE_HZ)
        self.intervals[msg_id] = interval
        # On the grid of whole intervals of simulation time, so that streams at related rates
        # (50, 10, 5 Hz, ...) fall due together and share one telemetry snapshot and datagram.
        due = math.ceil(t / interval - 1e-9) * interval
        self.next_due[msg_id] = due
        self.earliest_due = min(self.earliest_due, due)

    def interval_us(self, msg_id: int) -> int:
        """MESSAGE_INTERVAL value: the interval, or -1 when the stream is off."""
        iv = self.intervals.get(msg_id)
        return -1 if iv is None else round(iv * 1e6)


@dataclass
class EndpointStats:
    """What the endpoint saw and sent; `rejected` counts refused inputs by reason."""

    rx_datagrams: int = 0
    rx_bytes: int = 0
    rx_messages: int = 0
    tx_messages: int = 0
    tx_errors: int = 0
    malformed: int = 0  # bad prefix, CRC, length or an undecodable payload
    truncated: int = 0  # datagrams ending in an incomplete frame
    unknown_message: int = 0
    not_for_us: int = 0
    ignored: int = 0  # valid messages this autopilot does not act on
    rejected: Counter[str] = field(default_factory=Counter)

    def to_json(self) -> dict[str, Any]:
        d = {k: v for k, v in self.__dict__.items() if k != "rejected"}
        d["rejected"] = dict(self.rejected)
        return d


class VehicleEndpoint:
    """The MAVLink face of vehicle `index` of a `Fleet` over one or more links."""

    def __init__(
        self, fleet: Fleet, index: int, links: list[Link], tlog: IO[bytes] | None = None
    ) -> None:
        self.fleet = fleet
        self.index = index
        self.sys_id = index + 1
        self.links = links
        self.tlog = tlog
        self.stats = EndpointStats()
        self._acks: OrderedDict[tuple[int, int, int], tuple[bytes, MavResult, float]] = (
            OrderedDict()
        )
        self._status_id = 0
        self._telemetry: Telemetry | None = None
        self._handlers = {
            M.MAVLINK_MSG_ID_HEARTBEAT: self._on_heartbeat,
            M.MAVLINK_MSG_ID_COMMAND_LONG: self._on_command_long,
            M.MAVLINK_MSG_ID_COMMAND_INT: self._on_command_int,
            M.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED: self._on_position_target,
            M.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET: self._on_attitude_target,
            M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: self._on_param_request_list,
            M.MAVLINK_MSG_ID_PARAM_REQUEST_READ: self._on_param_request_read,
            M.MAVLINK_MSG_ID_PARAM_SET: self._on_param_set,
            M.MAVLINK_MSG_ID_TIMESYNC: self._on_timesync,
            M.MAVLINK_MSG_ID_MISSION_REQUEST_LIST: self._on_mission_request_list,
            M.MAVLINK_MSG_ID_MISSION_COUNT: self._on_mission_count,
            M.MAVLINK_MSG_ID_MISSION_CLEAR_ALL: self._on_mission_clear_all,
        }
        self._encoders = {
            M.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
            M.MAVLINK_MSG_ID_SYS_STATUS: self._sys_status,
            M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._extended_sys_state,
            M.MAVLINK_MSG_ID_ATTITUDE: self._attitude,
            M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self._attitude_quaternion,
            M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position,
            M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._global_position,
            M.MAVLINK_MSG_ID_ALTITUDE: self._altitude,
            M.MAVLINK_MSG_ID_BATTERY_STATUS: self._battery_status,
            M.MAVLINK_MSG_ID_HOME_POSITION: self._home_position,
            M.MAVLINK_MSG_ID_HIL_STATE_QUATERNION: self._hil_state,
            M.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._autopilot_version,
        }
        self._last_mode = fleet.commanders[index].mode
        self._last_armed = False

    # -- output ------------------------------------------------------------------------------

    def _send(self, link: Link, msg: Any) -> None:
        enc = link.encoder
        buf = msg.pack(enc)
        enc.seq = (enc.seq + 1) & 0xFF
        if link.outbox is not None:
            link.outbox.append(buf)
            return
        self._sendto(link, [buf])

    def _sendto(self, link: Link, frames: list[bytes]) -> None:
        try:
            link.sock.sendto(frames[0] if len(frames) == 1 else b"".join(frames), link.remote)
        except OSError:
            self.stats.tx_errors += len(frames)  # nobody listening (yet) is normal for UDP
            return
        self.stats.tx_messages += len(frames)
        if self.tlog is not None and link.name == "offboard":
            for buf in frames:  # a .tlog holds one frame per record
                self._log(buf)

    def _flush(self, link: Link) -> None:
        """Send the frames queued by `service` in as few datagrams as fit, as PX4 does: one
        wake-up and one read for the receiver instead of one per message."""
        frames, link.outbox = link.outbox or [], None
        start = size = 0
        for k, buf in enumerate(frames):
            if size and size + len(buf) > _MAX_DATAGRAM_BYTES:
                self._sendto(link, frames[start:k])
                start, size = k, 0
            size += len(buf)
        if size:
            self._sendto(link, frames[start:])

    def _log(self, buf: bytes | bytearray) -> None:
        assert self.tlog is not None
        # .tlog: each message prefixed by its wall-clock time, big-endian uint64 microseconds.
        self.tlog.write(struct.pack(">Q", int(time.time() * 1e6)) + bytes(buf))

    def telemetry(self) -> Telemetry:
        if self._telemetry is None:
            self._telemetry = self.fleet.telemetry(self.index)
        return self._telemetry

    def service(self, t: float) -> None:
        """Send whatever is due at sim time t: streams, status texts, an extra heartbeat on
        a mode or arming change (so clients see it at once)."""
        self._telemetry = None
        c = self.fleet.commanders[self.index]
        changed = c.mode is not self._last_mode or c.armed != self._last_armed
        self._last_mode, self._last_armed = c.mode, c.armed
        texts = self.fleet.pop_texts(self.index)
        for link in self.links:
            if not changed and not texts and t < link.earliest_due:
                continue  # the common case: the physics runs far more often than any stream
            link.outbox = []
            try:
                if changed:
                    self._send(link, self._heartbeat(link))
                for severity, text in texts:
                    self._send_text(link, severity, text)
                for msg_id, due in link.next_due.items():
                    if t < due:
                        continue
                    interval = link.intervals[msg_id]
                    # After a stall skip the missed slots rather than bursting them (on the grid).
                    skipped = math.floor((t - due) / interval) if t - due >= interval else 0
                    link.next_due[msg_id] = due + (skipped + 1) * interval
                    self._emit(link, msg_id)
            finally:
                self._flush(link)
            link.earliest_due = min(link.next_due.values(), default=math.inf)

    def _emit(self, link: Link, msg_id: int) -> None:
        try:
            msg = self._encoders[msg_id](link)
            if msg is not None:
                self._send(link, msg)
        except (struct.error, OverflowError, ValueError) as exc:
            # A value outside its wire range (a vehicle far beyond any plausible flight) must
            # cost one message, not the endpoint.
            self.stats.rejected["encode_error"] += 1
            log.debug("vehicle %d: cannot encode message %d: %s", self.index, msg_id, exc)

    def _send_text(self, link: Link, severity: Severity, text: str) -> None:
        data = text.encode("utf-8", errors="replace")
        if len(data) <= 50:
            self._send(link, link.encoder.statustext_encode(int(severity), data))
            return
        # MAVLink 2 long text: chunks of 50 bytes sharing an id, the last one shorter.
        self._status_id = self._status_id % 65535 + 1
        chunks = [data[k : k + 50] for k in range(0, len(data), 50)]
        if len(chunks[-1]) == 50:
            chunks.append(b"")
        for seq, chunk in enumerate(chunks):
            self._send(
                link, link.encoder.statustext_encode(int(severity), chunk, self._status_id, seq)
            )

    # -- encoders (one per stream) -------------------------------------------------------------

    def _heartbeat(self, link: Link) -> Any:
        tm = self.telemetry()
        return link.encoder.heartbeat_encode(
            M.MAV_TYPE_QUADROTOR,
            M.MAV_AUTOPILOT_PX4,
            tm.mode.base_mode(tm.armed),
            tm.mode.custom_mode,
            tm.system_status,
        )

    def _sys_status(self, link: Link) -> Any:
        tm = self.telemetry()
        present = _SENSORS | M.MAV_SYS_STATUS_PREARM_CHECK
        health = _SENSORS | (M.MAV_SYS_STATUS_PREARM_CHECK if tm.armable else 0)
        if not tm.position_valid:
            health &= ~M.MAV_SYS_STATUS_SENSOR_GPS
        return link.encoder.sys_status_encode(
            present,
            present,
            health,
            200,  # load, per mille
            round(tm.battery_voltage_v * 1000.0),
            round(tm.battery_current_a * 100.0),
            round(tm.battery_remaining * 100.0),
            0,
            min(self.stats.malformed, _UINT16_MAX),
            0,
            0,
            0,
            0,
        )

    def _extended_sys_state(self, link: Link) -> Any:
        tm = self.telemetry()
        return link.encoder.extended_sys_state_encode(
            M.MAV_VTOL_STATE_UNDEFINED, int(tm.landed_state)
        )

    def _attitude(self, link: Link) -> Any:
        tm = self.telemetry()
        r, p, y = tm.euler
        return link.encoder.attitude_encode(tm.time_boot_ms, r, p, y, *tm.rates)

    def _attitude_quaternion(self, link: Link) -> Any:
        tm = self.telemetry()
        return link.encoder.attitude_quaternion_encode(tm.time_boot_ms, *tm.quaternion, *tm.rates)

    def _local_position(self, link: Link) -> Any:
        tm = self.telemetry()
        if not tm.position_valid:
            return None
        return link.encoder.local_position_ned_encode(tm.time_boot_ms, *tm.position, *tm.velocity)

    def _global_position(self, link: Link) -> Any:
        tm = self.telemetry()
        if not tm.position_valid:
            return None
        vx, vy, vz = tm.velocity
        hdg = round(math.degrees(tm.euler[2]) * 100.0) % 36000
        return link.encoder.global_position_int_encode(
            tm.time_boot_ms,
            round(tm.lat_deg * 1e7),
            round(tm.lon_deg * 1e7),
            round(tm.alt_amsl_m * 1000.0),
            round((tm.alt_amsl_m - tm.home_alt_m) * 1000.0),
            _clamp16(vx * 100.0),
            _clamp16(vy * 100.0),
            _clamp16(vz * 100.0),
            hdg,
        )

    def _altitude(self, link: Link) -> Any:
        tm = self.telemetry()
        up = -tm.position[2]
        return link.encoder.altitude_encode(
            tm.time_boot_ms * 1000, tm.alt_amsl_m, tm.alt_amsl_m, up, up, up, up
        )

    def _battery_status(self, link: Link) -> Any:
        tm = self.telemetry()
        cell = round(tm.battery_voltage_v / 4.0 * 1000.0)
        return link.encoder.battery_status_encode(
            0,
            M.MAV_BATTERY_FUNCTION_ALL,
            M.MAV_BATTERY_TYPE_LIPO,
            32767,  # INT16_MAX: temperature unknown
            [cell] * 4 + [_UINT16_MAX] * 6,
            round(tm.battery_current_a * 100.0),
            -1,
            -1,
            round(tm.battery_remaining * 100.0),
        )

    def _home_position(self, link: Link) -> Any:
        tm = self.telemetry()
        if not tm.position_valid:
            return None
        return link.encoder.home_position_encode(
            round(tm.home_lat_deg * 1e7),
            round(tm.home_lon_deg * 1e7),
            round(tm.home_alt_m * 1000.0),
            0.0,
            0.0,
            0.0,
            [1.0, 0.0, 0.0, 0.0],
            0.0,
            0.0,
            0.0,
            tm.time_boot_ms * 1000,
        )

    def _hil_state(self, link: Link) -> Any:
        tm = self.telemetry()
        x = self.fleet.state
        i = self.index
        q = [float(a) for a in x.quaternion[i]]
        v = x.velocity[i]
        return link.encoder.hil_state_quaternion_encode(
            tm.time_boot_ms * 1000,
            q,
            *(float(a) for a in x.rates[i]),
            round(tm.lat_deg * 1e7),
            round(tm.lon_deg * 1e7),
            round(tm.alt_amsl_m * 1000.0),
            _clamp16(v[0] * 100.0),
            _clamp16(v[1] * 100.0),
            _clamp16(v[2] * 100.0),
            0,
            0,
            _clamp16(tm.acceleration[0] / 9.80665 * 1000.0),
            _clamp16(tm.acceleration[1] / 9.80665 * 1000.0),
            _clamp16(tm.acceleration[2] / 9.80665 * 1000.0),
        )

    def _autopilot_version(self, link: Link) -> Any:
        return link.encoder.autopilot_version_encode(
            _CAPABILITIES,
            _FLIGHT_SW_VERSION,
            0,
            0,
            0,
            [0] * 8,
            [0] * 8,
            [0] * 8,
            0,
            0,
            self.sys_id,
        )

    # -- input -------------------------------------------------------------------------------

    def receive(self, link: Link, data: bytes) -> None:
        """Handle one datagram from `link`; never raises for bad input."""
        st = self.stats
        st.rx_datagrams += 1
        st.rx_bytes += len(data)
        p = link.parser
        # A datagram is self-contained: a partial frame must not swallow the next datagram.
        p.buf = bytearray()
        p.buf_index = 0
        p.expected_length = mavlink.HEADER_LEN_V1 + 2
        try:
            msgs = p.parse_buffer(data) or []
        except (mavlink.MAVError, struct.error, ValueError, TypeError, IndexError, UnicodeError):
            st.malformed += 1  # robust parsing should not raise; be safe anyway
            return
        if p.buf_len() > 0:
            st.truncated += 1
        for m in msgs:
            if isinstance(m, mavlink.MAVLink_bad_data):
                st.malformed += 1
                continue
            if isinstance(m, mavlink.MAVLink_unknown):
                st.unknown_message += 1
                continue
            st.rx_messages += 1
            if self.tlog is not None and link.name == "offboard":
                self._log(m.get_msgbuf())
            handler = self._handlers.get(m.get_msgId())
            if handler is None:
                st.ignored += 1
                continue
            try:
                handler(link, m)
            except (ValueError, TypeError, OverflowError, struct.error) as exc:
                # A field value our handlers did not expect: drop the message, keep serving.
                st.rejected["bad_field"] += 1
                log.debug("vehicle %d: dropped %s: %s", self.index, m.get_type(), exc)

    def _for_me(self, target_system: int, target_component: int) -> bool:
        ok = target_system in (0, self.sys_id) and target_component in (0, COMPONENT_ID)
        if not ok:
            self.stats.not_for_us += 1
        return ok

    def _on_heartbeat(self, link: Link, m: Any) -> None:
        if m.type == M.MAV_TYPE_GCS:
            self.fleet.gcs_heartbeat(self.index)

    def _on_command_long(self, link: Link, m: Any) -> None:
        if self._for_me(m.target_system, m.target_component):
            params = (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7)
            self._command(link, m, m.command, params, m.confirmation)

    def _on_command_int(self, link: Link, m: Any) -> None:
        if self._for_me(m.target_system, m.target_component):
            # x, y are latitude/longitude in 1e-7 degrees for the global frames PX4 uses.
            params = (m.param1, m.param2, m.param3, m.param4, m.x * 1e-7, m.y * 1e-7, m.z)
            self._command(link, m, m.command, params, 0)

    def _command(
        self, link: Link, m: Any, command: int, params: tuple[float, ...], confirmation: int
    ) -> None:
        src = (m.get_srcSystem(), m.get_srcComponent())
        key = (src[0], src[1], command)
        packed = struct.pack("<7f", *params)
        t = self.fleet.t
        cached = self._acks.get(key)
        if (
            cached is not None
            and confirmation > 0
            and cached[0] == packed
            and t - cached[2] < _RETRANSMIT_WINDOW_S
        ):
            result, extra = cached[1], None  # a retransmission: same answer, no second execution
        else:
            result, extra = self._execute(link, command, params)
        self._acks[key] = (packed, result, t)
        self._acks.move_to_end(key)
        if len(self._acks) > _ACK_CACHE:
            self._acks.popitem(last=False)
        if result is not MavResult.ACCEPTED:
            self.stats.rejected[f"command_{result.name.lower()}"] += 1
        self._send(
            link, link.encoder.command_ack_encode(command, int(result), 0, 0, src[0], src[1])
        )
        if extra is not None:
            self._send(link, extra)

    def _execute(
        self, link: Link, command: int, params: tuple[float, ...]
    ) -> tuple[MavResult, Any]:
        """Commands the MAVLink layer answers itself; the rest go to the vehicle."""
        p1, p2 = params[0], params[1]
        if command == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id = _msg_id(p1)
            if msg_id is None or msg_id not in DEFAULT_ONBOARD_RATES_HZ or not math.isfinite(p2):
                return MavResult.DENIED, None
            if p2 < 0:
                link.set_rate(msg_id, 0.0, self.fleet.t)
            elif p2 == 0:
                link.set_rate(msg_id, link.default_rates.get(msg_id, 0.0), self.fleet.t)
            else:
                link.set_rate(msg_id, 1e6 / max(p2, 1.0), self.fleet.t)
            return MavResult.ACCEPTED, None
        if command == M.MAV_CMD_GET_MESSAGE_INTERVAL:
            msg_id = _msg_id(p1)
            if msg_id is None:
                return MavResult.DENIED, None
            return MavResult.ACCEPTED, link.encoder.message_interval_encode(
                msg_id, link.interval_us(msg_id)
            )
        if command == M.MAV_CMD_REQUEST_MESSAGE:
            msg_id = _msg_id(p1)
            if msg_id == M.MAVLINK_MSG_ID_MESSAGE_INTERVAL:
                other = _msg_id(p2)
                if other is None:
                    return MavResult.DENIED, None
                return MavResult.ACCEPTED, link.encoder.message_interval_encode(
                    other, link.interval_us(other)
                )
            if msg_id is None or msg_id not in self._encoders:
                return MavResult.DENIED, None
            msg = self._encoders[msg_id](link)
            return (
                (MavResult.ACCEPTED, msg)
                if msg is not None
                else (MavResult.TEMPORARILY_REJECTED, None)
            )
        if command == M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return MavResult.ACCEPTED, self._autopilot_version(link)
        if command == M.MAV_CMD_GET_HOME_POSITION:
            msg = self._home_position(link)
            return (
                (MavResult.ACCEPTED, msg)
                if msg is not None
                else (MavResult.TEMPORARILY_REJECTED, None)
            )
        return self.fleet.command(self.index, command, params).result, None

    def _on_position_target(self, link: Link, m: Any) -> None:
        if not self._for_me(m.target_system, m.target_component):
            return
        values = (m.x, m.y, m.z, m.vx, m.vy, m.vz, m.afx, m.afy, m.afz, m.yaw, m.yaw_rate)
        reason = self.fleet.set_position_target(self.index, m.type_mask, m.coordinate_frame, values)
        if reason is not None:
            self.stats.rejected[f"setpoint_{reason}"] += 1

    def _on_attitude_target(self, link: Link, m: Any) -> None:
        if not self._for_me(m.target_system, m.target_component):
            return
        rates = (m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate)
        thrust_body = getattr(m, "thrust_body", None)
        reason = self.fleet.set_attitude_target(
            self.index, m.type_mask, m.q, rates, m.thrust, thrust_body
        )
        if reason is not None:
            self.stats.rejected[f"setpoint_{reason}"] += 1

    # -- parameters --------------------------------------------------------------------------

    def _param_value(self, link: Link, name: str) -> Any:
        store = self.fleet.params[self.index]
        d = store.definition(name)
        value = store[name]
        if d.kind is ParamType.INT32:
            wire = struct.unpack("<f", struct.pack("<i", int(value)))[0]  # byte-wise, as PX4
        else:
            wire = value
        return link.encoder.param_value_encode(
            name.encode("ascii"), wire, int(d.kind), len(store), store.names.index(name)
        )

    def _on_param_request_list(self, link: Link, m: Any) -> None:
        if self._for_me(m.target_system, m.target_component):
            for name in self.fleet.params[self.index].names:
                self._send(link, self._param_value(link, name))

    def _on_param_request_read(self, link: Link, m: Any) -> None:
        if not self._for_me(m.target_system, m.target_component):
            return
        store = self.fleet.params[self.index]
        if m.param_index >= 0:
            if m.param_index >= len(store):
                self.stats.rejected["param_unknown"] += 1
                return
            name = store.names[m.param_index]
        else:
            name = m.param_id
            if name not in store:
                self.stats.rejected["param_unknown"] += 1
                return  # PX4 does not answer for unknown names
        self._send(link, self._param_value(link, name))

    def _on_param_set(self, link: Link, m: Any) -> None:
        if not self._for_me(m.target_system, m.target_component):
            return
        store = self.fleet.params[self.index]
        name = m.param_id
        if name not in store:
            self.stats.rejected["param_unknown"] += 1
            return
        fmt = _INT_TYPES.get(m.param_type)
        if fmt is not None:
            raw = struct.pack("<f", m.param_value)
            value = float(struct.unpack(fmt, raw[: struct.calcsize(fmt)])[0])
        else:
            value = float(m.param_value)
        reason = store.set(name, value)
        self._send(link, self._param_value(link, name))  # PX4 answers with the value it holds
        if reason is not None:
            self.stats.rejected["param_rejected"] += 1
            self._send_text(link, Severity.WARNING, f"Parameter {name} not set: {reason}")

    # -- the rest ----------------------------------------------------------------------------

    def _on_timesync(self, link: Link, m: Any) -> None:
        if m.tc1 == 0:  # a request: answer with our clock (ns since boot) and echo ts1
            self._send(link, link.encoder.timesync_encode(int(self.fleet.t * 1e9), m.ts1))

    def _on_mission_request_list(self, link: Link, m: Any) -> None:
        if self._for_me(m.target_system, m.target_component):
            src = m.get_srcSystem(), m.get_srcComponent()
            self._send(link, link.encoder.mission_count_encode(src[0], src[1], 0, m.mission_type))

    def _on_mission_count(self, link: Link, m: Any) -> None:
        if self._for_me(m.target_system, m.target_component):
            src = m.get_srcSystem(), m.get_srcComponent()
            ack = link.encoder.mission_ack_encode(
                src[0], src[1], M.MAV_MISSION_UNSUPPORTED, m.mission_type
            )
            self._send(link, ack)

    def _on_mission_clear_all(self, link: Link, m: Any) -> None:
        if self._for_me(m.target_system, m.target_component):
            src = m.get_srcSystem(), m.get_srcComponent()
            ack = link.encoder.mission_ack_encode(
                src[0], src[1], M.MAV_MISSION_ACCEPTED, m.mission_type
            )
            self._send(link, ack)

    def close(self) -> None:
        for link in self.links:
            link.sock.close()
        if self.tlog is not None:
            self.tlog.close()
            self.tlog = None


def _msg_id(value: float) -> int | None:
    """A message id sent as a float command parameter, or None if it cannot be one."""
    if not math.isfinite(value) or value != int(value) or not 0 <= value < (1 << 24):
        return None
    return int(value)


def _clamp16(value: float) -> int:
    return max(-32768, min(32767, round(value)))


def open_tlog(out_dir: Path, index: int) -> IO[bytes]:
    """The .tlog file of vehicle `index` in a run folder (pymavlink's mavlogdump reads it)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    return open(out_dir / f"vehicle{index}.tlog", "wb")  # noqa: SIM115 - closed by the endpoint
