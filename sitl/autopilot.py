"""A PX4-like onboard flight controller and commander for the simulated fleet.

What a companion sees through MAVLink is PX4's behaviour (DESIGN.md §4); this module is that
behaviour without the wire:

- **Setpoint validation** (`position_target`, `attitude_target`): SET_POSITION_TARGET_LOCAL_NED
  and SET_ATTITUDE_TARGET fields and type masks become targets in the vehicle's local NED
  frame, or a rejection reason ("non_finite", "out_of_range", "unsupported_frame", ...).
- **Control cascade** (vectorised over the fleet, PX4 ``mc_pos_control`` / ``mc_att_control``
  / ``mc_rate_control`` / control allocation): position P -> velocity PI (limits
  MPC_XY_VEL_MAX, MPC_Z_VEL_MAX_UP/DN, MPC_ACC_*) -> thrust vector and tilt limit -> attitude
  setpoint from body z and yaw -> quaternion attitude P -> body-rate PI with the gyroscopic
  term Omega x J Omega (eq. 2) -> mixer with PX4's desaturation order (roll/pitch first,
  then collective thrust, yaw last).
- **Commander** (one `Commander` per vehicle): arming rules, flight modes (OFFBOARD,
  POSCTL-like hold, AUTO.TAKEOFF / LOITER / LAND / RTL), OFFBOARD admission (a >= 2 Hz stream
  running for > 1 s), offboard-loss failsafe (COM_OF_LOSS_T, hold for COM_FAIL_ACT_T, then
  COM_OBL_RC_ACT), auto-disarm after landing, data-link loss (NAV_DLL_ACT).
- **Fleet**: N vehicles = `sitl.dynamics` physics at 1 kHz + this controller (rate loop
  250 Hz, position loop 100 Hz by default) + commanders, obstacle and vehicle contacts from
  `sitl.world` (a contact crashes the vehicle: motors stop, an event is recorded).

No I/O, no clocks, no logging: time advances only through `Fleet.step`, randomness (gusts,
sensor noise) comes from one seeded `numpy.random.Generator`, and everything that happens is
returned as events and status texts for the shell to send or write.
"""

from __future__ import annotations

import functools
import math
from collections import Counter, deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.arrays import frozen_array
from companion.frames import GeoOrigin, geodetic_to_ned, ned_to_geodetic
from companion.so3 import quat_conj, quat_mul
from sitl.dynamics import (
    GRAVITY,
    P_ROWS,
    Q_ROWS,
    V_ROWS,
    W_ROWS,
    FleetState,
    QuadrotorParams,
    gust_step,
    integrate,
)
from sitl.px4_modes import (
    FlightMode,
    LandedState,
    MavResult,
    ParamDef,
    Severity,
    param_table,
)
from sitl.runlog import Event
from sitl.world import World

if TYPE_CHECKING:
    from companion.config import ScenarioConfig, SitlConfig

__all__ = [
    "AttitudeSetpoint",
    "Commander",
    "CommandOutcome",
    "Fleet",
    "Gains",
    "ParamStore",
    "PositionSetpoint",
    "Telemetry",
    "attitude_rate_control",
    "attitude_target",
    "bodyz_to_quat",
    "mix",
    "position_control",
    "position_target",
]

# --- MAVLink constants (common.xml) -----------------------------------------------------------

FRAME_LOCAL_NED, FRAME_LOCAL_OFFSET_NED, FRAME_BODY_NED, FRAME_BODY_OFFSET_NED = 1, 7, 8, 9
PT_X, PT_Y, PT_Z, PT_VX, PT_VY, PT_VZ, PT_AX, PT_AY, PT_AZ = (1 << k for k in range(9))
PT_FORCE, PT_YAW, PT_YAW_RATE = 512, 1024, 2048
AT_ROLL_RATE, AT_PITCH_RATE, AT_YAW_RATE = 1, 2, 4
AT_THRUST_BODY, AT_THROTTLE, AT_ATTITUDE = 32, 64, 128

CMD_NAV_WAYPOINT = 16
CMD_NAV_RETURN_TO_LAUNCH = 20
CMD_NAV_LAND = 21
CMD_NAV_TAKEOFF = 22
CMD_DO_SET_MODE = 176
CMD_DO_REPOSITION = 192
CMD_COMPONENT_ARM_DISARM = 400
ARM_FORCE_MAGIC = 21196  # PX4: param2 of ARM_DISARM that skips the checks

# Magnitudes beyond these are not a setpoint but garbage (and would overflow the controller).
_MAX_POSITION_M = 1.0e5
_MAX_VELOCITY_MPS = 100.0
_MAX_ACCELERATION_MPS2 = 100.0
_MAX_YAW_RAD = 100.0
_MAX_RATE_RADPS = 50.0
_MAX_TAKEOFF_CLIMB_M = 1000.0

# Land detector: contact this long -> landed; airborne this long -> flying.
_LANDED_AFTER_S = 0.3
_AIRBORNE_AFTER_S = 0.1
# OFFBOARD admission: setpoints no further apart than this (2 Hz) for longer than _STREAM_MIN_S.
_STREAM_MAX_GAP_S = 0.5
_STREAM_MIN_S = 1.0
_REJECT_WARN_PERIOD_S = 2.0
_IDLE_THROTTLE = 0.05  # armed on the ground: motors spin slowly (PX4 PWM_MIN idle)
_HOLD_BRAKE_MPS2 = 3.0  # deceleration assumed when computing the hold point on mode entry
_RATE_GAINS = np.array([25.0, 25.0, 10.0])  # 1/s, body-rate P (per unit inertia)
_RATE_I_GAINS = np.array([5.0, 5.0, 2.0])  # 1/s^2
_RATE_I_LIMIT = np.array([2.0, 2.0, 1.0])  # rad/s^2 of integrator authority

_CONTROLLABLE = (
    FlightMode.POSCTL,
    FlightMode.AUTO_TAKEOFF,
    FlightMode.AUTO_LOITER,
    FlightMode.AUTO_RTL,
    FlightMode.AUTO_LAND,
    FlightMode.OFFBOARD,
)
_ARMABLE = (FlightMode.POSCTL, FlightMode.AUTO_TAKEOFF, FlightMode.AUTO_LOITER, FlightMode.OFFBOARD)

# Reference kinds of the controller.
KIND_IDLE, KIND_POSITION, KIND_ATTITUDE, KIND_RATES = 0, 1, 2, 3


# --- setpoints --------------------------------------------------------------------------------


Vec3 = tuple[float, float, float]
_NAN3: Vec3 = (math.nan, math.nan, math.nan)


@dataclass(frozen=True, slots=True)
class PositionSetpoint:
    """A validated position/velocity/acceleration target, vehicle-local NED; NaN = not given.

    Plain floats: setpoints arrive per message and per vehicle, far too often for numpy's
    per-call overhead on three-element arrays.
    """

    position: Vec3  # m
    velocity: Vec3 = _NAN3  # m/s
    acceleration: Vec3 = _NAN3  # m/s^2
    yaw: float = math.nan  # rad from north, clockwise
    yaw_rate: float = math.nan  # rad/s


@dataclass(frozen=True, slots=True)
class AttitudeSetpoint:
    """A validated attitude (or body-rate) target with normalised collective thrust [0, 1]."""

    quaternion: tuple[float, float, float, float] | None  # body FRD -> NED; None = rates only
    rates: Vec3  # body rad/s; NaN = not given
    thrust: float


def _yaw_rotate(v: Vec3, yaw: float) -> Vec3:
    c, s = math.cos(yaw), math.sin(yaw)
    return (c * v[0] - s * v[1], s * v[0] + c * v[1], v[2])


_FRAMES = (FRAME_LOCAL_NED, FRAME_LOCAL_OFFSET_NED, FRAME_BODY_NED, FRAME_BODY_OFFSET_NED)
# Per-field magnitude limits of SET_POSITION_TARGET_LOCAL_NED (x..afz, yaw, yaw_rate).
_PT_LIMITS = (
    (_MAX_POSITION_M,) * 3
    + (_MAX_VELOCITY_MPS,) * 3
    + (_MAX_ACCELERATION_MPS2,) * 3
    + (
        _MAX_YAW_RAD,
        _MAX_RATE_RADPS,
    )
)


