"""Frames: the scenario frame, each vehicle's local NED frame, ENU, and geodetic coordinates.

Conventions (DESIGN.md §4, STYLE.md §4): the scenario frame is NED (x north, y east, z down,
gravity +e3, paper eq. 1) with z = 0 on the ground; a 2-D scenario flies at z = -altitude_m.
Bodies are FRD; quaternions are (w, x, y, z) and rotate body to world.

Each autopilot's local frame (MAVLink ``LOCAL_POSITION_NED``) has NED axes and its origin where
the vehicle was switched on: on the ground below its spawn point, as PX4 multi-vehicle SITL does.
So scenario <-> vehicle-local is a pure translation by that origin; velocities, accelerations
and attitudes are the same in both.

``GLOBAL_POSITION_INT`` is tied to one home (lat, lon, alt AMSL) at the scenario origin by a
flat-earth (equirectangular) projection about home, exact enough over a few kilometres and the
same formula for the SITL that produces it and the companion that checks it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion import so3
from companion.arrays import frozen_array

if TYPE_CHECKING:
    from companion.config import ScenarioConfig, SitlConfig

__all__ = [
    "EARTH_RADIUS_M",
    "GeoOrigin",
    "VehicleFrame",
    "enu_to_ned",
    "geodetic_to_ned",
    "local_origins",
    "ned_to_enu",
    "ned_to_geodetic",
    "position_mismatch_m",
    "quat_enu_flu_to_ned_frd",
    "quat_ned_frd_to_enu_flu",
    "vehicle_frame",
    "vehicle_frames",
    "yaw_enu_to_ned",
    "yaw_ned_to_enu",
]

EARTH_RADIUS_M = 6_371_000.0  # mean radius, as PX4's flat-earth map projection uses

# NED <-> ENU swaps x and y and flips z; the matrix is its own inverse.
_NED_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
# Rotation world NED -> world ENU (pi about (1, 1, 0)/sqrt 2) and body FLU -> body FRD (pi about x).
_Q_ENU_FROM_NED = np.array([0.0, math.sqrt(0.5), math.sqrt(0.5), 0.0])
_Q_FRD_FROM_FLU = np.array([0.0, 1.0, 0.0, 0.0])


def _points(x: ArrayLike, name: str) -> NDArray[np.float64]:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim == 0 or a.shape[-1] != 3:
        raise ValueError(f"{name}: expected shape (..., 3), got {a.shape}")
    return a


# --- NED / ENU -------------------------------------------------------------------------------


def ned_to_enu(v: ArrayLike) -> NDArray[np.float64]:
    """(..., 3) NED vectors (north, east, down) as ENU (east, north, up)."""
    return _points(v, "ned_to_enu") @ _NED_ENU.T


def enu_to_ned(v: ArrayLike) -> NDArray[np.float64]:
    """(..., 3) ENU vectors (east, north, up) as NED (north, east, down)."""
    return _points(v, "enu_to_ned") @ _NED_ENU.T


def quat_ned_frd_to_enu_flu(q: ArrayLike) -> NDArray[np.float64]:
    """Attitude body FRD -> world NED (MAVLink) as body FLU -> world ENU (ROS); (..., 4)."""
    q = so3.quat_normalize(q)
    return so3.quat_normalize(so3.quat_mul(so3.quat_mul(_Q_ENU_FROM_NED, q), _Q_FRD_FROM_FLU))


def quat_enu_flu_to_ned_frd(q: ArrayLike) -> NDArray[np.float64]:
    """Attitude body FLU -> world ENU (ROS) as body FRD -> world NED (MAVLink); (..., 4)."""
    q = so3.quat_normalize(q)
    q_ned_from_enu = so3.quat_conj(_Q_ENU_FROM_NED)
    q_flu_from_frd = so3.quat_conj(_Q_FRD_FROM_FLU)
    return so3.quat_normalize(so3.quat_mul(so3.quat_mul(q_ned_from_enu, q), q_flu_from_frd))


def _wrap_pi(a: NDArray[np.float64]) -> NDArray[np.float64]:
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def yaw_ned_to_enu(yaw: ArrayLike) -> NDArray[np.float64]:
    """Heading from north, clockwise (NED yaw, rad) as angle from east, anticlockwise (ENU)."""
    return _wrap_pi(np.pi / 2.0 - np.asarray(yaw, dtype=np.float64))


def yaw_enu_to_ned(yaw: ArrayLike) -> NDArray[np.float64]:
    """ENU yaw (from east, anticlockwise, rad) as NED yaw (from north, clockwise)."""
    return _wrap_pi(np.pi / 2.0 - np.asarray(yaw, dtype=np.float64))


# --- geodetic ---------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class GeoOrigin:
    """Home of the scenario frame: the geodetic point at scenario (0, 0, 0), on the ground."""

    lat_deg: float
    lon_deg: float
    alt_m: float  # AMSL

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lat_deg) and -90.0 < self.lat_deg < 90.0):
            raise ValueError(f"GeoOrigin.lat_deg: expected in (-90, 90), got {self.lat_deg!r}")
        if not (math.isfinite(self.lon_deg) and -180.0 <= self.lon_deg <= 180.0):
            raise ValueError(f"GeoOrigin.lon_deg: expected in [-180, 180], got {self.lon_deg!r}")
        if not math.isfinite(self.alt_m):
            raise ValueError(f"GeoOrigin.alt_m: expected a finite altitude, got {self.alt_m!r}")

    @classmethod
    def from_config(cls, sitl: SitlConfig) -> GeoOrigin:
        """The home of `[sitl]` (`home_lat_deg`, `home_lon_deg`, `home_alt_m`)."""
        return cls(sitl.home_lat_deg, sitl.home_lon_deg, sitl.home_alt_m)


def ned_to_geodetic(p_ned: ArrayLike, home: GeoOrigin) -> NDArray[np.float64]:
    """(..., 3) NED positions relative to home (m) as (lat_deg, lon_deg, alt_m AMSL).

    Flat earth about home: north = R dlat, east = R cos(lat0) dlon, down = -(alt - alt0).
    """
    p = _points(p_ned, "ned_to_geodetic")
    lat0 = math.radians(home.lat_deg)
    lat = home.lat_deg + np.degrees(p[..., 0] / EARTH_RADIUS_M)
    lon = home.lon_deg + np.degrees(p[..., 1] / (EARTH_RADIUS_M * math.cos(lat0)))
    alt = home.alt_m - p[..., 2]
    return np.stack([lat, lon, alt], axis=-1)


def geodetic_to_ned(lla: ArrayLike, home: GeoOrigin) -> NDArray[np.float64]:
    """(..., 3) (lat_deg, lon_deg, alt_m AMSL) as NED relative to home (m); inverse of the above."""
    g = _points(lla, "geodetic_to_ned")
    lat0 = math.radians(home.lat_deg)
    # Longitude differences wrap across the antimeridian.
    dlon = (g[..., 1] - home.lon_deg + 180.0) % 360.0 - 180.0
    north = np.radians(g[..., 0] - home.lat_deg) * EARTH_RADIUS_M
    east = np.radians(dlon) * EARTH_RADIUS_M * math.cos(lat0)
    down = home.alt_m - g[..., 2]
    return np.stack([north, east, down], axis=-1)


# --- scenario frame <-> vehicle-local NED ------------------------------------------------------


@dataclass(frozen=True, slots=True, eq=False)
class VehicleFrame:
    """One vehicle's local NED frame: axes parallel to the scenario's, origin at `origin`."""

    vehicle_id: int  # 0 = leader, 1..N followers
    origin: NDArray[np.float64]  # (3,), scenario frame NED, m: where the autopilot's (0, 0, 0) is

    def __post_init__(self) -> None:
        object.__setattr__(self, "origin", frozen_array(self.origin, (3,)))
        if self.vehicle_id < 0:
            raise ValueError(f"VehicleFrame.vehicle_id: expected >= 0, got {self.vehicle_id}")
        if not np.all(np.isfinite(self.origin)):
            raise ValueError(f"VehicleFrame.origin: expected finite values, got {self.origin}")

    def to_local(self, p_scenario: ArrayLike) -> NDArray[np.float64]:
        """(..., 3) scenario-frame positions as this vehicle's local NED positions."""
        return _points(p_scenario, "to_local") - self.origin

    def to_scenario(self, p_local: ArrayLike) -> NDArray[np.float64]:
        """(..., 3) local NED positions (LOCAL_POSITION_NED) as scenario-frame positions."""
        return _points(p_local, "to_scenario") + self.origin

    def local_to_geodetic(self, p_local: ArrayLike, home: GeoOrigin) -> NDArray[np.float64]:
        """(..., 3) local NED positions as (lat_deg, lon_deg, alt_m AMSL) about the swarm home."""
        return ned_to_geodetic(self.to_scenario(p_local), home)

    def geodetic_to_local(self, lla: ArrayLike, home: GeoOrigin) -> NDArray[np.float64]:
        """(..., 3) (lat_deg, lon_deg, alt_m AMSL) as this vehicle's local NED positions."""
        return self.to_local(geodetic_to_ned(lla, home))


