"""Quadrotor rigid-body dynamics of a whole fleet (paper eq. 1-2), integrated with RK4.

Per vehicle, in its local NED frame (gravity +e3, body FRD, thrust along -R e3):

    p' = v
    m v' = m g e3 - F R e3 - c_d (v - w)              (1), w = wind velocity, c_d linear drag
    q' = 1/2 q ⊗ (0, Omega)                           (R = R(q), q = (w, x, y, z))
    J Omega' = -Omega x J Omega + M + M_d              (2), J = diag(Jxx, Jyy, Jzz)
    omega_k' = (omega_cmd,k - omega_k) / tau_m         first-order motors, k = 1..4
    f_k = k_f omega_k^2,  F = sum f_k,  M = B[1:] f    thrust and moments of the four rotors

Motors are numbered as PX4's quadrotor X airframe: 1 front right and 2 rear left spin
counter-clockwise seen from above, 3 front left and 4 rear right clockwise. A rotor at body
(x, y) pushing f up (along -z) gives the moment (-y f, x f, s k_m f), s = +1 for a
counter-clockwise rotor (its drag torque on the airframe turns it clockwise seen from above,
i.e. positively about FRD z). The ESC is thrust-linear: a normalised command u in [0, 1] asks
for the rotor speed omega_max sqrt(u), hence the steady thrust u k_f omega_max^2.

The state of N vehicles is a struct of arrays, `FleetState.x` of shape (17, N): rows
p (3), v (3), q (4), Omega (3), rotor speeds (4). Small fleets are integrated vehicle by vehicle
with Python floats, large ones with numpy rows; both run the same derivative function, so they
agree to round-off (a unit test checks it). The ground is the plane z = 0 of each local frame:
a vehicle that touches it and is not pushed up rests there (zero velocity and rates, level
attitude, yaw kept), so nothing falls through the floor.

Pure: no I/O, no clocks; randomness (wind gusts) only through a `numpy.random.Generator`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.arrays import frozen_array
from companion.so3 import quat_to_rot

if TYPE_CHECKING:
    from companion.config import SitlConfig

__all__ = [
    "GRAVITY",
    "MOTOR_SPIN",
    "STATE_ROWS",
    "FleetState",
    "QuadrotorParams",
    "angular_momentum",
    "gust_step",
    "integrate",
    "mechanical_energy",
    "step",
]

GRAVITY = 9.80665  # m/s^2, standard gravity (+e3 in NED)
STATE_ROWS = 17
# Row slices of the packed state.
P_ROWS, V_ROWS, Q_ROWS, W_ROWS, ROTOR_ROWS = (
    slice(0, 3),
    slice(3, 6),
    slice(6, 10),
    slice(10, 13),
    slice(13, 17),
)
# PX4 quad X: (x, y) directions of the arms (front right, rear left, front left, rear right).
_ARM_DIRECTIONS = np.array([[1.0, 1.0], [-1.0, -1.0], [1.0, -1.0], [-1.0, 1.0]]) / math.sqrt(2.0)
MOTOR_SPIN = np.array([1.0, 1.0, -1.0, -1.0])  # +1 counter-clockwise seen from above
# Fleets up to this size are integrated with Python floats: numpy's per-call overhead
# (~0.5 us) dominates arrays this small, and the float path is ~10x faster per vehicle.
_SCALAR_MAX_VEHICLES = 5


@dataclass(frozen=True, slots=True, eq=False)
class QuadrotorParams:
    """Physical parameters of one airframe (defaults: PX4's x500 Gazebo model)."""

    mass_kg: float = 2.0
    inertia_kg_m2: NDArray[np.float64] = field(
        default_factory=lambda: np.array([0.02166667, 0.02166667, 0.04])
    )  # (3,), principal moments Jxx, Jyy, Jzz about the FRD body axes
    arm_length_m: float = 0.246  # centre to rotor axis
    thrust_coeff: float = 8.54858e-6  # k_f, N / (rad/s)^2
    torque_coeff_m: float = 0.016  # k_m, yaw drag moment per newton of thrust, m
    motor_tau_s: float = 0.0125  # first-order rotor-speed time constant
    rotor_speed_max_rad_s: float = 1000.0
    drag_coeff_ns_m: float = 0.1  # c_d, linear translational drag, N / (m/s)
    gravity_mps2: float = GRAVITY
    # Derived (filled in __post_init__).
    allocation: NDArray[np.float64] = field(init=False)  # (4, 4): [F, Mx, My, Mz] = B f
    allocation_inverse: NDArray[np.float64] = field(init=False)
    mixer: NDArray[np.float64] = field(init=False)  # (3, 4): motor throttle per N m of torque
    _scalars: tuple[float, ...] = field(init=False, repr=False)
    _blocks: tuple[NDArray[np.float64], ...] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "inertia_kg_m2", frozen_array(self.inertia_kg_m2, (3,)))
        for name in (
            "mass_kg",
            "arm_length_m",
            "thrust_coeff",
            "torque_coeff_m",
            "motor_tau_s",
            "rotor_speed_max_rad_s",
            "gravity_mps2",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"QuadrotorParams.{name}: expected > 0, got {value!r}")
        if not (math.isfinite(self.drag_coeff_ns_m) and self.drag_coeff_ns_m >= 0):
            raise ValueError(
                f"QuadrotorParams.drag_coeff_ns_m: expected >= 0, got {self.drag_coeff_ns_m!r}"
            )
        if not np.all(self.inertia_kg_m2 > 0):
            raise ValueError(
                f"QuadrotorParams.inertia_kg_m2: expected > 0, got {self.inertia_kg_m2}"
            )
        xy = _ARM_DIRECTIONS * self.arm_length_m
        B = np.vstack(
            [np.ones(4), -xy[:, 1], xy[:, 0], self.torque_coeff_m * MOTOR_SPIN]
        )  # thrust, roll, pitch, yaw rows
        object.__setattr__(self, "allocation", frozen_array(B, (4, 4)))
        object.__setattr__(self, "allocation_inverse", frozen_array(np.linalg.inv(B), (4, 4)))
        f_max = self.thrust_coeff * self.rotor_speed_max_rad_s**2
        object.__setattr__(self, "mixer", frozen_array(np.linalg.inv(B)[:, 1:].T / f_max, (3, 4)))
        Jx, Jy, Jz = (float(v) for v in self.inertia_kg_m2)
        scalars = (
            self.thrust_coeff,
            self.mass_kg,
            Jx,
            Jy,
            Jz,
            self.arm_length_m / math.sqrt(2.0),
            self.torque_coeff_m,
            self.gravity_mps2,
            self.drag_coeff_ns_m / self.mass_kg,
            1.0 / self.motor_tau_s,
        )
        object.__setattr__(self, "_scalars", scalars)
        object.__setattr__(self, "_blocks", _block_operators(B * self.thrust_coeff, (Jx, Jy, Jz)))

    @property
    def max_motor_thrust_n(self) -> float:
        """Thrust of one rotor at full speed, N."""
        return self.thrust_coeff * self.rotor_speed_max_rad_s**2

    @property
    def max_thrust_n(self) -> float:
        """Collective thrust at full throttle, N."""
        return 4.0 * self.max_motor_thrust_n

    @property
    def hover_throttle(self) -> float:
        """Normalised collective command that holds the weight, m g / F_max (PX4 MPC_THR_HOVER)."""
        return self.mass_kg * self.gravity_mps2 / self.max_thrust_n

    @property
    def hover_rotor_speed_rad_s(self) -> float:
        return self.rotor_speed_max_rad_s * math.sqrt(self.hover_throttle)

    @classmethod
    def from_config(cls, sitl: SitlConfig) -> QuadrotorParams:
        """The airframe described by a `[sitl]` section."""
        return cls(
            mass_kg=sitl.mass_kg,
            inertia_kg_m2=np.array(sitl.inertia_kg_m2, dtype=np.float64),
            arm_length_m=sitl.arm_length_m,
            thrust_coeff=sitl.thrust_coeff,
            torque_coeff_m=sitl.torque_coeff_m,
            motor_tau_s=sitl.motor_tau_s,
            rotor_speed_max_rad_s=sitl.rotor_speed_max_rad_s,
            drag_coeff_ns_m=sitl.drag_coeff_ns_m,
        )

    def rotor_speed_command(self, throttle: NDArray[np.float64]) -> NDArray[np.float64]:
        """Rotor-speed targets (rad/s) of normalised motor commands u in [0, 1] (any shape)."""
        u = np.clip(throttle, 0.0, 1.0)
        return self.rotor_speed_max_rad_s * np.sqrt(u)


