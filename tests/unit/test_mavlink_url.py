"""Unit tests of the MAVLink conventions the vehicle link relies on (pure, no sockets):
connection URLs (companion.mavlink_url), PX4/ArduPilot mode codecs and the
SET_POSITION_TARGET_LOCAL_NED type_mask (companion.vehicle_link)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from companion.errors import ConfigError
from companion.mavlink_url import MavlinkUrl, default_vehicle_url, parse_mavlink_url
from companion.vehicle_link import (
    Autopilot,
    LandedState,
    MavResult,
    VehicleTelemetry,
    ardupilot_mode_number,
    flight_mode_name,
    is_vehicle_heartbeat,
    open_link,
    position_target_type_mask,
    px4_custom_mode,
    px4_custom_mode_value,
    px4_mode_name,
)

# --- URLs ---------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "kind", "host", "port"),
    [
        ("udpin://:14540", "udpin", "", 14540),
        ("udpin://0.0.0.0:14541", "udpin", "0.0.0.0", 14541),
        ("udpin://127.0.0.1:14542", "udpin", "127.0.0.1", 14542),
        ("udp://:14540", "udpin", "", 14540),  # MAVSDK's deprecated form
        ("udpout://192.168.1.10:14550", "udpout", "192.168.1.10", 14550),
        ("tcpout://localhost:5760", "tcpout", "localhost", 5760),
        ("tcp://127.0.0.1:5760", "tcpout", "127.0.0.1", 5760),
        ("tcpin://:5761", "tcpin", "", 5761),
        ("udpin:0.0.0.0:14540", "udpin", "0.0.0.0", 14540),
        ("udp:127.0.0.1:14540", "udpin", "127.0.0.1", 14540),
        ("udpout:10.0.0.2:14555", "udpout", "10.0.0.2", 14555),
        ("tcp:sitl.local:5760", "tcpout", "sitl.local", 5760),
        ("tcpin:0.0.0.0:5762", "tcpin", "0.0.0.0", 5762),
        ("  UDPIN://:14540 ", "udpin", "", 14540),
    ],
)
def test_network_urls(text: str, kind: str, host: str, port: int) -> None:
    url = parse_mavlink_url(text)
    assert (url.kind, url.host, url.port) == (kind, host, port)
    assert not url.is_serial
    assert str(url) == text  # messages quote what the user wrote


@pytest.mark.parametrize(
    ("text", "device", "baud"),
    [
        ("serial:///dev/ttyACM0", "/dev/ttyACM0", 57600),
        ("serial:///dev/ttyUSB0:921600", "/dev/ttyUSB0", 921600),
        (
            "serial:///dev/serial/by-id/usb-Holybro_Pixhawk6C-if00:115200",
            "/dev/serial/by-id/usb-Holybro_Pixhawk6C-if00",
            115200,
        ),
        ("serial://COM3:57600", "COM3", 57600),
        ("/dev/ttyACM0", "/dev/ttyACM0", 57600),
        ("/dev/ttyAMA0,921600", "/dev/ttyAMA0", 921600),
        ("COM3", "COM3", 57600),
        ("com12,115200", "com12", 115200),
    ],
)
def test_serial_urls(text: str, device: str, baud: int) -> None:
    url = parse_mavlink_url(text)
    assert url.is_serial
    assert (url.device, url.baud) == (device, baud)


@pytest.mark.parametrize(
    ("text", "mavsdk", "pymavlink"),
    [
        ("udpin://:14540", "udpin://0.0.0.0:14540", ("udpin:0.0.0.0:14540", 0)),
        ("udpin:127.0.0.1:14541", "udpin://127.0.0.1:14541", ("udpin:127.0.0.1:14541", 0)),
        ("udpout://10.0.0.1:14550", "udpout://10.0.0.1:14550", ("udpout:10.0.0.1:14550", 0)),
        ("tcp:127.0.0.1:5760", "tcpout://127.0.0.1:5760", ("tcp:127.0.0.1:5760", 0)),
        ("tcpin://:5760", "tcpin://0.0.0.0:5760", ("tcpin:0.0.0.0:5760", 0)),
        ("/dev/ttyACM0,115200", "serial:///dev/ttyACM0:115200", ("/dev/ttyACM0", 115200)),
        ("serial://COM3:57600", "serial://COM3:57600", ("COM3", 57600)),
    ],
)
def test_conversions_to_each_backend(text: str, mavsdk: str, pymavlink: tuple[str, int]) -> None:
    url = parse_mavlink_url(text)
    assert url.mavsdk() == mavsdk
    assert url.pymavlink() == pymavlink
    # What we hand MAVSDK parses back to the same endpoint.
    again = parse_mavlink_url(url.mavsdk())
    assert (again.kind, again.port, again.device, again.baud) == (
        url.kind,
        url.port,
        url.device,
        url.baud,
    )


@pytest.mark.parametrize(
    ("text", "why"),
    [
        ("", "empty"),
        ("udpin://", "missing ':port'"),
        ("udpin://:0", "outside 1..65535"),
        ("udpin://:70000", "outside 1..65535"),
        ("udpin://:port", "not a number"),
        ("udpout://:14550", "needs the peer's host"),
        ("tcpout://:5760", "needs the peer's host"),
        ("http://example.com:80", "unknown scheme 'http'"),
        ("udpin://[::1]:14540", "IPv6"),
        ("udpin://bad_host!:14540", "not an IPv4 address or host name"),
        ("serial://ttyUSB0:57600", "neither /dev/... nor COMn"),
        ("serial:///dev/:57600", "neither /dev/... nor COMn"),
        ("127.0.0.1:14540", "ambiguous"),
        ("bogus:1:2", "unknown prefix 'bogus'"),
        ("ttyUSB0", "not a URL"),
    ],
)
def test_bad_urls_are_one_clear_config_error(text: str, why: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_mavlink_url(text)
    message = str(info.value)
    assert "\n" not in message
    assert why in message
    assert repr(text) in message
    assert "udpin://" in message  # shows the accepted forms


@given(st.integers(1, 65535))
def test_every_port_round_trips(port: int) -> None:
    for text in (f"udpin://:{port}", f"udpin:0.0.0.0:{port}"):
        url = parse_mavlink_url(text)
        assert url.port == port
        assert parse_mavlink_url(url.mavsdk()).port == port
        assert parse_mavlink_url(url.pymavlink()[0]).port == port


def test_default_vehicle_url_follows_px4_multi_vehicle_ports() -> None:
    assert default_vehicle_url(14540, 0) == "udpin://0.0.0.0:14540"
    assert default_vehicle_url(14540, 3) == "udpin://0.0.0.0:14543"
    assert parse_mavlink_url(default_vehicle_url(20000, 24)).port == 20024
    with pytest.raises(ConfigError, match="not a port"):
        default_vehicle_url(65535, 1)
    with pytest.raises(ConfigError, match="vehicle id"):
        default_vehicle_url(14540, -1)


def test_open_link_rejects_unknown_backends_and_urls() -> None:
    with pytest.raises(ConfigError, match="backend"):
        open_link("grpc", "udpin://:14540")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="bad MAVLink URL"):
        open_link("pymavlink", "udpin://:99999")
    with pytest.raises(ConfigError, match="tlog"):
        open_link("mavsdk", "udpin://:14540", tlog_path="x.tlog")


def test_mavlink_url_is_a_value() -> None:
    assert parse_mavlink_url("udp://:14540") == MavlinkUrl("udpin", port=14540, text="udp://:14540")


# --- flight modes -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "custom_mode"),
    [
        ("OFFBOARD", 393216),  # 6 << 16
        ("AUTO.LOITER", 50593792),  # 4 << 16 | 3 << 24
        ("AUTO.TAKEOFF", (4 << 16) | (2 << 24)),
        ("AUTO.LAND", (4 << 16) | (6 << 24)),
        ("POSCTL", 3 << 16),
        ("MANUAL", 1 << 16),
    ],
)
def test_px4_custom_mode_encoding(name: str, custom_mode: int) -> None:
    assert px4_custom_mode_value(name) == custom_mode
    assert px4_mode_name(custom_mode) == name
    assert px4_custom_mode(name.lower()) == ((custom_mode >> 16) & 0xFF, custom_mode >> 24)


def test_px4_unknown_modes() -> None:
    assert px4_mode_name((4 << 16) | (99 << 24)) == "PX4(4.99)"
    with pytest.raises(ValueError, match="unknown PX4 mode"):
        px4_custom_mode("GUIDED")


def test_ardupilot_modes() -> None:
    assert ardupilot_mode_number("GUIDED") == 4
    assert ardupilot_mode_number("land") == 9
    with pytest.raises(ValueError, match="unknown ArduCopter mode"):
        ardupilot_mode_number("OFFBOARD")


def test_flight_mode_name_by_autopilot() -> None:
    assert flight_mode_name(Autopilot.PX4, 1 | 128, 393216) == "OFFBOARD"
    assert flight_mode_name(Autopilot.ARDUPILOT, 1 | 128, 4) == "GUIDED"
    assert flight_mode_name(Autopilot.ARDUPILOT, 1, 99) == "ARDUPILOT(99)"
    assert flight_mode_name(Autopilot.PX4, 0, 393216) == "BASE(0)"  # custom mode not enabled
    assert Autopilot.from_heartbeat(12) is Autopilot.PX4
    assert Autopilot.from_heartbeat(3) is Autopilot.ARDUPILOT
    assert Autopilot.from_heartbeat(0) is Autopilot.OTHER


def test_vehicle_heartbeats_exclude_ground_stations_and_companions() -> None:
    assert is_vehicle_heartbeat(2, 12)  # quadrotor, PX4
    assert not is_vehicle_heartbeat(6, 8)  # GCS
    assert not is_vehicle_heartbeat(18, 12)  # onboard controller
    assert not is_vehicle_heartbeat(2, 8)  # autopilot INVALID


def test_mav_result_names() -> None:
    assert MavResult.name_of(2) == "MAV_RESULT_DENIED"
    assert MavResult.name_of(42) == "MAV_RESULT 42"


# --- type_mask ------------------------------------------------------------------------------------

POS, VEL, ACC, YAW, YAW_RATE = 0b111, 0b111 << 3, 0b111 << 6, 1 << 10, 1 << 11


@pytest.mark.parametrize(
    ("given", "mask"),
    [
        ((True, False, False, True, False), VEL | ACC | YAW_RATE),  # 0x9F8 = 2552
        ((False, True, False, False, False), POS | ACC | YAW | YAW_RATE),  # 0xDC7 = 3527
        ((True, True, False, True, False), ACC | YAW_RATE),
        ((True, True, True, True, False), YAW_RATE),
        ((False, True, True, False, True), POS | YAW),
        ((False, False, True, False, False), POS | VEL | YAW | YAW_RATE),
    ],
)
def test_type_mask_ignores_what_is_not_given(given: tuple[bool, ...], mask: int) -> None:
    for autopilot in (Autopilot.PX4, Autopilot.ARDUPILOT):
        assert position_target_type_mask(*given, autopilot) == mask
    assert position_target_type_mask(True, False, False, True, False, Autopilot.PX4) == 2552
    assert position_target_type_mask(False, True, False, False, False, Autopilot.PX4) == 3527


def test_type_mask_refusals() -> None:
    with pytest.raises(ValueError, match="at least one"):
        position_target_type_mask(False, False, False, True, False, Autopilot.PX4)
    with pytest.raises(ValueError, match="not both"):
        position_target_type_mask(True, False, False, True, True, Autopilot.PX4)
    # PX4 takes position + acceleration; ArduCopter GUIDED does not.
    assert (
        position_target_type_mask(True, False, True, False, False, Autopilot.PX4)
        == VEL | YAW | YAW_RATE
    )
    with pytest.raises(ValueError, match="ArduPilot"):
        position_target_type_mask(True, False, True, False, False, Autopilot.ARDUPILOT)


# --- telemetry snapshot ---------------------------------------------------------------------------


def test_empty_telemetry_says_nothing_is_known() -> None:
    t = VehicleTelemetry.empty(5.0)
    assert not t.has_position
    assert t.heartbeat_age_s == float("inf")
    assert t.landed_state is LandedState.UNDEFINED
    assert np.isnan(t.yaw)
    with pytest.raises(ValueError):
        t.position_ned[0] = 1.0  # frozen


def test_telemetry_yaw_from_quaternion() -> None:
    half = np.pi / 8  # yaw = pi/4
    t = VehicleTelemetry.empty()
    q = (np.cos(half), 0.0, 0.0, np.sin(half))
    snapshot = VehicleTelemetry(**{**{f: getattr(t, f) for f in t.__slots__}, "attitude": q})
    assert snapshot.yaw == pytest.approx(np.pi / 4)
