"""Unit tests of companion.frames: scenario <-> vehicle-local NED, NED/ENU, flat-earth geodesy."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from companion import config, frames, so3

PAPER = Path(__file__).resolve().parents[2] / "configs" / "paper.toml"
HOME = frames.GeoOrigin(47.397742, 8.545594, 488.0)  # PX4 SITL's default home (Zurich)

coord = st.floats(-5e3, 5e3, allow_nan=False, allow_infinity=False)
point = st.tuples(coord, coord, coord).map(np.array)


def test_ned_to_enu_swaps_axes_and_flips_down() -> None:
    np.testing.assert_array_equal(frames.ned_to_enu([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])
    np.testing.assert_array_equal(frames.enu_to_ned([2.0, 1.0, -3.0]), [1.0, 2.0, 3.0])


@given(point)
def test_ned_enu_round_trip(p: np.ndarray) -> None:
    np.testing.assert_allclose(frames.enu_to_ned(frames.ned_to_enu(p)), p, atol=1e-12)


def test_ned_to_enu_batches() -> None:
    p = np.random.default_rng(0).normal(size=(4, 5, 3))
    out = frames.ned_to_enu(p)
    assert out.shape == (4, 5, 3)
    np.testing.assert_allclose(out[..., 2], -p[..., 2])


def test_quaternion_ned_frd_to_enu_flu_matches_the_matrix_form() -> None:
    rng = np.random.default_rng(0)
    q = so3.quat_normalize(rng.normal(size=(50, 4)))
    T = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # NED -> ENU
    F = np.diag([1.0, -1.0, -1.0])  # FLU -> FRD (its own inverse)
    expected = T @ so3.quat_to_rot(q) @ F
    np.testing.assert_allclose(
        so3.quat_to_rot(frames.quat_ned_frd_to_enu_flu(q)), expected, atol=1e-12
    )
    back = frames.quat_enu_flu_to_ned_frd(frames.quat_ned_frd_to_enu_flu(q))
    np.testing.assert_allclose(back, so3.quat_normalize(q), atol=1e-12)


def test_level_north_facing_vehicle_faces_enu_y() -> None:
    q_enu = frames.quat_ned_frd_to_enu_flu([1.0, 0.0, 0.0, 0.0])
    R = so3.quat_to_rot(q_enu)
    np.testing.assert_allclose(R @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)  # nose north
    np.testing.assert_allclose(R @ [0.0, 0.0, 1.0], [0.0, 0.0, 1.0], atol=1e-12)  # FLU up is up


@pytest.mark.parametrize(
    ("ned", "enu"),
    [(0.0, math.pi / 2), (math.pi / 2, 0.0), (math.pi, -math.pi / 2), (-math.pi / 2, math.pi)],
)
def test_yaw_conversions(ned: float, enu: float) -> None:
    assert math.cos(frames.yaw_ned_to_enu(ned) - enu) == pytest.approx(1.0)
    assert math.cos(frames.yaw_enu_to_ned(enu) - ned) == pytest.approx(1.0)


def test_one_degree_of_latitude_is_111_km() -> None:
    lla = frames.ned_to_geodetic([frames.EARTH_RADIUS_M * math.pi / 180.0, 0.0, 0.0], HOME)
    assert lla[0] == pytest.approx(HOME.lat_deg + 1.0, abs=1e-12)
    assert lla[1] == pytest.approx(HOME.lon_deg, abs=1e-12)


def test_east_shrinks_with_cos_latitude() -> None:
    east_per_deg = (
        frames.geodetic_to_ned([HOME.lat_deg, HOME.lon_deg + 1e-3, HOME.alt_m], HOME)[1] / 1e-3
    )
    expected = frames.EARTH_RADIUS_M * math.radians(1.0) * math.cos(math.radians(HOME.lat_deg))
    assert east_per_deg == pytest.approx(expected, rel=1e-9)  # lon + 1e-3 - lon cancels digits


def test_down_is_minus_altitude() -> None:
    lla = frames.ned_to_geodetic([0.0, 0.0, -2.0], HOME)
    assert lla[2] == pytest.approx(490.0)


@given(point)
def test_geodetic_round_trip(p: np.ndarray) -> None:
    back = frames.geodetic_to_ned(frames.ned_to_geodetic(p, HOME), HOME)
    np.testing.assert_allclose(back, p, atol=1e-6)  # micrometres over kilometres


def test_geodetic_wraps_the_antimeridian() -> None:
    home = frames.GeoOrigin(0.0, 179.9999, 0.0)
    east = frames.geodetic_to_ned([0.0, -179.9999, 0.0], home)[1]
    assert east == pytest.approx(2e-4 * math.radians(1.0) * frames.EARTH_RADIUS_M, rel=1e-6)


def test_geo_origin_validates() -> None:
    with pytest.raises(ValueError, match="lat_deg"):
        frames.GeoOrigin(91.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="lon_deg"):
        frames.GeoOrigin(0.0, 200.0, 0.0)
    with pytest.raises(ValueError, match="alt_m"):
        frames.GeoOrigin(0.0, 0.0, math.nan)


@pytest.fixture(scope="module")
def cfg() -> config.ScenarioConfig:
    return config.load(PAPER)


def test_local_origins_sit_on_the_ground_below_the_spawn_points(cfg: config.ScenarioConfig) -> None:
    spawn = config.spawn_positions(cfg)
    origins = frames.local_origins(cfg)
    assert origins.shape == (cfg.n_followers + 1, 3)
    np.testing.assert_array_equal(origins[:, :2], spawn[:, :2])
    np.testing.assert_array_equal(origins[:, 2], 0.0)


def test_vehicle_frame_translates_positions(cfg: config.ScenarioConfig) -> None:
    f = frames.vehicle_frame(cfg, 2)
    spawn = config.spawn_positions(cfg)[2]
    # At its spawn point at flight altitude the vehicle is 2 m above its local origin.
    np.testing.assert_allclose(f.to_local(spawn), [0.0, 0.0, -cfg.swarm.altitude_m], atol=1e-12)
    p = np.array([[13.0, 0.0, -2.0], [3.0, -1.0, -2.5]])
    np.testing.assert_allclose(f.to_scenario(f.to_local(p)), p, atol=1e-12)
    np.testing.assert_allclose(f.to_local(p) - f.to_local(p[::-1]), p - p[::-1], atol=1e-12)


def test_vehicle_frames_index_is_the_vehicle_id(cfg: config.ScenarioConfig) -> None:
    fs = frames.vehicle_frames(cfg)
    assert [f.vehicle_id for f in fs] == list(range(cfg.n_followers + 1))
    with pytest.raises(ValueError, match="vehicle id"):
        frames.vehicle_frame(cfg, cfg.n_followers + 1)


def test_vehicle_frame_is_frozen() -> None:
    f = frames.VehicleFrame(1, [1.0, 2.0, 0.0])
    with pytest.raises(ValueError):
        f.origin[0] = 5.0
    with pytest.raises(ValueError, match="shape"):
        frames.VehicleFrame(1, [1.0, 2.0])
    with pytest.raises(ValueError, match="vehicle_id"):
        frames.VehicleFrame(-1, [0.0, 0.0, 0.0])


def test_global_position_consistency(cfg: config.ScenarioConfig) -> None:
    home = frames.GeoOrigin.from_config(cfg.sitl)
    f = frames.vehicle_frame(cfg, 3)
    p_local = np.array([1.5, -0.5, -2.0])
    lla = f.local_to_geodetic(p_local, home)  # what a consistent GLOBAL_POSITION_INT says
    assert frames.position_mismatch_m(p_local, lla, f, home) == pytest.approx(0.0, abs=1e-6)
    # The same fix seen by a vehicle whose origin is elsewhere is off by the origin difference.
    other = frames.vehicle_frame(cfg, 1)
    expected = np.linalg.norm(f.origin - other.origin)
    assert frames.position_mismatch_m(p_local, lla, other, home) == pytest.approx(
        expected, abs=1e-6
    )