@dataclass(frozen=True, slots=True, eq=False)
class FleetState:
    """Ground truth of N vehicles, each in its own local NED frame (struct of arrays)."""

    x: NDArray[np.float64]  # (17, N): p, v, q (w, x, y, z), Omega (body FRD), rotor speeds
    contact: NDArray[np.bool_]  # (N,), resting on the ground

    def __post_init__(self) -> None:
        x = frozen_array(self.x, (STATE_ROWS, None))
        object.__setattr__(self, "x", x)
        c = np.array(self.contact, dtype=bool, copy=True).reshape(x.shape[1])
        c.setflags(write=False)
        object.__setattr__(self, "contact", c)

    @classmethod
    def at_rest(cls, n: int, yaw_rad: ArrayLike | None = None) -> FleetState:
        """N vehicles standing on the ground at their local origins, motors stopped."""
        if n < 1:
            raise ValueError(f"FleetState.at_rest: expected at least one vehicle, got {n}")
        yaw = (
            np.zeros(n)
            if yaw_rad is None
            else np.broadcast_to(np.asarray(yaw_rad, np.float64), (n,))
        )
        x = np.zeros((STATE_ROWS, n))
        x[6] = np.cos(yaw / 2)
        x[9] = np.sin(yaw / 2)
        return cls(x, np.ones(n, dtype=bool))

    @classmethod
    def from_arrays(
        cls,
        position: ArrayLike,
        velocity: ArrayLike | None = None,
        quaternion: ArrayLike | None = None,
        rates: ArrayLike | None = None,
        rotor_speed: ArrayLike | None = None,
    ) -> FleetState:
        """Build a state from per-vehicle rows: position (N, 3) and optional others."""
        p = np.atleast_2d(np.asarray(position, dtype=np.float64))
        n = p.shape[0]
        x = np.zeros((STATE_ROWS, n))
        x[P_ROWS] = p.T
        if velocity is not None:
            x[V_ROWS] = np.broadcast_to(np.asarray(velocity, np.float64), (n, 3)).T
        q = np.array([1.0, 0, 0, 0]) if quaternion is None else np.asarray(quaternion, np.float64)
        q = np.broadcast_to(q, (n, 4))
        x[Q_ROWS] = (q / np.linalg.norm(q, axis=1, keepdims=True)).T
        if rates is not None:
            x[W_ROWS] = np.broadcast_to(np.asarray(rates, np.float64), (n, 3)).T
        if rotor_speed is not None:
            x[ROTOR_ROWS] = np.broadcast_to(np.asarray(rotor_speed, np.float64), (n, 4)).T
        return cls(x, np.zeros(n, dtype=bool))

    @property
    def n(self) -> int:
        return int(self.x.shape[1])

    @property
    def position(self) -> NDArray[np.float64]:
        """(N, 3) local NED, m."""
        return self.x[P_ROWS].T

    @property
    def velocity(self) -> NDArray[np.float64]:
        """(N, 3) local NED, m/s."""
        return self.x[V_ROWS].T

    @property
    def quaternion(self) -> NDArray[np.float64]:
        """(N, 4) body FRD -> NED, (w, x, y, z)."""
        return self.x[Q_ROWS].T

    @property
    def rates(self) -> NDArray[np.float64]:
        """(N, 3) body angular velocity Omega, FRD, rad/s."""
        return self.x[W_ROWS].T

    @property
    def rotor_speed(self) -> NDArray[np.float64]:
        """(N, 4) rad/s, PX4 motor order."""
        return self.x[ROTOR_ROWS].T