def position_target(
    type_mask: int,
    frame: int,
    values: Sequence[float],
    position: Sequence[float],
    yaw: float,
) -> PositionSetpoint | str:
    """Validate SET_POSITION_TARGET_LOCAL_NED as PX4 reads it; a target or a rejection reason.

    values: 11 numbers x, y, z, vx, vy, vz, afx, afy, afz, yaw, yaw_rate as sent.
    position, yaw: the vehicle's current local position and heading (offset and body frames).
    PX4 rules: the FORCE bit is not supported; x/y come in pairs (both given or both
    ignored) for position, velocity and acceleration; every axis needs a position,
    velocity or acceleration; LOCAL_NED, LOCAL_OFFSET_NED, BODY_NED and BODY_OFFSET_NED
    frames (body frames rotate by the current yaw; offset frames add the current position).
    Fields the mask marks as used must be finite and of plausible magnitude.
    """
    if len(values) != 11:
        raise ValueError(f"position_target: expected 11 values, got {len(values)}")
    if frame not in _FRAMES:
        return "unsupported_frame"
    if type_mask & PT_FORCE:
        return "force_unsupported"
    used = [not (type_mask >> k) & 1 for k in range(9)]
    used.append(not type_mask & PT_YAW)
    used.append(not type_mask & PT_YAW_RATE)
    for k in (0, 3, 6):
        if used[k] != used[k + 1]:
            return "unsupported_type_mask"  # x and y must be given together
    for axis in range(3):
        if not (used[axis] or used[3 + axis] or used[6 + axis]):
            return "unsupported_type_mask"  # an axis with no setpoint at all
    vals = [float(x) for x in values]
    for k in range(11):
        if used[k]:
            if not math.isfinite(vals[k]):
                return "non_finite"
            if abs(vals[k]) > _PT_LIMITS[k]:
                return "out_of_range"
    nan = math.nan
    pos = tuple(vals[k] if used[k] else nan for k in range(3))
    vel = tuple(vals[k] if used[k] else nan for k in range(3, 6))
    acc = tuple(vals[k] if used[k] else nan for k in range(6, 9))
    if frame in (FRAME_BODY_NED, FRAME_BODY_OFFSET_NED):
        pos, vel, acc = _yaw_rotate(pos, yaw), _yaw_rotate(vel, yaw), _yaw_rotate(acc, yaw)  # type: ignore[arg-type]
    if frame != FRAME_LOCAL_NED:
        pos = tuple(pos[k] + float(position[k]) for k in range(3))
    return PositionSetpoint(
        pos,  # type: ignore[arg-type]
        vel,  # type: ignore[arg-type]
        acc,  # type: ignore[arg-type]
        vals[9] if used[9] else nan,
        vals[10] if used[10] else nan,
    )


def attitude_target(
    type_mask: int,
    q: Sequence[float],
    rates: Sequence[float],
    thrust: float,
    thrust_body: Sequence[float] | None = None,
) -> AttitudeSetpoint | str:
    """Validate SET_ATTITUDE_TARGET; a target or a rejection reason.

    Attitude (q, w x y z, normalised here; |q| must be within 0.5..1.5) with optional body-rate
    feedforward, or body rates alone when ATTITUDE_IGNORE is set (then all three rates are
    required). Collective thrust in [0, 1] from `thrust`, or from -thrust_body[2] when
    THRUST_BODY_SET is used (a multicopter cannot thrust sideways: x, y must be 0).
    """
    qa = [float(v) for v in q]
    ra = [float(v) for v in rates]
    if len(qa) != 4 or len(ra) != 3:
        raise ValueError("attitude_target: expected a 4-element q and 3 rates")
    if type_mask & AT_THROTTLE:
        return "unsupported_type_mask"
    use_rates = (
        not type_mask & AT_ROLL_RATE,
        not type_mask & AT_PITCH_RATE,
        not type_mask & AT_YAW_RATE,
    )
    use_att = not type_mask & AT_ATTITUDE
    if not use_att and not all(use_rates):
        return "unsupported_type_mask"
    thrust = float(thrust)
    if type_mask & AT_THRUST_BODY:
        tb = [float(v) for v in thrust_body] if thrust_body is not None else [math.nan] * 3
        if not all(math.isfinite(v) for v in tb):
            return "non_finite"
        if abs(tb[0]) > 1e-6 or abs(tb[1]) > 1e-6:
            return "unsupported_type_mask"
        thrust = -tb[2]
    used_rates = [ra[k] for k in range(3) if use_rates[k]]
    if not math.isfinite(thrust) or not all(math.isfinite(v) for v in used_rates):
        return "non_finite"
    if use_att and not all(math.isfinite(v) for v in qa):
        return "non_finite"
    if not 0.0 <= thrust <= 1.0 or any(abs(v) > _MAX_RATE_RADPS for v in used_rates):
        return "out_of_range"
    quat = None
    if use_att:
        norm = math.sqrt(sum(v * v for v in qa))
        if not 0.5 <= norm <= 1.5:
            return "bad_quaternion"
        quat = (qa[0] / norm, qa[1] / norm, qa[2] / norm, qa[3] / norm)
    r3 = tuple(ra[k] if use_rates[k] else math.nan for k in range(3))
    return AttitudeSetpoint(quat, r3, thrust)  # type: ignore[arg-type]


# --- control laws (vectorised over N vehicles) ---------------------------------------------------


@dataclass(frozen=True, slots=True, eq=False)
class Gains:
    """Per-vehicle controller gains and limits from the PX4 parameters; arrays (N,) or (N, 3)."""

    kp: NDArray[np.float64]  # (N, 3) position P, 1/s (MPC_XY_P, MPC_Z_P)
    kv: NDArray[np.float64]  # (N, 3) velocity P, 1/s (MPC_*_VEL_P_ACC)
    ki: NDArray[np.float64]  # (N, 3) velocity I, 1/s^2 (MPC_*_VEL_I_ACC)
    acc_xy_max: NDArray[np.float64]  # (N,) m/s^2
    acc_up_max: NDArray[np.float64]
    acc_down_max: NDArray[np.float64]
    tilt_max: NDArray[np.float64]  # (N,) rad
    hover: NDArray[np.float64]  # (N,) normalised hover thrust
    thr_min: NDArray[np.float64]
    thr_max: NDArray[np.float64]
    att_p: NDArray[np.float64]  # (N, 3) attitude P, 1/s
    rate_max: NDArray[np.float64]  # (N, 3) rad/s
    spoolup_s: NDArray[np.float64]  # (N,) COM_SPOOLUP_TIME

    @classmethod
    def from_params(cls, stores: list[ParamStore]) -> Gains:
        def col(name: str) -> NDArray[np.float64]:
            return np.array([s[name] for s in stores], dtype=np.float64)

        return cls(
            kp=np.stack([col("MPC_XY_P"), col("MPC_XY_P"), col("MPC_Z_P")], axis=1),
            kv=np.stack(
                [col("MPC_XY_VEL_P_ACC"), col("MPC_XY_VEL_P_ACC"), col("MPC_Z_VEL_P_ACC")], axis=1
            ),
            ki=np.stack(
                [col("MPC_XY_VEL_I_ACC"), col("MPC_XY_VEL_I_ACC"), col("MPC_Z_VEL_I_ACC")], axis=1
            ),
            acc_xy_max=col("MPC_ACC_HOR_MAX"),
            acc_up_max=col("MPC_ACC_UP_MAX"),
            acc_down_max=col("MPC_ACC_DOWN_MAX"),
            tilt_max=np.radians(col("MPC_TILTMAX_AIR")),
            hover=col("MPC_THR_HOVER"),
            thr_min=col("MPC_THR_MIN"),
            thr_max=col("MPC_THR_MAX"),
            att_p=np.stack([col("MC_ROLL_P"), col("MC_PITCH_P"), col("MC_YAW_P")], axis=1),
            rate_max=np.radians(
                np.stack(
                    [col("MC_ROLLRATE_MAX"), col("MC_PITCHRATE_MAX"), col("MC_YAWRATE_MAX")], axis=1
                )
            ),
            spoolup_s=col("COM_SPOOLUP_TIME"),
        )


def bodyz_to_quat(body_z: NDArray[np.float64], yaw: NDArray[np.float64]) -> NDArray[np.float64]:
    """Attitude whose body z axis is `body_z` (N, 3, unit, z > 0) and whose heading is yaw (N,).

    PX4 ``ControlMath::bodyzToAttitude`` builds R = [b_x, b_y, b_z] with
    b_x = (-sin yaw, cos yaw, 0) x b_z. In the frame turned by yaw that R has its x axis in
    the x-z plane, i.e. it is Ry(pitch) Rx(roll) with b_z' = Rz(-yaw) b_z =
    (cos roll sin pitch, -sin roll, cos roll cos pitch): so R is the Z-Y-X Euler rotation
    (roll, pitch, yaw), which is cheaper to build as a quaternion than R and Shepperd.
    """
    cy, sy = np.cos(yaw), np.sin(yaw)
    bx, by, bz = body_z[:, 0], body_z[:, 1], body_z[:, 2]
    x_r = cy * bx + sy * by  # Rz(-yaw) b_z
    y_r = cy * by - sy * bx
    roll = np.arcsin(np.minimum(np.maximum(-y_r, -1.0), 1.0))
    pitch = np.arctan2(x_r, bz)
    hr, hp, hy = 0.5 * roll, 0.5 * pitch, 0.5 * yaw
    cr, sr, cp, sp = np.cos(hr), np.sin(hr), np.cos(hp), np.sin(hp)
    ch, sh = np.cos(hy), np.sin(hy)
    q = np.empty((len(yaw), 4))
    q[:, 0] = cr * cp * ch + sr * sp * sh
    q[:, 1] = sr * cp * ch - cr * sp * sh
    q[:, 2] = cr * sp * ch + sr * cp * sh
    q[:, 3] = cr * cp * sh - sr * sp * ch
    return q


