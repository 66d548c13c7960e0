"""Rotations in SO(3): hat/vee, unit quaternions, Euler angles and the geometric attitude error.

Conventions (STYLE.md §4): a rotation matrix ``R`` maps body FRD coordinates to world NED
coordinates (paper eq. 1: thrust acts along ``-R e3``); quaternions are Hamilton, scalar
first ``q = (w, x, y, z)``, and describe the same body-to-world rotation; Euler angles are
the aerospace Z-Y-X sequence (yaw, then pitch, then roll) that MAVLink ``ATTITUDE`` reports,
``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``.

The attitude and angular-velocity errors are those of Lee, Leok & McClamroch (2010) used in
the paper's tracking law eq. (22):
``e_R = 1/2 (R_d^T R - R^T R_d)^vee`` and ``e_Omega = Omega - R^T R_d Omega_d``.

Every function accepts a single value or a batch with leading axes (``(..., 3)``,
``(..., 3, 3)``, ``(..., 4)``) so that the fleet-wide SITL can use them vectorised.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "angular_velocity_error",
    "attitude_error",
    "euler_to_quat",
    "euler_to_rot",
    "hat",
    "quat_conj",
    "quat_mul",
    "quat_normalize",
    "quat_to_euler",
    "quat_to_rot",
    "rot_to_euler",
    "rot_to_quat",
    "vee",
]


def _last_axis(x: ArrayLike, n: int, name: str) -> NDArray[np.float64]:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim == 0 or a.shape[-1] != n:
        raise ValueError(f"{name}: expected shape (..., {n}), got {a.shape}")
    return a


def _matrix(x: ArrayLike, name: str) -> NDArray[np.float64]:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim < 2 or a.shape[-2:] != (3, 3):
        raise ValueError(f"{name}: expected shape (..., 3, 3), got {a.shape}")
    return a


def hat(v: ArrayLike) -> NDArray[np.float64]:
    """Skew-symmetric matrix with ``hat(v) @ w == cross(v, w)``; (..., 3) -> (..., 3, 3)."""
    v = _last_axis(v, 3, "hat")
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    zero = np.zeros_like(x)
    return np.stack(
        [
            np.stack([zero, -z, y], axis=-1),
            np.stack([z, zero, -x], axis=-1),
            np.stack([-y, x, zero], axis=-1),
        ],
        axis=-2,
    )


def vee(M: ArrayLike) -> NDArray[np.float64]:
    """Inverse of :func:`hat`; (..., 3, 3) -> (..., 3).

    Reads the antisymmetric part, so ``vee(hat(v)) == v`` exactly and a matrix that is only
    nearly skew (numerical noise) maps to its closest so(3) element.
    """
    M = _matrix(M, "vee")
    return 0.5 * np.stack(
        [
            M[..., 2, 1] - M[..., 1, 2],
            M[..., 0, 2] - M[..., 2, 0],
            M[..., 1, 0] - M[..., 0, 1],
        ],
        axis=-1,
    )


def quat_normalize(q: ArrayLike) -> NDArray[np.float64]:
    """Unit quaternion with ``w >= 0`` (the same rotation); raises on a zero or non-finite q."""
    q = _last_axis(q, 4, "quat_normalize")
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if not np.all(np.isfinite(n)) or np.any(n < 1e-12):
        raise ValueError("quat_normalize: quaternion must be finite and non-zero")
    u = q / n
    # q and -q are the same rotation; fix the sign so values compare and log consistently.
    return np.where(u[..., :1] < 0.0, -u, u)


def quat_conj(q: ArrayLike) -> NDArray[np.float64]:
    """Conjugate (the inverse rotation for a unit quaternion); (..., 4)."""
    q = _last_axis(q, 4, "quat_conj")
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_mul(p: ArrayLike, q: ArrayLike) -> NDArray[np.float64]:
    """Hamilton product ``p ⊗ q``: the rotation ``q`` followed by ``p``; (..., 4)."""
    p = _last_axis(p, 4, "quat_mul")
    q = _last_axis(q, 4, "quat_mul")
    pw, px, py, pz = p[..., 0], p[..., 1], p[..., 2], p[..., 3]
    qw, qx, qy, qz = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ],
        axis=-1,
    )


def quat_to_rot(q: ArrayLike) -> NDArray[np.float64]:
    """Body-to-world rotation matrix of a quaternion (normalised first); (..., 4) -> (..., 3, 3)."""
    q = quat_normalize(q)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=-1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=-1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1),
        ],
        axis=-2,
    )


def rot_to_quat(R: ArrayLike) -> NDArray[np.float64]:
    """Unit quaternion (w >= 0) of a rotation matrix; (..., 3, 3) -> (..., 4).

    Shepperd's method: pick the largest of w², x², y², z² as the pivot so the square root
    never acts on a number near zero (accurate for every rotation, including 180°).
    """
    R = _matrix(R, "rot_to_quat")
    r00, r11, r22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    trace = r00 + r11 + r22
    # 4 * (w², x², y², z²) up to the common offset; argmax selects the pivot per element.
    cand = np.stack([trace, 2 * r00 - trace, 2 * r11 - trace, 2 * r22 - trace], axis=-1)
    pivot = np.argmax(cand, axis=-1)
    s = np.sqrt(np.maximum(1.0 + np.take_along_axis(cand, pivot[..., None], -1)[..., 0], 1e-300))
    # s = 2|component of the pivot|; the other components follow from off-diagonal sums.
    d21, d02, d10 = (
        R[..., 2, 1] - R[..., 1, 2],
        R[..., 0, 2] - R[..., 2, 0],
        R[..., 1, 0] - R[..., 0, 1],
    )
    s21, s02, s10 = (
        R[..., 2, 1] + R[..., 1, 2],
        R[..., 0, 2] + R[..., 2, 0],
        R[..., 1, 0] + R[..., 0, 1],
    )
    options = np.stack(
        [
            np.stack([s * s, d21, d02, d10], axis=-1),
            np.stack([d21, s * s, s10, s02], axis=-1),
            np.stack([d02, s10, s * s, s21], axis=-1),
            np.stack([d10, s02, s21, s * s], axis=-1),
        ],
        axis=-2,
    )
    q = np.take_along_axis(options, pivot[..., None, None], axis=-2)[..., 0, :] / (
        2.0 * s[..., None]
    )
    return quat_normalize(q)


def euler_to_rot(roll: ArrayLike, pitch: ArrayLike, yaw: ArrayLike) -> NDArray[np.float64]:
    """Rotation ``Rz(yaw) Ry(pitch) Rx(roll)`` (rad, FRD body to NED); broadcast -> (..., 3, 3)."""
    roll, pitch, yaw = np.broadcast_arrays(
        np.asarray(roll, np.float64), np.asarray(pitch, np.float64), np.asarray(yaw, np.float64)
    )
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    return np.stack(
        [
            np.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], axis=-1),
            np.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], axis=-1),
            np.stack([-sp, cp * sr, cp * cr], axis=-1),
        ],
        axis=-2,
    )


def rot_to_euler(R: ArrayLike) -> NDArray[np.float64]:
    """(roll, pitch, yaw) in rad of a rotation matrix; (..., 3, 3) -> (..., 3).

    roll, yaw in (-pi, pi], pitch in [-pi/2, pi/2]. At gimbal lock (pitch = ±90°) only
    yaw ± roll is defined; roll is then reported as 0.
    """
    R = _matrix(R, "rot_to_euler")
    pitch = np.arcsin(np.clip(-R[..., 2, 0], -1.0, 1.0))
    # atan2 of the un-normalised pairs is exact away from gimbal lock.
    roll = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    yaw = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    locked = np.hypot(R[..., 2, 1], R[..., 2, 2]) < 1e-9
    if np.any(locked):
        yaw_lock = np.arctan2(-R[..., 0, 1], R[..., 1, 1])
        roll = np.where(locked, 0.0, roll)
        yaw = np.where(locked, yaw_lock, yaw)
    return np.stack([roll, pitch, yaw], axis=-1)


def euler_to_quat(roll: ArrayLike, pitch: ArrayLike, yaw: ArrayLike) -> NDArray[np.float64]:
    """Quaternion (w, x, y, z) of Z-Y-X Euler angles (rad); broadcast -> (..., 4)."""
    roll, pitch, yaw = np.broadcast_arrays(
        np.asarray(roll, np.float64), np.asarray(pitch, np.float64), np.asarray(yaw, np.float64)
    )
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    q = np.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ],
        axis=-1,
    )
    return quat_normalize(q)


def quat_to_euler(q: ArrayLike) -> NDArray[np.float64]:
    """(roll, pitch, yaw) in rad of a quaternion; (..., 4) -> (..., 3)."""
    return rot_to_euler(quat_to_rot(q))


def attitude_error(R: ArrayLike, R_d: ArrayLike) -> NDArray[np.float64]:
    """Lee's attitude error ``e_R = 1/2 (R_d^T R - R^T R_d)^vee`` (body frame); -> (..., 3).

    Zero at ``R == R_d``; for a small rotation ``R = R_d expm(hat(theta))`` it equals theta
    to first order, so a positive gain on it drives R toward R_d.
    """
    R = _matrix(R, "attitude_error")
    R_d = _matrix(R_d, "attitude_error")
    E = np.swapaxes(R_d, -1, -2) @ R
    # vee() reads the antisymmetric part, i.e. vee(E - E^T) = 2 vee(skew(E)); keep Lee's 1/2.
    return 0.5 * vee(E - np.swapaxes(E, -1, -2))


def angular_velocity_error(
    R: ArrayLike, Omega: ArrayLike, R_d: ArrayLike, Omega_d: ArrayLike
) -> NDArray[np.float64]:
    """Lee's angular-velocity error ``e_Omega = Omega - R^T R_d Omega_d`` (body, rad/s)."""
    R = _matrix(R, "angular_velocity_error")
    R_d = _matrix(R_d, "angular_velocity_error")
    Omega = _last_axis(Omega, 3, "angular_velocity_error")
    Omega_d = _last_axis(Omega_d, 3, "angular_velocity_error")
    Rt_Rd = np.swapaxes(R, -1, -2) @ R_d
    return Omega - (Rt_Rd @ Omega_d[..., None])[..., 0]