def _derivative(
    x: Any, w_cmd: Any, wind: Any, moment: Any, c: tuple[float, ...]
) -> tuple[Any, ...]:
    """Right-hand side of eq. (1)-(2) plus motors, for floats or numpy rows alike.

    Only + - * / appear, so the same code serves a single vehicle as Python floats and a
    fleet as (N,) rows. Returns the 17 derivative components.
    """
    px, py, pz, vx, vy, vz, qw, qx, qy, qz, wx, wy, wz, r1, r2, r3, r4 = x
    kf, m, Jx, Jy, Jz, l, km, g, cd_m, inv_tau = c
    f1, f2, f3, f4 = kf * r1 * r1, kf * r2 * r2, kf * r3 * r3, kf * r4 * r4
    a_t = (f1 + f2 + f3 + f4) / m
    # Third column of R(q): the body z axis in NED.
    bzx = 2.0 * (qx * qz + qw * qy)
    bzy = 2.0 * (qy * qz - qw * qx)
    bzz = qw * qw - qx * qx - qy * qy + qz * qz
    ax = -a_t * bzx - cd_m * (vx - wind[0])
    ay = -a_t * bzy - cd_m * (vy - wind[1])
    az = g - a_t * bzz - cd_m * (vz - wind[2])
    dqw = 0.5 * (-qx * wx - qy * wy - qz * wz)
    dqx = 0.5 * (qw * wx + qy * wz - qz * wy)
    dqy = 0.5 * (qw * wy - qx * wz + qz * wx)
    dqz = 0.5 * (qw * wz + qx * wy - qy * wx)
    Mx = l * (-f1 + f2 + f3 - f4) + moment[0]
    My = l * (f1 - f2 + f3 - f4) + moment[1]
    Mz = km * (f1 + f2 - f3 - f4) + moment[2]
    dwx = (Mx - (Jz - Jy) * wy * wz) / Jx
    dwy = (My - (Jx - Jz) * wz * wx) / Jy
    dwz = (Mz - (Jy - Jx) * wx * wy) / Jz
    c1, c2, c3, c4 = w_cmd
    return (
        vx,
        vy,
        vz,
        ax,
        ay,
        az,
        dqw,
        dqx,
        dqy,
        dqz,
        dwx,
        dwy,
        dwz,
        (c1 - r1) * inv_tau,
        (c2 - r2) * inv_tau,
        (c3 - r3) * inv_tau,
        (c4 - r4) * inv_tau,
    )