def position_control(
    p: NDArray[np.float64],
    v: NDArray[np.float64],
    pos_sp: NDArray[np.float64],
    vel_sp: NDArray[np.float64],
    acc_sp: NDArray[np.float64],
    vxy_max: NDArray[np.float64],
    vz_up: NDArray[np.float64],
    vz_down: NDArray[np.float64],
    gains: Gains,
    vel_int: NDArray[np.float64],
    dt: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """PX4 PositionControl for N vehicles: (body_z (N, 3), thrust (N,), new vel_int, acc (N, 3)).

    Per axis: a position setpoint gives v_cmd = kp (p_sp - p) + v_ff; else a velocity setpoint
    is used as is; else only the acceleration feedforward acts. v_cmd is limited to the
    horizontal speed vxy_max and to [-vz_up, vz_down]; a = kv (v_cmd - v) + integral + a_ff,
    limited to MPC_ACC_HOR_MAX and [-MPC_ACC_UP_MAX, MPC_ACC_DOWN_MAX]. The thrust direction
    uses standard gravity for the vertical (PX4 decouples tilt from climb rate), is tilt
    limited, and the collective thrust is hover * (g - a_z) / (g cos tilt).
    """
    g = GRAVITY
    vel_ff = np.where(np.isfinite(vel_sp), vel_sp, 0.0)
    # NaN position setpoints make the first branch NaN, and `where` then takes vel_sp.
    vel_cmd = np.where(np.isfinite(pos_sp), gains.kp * (pos_sp - p) + vel_ff, vel_sp)
    vel_set = np.isfinite(vel_cmd)
    vc = np.where(vel_set, vel_cmd, 0.0)
    n_xy = np.sqrt(vc[:, 0] * vc[:, 0] + vc[:, 1] * vc[:, 1])
    vc[:, :2] *= np.minimum(1.0, vxy_max / np.maximum(n_xy, 1e-9))[:, None]
    vc[:, 2] = np.minimum(np.maximum(vc[:, 2], -vz_up), vz_down)
    err = np.where(vel_set, vc - v, 0.0)
    acc = gains.kv * err + vel_int + np.where(np.isfinite(acc_sp), acc_sp, 0.0)
    a_xy = np.sqrt(acc[:, 0] * acc[:, 0] + acc[:, 1] * acc[:, 1])
    xy_scale = np.minimum(1.0, gains.acc_xy_max / np.maximum(a_xy, 1e-9))
    acc[:, :2] *= xy_scale[:, None]
    az_raw = acc[:, 2].copy()
    acc[:, 2] = np.minimum(np.maximum(az_raw, -gains.acc_up_max), gains.acc_down_max)
    # Anti-windup: integrate only axes whose output is not at its limit.
    free = np.empty(acc.shape)
    free[:, 0] = free[:, 1] = xy_scale >= 1.0
    free[:, 2] = acc[:, 2] == az_raw
    vel_int = vel_int + free * (gains.ki * err * dt)
    inv = 1.0 / np.sqrt(a_xy * a_xy * xy_scale * xy_scale + g * g)
    body_z = np.empty(acc.shape)
    body_z[:, 0] = -acc[:, 0] * inv
    body_z[:, 1] = -acc[:, 1] * inv
    body_z[:, 2] = g * inv
    cos_max = np.cos(gains.tilt_max)
    too_steep = body_z[:, 2] < cos_max
    if too_steep.any():
        xy = body_z[too_steep, :2]
        xy /= np.linalg.norm(xy, axis=1, keepdims=True)
        s = np.sin(gains.tilt_max[too_steep])[:, None]
        body_z[too_steep] = np.concatenate([xy * s, cos_max[too_steep][:, None]], axis=1)
    thrust = gains.hover * (g - acc[:, 2]) / (g * body_z[:, 2])
    thrust = np.minimum(np.maximum(thrust, gains.thr_min), gains.thr_max)
    return body_z, thrust, vel_int, acc


def _quat_product_tensor(conjugate_left: bool) -> NDArray[np.float64]:
    """(16, 4) T with (p ⊗ q) = outer(p, q).ravel() @ T (or conj(p) ⊗ q)."""
    T = np.zeros((4, 4, 4))
    for j in range(4):
        for k in range(4):
            e_j, e_k = np.eye(4)[j], np.eye(4)[k]
            T[j, k] = quat_mul(quat_conj(e_j) if conjugate_left else e_j, e_k)
    return T.reshape(16, 4)


# Quaternion products and quadratic forms as one matmul over the fleet (cheaper than
# component-wise numpy arithmetic on small arrays).
_QCONJ_MUL = _quat_product_tensor(conjugate_left=True)
# Third row of R(q), i.e. world z in body axes: outer(q, q).ravel() @ _WORLD_Z_IN_BODY.
_WORLD_Z_IN_BODY = np.zeros((4, 4, 3))
_WORLD_Z_IN_BODY[1, 3, 0] = _WORLD_Z_IN_BODY[3, 1, 0] = 1.0  # 2 (x z - w y)
_WORLD_Z_IN_BODY[0, 2, 0] = _WORLD_Z_IN_BODY[2, 0, 0] = -1.0
_WORLD_Z_IN_BODY[2, 3, 1] = _WORLD_Z_IN_BODY[3, 2, 1] = 1.0  # 2 (y z + w x)
_WORLD_Z_IN_BODY[0, 1, 1] = _WORLD_Z_IN_BODY[1, 0, 1] = 1.0
_WORLD_Z_IN_BODY[0, 0, 2] = _WORLD_Z_IN_BODY[3, 3, 2] = 1.0  # w^2 - x^2 - y^2 + z^2
_WORLD_Z_IN_BODY[1, 1, 2] = _WORLD_Z_IN_BODY[2, 2, 2] = -1.0
_WORLD_Z_IN_BODY = _WORLD_Z_IN_BODY.reshape(16, 3)


@functools.lru_cache(maxsize=8)
def _gyro_tensor(inertia: tuple[float, float, float]) -> NDArray[np.float64]:
    """(9, 3) C with Omega x (J Omega) = outer(Omega, Omega).ravel() @ C."""
    C = np.zeros((3, 3, 3))
    for i, j, k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
        C[j, k, i] = inertia[k]
        C[k, j, i] = -inertia[j]
    return C.reshape(9, 3)


def attitude_rate_control(
    q: NDArray[np.float64],
    omega: NDArray[np.float64],
    q_sp: NDArray[np.float64],
    yaw_rate_ff: NDArray[np.float64],
    rates_sp: NDArray[np.float64],
    use_rates: NDArray[np.bool_],
    gains: Gains,
    inertia: NDArray[np.float64],
    rate_int: NDArray[np.float64],
    dt: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Quaternion attitude P and body-rate PI for N vehicles: (torque (N, 3) N m, new rate_int).

    Attitude (PX4 AttitudeControl): q_e = q^-1 ⊗ q_sp, rate_sp = K_att 2 sign(q_e,w) q_e,xyz
    plus the yaw-rate feedforward about world z expressed in the body (R^T e3). Where
    `use_rates`, rate_sp comes from `rates_sp` directly. Rates are limited to MC_*RATE_MAX.
    Rate loop: torque = J (K (rate_sp - Omega) + integral) + Omega x J Omega (eq. 2).
    """
    n = len(q)
    qe = (q[:, :, None] * q_sp[:, None, :]).reshape(n, 16) @ _QCONJ_MUL
    rate_sp = gains.att_p * np.where(qe[:, :1] >= 0.0, 2.0, -2.0) * qe[:, 1:]
    has_ff = np.isfinite(yaw_rate_ff)
    if has_ff.any():
        qq = (q[:, :, None] * q[:, None, :]).reshape(n, 16)
        rate_sp += np.where(has_ff, yaw_rate_ff, 0.0)[:, None] * (qq @ _WORLD_Z_IN_BODY)
    if use_rates.any():
        rate_sp = np.where(
            use_rates[:, None], np.where(np.isfinite(rates_sp), rates_sp, 0.0), rate_sp
        )
    rate_sp = np.minimum(np.maximum(rate_sp, -gains.rate_max), gains.rate_max)
    err = rate_sp - omega
    rate_int = np.minimum(
        np.maximum(rate_int + (_RATE_I_GAINS * dt) * err, -_RATE_I_LIMIT), _RATE_I_LIMIT
    )
    gyro = (omega[:, :, None] * omega[:, None, :]).reshape(n, 9) @ _gyro_tensor(
        (float(inertia[0]), float(inertia[1]), float(inertia[2]))
    )
    torque = inertia * (_RATE_GAINS * err + rate_int) + gyro
    return torque, rate_int


def mix(
    thrust: NDArray[np.float64], torque: NDArray[np.float64], params: QuadrotorParams
) -> NDArray[np.float64]:
    """Motor commands (N, 4) in [0, 1] for collective thrust (N,) in [0, 1] and torques (N, 3).

    Sequential desaturation as PX4's control allocation: keep roll/pitch (scaled down only if
    their spread exceeds the motor range), move the collective to fit, then add as much yaw
    as fits, then clip.
    """
    m = params.mixer  # (3, 4): motor throttle per N m of body torque
    u_rp = torque[:, :2] @ m[:2]
    u_yaw = torque[:, 2:3] * m[2]
    hi, lo = u_rp.max(axis=1), u_rp.min(axis=1)
    spread = hi - lo
    if (spread > 1.0).any():
        scale = np.minimum(1.0, 1.0 / np.maximum(spread, 1e-9))
        u_rp *= scale[:, None]
        hi, lo = hi * scale, lo * scale
    # Shift the collective down if the top motor saturates, then up if the bottom one does.
    down = np.maximum(thrust + hi - 1.0, 0.0)
    shift = np.maximum(down - thrust - lo, 0.0) - down
    u = u_rp + (thrust + shift)[:, None]
    # Largest yaw fraction s in [0, 1] with 0 <= u + s u_yaw <= 1 on every motor.
    room = np.where(u_yaw > 0, 1.0 - u, u) / np.maximum(np.abs(u_yaw), 1e-12)
    s = np.minimum(np.maximum(room.min(axis=1), 0.0), 1.0)
    return np.minimum(np.maximum(u + s[:, None] * u_yaw, 0.0), 1.0)


# --- parameters -------------------------------------------------------------------------------


class ParamStore:
    """The PX4 parameters of one vehicle: values by name, the protocol's index order."""

    def __init__(self, defs: tuple[ParamDef, ...]) -> None:
        self._defs = {d.name: d for d in defs}
        self.names: tuple[str, ...] = tuple(d.name for d in defs)
        self._values = {d.name: float(d.default) for d in defs}
        self.version = 0  # increments on every change, so users can cache derived values

    def __getitem__(self, name: str) -> float:
        return self._values[name]

    def __contains__(self, name: object) -> bool:
        return name in self._values

    def __len__(self) -> int:
        return len(self.names)

    def definition(self, name: str) -> ParamDef:
        return self._defs[name]

    def set(self, name: str, value: float) -> str | None:
        """Set a parameter; returns why it was refused (None when set)."""
        d = self._defs.get(name)
        if d is None:
            return "unknown parameter"
        reason = d.check(value)
        if reason is not None:
            return reason
        if self._values[name] != float(value):
            self._values[name] = float(value)
            self.version += 1
        return None


# --- commander --------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class CommandOutcome:
    """COMMAND_ACK result of a command, with the STATUSTEXT PX4 would send alongside."""

    result: MavResult
    text: str | None = None
    severity: Severity = Severity.CRITICAL


@dataclass(slots=True)
class Reference:
    """What one vehicle's controller follows (set by its commander)."""

    kind: int = KIND_IDLE
    position: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    velocity: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    acceleration: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    yaw: float = math.nan
    yaw_rate: float = math.nan
    vxy_max: float = math.inf
    vz_up: float = math.inf
    vz_down: float = math.inf
    quaternion: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    rates: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    use_rates: bool = False
    thrust: float = 0.0


class Commander:
    """Arming and flight-mode state machine of one vehicle (PX4 commander and navigator).

    Time comes in as arguments (sim seconds); the vehicle's estimated state is read through
    the owning `Fleet`. Outputs: `reference` for the controller, `texts` (STATUSTEXT queue)
    and `events`.
    """

    def __init__(self, fleet: Fleet, index: int, params: ParamStore) -> None:
        self.fleet = fleet
        self.index = index
        self.params = params
        self.mode = FlightMode.AUTO_LOITER  # PX4 without RC boots into Hold
        self.armed = False
        self.armed_t = -math.inf
        self.flew_since_arming = False
        self.landed = True
        self.landed_t = 0.0
        self.crashed = False
        self.failsafe: str | None = None  # "offboard_hold", "offboard_action", "datalink"
        self.failsafe_t = -math.inf
        self.sp_last_t = -math.inf  # last valid offboard setpoint
        self.sp_stream_start_t = -math.inf
        self.sp_count = 0
        self.offboard_sp: PositionSetpoint | AttitudeSetpoint | None = None
        self.stop_and_wait = False  # a setpoint was rejected since the last valid one
        self.rejects: Counter[str] = Counter()
        self.last_reject_warn_t = -math.inf
        self.takeoff_z = math.nan
        self.rtl_phase = ""
        self.gcs_last_t = -math.inf
        self.reference = Reference()
        self.texts: deque[tuple[Severity, str]] = deque(maxlen=64)
        self.home_alt_m = fleet.home.alt_m  # AMSL of the local origin (the ground)
        self._hold = np.zeros(3)  # hold point of LOITER/POSCTL/land, local NED
        self._hold_yaw = 0.0
        self._rtl_z = 0.0

    # -- helpers ---------------------------------------------------------------------------

    @property
    def t(self) -> float:
        return self.fleet.t

    def _text(self, text: str, severity: Severity = Severity.INFO) -> None:
        self.texts.append((severity, text))

    def _event(self, kind: str, detail: str = "") -> None:
        self.fleet._events.append(Event(self.t, self.index, kind, detail))

    def position_valid(self) -> bool:
        return self.t >= self.fleet.sitl.position_valid_after_s

    def offboard_available(self) -> bool:
        """A valid setpoint stream of >= 2 Hz has been running for more than one second."""
        t = self.t
        return (
            t - self.sp_last_t <= _STREAM_MAX_GAP_S and t - self.sp_stream_start_t > _STREAM_MIN_S
        )

    def arming_blocker(self) -> str | None:
        """Why the vehicle may not arm now in its current mode (None = it may)."""
        if self.crashed:
            return "Arming denied: vehicle crashed, reset the simulation"
        if not self.position_valid():
            return "Arming denied: no valid position estimate yet"
        if self.fleet.battery_remaining(self.index) < self.params["BAT_CRIT_THR"]:
            return "Arming denied: battery critically low"
        if self.mode not in _ARMABLE:
            return f"Arming denied: not possible in {self.mode.label}"
        if self.mode is FlightMode.OFFBOARD and not self.offboard_available():
            return "Arming denied: no offboard setpoint stream"
        if not self.landed:
            return "Arming denied: vehicle not landed"
        return None

    def landed_state(self) -> LandedState:
        if self.landed:
            return LandedState.ON_GROUND
        if self.mode is FlightMode.AUTO_TAKEOFF:
            return LandedState.TAKEOFF
        if self.mode is FlightMode.AUTO_LAND or (
            self.mode is FlightMode.AUTO_RTL and self.rtl_phase == "land"
        ):
            return LandedState.LANDING
        return LandedState.IN_AIR

    # -- mode changes ----------------------------------------------------------------------

    def _set_mode(self, mode: FlightMode, reason: str = "") -> None:
        if mode is self.mode:
            self._refresh_reference()
            return
        old = self.mode
        self.mode = mode
        if mode is FlightMode.AUTO_RTL:
            self.rtl_phase = "climb"
        self._event("mode", f"{old.label} -> {mode.label}" + (f" ({reason})" if reason else ""))
        self.fleet._mode_changed(self.index)
        self._enter_hold_point()
        self._refresh_reference()

    def _enter_hold_point(self) -> None:
        """Remember where to hold: the braking point ahead of the current motion."""
        p, v = self.fleet.estimated_position(self.index), self.fleet.estimated_velocity(self.index)
        brake = v * np.abs(v) / (2.0 * _HOLD_BRAKE_MPS2)
        self._hold = p + brake
        self._hold[2] = min(self._hold[2], 0.0)  # never below the ground
        if self.landed:
            self._hold = p.copy()
        self._hold_yaw = self.fleet.estimated_yaw(self.index)

    def _position_reference(self, position: ArrayLike, yaw: float, **limits: float) -> Reference:
        p = tuple(float(c) for c in np.asarray(position, dtype=np.float64))
        return Reference(
            kind=KIND_POSITION,
            position=(p[0], p[1], p[2]),
            yaw=yaw,
            vxy_max=limits.get("vxy", self.params["MPC_XY_VEL_MAX"]),
            vz_up=limits.get("up", self.params["MPC_Z_VEL_MAX_UP"]),
            vz_down=limits.get("down", self.params["MPC_Z_VEL_MAX_DN"]),
        )

    def _refresh_reference(self) -> None:
        """Rebuild the controller reference from the mode and its state."""
        prm = self.params
        mode = self.mode
        if not self.armed or self.crashed:
            ref = Reference(kind=KIND_IDLE)
        elif (
            mode is FlightMode.OFFBOARD and not self.stop_and_wait and self.offboard_sp is not None
        ):
            sp = self.offboard_sp
            if isinstance(sp, PositionSetpoint):
                ref = Reference(
                    kind=KIND_POSITION,
                    position=sp.position,
                    velocity=sp.velocity,
                    acceleration=sp.acceleration,
                    yaw=sp.yaw,
                    yaw_rate=sp.yaw_rate,
                    vxy_max=prm["MPC_XY_VEL_MAX"],
                    vz_up=prm["MPC_Z_VEL_MAX_UP"],
                    vz_down=prm["MPC_Z_VEL_MAX_DN"],
                )
            else:
                q = sp.quaternion
                ref = Reference(
                    kind=KIND_RATES if q is None else KIND_ATTITUDE,
                    quaternion=(1.0, 0.0, 0.0, 0.0) if q is None else q,
                    rates=sp.rates,
                    yaw_rate=sp.rates[2]
                    if q is not None and math.isfinite(sp.rates[2])
                    else math.nan,
                    use_rates=q is None,
                    thrust=sp.thrust,
                )
        elif mode is FlightMode.AUTO_TAKEOFF:
            target = self._hold.copy()
            target[2] = self.takeoff_z
            ref = self._position_reference(target, self._hold_yaw, up=prm["MPC_TKO_SPEED"])
        elif mode is FlightMode.AUTO_LAND or (
            mode is FlightMode.AUTO_RTL and self.rtl_phase == "land"
        ):
            xy = self._hold if mode is FlightMode.AUTO_LAND else np.zeros(3)
            ref = Reference(
                kind=KIND_POSITION,
                position=(float(xy[0]), float(xy[1]), math.nan),
                velocity=(math.nan, math.nan, prm["MPC_LAND_SPEED"]),
                yaw=self._hold_yaw,
                vxy_max=prm["MPC_XY_CRUISE"],
                vz_up=prm["MPC_Z_VEL_MAX_UP"],
                vz_down=prm["MPC_LAND_SPEED"],
            )
        elif mode is FlightMode.AUTO_RTL:
            ref = self._rtl_reference()
        else:  # AUTO.LOITER, POSCTL (sticks centred) and OFFBOARD's stop-and-wait
            ref = self._position_reference(self._hold, self._hold_yaw)
        self.reference = ref
        self.fleet._reference_changed(self.index)

    def _rtl_reference(self) -> Reference:
        prm = self.params
        p = self.fleet.estimated_position(self.index)
        z_return = min(p[2], -prm["RTL_RETURN_ALT"]) if self.rtl_phase == "climb" else self._rtl_z
        if self.rtl_phase == "climb":
            self._rtl_z = z_return
            return self._position_reference(
                [self._hold[0], self._hold[1], z_return], self._hold_yaw
            )
        if self.rtl_phase == "return":
            return self._position_reference(
                [0.0, 0.0, self._rtl_z], self._hold_yaw, vxy=prm["MPC_XY_CRUISE"]
            )
        # descend
        return self._position_reference(
            [0.0, 0.0, max(self._rtl_z, -prm["RTL_DESCEND_ALT"])], self._hold_yaw
        )

    # -- inputs ------------------------------------------------------------------------------

    def handle_command(self, command: int, params: tuple[float, ...]) -> CommandOutcome:
        """Execute a vehicle command (COMMAND_LONG / COMMAND_INT, params 1..7) as PX4 does.

        Re-sending a command the vehicle already obeyed is ACCEPTED again without side
        effects (arm when armed, the current mode, ...), so retransmissions are idempotent.
        """
        p1, p2, p3, p4, p5, p6, p7 = params
        if command == CMD_COMPONENT_ARM_DISARM:
            return self._arm_disarm(p1, p2)
        if command == CMD_DO_SET_MODE:
            return self._do_set_mode(p1, p2, p3)
        if command == CMD_NAV_TAKEOFF:
            return self._takeoff(p7)
        if command == CMD_NAV_LAND:
            return self._request_mode(FlightMode.AUTO_LAND)
        if command == CMD_NAV_RETURN_TO_LAUNCH:
            return self._request_mode(FlightMode.AUTO_RTL)
        if command == CMD_DO_REPOSITION:
            return self._reposition(p5, p6, p7)
        return CommandOutcome(MavResult.UNSUPPORTED)

    def _arm_disarm(self, action: float, magic: float) -> CommandOutcome:
        forced = math.isfinite(magic) and round(magic) == ARM_FORCE_MAGIC
        if action == 1.0:
            if self.armed:
                return CommandOutcome(MavResult.ACCEPTED)
            blocker = None if forced and not self.crashed else self.arming_blocker()
            if blocker is not None:
                return CommandOutcome(MavResult.TEMPORARILY_REJECTED, blocker)
            self._arm()
            return CommandOutcome(MavResult.ACCEPTED)
        if action == 0.0:
            if not self.armed:
                return CommandOutcome(MavResult.ACCEPTED)
            if not self.landed and not forced:
                return CommandOutcome(
                    MavResult.TEMPORARILY_REJECTED, "Disarming denied: not landed"
                )
            self._disarm("forced" if forced and not self.landed else "command")
            return CommandOutcome(MavResult.ACCEPTED)
        return CommandOutcome(MavResult.DENIED, "Arming/disarming: param1 must be 0 or 1")

    def _arm(self) -> None:
        self.armed = True
        self.armed_t = self.t
        self.flew_since_arming = False
        self._event("arm", self.mode.label)
        self._text("Armed by external command")
        self.fleet._arming_changed(self.index)
        self._enter_hold_point()
        self._refresh_reference()

    def _disarm(self, reason: str) -> None:
        self.armed = False
        self.failsafe = None
        self._event("disarm", reason)
        self._text(f"Disarmed ({reason})")
        self.fleet._arming_changed(self.index)
        self._refresh_reference()

    def _mode_blocker(self, mode: FlightMode) -> str | None:
        """Why PX4 would refuse to switch to `mode` now (None = it switches)."""
        if mode not in _CONTROLLABLE:
            needs = "a mission" if mode is FlightMode.AUTO_MISSION else "manual control input"
            return f"Switching to {mode.label} is currently not available: needs {needs}"
        if self.crashed:
            return f"Switching to {mode.label} is currently not available: vehicle crashed"
        if mode is not FlightMode.POSCTL and not self.position_valid():
            return f"Switching to {mode.label} is currently not available: no position estimate"
        if mode is FlightMode.OFFBOARD and not self.offboard_available():
            return (
                "Switching to Offboard is currently not available: "
                "no setpoint stream (>= 2 Hz for > 1 s)"
            )
        return None

    def _request_mode(self, mode: FlightMode) -> CommandOutcome:
        if mode is self.mode and self.failsafe is None:
            return CommandOutcome(MavResult.ACCEPTED)
        blocker = self._mode_blocker(mode)
        if blocker is not None:
            return CommandOutcome(MavResult.TEMPORARILY_REJECTED, blocker)
        self.failsafe = None  # a user mode change ends a failsafe
        self.fleet._deadline_changed(self.index)
        self._set_mode(mode, "command")
        return CommandOutcome(MavResult.ACCEPTED)

    def _do_set_mode(self, base_mode: float, main: float, sub: float) -> CommandOutcome:
        if not (math.isfinite(base_mode) and math.isfinite(main) and math.isfinite(sub)):
            return CommandOutcome(MavResult.DENIED, "Set mode: non-finite parameters")
        if not int(base_mode) & 1:  # MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            return CommandOutcome(
                MavResult.UNSUPPORTED, "Set mode: only PX4 custom modes are supported"
            )
        mode = FlightMode.from_custom(int(main), int(sub))
        if mode is None:
            return CommandOutcome(
                MavResult.TEMPORARILY_REJECTED,
                "Unsupported auto mode" if int(main) == 4 else "Unknown mode",
            )
        return self._request_mode(mode)

    def _takeoff(self, alt_amsl: float) -> CommandOutcome:
        if self.crashed or not self.position_valid():
            return CommandOutcome(
                MavResult.TEMPORARILY_REJECTED, self._mode_blocker(FlightMode.AUTO_TAKEOFF)
            )
        p = self.fleet.estimated_position(self.index)
        current_alt = self.home_alt_m - p[2]
        min_alt = current_alt + self.params["MIS_TAKEOFF_ALT"]
        if math.isfinite(alt_amsl) and alt_amsl - current_alt > _MAX_TAKEOFF_CLIMB_M:
            return CommandOutcome(MavResult.DENIED, "Takeoff denied: altitude out of range")
        if math.isfinite(alt_amsl) and alt_amsl >= min_alt:
            target = alt_amsl
        else:
            target = min_alt
            if math.isfinite(alt_amsl) and alt_amsl < min_alt - 0.1:
                self._text(
                    f"Using minimum takeoff altitude: {self.params['MIS_TAKEOFF_ALT']:.2f} m",
                    Severity.WARNING,
                )
        z = self.home_alt_m - target
        if self.mode is FlightMode.AUTO_TAKEOFF and abs(z - self.takeoff_z) < 0.01:
            return CommandOutcome(MavResult.ACCEPTED)  # a retransmission
        self.takeoff_z = z
        self.failsafe = None
        self.fleet._deadline_changed(self.index)
        self._set_mode(FlightMode.AUTO_TAKEOFF, "command")
        return CommandOutcome(MavResult.ACCEPTED)

    def _reposition(self, lat: float, lon: float, alt: float) -> CommandOutcome:
        """DO_REPOSITION: hold at a geodetic point (NaN keeps the current coordinate)."""
        if self.crashed or not self.position_valid() or not self.armed or self.landed:
            return CommandOutcome(MavResult.TEMPORARILY_REJECTED, "Reposition denied: not flying")
        target = self.fleet.estimated_position(self.index).copy()
        origin = self.fleet.origins[self.index]
        if math.isfinite(lat) and math.isfinite(lon):
            if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
                return CommandOutcome(MavResult.DENIED, "Reposition denied: bad coordinates")
            ned = geodetic_to_ned(np.array([lat, lon, self.fleet.home.alt_m]), self.fleet.home)
            target[:2] = ned[:2] - origin[:2]
        if math.isfinite(alt):
            target[2] = min(self.home_alt_m - alt, 0.0)
        if np.linalg.norm(target - self.fleet.estimated_position(self.index)) > _MAX_POSITION_M:
            return CommandOutcome(MavResult.DENIED, "Reposition denied: too far")
        self.failsafe = None
        self._set_mode(FlightMode.AUTO_LOITER, "reposition")
        self._hold = target
        self._refresh_reference()
        return CommandOutcome(MavResult.ACCEPTED)

    def accept_setpoint(self, sp: PositionSetpoint | AttitudeSetpoint) -> None:
        """A valid offboard setpoint arrived (any mode: it counts for the stream)."""
        t = self.t
        if t - self.sp_last_t > _STREAM_MAX_GAP_S:
            self.sp_stream_start_t = t
        self.sp_last_t = t
        self.sp_count += 1
        self.offboard_sp = sp
        resumed = self.stop_and_wait
        self.stop_and_wait = False
        self.fleet._deadline_moved_later(self.index)
        if self.failsafe == "offboard_hold" and self.offboard_available():
            # PX4 leaves a failsafe whose condition cleared during the hold delay.
            self.failsafe = None
            self.fleet._deadline_changed(self.index)
            self._text("Offboard signal regained", Severity.INFO)
            self._set_mode(FlightMode.OFFBOARD, "offboard regained")
            return
        if self.mode is FlightMode.OFFBOARD or resumed:
            self._refresh_reference()

    def reject_setpoint(self, reason: str) -> None:
        """A setpoint was refused: count it, stop and hold until a valid one comes."""
        self.rejects[reason] += 1
        if self.mode is FlightMode.OFFBOARD and not self.stop_and_wait:
            self.stop_and_wait = True
            self._enter_hold_point()
            self._refresh_reference()
        if self.t - self.last_reject_warn_t >= _REJECT_WARN_PERIOD_S:
            self.last_reject_warn_t = self.t
            total = sum(self.rejects.values())
            self._text(f"Offboard setpoint rejected: {reason} ({total} so far)", Severity.WARNING)

    def gcs_heartbeat(self) -> None:
        self.gcs_last_t = self.t
        if self.failsafe == "datalink":
            self.failsafe = None
            self._text("Data link regained", Severity.INFO)

    # -- time-driven logic -------------------------------------------------------------------

    def deadline(self) -> float:
        """Next time `timed` must run (offboard loss, end of the failsafe hold)."""
        if self.failsafe == "offboard_hold":
            return self.failsafe_t + self.params["COM_FAIL_ACT_T"]
        if self.mode is FlightMode.OFFBOARD and self.failsafe is None:
            return self.sp_last_t + self.params["COM_OF_LOSS_T"]
        return math.inf

    def timed(self) -> None:
        """Run the deadline checks (called by the fleet at or after `deadline()`)."""
        t = self.t
        prm = self.params
        if (
            self.failsafe is None
            and self.mode is FlightMode.OFFBOARD
            and t >= self.sp_last_t + prm["COM_OF_LOSS_T"]
        ):
            self.failsafe = "offboard_hold"
            self.failsafe_t = t
            hold_s = prm["COM_FAIL_ACT_T"]
            self._event("failsafe_hold", f"offboard lost; last setpoint at {self.sp_last_t:.4f} s")
            self._text(
                f"Failsafe activated: no offboard signal, hold for {hold_s:g} s", Severity.CRITICAL
            )
            self._set_mode(FlightMode.AUTO_LOITER, "offboard lost")
        elif self.failsafe == "offboard_hold" and t >= self.failsafe_t + prm["COM_FAIL_ACT_T"]:
            self.failsafe = "offboard_action"
            self._failsafe_action(int(prm["COM_OBL_RC_ACT"]), "offboard lost")
        self.fleet._deadline_changed(self.index)

    def _failsafe_action(self, action: int, why: str) -> None:
        """COM_OBL_RC_ACT / NAV_DLL_ACT style action (PX4 numbering of COM_OBL_RC_ACT)."""
        if action == 5:
            self._event("failsafe_action", f"{why}: hold")
            return
        if action in (6, 7):
            self._event("failsafe_action", f"{why}: disarm")
            self._text(f"Failsafe: {why}, disarming", Severity.EMERGENCY)
            self._disarm("failsafe")
            return
        mode = FlightMode.AUTO_RTL if action == 3 else FlightMode.AUTO_LAND  # 0-2: no RC here
        self._event("failsafe_action", f"{why}: {mode.label}")
        self._text(
            f"Failsafe: {why}, {'returning' if action == 3 else 'landing'}", Severity.CRITICAL
        )
        self._set_mode(mode, why)

    def tick(self) -> None:
        """Mode logic of the position loop (takeoff done, RTL phases, disarm, link loss)."""
        prm = self.params
        t = self.t
        if self.armed:
            if self.landed:
                disarm_land = prm["COM_DISARM_LAND"]
                disarm_prflt = prm["COM_DISARM_PRFLT"]
                if self.flew_since_arming and disarm_land > 0 and t - self.landed_t >= disarm_land:
                    self._disarm("auto disarm after landing")
                elif (
                    not self.flew_since_arming
                    and disarm_prflt > 0
                    and t - self.armed_t >= disarm_prflt
                ):
                    self._disarm("auto preflight disarming")
            elif self.mode is FlightMode.AUTO_TAKEOFF:
                z = self.fleet.estimated_position(self.index)[2]
                if abs(z - self.takeoff_z) <= prm["NAV_MC_ALT_RAD"]:
                    target = self._hold.copy()
                    target[2] = self.takeoff_z
                    self._set_mode(FlightMode.AUTO_LOITER, "takeoff complete")
                    self._hold = target  # loiter at the takeoff point, not where we are now
                    self._refresh_reference()
            elif self.mode is FlightMode.AUTO_RTL:
                self._rtl_tick()
            dll = int(prm["NAV_DLL_ACT"])
            if (
                dll
                and self.failsafe is None
                and math.isfinite(self.gcs_last_t)
                and t - self.gcs_last_t > prm["COM_DL_LOSS_T"]
            ):
                self.failsafe = "datalink"
                self._text("Failsafe activated: no connection to ground station", Severity.CRITICAL)
                self._failsafe_action({1: 5, 2: 3, 3: 4, 5: 7, 6: 7}.get(dll, 4), "data link lost")

    def _rtl_tick(self) -> None:
        p = self.fleet.estimated_position(self.index)
        if self.rtl_phase == "climb" and p[2] <= self._rtl_z + 0.5:
            self.rtl_phase = "return"
            self._refresh_reference()
        elif self.rtl_phase == "return" and math.hypot(p[0], p[1]) < 0.5:
            self.rtl_phase = "descend"
            self._refresh_reference()
        elif self.rtl_phase == "descend" and p[2] >= -self.params["RTL_DESCEND_ALT"] - 0.5:
            self.rtl_phase = "land"
            self._refresh_reference()

    def on_landed(self) -> None:
        self.landed = True
        self.landed_t = self.t
        self._event("landed")
        if self.armed and self.flew_since_arming:
            self._text("Landing detected")
        self._enter_hold_point()
        self._refresh_reference()

    def on_airborne(self) -> None:
        self.landed = False
        if self.armed:
            self.flew_since_arming = True
            self._event("takeoff")
            self._text("Takeoff detected")

    def on_crash(self, detail: str) -> None:
        self.crashed = True
        self._event("crash", detail)
        self._text(
            f"Critical failure detected: collision ({detail}), motors stopped", Severity.EMERGENCY
        )
        if self.armed:
            self._disarm("crash")
        self._refresh_reference()