def local_origins(cfg: ScenarioConfig) -> NDArray[np.float64]:
    """(N+1, 3) scenario-frame origins of the vehicles' local frames: spawn (x, y), ground z = 0."""
    from companion.config import spawn_positions  # noqa: PLC0415 - config imports the geometry modules

    origins = np.array(spawn_positions(cfg), dtype=np.float64)
    origins[:, 2] = 0.0  # autopilots zero their local frame where they boot: on the ground
    return origins


def vehicle_frame(cfg: ScenarioConfig, vehicle_id: int) -> VehicleFrame:
    """The local frame of vehicle `vehicle_id` (0 = leader) of a scenario."""
    n = cfg.n_followers
    if not 0 <= vehicle_id <= n:
        raise ValueError(f"vehicle_frame: expected a vehicle id in 0..{n}, got {vehicle_id}")
    return VehicleFrame(vehicle_id, local_origins(cfg)[vehicle_id])


def vehicle_frames(cfg: ScenarioConfig) -> tuple[VehicleFrame, ...]:
    """Every vehicle's local frame, index = vehicle id."""
    return tuple(VehicleFrame(i, o) for i, o in enumerate(local_origins(cfg)))


def position_mismatch_m(
    p_local: ArrayLike, lla: ArrayLike, frame: VehicleFrame, home: GeoOrigin
) -> NDArray[np.float64]:
    """(...,) distance (m) between LOCAL_POSITION_NED and GLOBAL_POSITION_INT of one vehicle.

    Large values mean the autopilot's local origin or home is not where the config says (wrong
    spawn offsets, another home, an EKF origin reset): the companion should refuse to fly.
    """
    return np.linalg.norm(frame.geodetic_to_local(lla, home) - _points(p_local, "p_local"), axis=-1)
