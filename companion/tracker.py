"""Tracking controllers: the Section 5 velocity laws and the geometric SE(3) controller (eq. 22).

Velocity laws (Section 5, single-integrator vehicles):

    leader     v_0 = sat(k_L (p_r - p_0), v_max,L)
    followers  v_i = sat(-k_track (p_i - p_hat_r,i) + v_i^rep, v_max,F)

``sat(v, v_max)`` scales v back onto the ball of radius v_max (direction kept). The optional
``feedforward`` adds the reference velocity inside the saturation (config ``control =
"feedforward"``). ``v_i^rep`` is a light obstacle repulsion: for each obstacle closer than the
repulsion radius (clearance measured from the obstacle surface), a push along the outward normal
growing linearly from 0 at the radius to ``gain`` at contact.

Geometric controller (Section 3.3, Lee, Leok & McClamroch 2010), NED, gravity +e3, thrust
along -R e3 (eq. 1):

    e_p = p - p_hat_r,i,  e_v = v - p_hat_r,i',  a_c = p_hat_r,i'' - K_p e_p - K_v e_v
    F = m (g e3 - a_c) . (R e3) >= 0        (the paper's m a_c^T R e3, written for NED)
    R_c e3 = (g e3 - a_c) / |g e3 - a_c|    (so a_c - g e3 points along -R_c e3)
    heading psi:  b1 = ([-sin psi, cos psi, 0] x b3) / |.|,  b2 = b3 x b1  (Euler yaw of R_c = psi)
    Omega_c = (R_c^T R_c')^vee,  Omega_c' = (R_c^T R_c'' - Omega_c^2)^vee
    M = -K_R e_R - K_Omega e_Omega + Omega x J Omega - J (Omega^ R^T R_c Omega_c - R^T R_c Omega_c')

(22) in the paper drops Omega_c' from the last bracket (a typo); Lee's law has it. R_c' and R_c''
are analytic, from the reference jerk and snap: the derivative of a_c uses only the reference
terms (a_c' = p''' , a_c'' = p''''), the usual feedforward choice, exact when the tracking
errors are zero, so Omega_c is the reference angular velocity the paper names.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.arrays import frozen_array
from companion.obstacles import Circle, Obstacle, Sphere
from companion.so3 import attitude_error, hat, vee

__all__ = [
    "GRAVITY",
    "Se3Command",
    "RepulsionField",
    "Se3Gains",
    "desired_attitude",
    "follower_velocity",
    "leader_velocity",
    "obstacle_repulsion",
    "saturate",
    "se3_control",
]

GRAVITY = 9.80665  # m/s^2, standard gravity (+e3 in NED)
_E3 = np.array([0.0, 0.0, 1.0])


def saturate(v: ArrayLike, v_max: float) -> NDArray[np.float64]:
    """Scale each vector (..., dim) down to norm <= v_max, keeping its direction."""
    x = np.asarray(v, dtype=np.float64)
    if not v_max >= 0:
        raise ValueError(f"v_max: expected >= 0, got {v_max}")
    norm = np.sqrt(np.einsum("...i,...i->...", x, x))[..., None]
    # Only shrink: the factor is min(1, v_max / |v|), and 1 for a zero vector.
    scale = np.where(norm > v_max, v_max / np.maximum(norm, 1e-300), 1.0)
    return x * scale


def leader_velocity(
    p_r: ArrayLike,
    p_0: ArrayLike,
    gain: float,
    v_max: float,
    feedforward: ArrayLike | None = None,
) -> NDArray[np.float64]:
    """v_0 = sat(k_L (p_r - p_0) [+ v_r], v_max,L); positions (..., dim), m -> m/s."""
    v = gain * (np.asarray(p_r, dtype=np.float64) - np.asarray(p_0, dtype=np.float64))
    if feedforward is not None:
        v = v + np.asarray(feedforward, dtype=np.float64)
    return saturate(v, v_max)


def follower_velocity(
    p: ArrayLike,
    ref: ArrayLike,
    gain: float,
    v_max: float,
    repulsion: ArrayLike | None = None,
    feedforward: ArrayLike | None = None,
) -> NDArray[np.float64]:
    """v_i = sat(-k_track (p_i - p_hat_r,i) + v_i^rep [+ p_hat_r,i'], v_max,F); (N, dim)."""
    v = -gain * (np.asarray(p, dtype=np.float64) - np.asarray(ref, dtype=np.float64))
    if repulsion is not None:
        v = v + np.asarray(repulsion, dtype=np.float64)
    if feedforward is not None:
        v = v + np.asarray(feedforward, dtype=np.float64)
    return saturate(v, v_max)


def _round_push(
    pts: NDArray[np.float64],
    centers: NDArray[np.float64],
    radii: NDArray[np.float64],
    radius: float,
    gain: float,
) -> NDArray[np.float64]:
    """Summed push of round obstacles (centres (C, k) over the first k columns of pts)."""
    k = centers.shape[1]
    diff = pts[:, None, :k] - centers[None, :, :]  # (K, C, k)
    dist = np.sqrt(np.einsum("kci,kci->kc", diff, diff))
    clearance = dist - radii[None, :]
    strength = gain * np.clip(1.0 - clearance / radius, 0.0, 1.0)  # 0 beyond the radius
    # Outward unit normal; a point exactly at a centre has none and gets no push.
    unit = diff / np.where(dist > 1e-12, dist, np.inf)[:, :, None]
    out = np.zeros_like(pts)
    out[:, :k] = np.einsum("kc,kci->ki", strength, unit)
    return out


@dataclass(frozen=True, slots=True, eq=False)
class RepulsionField:
    """The obstacles of a scenario arranged for `obstacle_repulsion`: circles and spheres
    stacked into arrays (one vectorised evaluation per tick), other shapes queried one by one."""

    circle_c: NDArray[np.float64]  # (C, 2)
    circle_r: NDArray[np.float64]  # (C,)
    sphere_c: NDArray[np.float64]  # (S, 3)
    sphere_r: NDArray[np.float64]  # (S,)
    others: tuple[Obstacle, ...]

    @classmethod
    def of(cls, obstacles: Sequence[Obstacle]) -> RepulsionField:
        circles = [o for o in obstacles if isinstance(o, Circle)]
        spheres = [o for o in obstacles if isinstance(o, Sphere)]
        others = tuple(o for o in obstacles if not isinstance(o, Circle | Sphere))
        return cls(
            np.array([o.center for o in circles], dtype=np.float64).reshape(-1, 2),
            np.array([o.radius for o in circles], dtype=np.float64),
            np.array([o.center for o in spheres], dtype=np.float64).reshape(-1, 3),
            np.array([o.radius for o in spheres], dtype=np.float64),
            others,
        )


def obstacle_repulsion(
    points: ArrayLike,
    obstacles: Sequence[Obstacle] | RepulsionField,
    radius: float,
    gain: float,
) -> NDArray[np.float64]:
    """Light repulsion v_rep (K, d) for points (K, d), d = 2 or 3 (scenario frame, m/s).

    Each obstacle whose clearance c is below ``radius`` pushes along the outward unit normal with
    speed gain (1 - c / radius) (so gain at contact, 0 at the radius); contributions add. Inside an
    obstacle (c < 0) the push is capped at ``gain``. Pass a `RepulsionField` built once to avoid
    rearranging the obstacles every tick."""
    pts = np.atleast_2d(np.asarray(points, dtype=np.float64))
    out = np.zeros_like(pts)
    if radius <= 0 or gain <= 0:
        return out
    field = obstacles if isinstance(obstacles, RepulsionField) else RepulsionField.of(obstacles)
    if field.circle_r.size:
        out += _round_push(pts, field.circle_c, field.circle_r, radius, gain)
    if field.sphere_r.size:
        out += _round_push(pts, field.sphere_c, field.sphere_r, radius, gain)
    for ob in field.others:
        c = ob.signed_distance(pts)
        near = c < radius
        if not near.any():
            continue
        q = pts[near]
        diff = q - ob.closest_point(q)
        norm = np.linalg.norm(diff, axis=1, keepdims=True)
        # Outward normal: away from the closest surface point; flipped when inside.
        sign = np.where(c[near] < 0, -1.0, 1.0)[:, None]
        unit = np.where(norm > 1e-12, diff / np.maximum(norm, 1e-12), 0.0) * sign
        strength = gain * np.clip(1.0 - c[near] / radius, 0.0, 1.0)
        out[near] += unit * strength[:, None]
    return out


# --- geometric SE(3) controller ------------------------------------------------------------


@dataclass(frozen=True, slots=True, eq=False)
class Se3Gains:
    """Gains and rigid-body constants of the geometric controller (eq. 22)."""

    mass: float  # kg
    inertia: NDArray[np.float64]  # (3, 3) J, kg m^2, body FRD
    k_p: float = 6.0  # 1/s^2
    k_v: float = 4.0  # 1/s
    k_R: float = 150.0  # 1/s^2 (times J when ``scale_by_inertia``, else N m / rad)
    k_Omega: float = 20.0  # 1/s (times J when ``scale_by_inertia``, else N m s / rad)
    gravity: float = GRAVITY
    # J K_R, J K_Omega: the attitude loop then has the same bandwidth on every axis
    # (about 12 rad/s with the defaults, well above the ~2.5 rad/s position loop).
    scale_by_inertia: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "inertia", frozen_array(self.inertia, (3, 3)))
        for name in ("mass", "k_p", "k_v", "k_R", "k_Omega", "gravity"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name}: expected a finite value > 0, got {value}")
        J = self.inertia
        if not np.allclose(J, J.T) or np.linalg.eigvalsh(J).min() <= 0:
            raise ValueError("inertia: expected a symmetric positive-definite matrix")


@dataclass(frozen=True, slots=True, eq=False)
class Se3Command:
    """Output of `se3_control` (NED world, FRD body)."""

    thrust: float  # N, along -R e3
    moment: NDArray[np.float64]  # (3,), N m, body
    R_c: NDArray[np.float64]  # (3, 3) desired attitude, body -> world
    Omega_c: NDArray[np.float64]  # (3,), rad/s, body of R_c
    Omega_c_dot: NDArray[np.float64]  # (3,), rad/s^2
    a_c: NDArray[np.float64]  # (3,), m/s^2, commanded acceleration
    e_R: NDArray[np.float64]  # (3,) attitude error
    e_Omega: NDArray[np.float64]  # (3,) angular-velocity error


def _unit_and_derivatives(
    f: NDArray[np.float64], f1: NDArray[np.float64], f2: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """u = f/|f| and its first two time derivatives from f, f', f''."""
    n = float(np.linalg.norm(f))
    if n < 1e-9:
        raise ValueError("cannot normalise a zero vector (free fall: g e3 - a_c = 0)")
    u = f / n
    n1 = float(u @ f1)
    u1 = (f1 - n1 * u) / n
    n2 = float(u1 @ f1 + u @ f2)
    u2 = (f2 - n2 * u - 2.0 * n1 * u1) / n
    return u, u1, u2


def desired_attitude(
    a_c: ArrayLike,
    yaw: ArrayLike,
    a_c_derivs: ArrayLike = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
    gravity: float = GRAVITY,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """R_c, Omega_c, Omega_c' from the commanded acceleration and yaw (NED).

    ``a_c`` (3,) m/s^2 and its derivatives ``a_c_derivs`` (2, 3) [a_c', a_c'']; ``yaw`` either a
    float or [psi, psi', psi''] (rad, rad/s, rad/s^2). R_c e3 = (g e3 - a_c)/|.|, heading psi.
    """
    a = np.asarray(a_c, dtype=np.float64)
    ad = np.asarray(a_c_derivs, dtype=np.float64).reshape(2, 3)
    y = np.atleast_1d(np.asarray(yaw, dtype=np.float64))
    psi, psi1, psi2 = (np.append(y, np.zeros(3 - y.size)) if y.size < 3 else y[:3]).tolist()
    f = gravity * _E3 - a
    b3, b3_1, b3_2 = _unit_and_derivatives(f, -ad[0], -ad[1])
    cs, sn = math.cos(psi), math.sin(psi)
    # y_C: the horizontal axis perpendicular to the heading (PX4's construction), so b1 lies in
    # the vertical plane of the heading and the Z-Y-X Euler yaw of R_c is exactly psi.
    y = np.array([-sn, cs, 0.0])
    y1 = np.array([-cs, -sn, 0.0]) * psi1
    y2 = np.array([sn, -cs, 0.0]) * psi1**2 + np.array([-cs, -sn, 0.0]) * psi2
    c = np.cross(y, b3)
    c1 = np.cross(y1, b3) + np.cross(y, b3_1)
    c2 = np.cross(y2, b3) + 2.0 * np.cross(y1, b3_1) + np.cross(y, b3_2)
    b1, b1_1, b1_2 = _unit_and_derivatives(c, c1, c2)
    b2 = np.cross(b3, b1)
    b2_1 = np.cross(b3_1, b1) + np.cross(b3, b1_1)
    b2_2 = np.cross(b3_2, b1) + 2.0 * np.cross(b3_1, b1_1) + np.cross(b3, b1_2)
    R = np.column_stack([b1, b2, b3])
    R1 = np.column_stack([b1_1, b2_1, b3_1])
    R2 = np.column_stack([b1_2, b2_2, b3_2])
    Omega = vee(R.T @ R1)
    # d/dt (R^T R') = R'^T R' + R^T R'' and R'^T R' = -Omega^2 (R' = R Omega^).
    W = hat(Omega)
    Omega_dot = vee(R.T @ R2 - W @ W)
    return R, Omega, Omega_dot


def se3_control(
    p: ArrayLike,
    v: ArrayLike,
    R: ArrayLike,
    Omega: ArrayLike,
    ref: ArrayLike,
    yaw: ArrayLike,
    gains: Se3Gains,
) -> Se3Command:
    """The geometric tracking law (Section 3.3, eq. 22) for one vehicle.

    ``p``, ``v`` (3,) NED position (m) and velocity (m/s); ``R`` (3, 3) body -> world, ``Omega``
    (3,) body rate (rad/s); ``ref`` (5, 3) reference p, p', p'', p''', p'''' (eq. 21, e.g. one row
    of `companion.reference.reconstruct` lifted to 3-D); ``yaw`` psi or [psi, psi', psi''].
    """
    pos = np.asarray(p, dtype=np.float64)
    vel = np.asarray(v, dtype=np.float64)
    Rm = np.asarray(R, dtype=np.float64)
    Om = np.asarray(Omega, dtype=np.float64)
    r = np.asarray(ref, dtype=np.float64)
    if r.shape != (5, 3):
        raise ValueError(f"ref: expected shape (5, 3) (p and 4 derivatives), got {r.shape}")
    e_p = pos - r[0]
    e_v = vel - r[1]
    a_c = r[2] - gains.k_p * e_p - gains.k_v * e_v
    # A rotor cannot pull: thrust is clipped at zero (only in extreme attitude errors).
    thrust = max(0.0, gains.mass * float((gains.gravity * _E3 - a_c) @ (Rm @ _E3)))
    R_c, Omega_c, Omega_c_dot = desired_attitude(a_c, yaw, r[3:5], gains.gravity)
    J = gains.inertia
    e_R = attitude_error(Rm, R_c)
    Rt_Rc = Rm.T @ R_c
    e_Omega = Om - Rt_Rc @ Omega_c
    kR = J * gains.k_R if gains.scale_by_inertia else gains.k_R * np.eye(3)
    kO = J * gains.k_Omega if gains.scale_by_inertia else gains.k_Omega * np.eye(3)
    moment = (
        -kR @ e_R
        - kO @ e_Omega
        + np.cross(Om, J @ Om)
        - J @ (hat(Om) @ Rt_Rc @ Omega_c - Rt_Rc @ Omega_c_dot)
    )
    return Se3Command(thrust, moment, R_c, Omega_c, Omega_c_dot, a_c, e_R, e_Omega)
