"""Unit and closed-loop tests of sitl.autopilot: setpoint rules, control laws, commander, fleet."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from companion.config import load, with_overrides
from companion.obstacles import Circle
from companion.so3 import euler_to_quat, quat_to_rot
from sitl.autopilot import (
    Fleet,
    Gains,
    ParamStore,
    PositionSetpoint,
    attitude_rate_control,
    attitude_target,
    bodyz_to_quat,
    mix,
    position_control,
    position_target,
)
from sitl.dynamics import GRAVITY, QuadrotorParams
from sitl.px4_modes import FlightMode, LandedState, MavResult, param_table
from sitl.world import World

PAPER = Path(__file__).resolve().parents[2] / "configs" / "paper.toml"
NAN = math.nan
POS_ONLY = 0b100111111000  # x y z and yaw used; velocity, acceleration, yaw rate ignored
VEL_ONLY = 0b100111000111  # vx vy vz and yaw used
ARM = (1.0, 0, 0, 0, 0, 0, 0)
DISARM = (0.0, 0, 0, 0, 0, 0, 0)


def make_fleet(
    n: int = 1, world: World | None = None, physics_hz: float = 500.0, **sitl: object
) -> Fleet:
    """A fleet in a line 3 m apart, position valid at once, no spool-up delay.

    500 Hz physics keeps these closed-loop tests fast; the control loops run at their
    defaults (250 Hz / 100 Hz) either way.
    """
    cfg = with_overrides(
        load(PAPER), sitl={"position_valid_after_s": 0.0, "physics_rate_hz": physics_hz, **sitl}
    )
    origins = np.column_stack([3.0 * np.arange(n), np.zeros(n), np.zeros(n)])
    fleet = Fleet(cfg.sitl, origins, world=world, rng=np.random.default_rng(0))
    for store in fleet.params:
        assert store.set("COM_SPOOLUP_TIME", 0.0) is None
    return fleet


def cmd(fleet: Fleet, command: int, *params: float, i: int = 0) -> MavResult:
    full = tuple(params) + (NAN,) * (7 - len(params))
    return fleet.command(i, command, full).result


def take_off(fleet: Fleet, i: int = 0) -> None:
    assert cmd(fleet, 400, 1.0, i=i) is MavResult.ACCEPTED
    assert cmd(fleet, 22, i=i) is MavResult.ACCEPTED
    for _ in range(100):
        fleet.run_for(0.1)
        c = fleet.commanders[i]
        if (
            c.mode is FlightMode.AUTO_LOITER
            and abs(fleet.state.position[i, 2] + fleet.params[i]["MIS_TAKEOFF_ALT"]) < 0.1
        ):
            return
    raise AssertionError("takeoff did not complete")


def stream(
    fleet: Fleet,
    seconds: float,
    values: list[float],
    mask: int = POS_ONLY,
    hz: float = 20.0,
    i: int = 0,
) -> None:
    for _ in range(round(seconds * hz)):
        assert fleet.set_position_target(i, mask, 1, values) is None
        fleet.run_for(1.0 / hz)


def go_offboard(fleet: Fleet, values: list[float], mask: int = POS_ONLY, i: int = 0) -> None:
    stream(fleet, 1.2, values, mask, i=i)
    assert cmd(fleet, 176, 1.0, 6.0, 0.0, i=i) is MavResult.ACCEPTED
    assert fleet.commanders[i].mode is FlightMode.OFFBOARD


def hover_values(fleet: Fleet, i: int = 0) -> list[float]:
    p = fleet.state.position[i]
    return [float(p[0]), float(p[1]), float(p[2])] + [0.0] * 6 + [0.0, 0.0]


# --- PX4 conventions -----------------------------------------------------------------------------


def test_px4_custom_mode_encoding() -> None:
    assert FlightMode.OFFBOARD.custom_mode == 393216
    assert FlightMode.AUTO_LOITER.custom_mode == 50593792
    assert FlightMode.POSCTL.custom_mode == 3 << 16
    assert FlightMode.AUTO_LAND.custom_mode == (4 << 16) | (6 << 24)
    for mode in FlightMode:
        assert FlightMode.from_custom_mode(mode.custom_mode) is mode
    assert FlightMode.from_custom(4, 0) is FlightMode.AUTO_MISSION  # PX4: AUTO without sub mode
    assert FlightMode.from_custom(42, 0) is None
    assert FlightMode.OFFBOARD.base_mode(armed=True) == 1 | 4 | 8 | 16 | 128
    assert FlightMode.AUTO_LOITER.label == "AUTO.LOITER"


def test_params_validate_range_type_and_read_only() -> None:
    store = ParamStore(param_table(load(PAPER).sitl, 0.57, 3))
    assert store["MAV_SYS_ID"] == 3
    assert store.set("COM_OF_LOSS_T", 2.0) is None and store["COM_OF_LOSS_T"] == 2.0
    assert store.set("COM_OF_LOSS_T", -1.0) is not None
    assert store.set("COM_OF_LOSS_T", NAN) == "not a finite number"
    assert store.set("COM_OBL_RC_ACT", 2.5) == "not an integer"
    assert store.set("MAV_SYS_ID", 7) == "read-only"
    assert store.set("NO_SUCH_PARAM", 1.0) == "unknown parameter"
    for name in (
        "MIS_TAKEOFF_ALT",
        "COM_OF_LOSS_T",
        "MPC_XY_VEL_MAX",
        "MPC_Z_VEL_MAX_UP",
        "COM_FAIL_ACT_T",
    ):
        assert name in store


# --- setpoint validation -------------------------------------------------------------------------

_V = [1.0, 2.0, -3.0, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.3, 0.0]


@pytest.mark.parametrize(
    ("mask", "frame", "values", "reason"),
    [
        (POS_ONLY, 1, [NAN] + _V[1:], "non_finite"),
        (POS_ONLY, 1, [math.inf] + _V[1:], "non_finite"),
        (POS_ONLY, 1, [1e9] + _V[1:], "out_of_range"),
        (VEL_ONLY, 1, _V[:3] + [1e4] + _V[4:], "out_of_range"),
        (POS_ONLY, 6, _V, "unsupported_frame"),
        (POS_ONLY | 512, 1, _V, "force_unsupported"),
        (POS_ONLY | 1, 1, _V, "unsupported_type_mask"),  # x ignored, y used
        (0b110111111100, 1, _V, "unsupported_type_mask"),  # z has no setpoint at all
        (0b110111111111, 1, _V, "unsupported_type_mask"),
    ],
)
def test_position_target_rejections(
    mask: int, frame: int, values: list[float], reason: str
) -> None:
    assert position_target(mask, frame, values, np.zeros(3), 0.0) == reason


def test_position_target_ignored_fields_may_be_nan() -> None:
    values = [1.0, 2.0, -3.0] + [NAN] * 6 + [0.3, NAN]
    sp = position_target(POS_ONLY, 1, values, np.zeros(3), 0.0)
    assert isinstance(sp, PositionSetpoint)
    np.testing.assert_array_equal(sp.position, [1.0, 2.0, -3.0])
    assert np.isnan(sp.velocity).all() and np.isnan(sp.acceleration).all()
    assert sp.yaw == 0.3 and math.isnan(sp.yaw_rate)


def test_position_target_frames() -> None:
    here = np.array([5.0, 5.0, -2.0])
    vel = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    sp = position_target(VEL_ONLY, 8, vel, here, math.pi / 2)  # BODY_NED, heading east
    assert isinstance(sp, PositionSetpoint)
    np.testing.assert_allclose(sp.velocity, [0.0, 1.0, 0.0], atol=1e-15)
    off = [1.0, 0.0, 0.0] + [0.0] * 8
    sp = position_target(POS_ONLY, 7, off, here, math.pi / 2)  # LOCAL_OFFSET_NED
    assert isinstance(sp, PositionSetpoint)
    np.testing.assert_allclose(sp.position, [6.0, 5.0, -2.0])
    sp = position_target(POS_ONLY, 9, off, here, math.pi / 2)  # BODY_OFFSET_NED
    assert isinstance(sp, PositionSetpoint)
    np.testing.assert_allclose(sp.position, [5.0, 6.0, -2.0], atol=1e-12)


def test_attitude_target_rules() -> None:
    q = euler_to_quat(0.1, 0.0, 0.0)
    ok = attitude_target(0b111, 2 * q, [NAN] * 3, 0.5)  # rates ignored; |q| = 2 is rejected
    assert ok == "bad_quaternion"
    sp = attitude_target(0b111, 1.1 * q, [NAN] * 3, 0.5)
    assert not isinstance(sp, str) and sp.quaternion is not None
    np.testing.assert_allclose(sp.quaternion, q)
    assert attitude_target(0b111, [NAN, 0, 0, 0], [0, 0, 0], 0.5) == "non_finite"
    assert attitude_target(0b111, q, [0, 0, 0], 1.5) == "out_of_range"
    assert attitude_target(0b111, q, [0, 0, 0], NAN) == "non_finite"
    assert attitude_target(0b111 | 64, q, [0, 0, 0], 0.5) == "unsupported_type_mask"
    assert attitude_target(128 | 0b100, q, [0.1, 0.2, 0.0], 0.5) == "unsupported_type_mask"
    rates = attitude_target(128, [NAN] * 4, [0.1, 0.2, 0.3], 0.4)
    assert not isinstance(rates, str) and rates.quaternion is None
    np.testing.assert_allclose(rates.rates, [0.1, 0.2, 0.3])
    body = attitude_target(0b111 | 32, q, [NAN] * 3, 0.0, thrust_body=[0.0, 0.0, -0.6])
    assert not isinstance(body, str) and body.thrust == pytest.approx(0.6)
    assert (
        attitude_target(0b111 | 32, q, [NAN] * 3, 0.0, thrust_body=[0.2, 0.0, -0.6])
        == "unsupported_type_mask"
    )


# --- control laws --------------------------------------------------------------------------------


def _gains(n: int = 1) -> Gains:
    return Gains.from_params([ParamStore(param_table(load(PAPER).sitl, 0.57, 1)) for _ in range(n)])


def test_bodyz_to_quat_matches_px4_construction() -> None:
    rng = np.random.default_rng(0)
    bz = rng.normal(size=(50, 3))
    bz[:, 2] = np.abs(bz[:, 2]) + 0.2
    bz /= np.linalg.norm(bz, axis=1, keepdims=True)
    yaw = rng.uniform(-math.pi, math.pi, 50)
    R = quat_to_rot(bodyz_to_quat(bz, yaw))
    for k in range(50):
        y_c = np.array([-math.sin(yaw[k]), math.cos(yaw[k]), 0.0])
        bx = np.cross(y_c, bz[k])
        bx /= np.linalg.norm(bx)
        R_px4 = np.column_stack([bx, np.cross(bz[k], bx), bz[k]])
        np.testing.assert_allclose(R[k], R_px4, atol=1e-12)


def test_mix_reproduces_unsaturated_wrench() -> None:
    p = QuadrotorParams()
    thrust = np.array([0.5, 0.6])
    torque = np.array([[0.1, -0.2, 0.01], [-0.3, 0.1, -0.02]])
    u = mix(thrust, torque, p)
    wrench = (u * p.max_motor_thrust_n) @ p.allocation.T
    np.testing.assert_allclose(wrench[:, 0], thrust * p.max_thrust_n, rtol=1e-12)
    np.testing.assert_allclose(wrench[:, 1:], torque, atol=1e-12)


def test_mix_saturation_keeps_roll_pitch_first() -> None:
    p = QuadrotorParams()
    # Full throttle plus roll and yaw: thrust gives way, roll is kept, yaw is cut.
    u = mix(np.array([1.0]), np.array([[0.5, 0.0, 0.3]]), p)
    assert u.min() >= 0.0 and u.max() <= 1.0
    wrench = (u * p.max_motor_thrust_n) @ p.allocation.T
    assert wrench[0, 1] == pytest.approx(0.5, rel=1e-9)
    assert wrench[0, 0] < p.max_thrust_n
    assert 0.0 <= wrench[0, 3] < 0.3


def test_position_control_hover_and_limits() -> None:
    g = _gains(3)
    p = np.array([[0.0, 0.0, -2.0], [0.0, 0.0, -2.0], [0.0, 0.0, -2.0]])
    sp = np.array([[0.0, 0.0, -2.0], [100.0, 0.0, -2.0], [0.0, 0.0, -50.0]])
    nan3 = np.full((3, 3), NAN)
    body_z, thrust, _, acc = position_control(
        p,
        np.zeros((3, 3)),
        sp,
        nan3,
        nan3,
        np.full(3, 2.0),
        np.full(3, 1.0),
        np.full(3, 1.0),
        g,
        np.zeros((3, 3)),
        0.01,
    )
    np.testing.assert_allclose(body_z[0], [0, 0, 1], atol=1e-15)
    assert thrust[0] == pytest.approx(0.57)
    # Far away: the commanded velocity is limited to 2 m/s, i.e. a = kv * 2 horizontally.
    assert acc[1, 0] == pytest.approx(min(g.kv[1, 0] * 2.0, g.acc_xy_max[1]))
    assert body_z[1, 0] < 0  # thrust (along -body z) tilts north
    # Climb: limited to vz_up = 1 m/s, so a_z = -kv_z * 1.
    assert acc[2, 2] == pytest.approx(-min(g.kv[2, 2] * 1.0, g.acc_up_max[2]))
    assert thrust[2] > 0.57


def test_position_control_tilt_limit() -> None:
    g = _gains()
    acc_sp = np.array([[50.0, 0.0, 0.0]])
    nan = np.full((1, 3), NAN)
    zero = np.zeros((1, 3))
    inf = np.full(1, np.inf)
    body_z, *_ = position_control(zero, zero, nan, nan, acc_sp, inf, inf, inf, g, zero, 0.01)
    tilt = math.acos(body_z[0, 2])
    assert tilt <= math.radians(45.0) + 1e-12


def test_attitude_rate_control_signs() -> None:
    g = _gains()
    J = QuadrotorParams().inertia_kg_m2
    q = euler_to_quat(0.0, 0.0, 0.0)[None]
    q_sp = euler_to_quat(0.1, 0.0, 0.0)[None]  # want to roll right
    torque, _ = attitude_rate_control(
        q,
        np.zeros((1, 3)),
        q_sp,
        np.full(1, NAN),
        np.full((1, 3), NAN),
        np.zeros(1, bool),
        g,
        J,
        np.zeros((1, 3)),
        0.004,
    )
    assert torque[0, 0] > 0 and abs(torque[0, 1]) < 1e-12
    # At the setpoint and spinning at the commanded rate only the gyroscopic term remains.
    omega = np.array([[0.0, 0.0, 0.0]])
    torque, _ = attitude_rate_control(
        q,
        omega,
        q,
        np.full(1, NAN),
        np.full((1, 3), NAN),
        np.zeros(1, bool),
        g,
        J,
        np.zeros((1, 3)),
        0.004,
    )
    np.testing.assert_allclose(torque, 0.0, atol=1e-15)
    rates = np.array([[0.2, -0.1, 0.3]])
    torque, _ = attitude_rate_control(
        q, rates, q, np.full(1, NAN), rates, np.ones(1, bool), g, J, np.zeros((1, 3)), 0.004
    )
    np.testing.assert_allclose(torque[0], np.cross(rates[0], J * rates[0]), atol=1e-12)


# --- closed loop: flight -------------------------------------------------------------------------


def test_takeoff_to_mis_takeoff_alt_and_hover_thrust() -> None:
    f = make_fleet()
    assert f.params[0].set("MIS_TAKEOFF_ALT", 3.0) is None
    states = set()
    assert cmd(f, 400, 1.0) is MavResult.ACCEPTED
    assert cmd(f, 22) is MavResult.ACCEPTED
    for _ in range(80):
        f.run_for(0.1)
        states.add(f.commanders[0].landed_state())
    assert f.commanders[0].mode is FlightMode.AUTO_LOITER
    assert f.state.position[0, 2] == pytest.approx(-3.0, abs=0.1)
    assert {LandedState.ON_GROUND, LandedState.TAKEOFF, LandedState.IN_AIR} <= states
    # Hover: collective thrust equals the weight (motor lag settled, 1 % for the residual motion).
    thrust = np.sum(f.quad.thrust_coeff * f.state.rotor_speed[0] ** 2)
    assert thrust == pytest.approx(f.quad.mass_kg * GRAVITY, rel=0.01)


def test_takeoff_altitude_amsl_and_minimum() -> None:
    f = make_fleet()
    home = f.home.alt_m
    assert cmd(f, 400, 1.0) is MavResult.ACCEPTED
    assert cmd(f, 22, 0, 0, 0, NAN, NAN, NAN, home + 4.0) is MavResult.ACCEPTED
    assert f.commanders[0].takeoff_z == pytest.approx(-4.0)
    # Below home + MIS_TAKEOFF_ALT: PX4 raises it and says so.
    assert cmd(f, 22, 0, 0, 0, NAN, NAN, NAN, home + 1.0) is MavResult.ACCEPTED
    assert f.commanders[0].takeoff_z == pytest.approx(-2.5)
    assert any("minimum takeoff altitude" in t for _, t in f.pop_texts(0))


def test_position_step_settles_without_overshoot() -> None:
    f = make_fleet()
    take_off(f)
    go_offboard(f, hover_values(f))
    stream(f, 2.0, hover_values(f))
    start = f.state.position[0].copy()
    target = start + [2.0, 0.0, 0.0]
    xs = []
    for _ in range(160):  # 8 s at 20 Hz
        stream(f, 0.05, [*target, 0, 0, 0, 0, 0, 0, 0.0, 0.0])
        xs.append(f.state.position[0, 0] - start[0])
    xs = np.array(xs)
    # Stated: overshoot < 10 % of the 2 m step, within 0.1 m of the target after 6 s.
    assert xs.max() < 2.0 * 1.10
    assert np.all(np.abs(xs[120:] - 2.0) < 0.1)
    np.testing.assert_allclose(f.state.position[0], target, atol=0.3)


def test_velocity_setpoint_tracked_and_limited() -> None:
    f = make_fleet()
    take_off(f)
    go_offboard(f, hover_values(f))
    vel = [NAN, NAN, NAN, 0.0, 1.0, 0.0, NAN, NAN, NAN, 0.0, NAN]
    stream(f, 3.0, vel, VEL_ONLY)
    # PX4's velocity PI (P 1.8, I 0.4) has a slow closed-loop pole near 0.26 1/s: a few
    # percent of overshoot decays over seconds.
    np.testing.assert_allclose(f.state.velocity[0], [0.0, 1.0, 0.0], atol=0.1)
    stream(f, 3.0, vel, VEL_ONLY)
    np.testing.assert_allclose(f.state.velocity[0], [0.0, 1.0, 0.0], atol=0.05)
    # MPC_XY_VEL_MAX caps both velocity and position-derived commands.
    assert f.params[0].set("MPC_XY_VEL_MAX", 2.0) is None
    far = [50.0, 0.0, float(f.state.position[0, 2])] + [0.0] * 6 + [0.0, 0.0]
    speeds = []
    for _ in range(80):
        stream(f, 0.05, far)
        speeds.append(np.linalg.norm(f.state.velocity[0, :2]))
    # The command is capped at 2 m/s; the PI loop's integrator lets the speed overshoot it by
    # a few percent during the acceleration and that decays slowly (the 0.26 1/s pole).
    assert max(speeds) < 2.0 * 1.1
    assert 1.9 < np.mean(speeds[-10:]) < 2.0 * 1.1
    assert speeds[-1] < speeds[-10]  # settling back toward the limit


def test_attitude_offboard() -> None:
    f = make_fleet()
    take_off(f)
    hover = f.params[0]["MPC_THR_HOVER"]
    level = euler_to_quat(0.0, 0.0, 0.0)
    for _ in range(30):
        assert f.set_attitude_target(0, 0b111, level, [NAN] * 3, hover) is None
        f.run_for(0.05)
    assert cmd(f, 176, 1.0, 6.0, 0.0) is MavResult.ACCEPTED
    pitch_down = euler_to_quat(0.0, -0.1, 0.0)
    for _ in range(20):
        f.set_attitude_target(0, 0b111, pitch_down, [NAN] * 3, hover / math.cos(0.1))
        f.run_for(0.05)
    v = f.state.velocity[0]
    assert v[0] > 0.5  # nose down flies north
    assert abs(v[2]) < 0.2  # thrust compensated for the tilt


# --- closed loop: commander ----------------------------------------------------------------------


def test_arming_rules() -> None:
    f = make_fleet(position_valid_after_s=1.0)
    assert cmd(f, 400, 1.0) is MavResult.TEMPORARILY_REJECTED
    assert any("position" in t for _, t in f.pop_texts(0))
    f.run_for(1.1)
    assert cmd(f, 400, 2.0) is MavResult.DENIED
    assert cmd(f, 400, 1.0) is MavResult.ACCEPTED
    assert cmd(f, 400, 1.0) is MavResult.ACCEPTED  # idempotent
    assert cmd(f, 400, 0.0) is MavResult.ACCEPTED  # on the ground
    assert cmd(f, 400, 0.0) is MavResult.ACCEPTED
    take_off(f)
    assert cmd(f, 400, 0.0) is MavResult.TEMPORARILY_REJECTED
    assert any("not landed" in t for _, t in f.pop_texts(0))
    assert cmd(f, 400, 0.0, 21196.0) is MavResult.ACCEPTED  # forced: motors stop in the air
    f.run_for(2.0)
    assert f.state.contact[0] and not f.commanders[0].armed


def test_unsupported_modes_and_commands() -> None:
    f = make_fleet()
    assert cmd(f, 176, 1.0, 1.0, 0.0) is MavResult.TEMPORARILY_REJECTED  # MANUAL: no RC
    assert any("manual control" in t for _, t in f.pop_texts(0))
    assert cmd(f, 176, 1.0, 4.0, 4.0) is MavResult.TEMPORARILY_REJECTED  # MISSION: none
    assert cmd(f, 176, 0.0, 6.0, 0.0) is MavResult.UNSUPPORTED  # not a custom mode
    assert cmd(f, 176, 1.0, 4.0, 42.0) is MavResult.TEMPORARILY_REJECTED
    assert cmd(f, 176, 1.0, 3.0, 0.0) is MavResult.ACCEPTED  # POSCTL: hold, sticks centred
    assert cmd(f, 31000) is MavResult.UNSUPPORTED
    assert cmd(f, 176, 1.0, 3.0, 0.0) is MavResult.ACCEPTED


def test_offboard_admission_needs_a_stream() -> None:
    f = make_fleet()
    assert cmd(f, 176, 1.0, 6.0, 0.0) is MavResult.TEMPORARILY_REJECTED
    assert any("Offboard" in t for _, t in f.pop_texts(0))
    values = hover_values(f)
    stream(f, 3.0, values, hz=1.0)  # too slow
    assert cmd(f, 176, 1.0, 6.0, 0.0) is MavResult.TEMPORARILY_REJECTED
    stream(f, 0.8, values, hz=10.0)  # fast enough, not yet for a second
    assert cmd(f, 176, 1.0, 6.0, 0.0) is MavResult.TEMPORARILY_REJECTED
    stream(f, 0.4, values, hz=10.0)
    assert cmd(f, 176, 1.0, 6.0, 0.0) is MavResult.ACCEPTED
    assert f.commanders[0].mode is FlightMode.OFFBOARD


def test_offboard_loss_holds_then_lands_then_disarms() -> None:
    f = make_fleet(physics_hz=1000.0)
    assert f.params[0].set("COM_FAIL_ACT_T", 1.0) is None
    take_off(f)
    go_offboard(f, hover_values(f))
    stream(f, 1.0, hover_values(f))
    t_last = f.commanders[0].sp_last_t
    f.drain_events()
    f.run_for(1.5)
    events = f.drain_events()
    hold = [e for e in events if e.kind == "failsafe_hold"]
    assert len(hold) == 1
    # Hold within COM_OF_LOSS_T + 2 physics steps of the last setpoint.
    assert 1.0 <= hold[0].t - t_last <= 1.0 + 2 * f.dt + 1e-9
    assert f.commanders[0].mode is FlightMode.AUTO_LOITER
    f.run_for(0.6)
    assert f.commanders[0].mode is FlightMode.AUTO_LAND
    for _ in range(100):
        f.run_for(0.1)
        if not f.commanders[0].armed:
            break
    assert f.state.position[0, 2] == 0.0
    kinds = [e.kind for e in f.drain_events()]
    assert kinds.index("landed") < kinds.index("disarm")


def test_offboard_regained_during_hold() -> None:
    f = make_fleet()
    take_off(f)
    go_offboard(f, hover_values(f))
    f.run_for(1.3)
    assert f.commanders[0].mode is FlightMode.AUTO_LOITER
    stream(f, 1.2, hover_values(f))
    assert f.commanders[0].mode is FlightMode.OFFBOARD
    assert f.commanders[0].failsafe is None


def test_rejected_setpoints_stop_and_wait_and_warn_sparingly() -> None:
    f = make_fleet()
    take_off(f)
    vel = [NAN, NAN, NAN, 1.0, 0.0, 0.0, NAN, NAN, NAN, 0.0, NAN]
    go_offboard(f, vel, VEL_ONLY)
    stream(f, 2.0, vel, VEL_ONLY)
    assert f.state.velocity[0, 0] > 0.9
    f.pop_texts(0)
    bad = [NAN, NAN, NAN, NAN, 0.0, 0.0, NAN, NAN, NAN, 0.0, NAN]
    for _ in range(60):  # 3 s of NaN velocity at 20 Hz: stop and hold, not fly on
        assert f.set_position_target(0, VEL_ONLY, 1, bad) == "non_finite"
        f.run_for(0.05)
    assert f.rejects(0)["non_finite"] == 60
    assert np.linalg.norm(f.state.velocity[0]) < 0.1
    warnings = [t for _, t in f.pop_texts(0) if "rejected" in t]
    assert 1 <= len(warnings) <= 2  # at most one per 2 s
    stream(f, 2.0, vel, VEL_ONLY)  # valid again: resumes
    assert f.state.velocity[0, 0] > 0.9


def test_land_and_rtl() -> None:
    f = make_fleet()
    assert f.params[0].set("RTL_RETURN_ALT", 4.0) is None
    assert f.params[0].set("RTL_DESCEND_ALT", 3.0) is None
    take_off(f)
    go_offboard(f, [3.0, 2.0, -2.5] + [0.0] * 6 + [0.0, 0.0])
    stream(f, 5.0, [3.0, 2.0, -2.5] + [0.0] * 6 + [0.0, 0.0])
    assert cmd(f, 20) is MavResult.ACCEPTED
    max_up = 0.0
    for _ in range(250):
        f.run_for(0.1)
        max_up = max(max_up, -f.state.position[0, 2])
        if not f.commanders[0].armed:
            break
    assert max_up == pytest.approx(4.0, abs=0.3)
    assert np.linalg.norm(f.state.position[0, :2]) < 0.5
    assert f.state.position[0, 2] == 0.0 and not f.commanders[0].armed


def test_obstacle_collision_crashes_the_vehicle() -> None:
    world = World((Circle(np.array([4.0, 0.0]), 0.5),), dim=2, vehicle_radius=0.1)
    f = make_fleet(world=world)
    take_off(f)
    go_offboard(f, [8.0, 0.0, -2.5] + [0.0] * 6 + [0.0, 0.0])
    stream(f, 4.0, [8.0, 0.0, -2.5] + [0.0] * 6 + [0.0, 0.0])
    events = f.drain_events()
    hits = [e for e in events if e.kind == "collision"]
    assert len(hits) == 1 and "obstacle 0" in hits[0].detail
    assert f.crashed(0) and not f.commanders[0].armed
    assert np.all(f._throttle[0] == 0.0)  # motors stopped
    f.run_for(2.0)
    assert f.state.position[0, 2] == 0.0  # fell and rests on the ground
    assert cmd(f, 400, 1.0) is MavResult.TEMPORARILY_REJECTED
    assert cmd(f, 400, 1.0, 21196.0) is MavResult.TEMPORARILY_REJECTED  # not even forced


def test_vehicle_contact_crashes_both() -> None:
    world = World((), dim=2, vehicle_radius=0.1)
    f = make_fleet(n=2, world=world)
    take_off(f, 0)
    take_off(f, 1)
    # Vehicle 0 flies to vehicle 1 (3 m north of it in the scenario frame).
    target = [3.0, 0.0, -2.5] + [0.0] * 6 + [0.0, 0.0]
    for _ in range(24):
        f.set_position_target(0, POS_ONLY, 1, target)
        f.set_position_target(1, POS_ONLY, 1, hover_values(f, 1))
        f.run_for(0.05)
    assert cmd(f, 176, 1.0, 6.0, 0.0, i=0) is MavResult.ACCEPTED
    for _ in range(100):
        f.set_position_target(0, POS_ONLY, 1, target)
        f.run_for(0.05)
        if f.crashed(0):
            break
    assert f.crashed(0) and f.crashed(1)
    assert any(e.kind == "vehicle_contact" for e in f.drain_events())


def test_wind_and_noise_are_seeded_and_rejected() -> None:
    def fly() -> np.ndarray:
        f = make_fleet(
            wind_mps=[2.0, 0.0, 0.0],
            gust_std_mps=0.5,
            noise_position_m=0.02,
            noise_velocity_mps=0.02,
        )
        take_off(f)
        p0 = f.state.position[0].copy()
        f.run_for(5.0)
        return f.state.position[0] - p0

    a, b = fly(), fly()
    np.testing.assert_array_equal(a, b)  # same seed, same flight
    assert np.linalg.norm(a) < 0.3  # holds against 2 m/s wind and gusts


def test_fleet_from_config_uses_spawn_origins() -> None:
    cfg = load(PAPER)
    f = Fleet.from_config(cfg)
    assert f.n == cfg.n_followers + 1
    from companion.frames import local_origins

    np.testing.assert_allclose(f.positions_scenario(), local_origins(cfg))
    tm = f.telemetry(2)
    assert tm.mode is FlightMode.AUTO_LOITER and not tm.armed
    assert tm.landed_state is LandedState.ON_GROUND


def test_telemetry_geodetic_follows_the_estimate_of_each_vehicle() -> None:
    """GLOBAL_POSITION_INT and HOME_POSITION come from the fleet's geodetic views, computed once
    per estimator update: they must still be each vehicle's own, and move with its estimate."""
    from companion.frames import ned_to_geodetic

    f = make_fleet(3, position_valid_after_s=0.0)
    f.run_for(0.2)
    for i in range(3):
        tm = f.telemetry(i)
        lla = ned_to_geodetic(f.origins[i] + np.array(tm.position), f.home)
        np.testing.assert_allclose((tm.lat_deg, tm.lon_deg, tm.alt_amsl_m), lla, rtol=0, atol=1e-9)
        home = ned_to_geodetic(f.origins[i] * np.array([1.0, 1.0, 0.0]), f.home)
        np.testing.assert_allclose((tm.home_lat_deg, tm.home_lon_deg, tm.home_alt_m), home)
    before = f.telemetry(1)
    f._x[0, 1] += 10.0  # noqa: SLF001 - move vehicle 1 north by 10 m
    f.run_for(0.05)  # past the next estimator update
    after = f.telemetry(1)
    assert after.position[0] == pytest.approx(before.position[0] + 10.0, abs=0.1)
    lla = ned_to_geodetic(f.origins[1] + np.array(after.position), f.home)
    np.testing.assert_allclose((after.lat_deg, after.lon_deg), lla[:2], rtol=0, atol=1e-9)