# --- the fleet --------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Telemetry:
    """One vehicle's state as its autopilot reports it (estimates; local NED; SI units)."""

    time_boot_ms: int
    position: tuple[float, float, float]  # local NED, m
    velocity: tuple[float, float, float]  # m/s
    quaternion: tuple[float, float, float, float]  # (w, x, y, z)
    euler: tuple[float, float, float]  # roll, pitch, yaw, rad
    rates: tuple[float, float, float]  # body, rad/s
    acceleration: tuple[float, float, float]  # local NED, m/s^2 (specific force + g not removed)
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    home_lat_deg: float
    home_lon_deg: float
    home_alt_m: float
    mode: FlightMode
    armed: bool
    landed_state: LandedState
    system_status: int  # MAV_STATE
    armable: bool
    position_valid: bool
    battery_remaining: float  # 0..1
    battery_voltage_v: float
    battery_current_a: float
    thrust: float  # normalised collective


class Fleet:
    """N simulated PX4-like quadrotors stepped together at the physics rate.

    Each vehicle lives in its own local NED frame whose origin is `origins[i]` (scenario
    frame, on the ground below its spawn point); `positions_scenario()` gives ground truth in
    the scenario frame. The shell (MAVLink server) feeds commands and setpoints with
    `command`, `set_position_target`, `set_attitude_target`, reads `telemetry(i)` and
    drains `pop_texts(i)` and `drain_events()`.
    """

    def __init__(
        self,
        sitl: SitlConfig,
        origins: ArrayLike,
        *,
        world: World | None = None,
        rng: np.random.Generator | None = None,
        yaw_rad: ArrayLike | None = None,
    ) -> None:
        o = np.atleast_2d(np.asarray(origins, dtype=np.float64))
        if o.ndim != 2 or o.shape[1] != 3 or not np.all(np.isfinite(o)):
            raise ValueError(f"Fleet: origins must be finite (N, 3), got shape {o.shape}")
        self.sitl = sitl
        self.n = int(o.shape[0])
        self.origins = frozen_array(o, (self.n, 3))
        self.world = world
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.quad = QuadrotorParams.from_config(sitl)
        self.home = GeoOrigin.from_config(sitl)
        self.dt = 1.0 / sitl.physics_rate_hz
        self.rate_every = max(1, round(sitl.physics_rate_hz / sitl.rate_loop_hz))
        self.pos_every = max(1, round(sitl.physics_rate_hz / sitl.position_loop_hz))
        self.t = 0.0
        self._k = 0
        state = FleetState.at_rest(self.n, yaw_rad)
        self._x = np.array(state.x)
        self._contact = np.ones(self.n, dtype=bool)
        self._contact_since = np.zeros(self.n)
        self._air_since = np.full(self.n, math.inf)
        n = self.n
        self._w_cmd = np.zeros((4, n))
        self._throttle = np.zeros((n, 4))
        self._wind_mean = np.asarray(sitl.wind_mps, dtype=np.float64)
        self._gust = np.zeros((n, 3))
        self._wind_rows = np.tile(self._wind_mean[:, None], (1, n))
        self._moment_rows = np.zeros((3, n))
        self._est_p = np.zeros((n, 3))
        self._est_v = np.zeros((n, 3))
        self._est_q = np.array(state.quaternion)
        # Geodetic views for telemetry: home is fixed; the estimate's, computed for the whole
        # fleet when first asked after an estimator update (streams ask ~50 times per update).
        self._home_lla = ned_to_geodetic(self.origins * np.array([1.0, 1.0, 0.0]), self.home)
        self._est_lla: NDArray[np.float64] | None = None
        # Controller memory.
        self._vel_int = np.zeros((n, 3))
        self._rate_int = np.zeros((n, 3))
        self._q_sp = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
        self._thrust = np.zeros(n)
        self._yaw_hold = np.array(self._yaw_of(self._est_q))
        self._yaw_rate_ff = np.full(n, math.nan)
        self._acc_cmd = np.zeros((n, 3))
        # References (struct of arrays, written when a commander's reference changes).
        self._kind = np.zeros(n, dtype=np.int8)
        self._pos_sp = np.full((n, 3), math.nan)
        self._vel_sp = np.full((n, 3), math.nan)
        self._acc_sp = np.full((n, 3), math.nan)
        self._yaw_sp = np.full(n, math.nan)
        self._yawrate_sp = np.full(n, math.nan)
        self._vxy_max = np.full(n, math.inf)
        self._vz_up = np.full(n, math.inf)
        self._vz_down = np.full(n, math.inf)
        self._att_q = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
        self._att_rates = np.full((n, 3), math.nan)
        self._att_use_rates = np.zeros(n, dtype=bool)
        self._att_thrust = np.zeros(n)
        self._armed = np.zeros(n, dtype=bool)
        self._landed = np.ones(n, dtype=bool)
        self._armed_t = np.full(n, -math.inf)
        self._battery = np.ones(n)
        self._crashed = np.zeros(n, dtype=bool)
        self._ground_idle = np.zeros(n, dtype=bool)
        self._motors_off = np.ones(n, dtype=bool)
        self._prev_contact = self._contact.copy()
        self._battery_ticks = 0
        self._events: list[Event] = []
        self._deadlines = np.full(n, math.inf)
        self._next_deadline = math.inf
        self.params = [
            ParamStore(param_table(sitl, self.quad.hover_throttle, i + 1)) for i in range(n)
        ]
        self._param_versions = [-1] * n
        self._gains = Gains.from_params(self.params)
        self.commanders = [Commander(self, i, self.params[i]) for i in range(n)]
        for c in self.commanders:
            c._enter_hold_point()
            c._refresh_reference()

    @classmethod
    def from_config(cls, cfg: ScenarioConfig, rng: np.random.Generator | None = None) -> Fleet:
        """The vehicles of a scenario at their spawn points (vehicle 0 = leader)."""
        from companion.frames import local_origins

        return cls(
            cfg.sitl,
            local_origins(cfg),
            world=World.from_config(cfg),
            rng=rng if rng is not None else np.random.default_rng(cfg.swarm.seed),
        )

    # -- state access ------------------------------------------------------------------------

    @property
    def state(self) -> FleetState:
        """Ground truth, each vehicle in its local frame."""
        return FleetState(self._x, self._contact)

    def positions_scenario(self) -> NDArray[np.float64]:
        """(N, 3) ground-truth positions in the scenario frame."""
        return self._x[P_ROWS].T + self.origins

    @staticmethod
    def _yaw_of(q: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.arctan2(
            2.0 * (q[:, 0] * q[:, 3] + q[:, 1] * q[:, 2]), 1.0 - 2.0 * (q[:, 2] ** 2 + q[:, 3] ** 2)
        )

    def estimated_position(self, i: int) -> NDArray[np.float64]:
        return self._est_p[i].copy()

    def estimated_velocity(self, i: int) -> NDArray[np.float64]:
        return self._est_v[i].copy()

    def estimated_yaw(self, i: int) -> float:
        q = self._est_q[i]
        return math.atan2(2.0 * (q[0] * q[3] + q[1] * q[2]), 1.0 - 2.0 * (q[2] ** 2 + q[3] ** 2))

    def battery_remaining(self, i: int) -> float:
        return float(self._battery[i])

    def crashed(self, i: int) -> bool:
        return bool(self._crashed[i])

    def rejects(self, i: int) -> Counter[str]:
        """Setpoints refused so far, by reason."""
        return self.commanders[i].rejects

    def drain_events(self) -> list[Event]:
        out, self._events = self._events, []
        return out

    def pop_texts(self, i: int) -> list[tuple[Severity, str]]:
        texts = self.commanders[i].texts
        out = list(texts)
        texts.clear()
        return out

    # -- inputs ------------------------------------------------------------------------------

    def command(self, i: int, command: int, params: tuple[float, ...]) -> CommandOutcome:
        """A COMMAND_LONG/COMMAND_INT for vehicle i (params 1..7, NaN where unset)."""
        if len(params) != 7:
            raise ValueError(f"command: expected 7 parameters, got {len(params)}")
        outcome = self.commanders[i].handle_command(command, tuple(float(p) for p in params))
        if outcome.text and outcome.result is not MavResult.ACCEPTED:
            self.commanders[i]._text(outcome.text, outcome.severity)
        return outcome

    def set_position_target(
        self, i: int, type_mask: int, frame: int, values: ArrayLike
    ) -> str | None:
        """SET_POSITION_TARGET_LOCAL_NED for vehicle i; the rejection reason or None."""
        c = self.commanders[i]
        sp = position_target(type_mask, frame, values, self._est_p[i], self.estimated_yaw(i))
        if isinstance(sp, str):
            c.reject_setpoint(sp)
            return sp
        c.accept_setpoint(sp)
        return None

    def set_attitude_target(
        self,
        i: int,
        type_mask: int,
        q: ArrayLike,
        rates: ArrayLike,
        thrust: float,
        thrust_body: ArrayLike | None = None,
    ) -> str | None:
        """SET_ATTITUDE_TARGET for vehicle i; the rejection reason or None."""
        c = self.commanders[i]
        sp = attitude_target(type_mask, q, rates, thrust, thrust_body)
        if isinstance(sp, str):
            c.reject_setpoint(sp)
            return sp
        c.accept_setpoint(sp)
        return None

    def gcs_heartbeat(self, i: int) -> None:
        self.commanders[i].gcs_heartbeat()

    # -- commander callbacks -------------------------------------------------------------------

    def _reference_changed(self, i: int) -> None:
        r = self.commanders[i].reference
        self._kind[i] = r.kind
        self._pos_sp[i] = r.position
        self._vel_sp[i] = r.velocity
        self._acc_sp[i] = r.acceleration
        self._yaw_sp[i] = r.yaw
        self._yawrate_sp[i] = r.yaw_rate
        self._vxy_max[i] = r.vxy_max
        self._vz_up[i] = r.vz_up
        self._vz_down[i] = r.vz_down
        self._att_q[i] = r.quaternion
        self._att_rates[i] = r.rates
        self._att_use_rates[i] = r.use_rates
        self._att_thrust[i] = r.thrust
        self._motors_off[i] = r.kind == KIND_IDLE or not self._armed[i] or self._crashed[i]

    def _mode_changed(self, i: int) -> None:
        self._vel_int[i] = 0.0
        self._yaw_hold[i] = self.estimated_yaw(i)
        self._deadline_changed(i)

    def _arming_changed(self, i: int) -> None:
        c = self.commanders[i]
        self._armed[i] = c.armed
        self._armed_t[i] = c.armed_t
        self._motors_off[i] = c.reference.kind == KIND_IDLE or not c.armed or self._crashed[i]
        self._vel_int[i] = 0.0
        self._rate_int[i] = 0.0

    def _deadline_changed(self, i: int) -> None:
        d = self.commanders[i].deadline()
        self._deadlines[i] = d
        self._next_deadline = min(self._next_deadline, d)

    def _deadline_moved_later(self, i: int) -> None:
        # Only later: the cached minimum stays a safe (early) bound, recomputed when reached.
        self._deadlines[i] = self.commanders[i].deadline()

    # -- simulation ----------------------------------------------------------------------------

    def step(self, n_steps: int = 1) -> None:
        """Advance the whole fleet by n_steps physics steps."""
        dt = self.dt
        quad = self.quad
        for _ in range(n_steps):
            k = self._k
            if k % self.pos_every == 0:
                self._position_tick()
            if k % self.rate_every == 0:
                self._rate_tick()
            self._x, self._contact = integrate(
                self._x, self._w_cmd, self._wind_rows, self._moment_rows, dt, quad
            )
            self._k = k + 1
            self.t = self._k * dt
            if self.t >= self._next_deadline:
                self._run_deadlines()

    def run_for(self, seconds: float) -> None:
        """Advance by (the nearest whole number of physics steps in) `seconds`."""
        self.step(max(0, round(seconds / self.dt)))

    def _run_deadlines(self) -> None:
        due = np.nonzero(self._deadlines <= self.t)[0]
        for i in due:
            self.commanders[int(i)].timed()
        for i in due:
            self._deadlines[i] = self.commanders[int(i)].deadline()
        self._next_deadline = float(np.min(self._deadlines))

    def _update_estimates(self, dt_pos: float) -> None:
        s = self.sitl
        x = self._x
        self._est_p = x[P_ROWS].T.copy()
        self._est_v = x[V_ROWS].T.copy()
        if s.noise_position_m > 0:
            self._est_p += s.noise_position_m * self.rng.standard_normal((self.n, 3))
        if s.noise_velocity_mps > 0:
            self._est_v += s.noise_velocity_mps * self.rng.standard_normal((self.n, 3))
        self._est_lla = None

    def _position_tick(self) -> None:
        dt_pos = self.pos_every * self.dt
        self._update_estimates(dt_pos)
        self._land_detector()
        for c in self.commanders:
            if c.armed:  # disarmed vehicles have no timed mode logic
                c.tick()
        self._refresh_gains()
        self._battery_ticks += 1
        if self._battery_ticks == 10:  # 10 Hz is plenty for the charge
            self._battery_tick(10 * dt_pos)
            self._battery_ticks = 0
        if self.world is not None and self.n > 1:
            self._vehicle_contacts()
        # Yaw: a given yaw wins, else integrate a given yaw rate, else hold.
        has_yaw = np.isfinite(self._yaw_sp)
        has_rate = np.isfinite(self._yawrate_sp)
        self._yaw_hold = np.where(
            has_yaw,
            self._yaw_sp,
            np.where(
                has_rate,
                self._yaw_hold + np.where(has_rate, self._yawrate_sp, 0.0) * dt_pos,
                self._yaw_hold,
            ),
        )
        body_z, thrust, vel_int, acc = position_control(
            self._est_p,
            self._est_v,
            self._pos_sp,
            self._vel_sp,
            self._acc_sp,
            self._vxy_max,
            self._vz_up,
            self._vz_down,
            self._gains,
            self._vel_int,
            dt_pos,
        )
        q_sp = bodyz_to_quat(body_z, self._yaw_hold)
        position = self._kind == KIND_POSITION
        attitude = self._kind == KIND_ATTITUDE
        # Landed and not asked to climb (or still spooling up): motors idle, integrators reset.
        on_ground = self._armed & self._landed
        if on_ground.any():
            climb = self._climb_requested()
            spooling = self.t - self._armed_t < self._gains.spoolup_s
            self._ground_idle = on_ground & (~climb | spooling)
        elif self._ground_idle.any():
            self._ground_idle = on_ground
        self._vel_int = np.where((position & ~self._ground_idle)[:, None], vel_int, 0.0)
        self._q_sp = np.where(position[:, None], q_sp, self._att_q)
        self._thrust = np.where(position, thrust, self._att_thrust)
        self._yaw_rate_ff = np.where(
            position, self._yawrate_sp, np.where(attitude, self._yawrate_sp, math.nan)
        )
        self._acc_cmd = acc

    def _climb_requested(self) -> NDArray[np.bool_]:
        z = self._est_p[:, 2]
        pz, vz, az = self._pos_sp[:, 2], self._vel_sp[:, 2], self._acc_sp[:, 2]
        has_p, has_v = np.isfinite(pz), np.isfinite(vz)
        by_pos = has_p & (np.where(has_p, pz, 0.0) < z - 0.1)
        by_vel = ~has_p & has_v & (np.where(has_v, vz, 0.0) < -0.05)
        by_acc = ~has_p & ~has_v & (np.where(np.isfinite(az), az, 0.0) < -0.5)
        position = self._kind == KIND_POSITION
        direct = (self._kind == KIND_ATTITUDE) | (self._kind == KIND_RATES)
        return (position & (by_pos | by_vel | by_acc)) | (direct & (self._att_thrust > 0.05))

    def _rate_tick(self) -> None:
        dt_rate = self.rate_every * self.dt
        x = self._x
        q = np.ascontiguousarray(x[Q_ROWS].T)
        omega = np.ascontiguousarray(x[W_ROWS].T)
        if self.sitl.noise_attitude_rad > 0:
            half = 0.5 * self.sitl.noise_attitude_rad * self.rng.standard_normal((self.n, 3))
            dq = np.concatenate([np.ones((self.n, 1)), half], axis=1)
            q = quat_mul(q, dq / np.linalg.norm(dq, axis=1, keepdims=True))
        self._est_q = q
        torque, self._rate_int = attitude_rate_control(
            q,
            omega,
            self._q_sp,
            self._yaw_rate_ff,
            self._att_rates,
            self._att_use_rates,
            self._gains,
            self.quad.inertia_kg_m2,
            self._rate_int,
            dt_rate,
        )
        u = mix(self._thrust, torque, self.quad)
        idle = self._ground_idle
        off = self._motors_off
        u = np.where(idle[:, None], _IDLE_THROTTLE, u)
        u = np.where(off[:, None], 0.0, u)
        self._rate_int = np.where((idle | off)[:, None], 0.0, self._rate_int)
        self._throttle = u
        # u is in [0, 1] here; thrust-linear ESC: omega = omega_max sqrt(u).
        self._w_cmd = self.quad.rotor_speed_max_rad_s * np.sqrt(u.T)
        s = self.sitl
        if s.gust_std_mps > 0:
            self._gust = gust_step(self._gust, dt_rate, s.gust_tau_s, s.gust_std_mps, self.rng)
            self._wind_rows = (self._wind_mean + self._gust).T.copy()
        if self.world is not None and self.world.obstacles:
            self._obstacle_contacts()

    def _land_detector(self) -> None:
        t = self.t
        contact = self._contact
        changed = contact != self._prev_contact
        if changed.any():
            self._prev_contact = contact.copy()
            self._contact_since = np.where(changed & contact, t, self._contact_since)
            self._air_since = np.where(changed & ~contact, t, self._air_since)
        pending = contact != self._landed
        if not pending.any():
            return
        for i in np.nonzero(pending)[0]:
            i = int(i)
            if contact[i] and t - self._contact_since[i] >= _LANDED_AFTER_S:
                self._landed[i] = True
                self.commanders[i].on_landed()
            elif not contact[i] and t - self._air_since[i] >= _AIRBORNE_AFTER_S:
                self._landed[i] = False
                self.commanders[i].on_airborne()

    def _refresh_gains(self) -> None:
        versions = [p.version for p in self.params]
        if versions != self._param_versions:
            self._param_versions = versions
            self._gains = Gains.from_params(self.params)
            for c in self.commanders:
                c._refresh_reference()  # limits in the references come from parameters
                self._deadline_changed(c.index)

    def _battery_tick(self, dt: float) -> None:
        # Charge drains with thrust: a full battery lasts battery_duration_s at hover.
        load = np.sum(self._throttle, axis=1) / (4.0 * self.quad.hover_throttle)
        self._battery = np.maximum(self._battery - load * dt / self.sitl.battery_duration_s, 0.0)

    def _obstacle_contacts(self) -> None:
        assert self.world is not None
        pts = self.positions_scenario()
        hit = self.world.obstacle_contacts(pts) & ~self._crashed
        for i in np.nonzero(hit)[0]:
            k = int(self.world.nearest_obstacle(pts[i : i + 1])[0])
            p = pts[i]
            self._crash(
                int(i), "collision", f"obstacle {k} at ({p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f})"
            )

    def _vehicle_contacts(self) -> None:
        assert self.world is not None
        for i, j in self.world.vehicle_contacts(self.positions_scenario()):
            if self._crashed[i] and self._crashed[j]:
                continue
            self._events.append(Event(self.t, i, "vehicle_contact", f"vehicles {i} and {j}"))
            for v in (i, j):
                if not self._crashed[v]:
                    self._crash(v, "vehicle_contact", f"with vehicle {j if v == i else i}")

    def _crash(self, i: int, kind: str, detail: str) -> None:
        self._crashed[i] = True
        self._motors_off[i] = True
        if kind == "collision":
            self._events.append(Event(self.t, i, "collision", detail))
        self.commanders[i].on_crash(detail)
        self._armed[i] = False

    # -- telemetry -----------------------------------------------------------------------------

    def telemetry(self, i: int) -> Telemetry:
        """The autopilot's view of vehicle i, for the MAVLink streams."""
        c = self.commanders[i]
        p = self._est_p[i]
        v = self._est_v[i]
        q = self._est_q[i]
        w, x, y, z = (float(a) for a in q)
        roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
        pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
        yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        if self._est_lla is None:
            self._est_lla = ned_to_geodetic(self.origins + self._est_p, self.home)
        lla, home = self._est_lla[i], self._home_lla[i]
        rates = self._x[W_ROWS, i]
        if c.crashed:
            status = 6  # MAV_STATE_EMERGENCY
        elif not c.position_valid():
            status = 0  # MAV_STATE_UNINIT while the estimator initialises
        elif c.armed:
            status = 5 if c.failsafe else 4  # CRITICAL in a failsafe, else ACTIVE
        else:
            status = 3  # STANDBY
        rem = float(self._battery[i])
        thrust = float(np.mean(self._throttle[i]))
        return Telemetry(
            time_boot_ms=int(self.t * 1000.0),
            position=(float(p[0]), float(p[1]), float(p[2])),
            velocity=(float(v[0]), float(v[1]), float(v[2])),
            quaternion=(w, x, y, z),
            euler=(roll, pitch, yaw),
            rates=(float(rates[0]), float(rates[1]), float(rates[2])),
            acceleration=(
                float(self._acc_cmd[i, 0]),
                float(self._acc_cmd[i, 1]),
                float(self._acc_cmd[i, 2]),
            ),
            lat_deg=float(lla[0]),
            lon_deg=float(lla[1]),
            alt_amsl_m=float(lla[2]),
            home_lat_deg=float(home[0]),
            home_lon_deg=float(home[1]),
            home_alt_m=float(home[2]),
            mode=c.mode,
            armed=c.armed,
            landed_state=c.landed_state(),
            system_status=status,
            armable=c.arming_blocker() is None,
            position_valid=c.position_valid(),
            battery_remaining=rem,
            battery_voltage_v=4.0 * (3.5 + 0.7 * rem),  # 4S pack, linear discharge curve
            battery_current_a=0.5 + 30.0 * thrust,
            thrust=thrust,
        )

    def truth_row(self) -> NDArray[np.float64]:
        """(N, 14) ground truth in the scenario frame: x y z vx vy vz qw qx qy qz p q r armed."""
        x = self._x
        return np.column_stack(
            [self.positions_scenario(), x[V_ROWS].T, x[Q_ROWS].T, x[W_ROWS].T, self._armed]
        )