def _rk4_scalar(
    x: list[float],
    w_cmd: list[float],
    wind: list[float],
    moment: list[float],
    dt: float,
    c: tuple[float, ...],
) -> list[float]:
    h = 0.5 * dt
    k1 = _derivative(x, w_cmd, wind, moment, c)
    k2 = _derivative([a + h * b for a, b in zip(x, k1, strict=True)], w_cmd, wind, moment, c)
    k3 = _derivative([a + h * b for a, b in zip(x, k2, strict=True)], w_cmd, wind, moment, c)
    k4 = _derivative([a + dt * b for a, b in zip(x, k3, strict=True)], w_cmd, wind, moment, c)
    d6 = dt / 6.0
    y = [
        a + d6 * (b1 + 2.0 * (b2 + b3) + b4)
        for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4, strict=True)
    ]
    # RK4 drifts off the unit sphere by O(dt^5) per step; project back.
    n = 1.0 / math.sqrt(y[6] * y[6] + y[7] * y[7] + y[8] * y[8] + y[9] * y[9])
    y[6] *= n
    y[7] *= n
    y[8] *= n
    y[9] *= n
    return y


def _block_operators(
    B_kf: NDArray[np.float64], J: tuple[float, float, float]
) -> tuple[NDArray[np.float64], ...]:
    """Constant matrices that turn eq. (1)-(2) into a few matrix products over a fleet.

    Products of two state vectors are formed per vehicle as outer products (a, b) -> a_i b_j
    and contracted with a constant tensor: the quaternion rate 1/2 q ⊗ (0, Omega), the body z
    axis R(q) e3 (quadratic in q) and the gyroscopic term Omega x J Omega. On numpy rows this
    is ~20 array operations per derivative instead of ~80 scalar-like ones.
    """
    # 1/2 q ⊗ (0, w): rows of the (4, 4*3) bilinear map in (q_j w_k).
    Tq = np.zeros((4, 4, 3))
    Tq[0, 1, 0] = Tq[0, 2, 1] = Tq[0, 3, 2] = -0.5
    Tq[1, 0, 0] = Tq[1, 2, 2] = 0.5
    Tq[1, 3, 1] = -0.5
    Tq[2, 0, 1] = Tq[2, 3, 0] = 0.5
    Tq[2, 1, 2] = -0.5
    Tq[3, 0, 2] = Tq[3, 1, 1] = 0.5
    Tq[3, 2, 0] = -0.5
    # R(q) e3 = (2 (x z + w y), 2 (y z - w x), w^2 - x^2 - y^2 + z^2) in (q_j q_k).
    A = np.zeros((3, 4, 4))
    A[0, 1, 3] = A[0, 0, 2] = 2.0
    A[1, 2, 3] = 2.0
    A[1, 0, 1] = -2.0
    A[2, 0, 0] = A[2, 3, 3] = 1.0
    A[2, 1, 1] = A[2, 2, 2] = -1.0
    # J^-1 (Omega x J Omega) in (w_j w_k): component i = sum eps_ijk J_k w_j w_k / J_i.
    G = np.zeros((3, 3, 3))
    for i, j, k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
        G[i, j, k] = J[k] / J[i]
        G[i, k, j] = -J[j] / J[i]
    return B_kf, Tq.reshape(4, 12), A.reshape(3, 16), G.reshape(3, 9), 1.0 / np.array(J)[:, None]


