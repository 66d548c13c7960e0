"""Tracking laws: saturation, Section 5 velocity laws, repulsion, and the SE(3) controller (22)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.typing import NDArray

from companion.obstacles import Box, Circle, Sphere
from companion.so3 import hat, vee
from companion.tracker import (
    GRAVITY,
    RepulsionField,
    Se3Gains,
    desired_attitude,
    follower_velocity,
    leader_velocity,
    obstacle_repulsion,
    saturate,
    se3_control,
)

MASS = 1.5
J = np.diag([0.029, 0.029, 0.055])
GAINS = Se3Gains(MASS, J)
E3 = np.array([0.0, 0.0, 1.0])


def test_saturate_keeps_direction() -> None:
    v = np.array([[3.0, 4.0], [0.3, 0.4], [0.0, 0.0]])
    out = saturate(v, 1.0)
    np.testing.assert_allclose(out, [[0.6, 0.8], [0.3, 0.4], [0.0, 0.0]])
    with pytest.raises(ValueError, match="v_max"):
        saturate(v, -1.0)


def test_velocity_laws_section5() -> None:
    # Leader: k_L (p_r - p_0) = 1.5 * [0.2, 0] = 0.3 m/s (inside 0.9); far away: saturated.
    np.testing.assert_allclose(leader_velocity([0.2, 0.0], [0.0, 0.0], 1.5, 0.9), [0.3, 0.0])
    np.testing.assert_allclose(leader_velocity([10.0, 0.0], [0.0, 0.0], 1.5, 0.9), [0.9, 0.0])
    np.testing.assert_allclose(
        leader_velocity([0.0, 0.0], [0.0, 0.0], 1.5, 0.9, feedforward=[0.5, 0.0]), [0.5, 0.0]
    )
    p = np.array([[1.0, 0.0], [0.0, 1.0]])
    ref = np.array([[1.1, 0.0], [0.0, 0.0]])
    rep = np.array([[0.0, 0.1], [0.0, 0.0]])
    v = follower_velocity(p, ref, 2.0, 1.1, repulsion=rep)
    np.testing.assert_allclose(v[0], [0.2, 0.1])
    np.testing.assert_allclose(v[1], [0.0, -1.1])  # -2 * [0, 1] saturated at 1.1


def test_repulsion_profile() -> None:
    ob = Circle(np.array([0.0, 0.0]), 1.0)
    pts = np.array([[1.1, 0.0], [0.0, -1.2], [2.0, 0.0], [0.9, 0.0]])
    v = obstacle_repulsion(pts, [ob], radius=0.25, gain=0.3)
    np.testing.assert_allclose(v[0], [0.3 * (1 - 0.1 / 0.25), 0.0])  # outward, linear profile
    np.testing.assert_allclose(v[1], [0.0, -0.3 * (1 - 0.2 / 0.25)])
    np.testing.assert_allclose(v[2], [0.0, 0.0])  # beyond the radius
    np.testing.assert_allclose(v[3], [0.3, 0.0])  # inside: capped, still outward
    # 3-D points against a planar circle: the push stays horizontal.
    v3 = obstacle_repulsion(np.array([[1.1, 0.0, -2.0]]), [ob], 0.25, 0.3)
    np.testing.assert_allclose(v3, [[0.18, 0.0, 0.0]])
    assert not obstacle_repulsion(pts, [], 0.25, 0.3).any()


def test_repulsion_generic_shapes_and_prebuilt_field() -> None:
    # Boxes go through signed_distance / closest_point; spheres through the stacked fast path.
    box = Box(np.array([0.0, 0.0]), np.array([1.0, 1.0]))
    ball = Sphere(np.array([5.0, 0.0, 0.0]), 0.5)
    pts = np.array([[1.1, 0.5, 0.0], [0.5, -0.05, 0.0], [5.0, 0.6, 0.0], [3.0, 3.0, 0.0]])
    field = RepulsionField.of([box, ball])
    v = obstacle_repulsion(pts, field, radius=0.25, gain=0.3)
    np.testing.assert_allclose(v[0], [0.3 * (1 - 0.1 / 0.25), 0.0, 0.0])
    np.testing.assert_allclose(v[1], [0.0, -0.3 * (1 - 0.05 / 0.25), 0.0])
    np.testing.assert_allclose(v[2], [0.0, 0.3 * (1 - 0.1 / 0.25), 0.0])
    np.testing.assert_allclose(v[3], 0.0)
    np.testing.assert_allclose(obstacle_repulsion(pts, [box, ball], 0.25, 0.3), v)


def _hover_ref(p: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
    ref = np.zeros((5, 3))
    ref[0] = np.zeros(3) if p is None else p
    return ref


def test_hover_thrust_is_mg() -> None:
    cmd = se3_control(np.zeros(3), np.zeros(3), np.eye(3), np.zeros(3), _hover_ref(), 0.0, GAINS)
    assert cmd.thrust == pytest.approx(MASS * GRAVITY, rel=1e-12)
    np.testing.assert_allclose(cmd.moment, 0.0, atol=1e-12)
    np.testing.assert_allclose(cmd.R_c, np.eye(3), atol=1e-12)


def test_commanded_acceleration_is_realised_by_thrust_and_attitude() -> None:
    # With R = R_c the thrust -F R_c e3 / m plus gravity gives back a_c (NED, eq. 1).
    a_c = np.array([1.0, -0.5, -2.0])  # forward, left and up (z down)
    ref = np.zeros((5, 3))
    ref[2] = a_c
    R_c, _, _ = desired_attitude(a_c, 0.3)
    cmd = se3_control(np.zeros(3), np.zeros(3), R_c, np.zeros(3), ref, 0.3, GAINS)
    np.testing.assert_allclose(cmd.R_c, R_c, atol=1e-12)
    acc = GRAVITY * E3 - cmd.thrust / MASS * R_c @ E3
    np.testing.assert_allclose(acc, a_c, atol=1e-12)
    # The heading of the body x axis is the yaw.
    assert math.atan2(R_c[1, 0], R_c[0, 0]) == pytest.approx(0.3)
    # Accelerating north tilts the nose down: body z (down) leans backwards (negative north).
    assert R_c[0, 2] < 0


def test_attitude_error_sign_restores() -> None:
    # Rolled right by 0.1 rad while R_c = I: the moment about body x must be negative.
    th = 0.1
    R = np.array([[1, 0, 0], [0, math.cos(th), -math.sin(th)], [0, math.sin(th), math.cos(th)]])
    cmd = se3_control(np.zeros(3), np.zeros(3), R, np.zeros(3), _hover_ref(), 0.0, GAINS)
    assert cmd.e_R[0] == pytest.approx(math.sin(th), rel=1e-12)
    assert cmd.moment[0] < 0 and abs(cmd.moment[1]) < 1e-12


def _circle_ref(t: float, radius: float = 1.5, w: float = 0.8) -> NDArray[np.float64]:
    """p(t) = [r cos wt, r sin wt, -2 - 0.3 sin wt] and its four derivatives (NED)."""
    out = np.zeros((5, 3))
    for k in range(5):
        c = w**k
        ph = w * t + k * math.pi / 2
        out[k] = [radius * c * math.cos(ph), radius * c * math.sin(ph), -0.3 * c * math.sin(ph)]
    out[0, 2] -= 2.0
    return out


def test_reference_angular_velocity_matches_finite_differences() -> None:
    # On the reference (zero errors) a_c = p'' and its derivatives are p''', p'''': Omega_c and
    # Omega_c' must be the true body rates of R_c(t).
    h = 1e-4
    yaw = lambda t: (0.4 * t, 0.4, 0.0)  # noqa: E731 - a short local closed form

    def attitude(t: float) -> tuple[NDArray[np.float64], ...]:
        r = _circle_ref(t)
        return desired_attitude(r[2], yaw(t), r[3:5])

    t = 0.7
    R, Om, Om_dot = attitude(t)
    Rp, Om_p, _ = attitude(t + h)
    Rm, Om_m, _ = attitude(t - h)
    Om_fd = vee(R.T @ (Rp - Rm) / (2 * h))
    np.testing.assert_allclose(Om, Om_fd, atol=1e-7)
    np.testing.assert_allclose(Om_dot, (Om_p - Om_m) / (2 * h), atol=1e-6)
    assert np.abs(Om).max() > 0.1  # a non-trivial rate, so the check has teeth


def _expm_so3(w: NDArray[np.float64]) -> NDArray[np.float64]:
    th = float(np.linalg.norm(w))
    K = hat(w)
    if th < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + math.sin(th) / th * K + (1 - math.cos(th)) / th**2 * K @ K


def _fly(t_end: float, dt: float, p0: NDArray[np.float64], R0: NDArray[np.float64]) -> float:
    """Rigid body (1)-(2) in NED under se3_control; returns the final position error."""
    p, v, R, Om = p0.copy(), np.zeros(3), R0.copy(), np.zeros(3)
    J_inv = np.linalg.inv(J)
    steps = round(t_end / dt)
    for k in range(steps):
        t = k * dt
        ref = _circle_ref(t)
        cmd = se3_control(p, v, R, Om, ref, (0.4 * t, 0.4, 0.0), GAINS)
        # Semi-implicit Euler on the group: rates, attitude, then translation.
        Om = Om + dt * J_inv @ (cmd.moment - np.cross(Om, J @ Om))
        R = R @ _expm_so3(Om * dt)
        v = v + dt * (GRAVITY * E3 - cmd.thrust / MASS * R @ E3)
        p = p + dt * v
    return float(np.linalg.norm(p - _circle_ref(steps * dt)[0]))


def test_closed_loop_converges_from_offset_and_tilt() -> None:
    tilt = _expm_so3(np.array([0.35, -0.2, 0.5]))
    err0 = float(np.linalg.norm(np.array([0.5, 0.8, -2.8]) - _circle_ref(0.0)[0]))
    err = _fly(8.0, 4e-3, np.array([0.5, 0.8, -2.8]), tilt)
    assert err0 > 1.0 and err < 0.01


def test_gain_validation() -> None:
    with pytest.raises(ValueError, match="mass"):
        Se3Gains(0.0, J)
    with pytest.raises(ValueError, match="inertia"):
        Se3Gains(1.0, -J)
    with pytest.raises(ValueError, match="ref"):
        se3_control(np.zeros(3), np.zeros(3), np.eye(3), np.zeros(3), np.zeros((3, 3)), 0.0, GAINS)
