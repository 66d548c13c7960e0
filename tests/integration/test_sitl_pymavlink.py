"""A pymavlink client (MAVLink 2) against the built-in SITL over loopback UDP.

The SITL runs in a background thread (`SitlServer.start`) on free ports; the client listens on
the port the vehicle streams to (``udpin``), as a companion does on 14540 + i with PX4.
"""

from __future__ import annotations

import math
import os
import struct
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from companion.config import load  # noqa: E402
from companion.frames import GeoOrigin, VehicleFrame, position_mismatch_m  # noqa: E402
from sitl.autopilot import Fleet  # noqa: E402
from sitl.ports import free_udp_port
from sitl.serve import SitlServer  # noqa: E402

pytestmark = pytest.mark.integration

PAPER = os.path.join(os.path.dirname(__file__), "..", "..", "configs", "paper.toml")
NAN = math.nan
POS_MASK = 0b100111111000  # position + yaw
VEL_MASK = 0b100111000111  # velocity + yaw
OFFBOARD = 6 << 16
LOITER = (4 << 16) | (3 << 24)
LAND = (4 << 16) | (6 << 24)
ORIGIN = (2.0, -1.0, 0.0)  # the vehicle's local origin in the scenario frame


class Client:
    """A thin pymavlink GCS/companion with waits that always time out."""

    def __init__(self, port: int) -> None:
        mavutil.set_dialect("common")
        self.conn = mavutil.mavlink_connection(
            f"udpin:127.0.0.1:{port}", source_system=245, source_component=190
        )
        self.mav = self.conn.mav

    def wait(
        self,
        type_: str | list[str],
        cond: Callable[[Any], bool] = lambda m: True,
        timeout: float = 5.0,
    ) -> Any:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            m = self.conn.recv_match(type=type_, blocking=True, timeout=0.1)
            if m is not None and cond(m):
                return m
        raise AssertionError(f"no {type_} matching within {timeout} s")

    def command(
        self, command: int, *params: float, confirmation: int = 0, timeout: float = 3.0
    ) -> int:
        full = list(params) + [NAN] * (7 - len(params))
        self.mav.command_long_send(1, 1, command, confirmation, *full)
        ack = self.wait("COMMAND_ACK", lambda m: m.command == command, timeout)
        assert ack.target_system == 245 and ack.target_component == 190
        return int(ack.result)

    def setpoint(self, values: list[float], mask: int = POS_MASK, frame: int = 1) -> None:
        self.mav.set_position_target_local_ned_send(0, 1, 1, frame, mask, *values)

    def stream(
        self,
        seconds: float,
        values: list[float],
        mask: int = POS_MASK,
        hz: float = 20.0,
        until: Callable[[Any], bool] | None = None,
    ) -> Any:
        """Send setpoints at `hz` for `seconds` (wall), returning the first LOCAL_POSITION_NED
        that satisfies `until` (or the last one seen)."""
        end = time.monotonic() + seconds
        last = None
        while time.monotonic() < end:
            self.setpoint(values, mask)
            tick = time.monotonic() + 1.0 / hz
            while time.monotonic() < tick:
                m = self.conn.recv_match(
                    type="LOCAL_POSITION_NED",
                    blocking=True,
                    timeout=max(tick - time.monotonic(), 0.0),
                )
                if m is not None:
                    last = m
                    if until is not None and until(m):
                        return m
        return last

    def close(self) -> None:
        self.conn.close()


def _server(speed: float = 1.0) -> tuple[SitlServer, Client]:
    cfg = load(PAPER)
    fleet = Fleet(cfg.sitl, [ORIGIN])
    port = free_udp_port()
    client = Client(port)
    server = SitlServer(cfg, speed=speed, fleet=fleet, remote_ports=[port], bind_ports=[0]).start()
    return server, client


@pytest.fixture(scope="module")
def sitl() -> Iterator[tuple[SitlServer, Client]]:
    server, client = _server()
    client.wait("HEARTBEAT", timeout=5.0)
    try:
        yield server, client
    finally:
        client.close()
        server.stop()