def _derivative_rows(
    x: NDArray[np.float64],
    w_cmd: NDArray[np.float64],
    wind: NDArray[np.float64],
    moment: NDArray[np.float64],
    c: tuple[float, ...],
    blocks: tuple[NDArray[np.float64], ...],
) -> NDArray[np.float64]:
    """`_derivative` for a fleet as (17, N) rows, written with the block operators."""
    B_kf, Tq, A, G, j_inv = blocks
    m, g, cd_m, inv_tau = c[1], c[7], c[8], c[9]
    n = x.shape[1]
    v, q, w, r = x[3:6], x[6:10], x[10:13], x[13:17]
    wrench = B_kf @ (r * r)  # thrust and body moments, (4, N)
    out = np.empty_like(x)
    out[0:3] = v
    out[3:6] = (A @ (q[:, None, :] * q[None, :, :]).reshape(16, n)) * (-wrench[0] / m) - cd_m * (
        v - wind
    )
    out[5] += g
    out[6:10] = Tq @ (q[:, None, :] * w[None, :, :]).reshape(12, n)
    out[10:13] = j_inv * (wrench[1:] + moment) - G @ (w[:, None, :] * w[None, :, :]).reshape(9, n)
    out[13:17] = (w_cmd - r) * inv_tau
    return out


def _rk4_rows(
    x: NDArray[np.float64],
    w_cmd: NDArray[np.float64],
    wind: NDArray[np.float64],
    moment: NDArray[np.float64],
    dt: float,
    c: tuple[float, ...],
    blocks: tuple[NDArray[np.float64], ...],
) -> NDArray[np.float64]:
    k1 = _derivative_rows(x, w_cmd, wind, moment, c, blocks)
    k2 = _derivative_rows(x + (0.5 * dt) * k1, w_cmd, wind, moment, c, blocks)
    k3 = _derivative_rows(x + (0.5 * dt) * k2, w_cmd, wind, moment, c, blocks)
    k4 = _derivative_rows(x + dt * k3, w_cmd, wind, moment, c, blocks)
    y = x + (dt / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)
    y[Q_ROWS] /= np.sqrt(np.sum(y[Q_ROWS] * y[Q_ROWS], axis=0))
    return y


def _ground_scalar(y: list[float], c: tuple[float, ...]) -> bool:
    """`_ground_contact` for one vehicle as a list of floats (modified in place)."""
    if y[2] < 0.0:
        return False
    kf, m, g = c[0], c[1], c[7]
    qw, qx, qy, qz = y[6], y[7], y[8], y[9]
    thrust = kf * (y[13] * y[13] + y[14] * y[14] + y[15] * y[15] + y[16] * y[16])
    y[2] = 0.0
    if y[5] > 0.0:
        y[5] = 0.0
    if g - thrust / m * (qw * qw - qx * qx - qy * qy + qz * qz) < 0.0:
        return False
    y[3] = y[4] = y[5] = y[10] = y[11] = y[12] = 0.0
    yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    y[6], y[7], y[8], y[9] = math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw)
    return True


def _ground_contact(y: NDArray[np.float64], params: QuadrotorParams) -> NDArray[np.bool_]:
    """Resolve contact with the ground plane z = 0 in place; returns the resting mask (N,)."""
    below = y[2] >= 0.0
    if not below.any():
        return below
    idx = np.nonzero(below)[0]
    q = y[Q_ROWS, idx]
    rotor = y[ROTOR_ROWS, idx]
    thrust = params.thrust_coeff * np.sum(rotor * rotor, axis=0)
    bzz = q[0] ** 2 - q[1] ** 2 - q[2] ** 2 + q[3] ** 2
    # Downward specific force with the vehicle held at the ground: if it is >= 0 the ground
    # carries the vehicle (it rests); if < 0 the rotors lift it off this step.
    az = params.gravity_mps2 - thrust / params.mass_kg * bzz
    rest = az >= 0.0
    y[2, idx] = 0.0
    y[5, idx] = np.minimum(y[5, idx], 0.0)
    if rest.any():
        r = idx[rest]
        y[V_ROWS, r] = 0.0
        y[W_ROWS, r] = 0.0
        qr = y[Q_ROWS, r]
        # Level the airframe, keep its heading (friction and the landing gear do this).
        yaw = np.arctan2(
            2.0 * (qr[0] * qr[3] + qr[1] * qr[2]), 1.0 - 2.0 * (qr[2] ** 2 + qr[3] ** 2)
        )
        y[6, r] = np.cos(0.5 * yaw)
        y[7, r] = 0.0
        y[8, r] = 0.0
        y[9, r] = np.sin(0.5 * yaw)
    resting = np.zeros(y.shape[1], dtype=bool)
    resting[idx[rest]] = True
    return resting


