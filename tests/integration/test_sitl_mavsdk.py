"""An unmodified MAVSDK 4.x client (the native C++ library) flies the built-in SITL.

This is the proof that real PX4 clients accept the endpoint: connection discovery
(HEARTBEAT, AUTOPILOT_VERSION), telemetry (GLOBAL_POSITION_INT, HEARTBEAT armed flag,
EXTENDED_SYS_STATE, LOCAL_POSITION_NED), Action.arm / takeoff / land and the Offboard plugin
(SET_POSITION_TARGET_LOCAL_NED stream, DO_SET_MODE with PX4 custom modes).
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from companion.config import load
from companion.frames import GeoOrigin, ned_to_geodetic
from sitl.autopilot import Fleet
from sitl.serve import SitlServer

mavsdk = pytest.importorskip("mavsdk")
from mavsdk import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.plugins.action import Action  # noqa: E402
from mavsdk.plugins.offboard import Offboard, PositionNedYaw  # noqa: E402
from mavsdk.plugins.telemetry import FlightMode, LandedState, Telemetry  # noqa: E402

from sitl.ports import free_udp_port  # noqa: E402

pytestmark = [pytest.mark.integration, pytest.mark.slow]

PAPER = os.path.join(os.path.dirname(__file__), "..", "..", "configs", "paper.toml")
VEHICLE = 1  # use a follower's endpoint: system id 2, on the port for vehicle 1


def wait_for(what: str, fn: Callable[[], Any], timeout: float) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = fn()
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def test_mavsdk_connect_arm_takeoff_offboard_land() -> None:
    cfg = load(PAPER)
    origins = np.array([[0.0, 0.0, 0.0], [1.5, -0.5, 0.0]])
    fleet = Fleet(cfg.sitl, origins)
    ports = [free_udp_port(), free_udp_port()]
    server = SitlServer(cfg, fleet=fleet, remote_ports=ports, bind_ports=[0, 0]).start()
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        assert sdk.add_any_connection(f"udpin://127.0.0.1:{ports[VEHICLE]}") == 0  # SUCCESS
        system = sdk.first_autopilot(10.0)
        assert system is not None
        telemetry, action, offboard = Telemetry(system), Action(system), Offboard(system)

        # Telemetry: a position fix at this vehicle's spawn point, not armed.
        home = GeoOrigin.from_config(cfg.sitl)
        spawn = ned_to_geodetic(origins[VEHICLE], home)
        pos = wait_for(
            "a GPS position",
            lambda: (p := telemetry.position()) and abs(p.latitude_deg) > 1 and p,
            10,
        )
        assert pos.latitude_deg == pytest.approx(spawn[0], abs=1e-6)
        assert pos.longitude_deg == pytest.approx(spawn[1], abs=1e-6)
        assert not telemetry.armed()

        action.arm()
        wait_for("armed", telemetry.armed, 5)
        alt = action.get_takeoff_altitude()
        assert alt == pytest.approx(cfg.sitl.takeoff_alt_m)
        action.takeoff()
        wait_for("in air", lambda: telemetry.landed_state() == LandedState.IN_AIR, 15)
        wait_for(
            "takeoff altitude",
            lambda: (
                abs(telemetry.position_velocity_ned().position.down_m + alt) < 0.2
                and telemetry.flight_mode() == FlightMode.HOLD
            ),
            15,
        )

        # Offboard: MAVSDK streams the setpoint; PX4 wants it flowing for a while before OFFBOARD.
        target = (2.0, 1.0, -3.0)
        offboard.set_position_ned(PositionNedYaw(*target, 0.0))
        time.sleep(1.5)
        offboard.start()
        wait_for("OFFBOARD", lambda: telemetry.flight_mode() == FlightMode.OFFBOARD, 5)

        def reached() -> bool:
            p = telemetry.position_velocity_ned().position
            return math.dist((p.north_m, p.east_m, p.down_m), target) < 0.3

        wait_for("the offboard setpoint", reached, 15)
        offboard.stop()
        wait_for("HOLD after Offboard.stop", lambda: telemetry.flight_mode() == FlightMode.HOLD, 5)

        action.land()
        wait_for("LAND", lambda: telemetry.flight_mode() == FlightMode.LAND, 5)
        wait_for("on the ground", lambda: telemetry.landed_state() == LandedState.ON_GROUND, 15)
        wait_for("auto-disarm", lambda: not telemetry.armed(), 6)

        truth = server.snapshot()
        assert not truth.crashed.any()
        np.testing.assert_allclose(
            truth.position[VEHICLE], origins[VEHICLE] + [target[0], target[1], 0.0], atol=0.3
        )
        # Only the vehicle MAVSDK flew has moved.
        np.testing.assert_allclose(truth.position[0], origins[0], atol=1e-9)
    finally:
        sdk.destroy()
        server.stop()