# --- protocol ------------------------------------------------------------------------------------


def test_heartbeat_identity_and_mode(sitl: tuple[SitlServer, Client]) -> None:
    _, c = sitl
    hb = c.wait("HEARTBEAT")
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
    assert hb.type == mavutil.mavlink.MAV_TYPE_QUADROTOR
    assert hb.autopilot == mavutil.mavlink.MAV_AUTOPILOT_PX4
    assert hb.custom_mode == LOITER and hb.base_mode & 1
    assert hb.get_header().mlen is not None and hb._header.incompat_flags == 0
    assert c.conn.WIRE_PROTOCOL_VERSION == "2.0"
    ext = c.wait("EXTENDED_SYS_STATE")
    assert ext.landed_state == mavutil.mavlink.MAV_LANDED_STATE_ON_GROUND
    status = c.wait(
        "SYS_STATUS",
        lambda m: m.onboard_control_sensors_health & mavutil.mavlink.MAV_SYS_STATUS_PREARM_CHECK,
    )
    assert status.voltage_battery > 14000
    for name in ("ATTITUDE", "ATTITUDE_QUATERNION", "ALTITUDE", "BATTERY_STATUS"):
        c.wait(name)


def test_positions_consistent_with_home(sitl: tuple[SitlServer, Client]) -> None:
    server, c = sitl
    c.command(512, 242)  # REQUEST_MESSAGE HOME_POSITION
    home = c.wait("HOME_POSITION")
    gpi = c.wait("GLOBAL_POSITION_INT")
    lpn = c.wait("LOCAL_POSITION_NED")
    cfg = server.cfg
    geo = GeoOrigin.from_config(cfg.sitl)
    frame = VehicleFrame(0, np.array(ORIGIN))
    lla = [gpi.lat * 1e-7, gpi.lon * 1e-7, gpi.alt * 1e-3]
    assert position_mismatch_m([lpn.x, lpn.y, lpn.z], lla, frame, geo) < 0.05
    # Home is the vehicle's own spawn point on the ground, not the swarm origin.
    home_ned = frame.geodetic_to_local(
        [home.latitude * 1e-7, home.longitude * 1e-7, home.altitude * 1e-3], geo
    )
    np.testing.assert_allclose(home_ned, [0.0, 0.0, 0.0], atol=0.02)
    assert gpi.relative_alt == pytest.approx(-lpn.z * 1000, abs=20)


def test_autopilot_version(sitl: tuple[SitlServer, Client]) -> None:
    _, c = sitl
    assert c.command(520, 1) == 0
    av = c.wait("AUTOPILOT_VERSION")
    caps = mavutil.mavlink
    for bit in (
        caps.MAV_PROTOCOL_CAPABILITY_MAVLINK2,
        caps.MAV_PROTOCOL_CAPABILITY_COMMAND_INT,
        caps.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE,
        caps.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED,
    ):
        assert av.capabilities & bit
    assert c.command(512, 148) == 0  # REQUEST_MESSAGE AUTOPILOT_VERSION
    c.wait("AUTOPILOT_VERSION")
    assert c.command(512, 12345) == mavutil.mavlink.MAV_RESULT_DENIED