def step(
    state: FleetState,
    throttle: ArrayLike,
    dt: float,
    params: QuadrotorParams,
    wind: ArrayLike | None = None,
    moment_disturbance: ArrayLike | None = None,
) -> FleetState:
    """Advance every vehicle by one RK4 step of dt seconds under constant motor commands.

    throttle: (N, 4) normalised motor commands in [0, 1] (PX4 motor order), held over the step.
    wind: (N, 3) air velocity, local NED, m/s (drag acts on v - wind); None = still air.
    moment_disturbance: (N, 3) body moments, N m; None = none.
    """
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"step: dt must be > 0, got {dt!r}")
    n = state.n
    u = np.asarray(throttle, dtype=np.float64)
    if u.shape != (n, 4):
        raise ValueError(f"step: throttle must have shape ({n}, 4), got {u.shape}")
    w_cmd = params.rotor_speed_command(u).T  # (4, N)
    wind_rows = np.zeros((3, n)) if wind is None else np.asarray(wind, np.float64).reshape(n, 3).T
    moment_rows = (
        np.zeros((3, n))
        if moment_disturbance is None
        else np.asarray(moment_disturbance, np.float64).reshape(n, 3).T
    )
    y, contact = integrate(state.x, w_cmd, wind_rows, moment_rows, dt, params)
    return FleetState(y, contact)


def integrate(
    x: NDArray[np.float64],
    w_cmd: NDArray[np.float64],
    wind: NDArray[np.float64],
    moment: NDArray[np.float64],
    dt: float,
    params: QuadrotorParams,
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """The work of `step` on packed rows: x (17, N), rotor-speed targets w_cmd (4, N),
    wind (3, N), body moment disturbance (3, N); returns (new x, resting mask).

    For callers that step many times under the same commands (the fleet simulator) and
    want to skip the per-step validation and conversions of `step`.
    """
    c = params._scalars
    n = x.shape[1]
    if n <= _SCALAR_MAX_VEHICLES:
        cols = x.T.tolist()
        wc, wi, mo = w_cmd.T.tolist(), wind.T.tolist(), moment.T.tolist()
        ys = [_rk4_scalar(cols[i], wc[i], wi[i], mo[i], dt, c) for i in range(n)]
        contact = np.array([_ground_scalar(yi, c) for yi in ys], dtype=bool)
        return np.array(ys).T, contact
    y = _rk4_rows(x, w_cmd, wind, moment, dt, c, params._blocks)
    return y, _ground_contact(y, params)


def gust_step(
    gust: NDArray[np.float64], dt: float, tau_s: float, sigma_mps: float, rng: np.random.Generator
) -> NDArray[np.float64]:
    """One exact step of an Ornstein-Uhlenbeck gust velocity (any shape), stationary std sigma.

    g(t + dt) = g(t) e^(-dt/tau) + sigma sqrt(1 - e^(-2 dt/tau)) xi, xi ~ N(0, 1).
    """
    if sigma_mps == 0.0:
        return np.zeros_like(gust)
    a = math.exp(-dt / tau_s)
    return gust * a + sigma_mps * math.sqrt(1.0 - a * a) * rng.standard_normal(np.shape(gust))


def mechanical_energy(state: FleetState, params: QuadrotorParams) -> NDArray[np.float64]:
    """Kinetic (translational + rotational) plus potential energy m g h, h = -z; (N,), J."""
    v = state.velocity
    w = state.rates
    kinetic = 0.5 * params.mass_kg * np.sum(v * v, axis=1)
    rotational = 0.5 * np.sum(params.inertia_kg_m2 * w * w, axis=1)
    return kinetic + rotational - params.mass_kg * params.gravity_mps2 * state.position[:, 2]


def angular_momentum(state: FleetState, params: QuadrotorParams) -> NDArray[np.float64]:
    """World-frame angular momentum R J Omega about the centre of mass; (N, 3), kg m^2/s."""
    R = quat_to_rot(state.quaternion)
    return (R @ (params.inertia_kg_m2 * state.rates)[:, :, None])[:, :, 0]