def test_parameter_protocol(sitl: tuple[SitlServer, Client]) -> None:
    _, c = sitl
    c.mav.param_request_list_send(1, 1)
    first = c.wait("PARAM_VALUE")
    seen = {first.param_id: first}
    deadline = time.monotonic() + 5
    while len(seen) < first.param_count and time.monotonic() < deadline:
        m = c.wait("PARAM_VALUE")
        seen[m.param_id] = m
    assert len(seen) == first.param_count
    assert {
        "MIS_TAKEOFF_ALT",
        "COM_OF_LOSS_T",
        "MPC_XY_VEL_MAX",
        "MPC_Z_VEL_MAX_UP",
        "COM_FAIL_ACT_T",
    } <= set(seen)
    assert seen["COM_OF_LOSS_T"].param_value == pytest.approx(1.0)
    # INT32 travels byte-wise.
    sys_id = seen["MAV_SYS_ID"]
    assert sys_id.param_type == mavutil.mavlink.MAV_PARAM_TYPE_INT32
    assert struct.unpack("<i", struct.pack("<f", sys_id.param_value))[0] == 1
    c.mav.param_request_read_send(1, 1, b"MPC_XY_VEL_MAX", -1)
    assert c.wait(
        "PARAM_VALUE", lambda m: m.param_id == "MPC_XY_VEL_MAX"
    ).param_value == pytest.approx(12.0)
    index = seen["MIS_TAKEOFF_ALT"].param_index
    c.mav.param_request_read_send(1, 1, b"", index)
    assert c.wait("PARAM_VALUE", lambda m: m.param_index == index).param_id == "MIS_TAKEOFF_ALT"
    c.mav.param_set_send(1, 1, b"MIS_TAKEOFF_ALT", 3.0, mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
    assert c.wait(
        "PARAM_VALUE", lambda m: m.param_id == "MIS_TAKEOFF_ALT"
    ).param_value == pytest.approx(3.0)
    c.mav.param_set_send(1, 1, b"MIS_TAKEOFF_ALT", NAN, mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
    assert c.wait(
        "PARAM_VALUE", lambda m: m.param_id == "MIS_TAKEOFF_ALT"
    ).param_value == pytest.approx(3.0)
    assert "MIS_TAKEOFF_ALT" in c.wait("STATUSTEXT", lambda m: "not set" in m.text).text
    raw = struct.unpack("<f", struct.pack("<i", 5))[0]
    c.mav.param_set_send(1, 1, b"COM_OBL_RC_ACT", raw, mavutil.mavlink.MAV_PARAM_TYPE_INT32)
    back = c.wait("PARAM_VALUE", lambda m: m.param_id == "COM_OBL_RC_ACT")
    assert struct.unpack("<i", struct.pack("<f", back.param_value))[0] == 5
    c.mav.param_set_send(1, 1, b"COM_OBL_RC_ACT", struct.unpack("<f", struct.pack("<i", 4))[0], 6)


def test_timesync_mission_and_intervals(sitl: tuple[SitlServer, Client]) -> None:
    server, c = sitl
    c.mav.timesync_send(0, 123456789)
    ts = c.wait("TIMESYNC", lambda m: m.ts1 == 123456789)
    assert ts.tc1 == pytest.approx(server.fleet.t * 1e9, abs=2e9)
    c.mav.mission_request_list_send(1, 1)
    assert c.wait("MISSION_COUNT").count == 0
    # SET_MESSAGE_INTERVAL: ATTITUDE at 5 Hz, then off, then back to the default.
    assert c.command(511, 30, 200_000) == 0
    assert c.command(510, 30) == 0
    assert c.wait("MESSAGE_INTERVAL", lambda m: m.message_id == 30).interval_us == 200_000
    c.wait("ATTITUDE")
    t0, n = time.monotonic(), 0
    while time.monotonic() - t0 < 2.0:
        if c.conn.recv_match(type="ATTITUDE", blocking=True, timeout=0.1) is not None:
            n += 1
    assert 7 <= n <= 13
    assert c.command(511, 30, -1) == 0
    c.conn.recv_match(type="ATTITUDE", blocking=True, timeout=0.3)  # in flight before the change
    assert c.conn.recv_match(type="ATTITUDE", blocking=True, timeout=0.5) is None
    assert c.command(511, 30, 0) == 0
    c.wait("ATTITUDE", timeout=1.0)
    assert c.command(511, 99999, 1000) == mavutil.mavlink.MAV_RESULT_DENIED


def test_commands_unsupported_int_and_retransmission(sitl: tuple[SitlServer, Client]) -> None:
    server, c = sitl
    assert c.command(31010) == mavutil.mavlink.MAV_RESULT_UNSUPPORTED
    # COMMAND_INT DO_SET_MODE POSCTL (hold with centred sticks), then back to AUTO.LOITER.
    c.mav.command_int_send(1, 1, 0, 176, 0, 0, 1, 3, 0, 0, 0, 0, 0)
    assert c.wait("COMMAND_ACK", lambda m: m.command == 176).result == 0
    c.wait("HEARTBEAT", lambda m: m.custom_mode == 3 << 16)
    assert c.command(176, 1, 4, 3) == 0
    # A retransmitted ARM (confirmation 1) gets the same answer and arms only once.
    n_arm = sum(e.kind == "arm" for e in server.events())
    assert c.command(400, 1) == 0
    assert c.command(400, 1, confirmation=1) == 0
    assert sum(e.kind == "arm" for e in server.events()) == n_arm + 1
    assert c.command(400, 0) == 0
    c.wait("HEARTBEAT", lambda m: not m.base_mode & 128)


def test_streams_due_together_share_a_datagram() -> None:
    """ATTITUDE and ATTITUDE_QUATERNION (both 50 Hz by default) fall due on the same grid of
    simulation time and leave in one datagram, at their rate."""
    import socket

    cfg = load(PAPER)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.2)
    port = sock.getsockname()[1]
    server = SitlServer(
        cfg, fleet=Fleet(cfg.sitl, [ORIGIN]), remote_ports=[port], bind_ports=[0]
    ).start()
    parser = mavutil.mavlink.MAVLink(None)
    datagrams: list[list[str]] = []
    try:
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            try:
                data = sock.recv(65535)
            except TimeoutError:
                continue
            datagrams.append([m.get_type() for m in parser.parse_buffer(data) or []])
    finally:
        server.stop()
        sock.close()
    together = [d for d in datagrams if "ATTITUDE" in d and "ATTITUDE_QUATERNION" in d]
    attitude = sum(d.count("ATTITUDE") for d in datagrams)
    assert 35 <= attitude <= 60  # 50 Hz for a second (the first few ms go to start-up)
    assert len(together) >= 0.9 * attitude
    assert all(d.count("ATTITUDE") <= 1 for d in datagrams)  # one sample per datagram


def test_malformed_input_is_counted(sitl: tuple[SitlServer, Client]) -> None:
    server, c = sitl
    stats = server.endpoints[0].stats
    before = stats.malformed
    good = c.mav.heartbeat_encode(6, 8, 0, 0, 0).pack(c.mav)
    bad_crc = good[:-1] + bytes([good[-1] ^ 0xFF])
    c.conn.write(bad_crc)
    c.conn.write(b"\x00\x01garbage\xfe\xfd")
    c.wait("HEARTBEAT")
    time.sleep(0.1)
    assert stats.malformed >= before + 2
    c.wait("HEARTBEAT")  # still serving


# --- a whole flight ------------------------------------------------------------------------------


@pytest.mark.slow
def test_flight_arm_takeoff_offboard_loss_land_disarm() -> None:
    server, c = _server(speed=2.0)
    try:
        c.wait("HEARTBEAT")
        c.wait(
            "SYS_STATUS",
            lambda m: (
                m.onboard_control_sensors_health & mavutil.mavlink.MAV_SYS_STATUS_PREARM_CHECK
            ),
        )
        c.mav.param_set_send(1, 1, b"COM_FAIL_ACT_T", 1.0, mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
        c.wait("PARAM_VALUE", lambda m: m.param_id == "COM_FAIL_ACT_T")
        alt = server.fleet.params[0]["MIS_TAKEOFF_ALT"]

        assert c.command(400, 1) == 0
        c.wait("HEARTBEAT", lambda m: m.base_mode & 128)
        assert c.command(22) == 0  # NaN altitude -> MIS_TAKEOFF_ALT
        c.wait(
            "EXTENDED_SYS_STATE",
            lambda m: m.landed_state == mavutil.mavlink.MAV_LANDED_STATE_TAKEOFF,
        )
        c.wait("HEARTBEAT", lambda m: m.custom_mode == LOITER, timeout=10)
        c.wait("LOCAL_POSITION_NED", lambda m: abs(m.z + alt) < 0.15, timeout=10)

        # OFFBOARD needs a stream first.
        assert c.command(176, 1, 6, 0) == mavutil.mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        assert "Offboard" in c.wait("STATUSTEXT", lambda m: "Offboard" in m.text).text
        lpn = c.wait("LOCAL_POSITION_NED")
        hover = [lpn.x, lpn.y, -alt, 0, 0, 0, 0, 0, 0, 0, 0]
        c.stream(0.8, hover)  # 1.6 s of sim time at speed 2
        assert c.command(176, 1, 6, 0) == 0
        c.wait("HEARTBEAT", lambda m: m.custom_mode == OFFBOARD)

        # Position setpoint reached within 0.3 m.
        target = [2.0, 1.0, -3.0]
        m = c.stream(
            6.0,
            [*target, 0, 0, 0, 0, 0, 0, 0, 0],
            until=lambda m: math.dist((m.x, m.y, m.z), target) < 0.3,
        )
        assert math.dist((m.x, m.y, m.z), target) < 0.3
        # Velocity setpoint tracked.
        m = c.stream(2.5, [NAN, NAN, NAN, 0.0, 1.0, 0.0, NAN, NAN, NAN, 0.0, NAN], VEL_MASK)
        assert m.vy == pytest.approx(1.0, abs=0.1) and abs(m.vx) < 0.1 and abs(m.vz) < 0.1

        # Stream stops: hold within COM_OF_LOSS_T + 2 physics steps, then land.
        c.wait("HEARTBEAT", lambda m: m.custom_mode == LOITER, timeout=3)
        t_last = server.call(lambda f: f.commanders[0].sp_last_t)
        hold = [e for e in server.events() if e.kind == "failsafe_hold"]
        assert len(hold) == 1
        loss_t = server.fleet.params[0]["COM_OF_LOSS_T"]
        assert loss_t <= hold[0].t - t_last <= loss_t + 2 * server.fleet.dt + 1e-9
        c.wait("HEARTBEAT", lambda m: m.custom_mode == LAND, timeout=3)
        c.wait(
            "EXTENDED_SYS_STATE",
            lambda m: m.landed_state == mavutil.mavlink.MAV_LANDED_STATE_ON_GROUND,
            timeout=10,
        )
        # Disarm on the ground (PX4 would also auto-disarm after COM_DISARM_LAND).
        assert c.command(400, 0) == 0
        c.wait("HEARTBEAT", lambda m: not m.base_mode & 128)
        assert not server.snapshot().crashed[0]
    finally:
        c.close()
        server.stop()


def test_gcs_link_and_ground_truth_stream() -> None:
    """The optional GCS stream goes to its own port; HIL_STATE_QUATERNION carries ground truth."""
    from companion.config import with_overrides

    gcs_port, port = free_udp_port(), free_udp_port()
    cfg = with_overrides(
        load(PAPER), sitl={"gcs_port": gcs_port, "gcs_bind_base_port": 0, "hil_state_rate_hz": 10.0}
    )
    gcs, client = Client(gcs_port), Client(port)
    server = SitlServer(
        cfg, fleet=Fleet(cfg.sitl, [ORIGIN]), gcs=True, remote_ports=[port], bind_ports=[0]
    ).start()
    try:
        assert gcs.wait("HEARTBEAT").get_srcSystem() == 1
        gcs.wait("GLOBAL_POSITION_INT", timeout=3)
        # Commands work on the GCS link too, answered on that link.
        assert gcs.command(512, 148) == 0
        gcs.wait("AUTOPILOT_VERSION")
        hil = client.wait("HIL_STATE_QUATERNION", timeout=3)
        assert hil.attitude_quaternion[0] == pytest.approx(1.0)
        assert client.conn.recv_match(type="AUTOPILOT_VERSION", blocking=True, timeout=0.3) is None
    finally:
        gcs.close()
        client.close()
        server.stop()
