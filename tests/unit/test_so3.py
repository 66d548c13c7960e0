"""Unit tests of companion.so3 against closed forms, scipy and finite differences."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import expm
from scipy.spatial.transform import Rotation

from companion import so3

finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)
angle = st.floats(-np.pi, np.pi, allow_nan=False)
vec3 = st.tuples(finite, finite, finite).map(np.array)


def _random_quats(n: int) -> np.ndarray:
    rng = np.random.default_rng(0)
    q = rng.normal(size=(n, 4))
    return so3.quat_normalize(q)


@given(vec3, vec3)
def test_hat_is_cross_product(v: np.ndarray, w: np.ndarray) -> None:
    np.testing.assert_allclose(so3.hat(v) @ w, np.cross(v, w), rtol=1e-12, atol=1e-9)


@given(vec3)
def test_vee_inverts_hat(v: np.ndarray) -> None:
    np.testing.assert_array_equal(so3.vee(so3.hat(v)), v)
    H = so3.hat(v)
    np.testing.assert_array_equal(H, -H.T)


def test_hat_vee_batched() -> None:
    v = np.random.default_rng(0).normal(size=(5, 7, 3))
    H = so3.hat(v)
    assert H.shape == (5, 7, 3, 3)
    np.testing.assert_array_equal(so3.vee(H), v)


def test_shape_errors() -> None:
    with pytest.raises(ValueError, match="hat"):
        so3.hat(np.zeros(4))
    with pytest.raises(ValueError, match="vee"):
        so3.vee(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="non-zero"):
        so3.quat_normalize(np.zeros(4))
    with pytest.raises(ValueError, match="finite"):
        so3.quat_to_rot([np.nan, 0, 0, 1])


def test_quat_to_rot_matches_scipy() -> None:
    q = _random_quats(200)
    R = so3.quat_to_rot(q)
    # scipy is scalar-last (x, y, z, w).
    R_ref = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix()
    np.testing.assert_allclose(R, R_ref, atol=1e-14)
    np.testing.assert_allclose(
        R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-14
    )
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-14)


def test_rot_to_quat_round_trip_including_half_turns() -> None:
    q = _random_quats(500)
    np.testing.assert_allclose(so3.rot_to_quat(so3.quat_to_rot(q)), q, atol=1e-12)
    # 180 degree rotations about each axis and a diagonal: trace = -1, w = 0.
    for axis in (np.eye(3)[0], np.eye(3)[1], np.eye(3)[2], np.ones(3) / np.sqrt(3)):
        R = expm(so3.hat(np.pi * axis))
        q1 = so3.rot_to_quat(R)
        np.testing.assert_allclose(so3.quat_to_rot(q1), R, atol=1e-12)


def test_quat_mul_composes_rotations() -> None:
    p, q = _random_quats(50), _random_quats(50)[::-1]
    R_pq = so3.quat_to_rot(so3.quat_mul(p, q))
    np.testing.assert_allclose(R_pq, so3.quat_to_rot(p) @ so3.quat_to_rot(q), atol=1e-13)
    ident = so3.quat_mul(p, so3.quat_conj(p))
    np.testing.assert_allclose(
        so3.quat_normalize(ident), np.tile([1.0, 0, 0, 0], (50, 1)), atol=1e-13
    )


def test_euler_closed_forms_ned_frd() -> None:
    # Yaw 90 deg: body x (forward) points east (world y).
    R = so3.euler_to_rot(0.0, 0.0, np.pi / 2)
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    # Pitch up 30 deg: nose rises, i.e. forward axis gets a negative down component.
    R = so3.euler_to_rot(0.0, np.radians(30), 0.0)
    np.testing.assert_allclose(R @ [1, 0, 0], [np.cos(np.pi / 6), 0, -0.5], atol=1e-15)
    # Roll right 30 deg: body right wing (y) dips, gaining a positive down component.
    R = so3.euler_to_rot(np.radians(30), 0.0, 0.0)
    np.testing.assert_allclose(R @ [0, 1, 0], [0, np.cos(np.pi / 6), 0.5], atol=1e-15)
    # Thrust -R e3 tilts toward north when pitched nose down (negative pitch).
    R = so3.euler_to_rot(0.0, -0.2, 0.0)
    assert (-R @ [0, 0, 1])[0] > 0


@settings(max_examples=200)
@given(angle, st.floats(-1.5, 1.5), angle)
def test_euler_round_trip(roll: float, pitch: float, yaw: float) -> None:
    R = so3.euler_to_rot(roll, pitch, yaw)
    np.testing.assert_allclose(so3.euler_to_rot(*so3.rot_to_euler(R)), R, atol=1e-12)
    q = so3.euler_to_quat(roll, pitch, yaw)
    np.testing.assert_allclose(so3.quat_to_rot(q), R, atol=1e-12)
    np.testing.assert_allclose(so3.euler_to_rot(*so3.quat_to_euler(q)), R, atol=1e-12)


def test_euler_matches_scipy_intrinsic_zyx() -> None:
    rng = np.random.default_rng(0)
    e = rng.uniform([-3, -1.5, -3], [3, 1.5, 3], size=(100, 3))
    R = so3.euler_to_rot(e[:, 0], e[:, 1], e[:, 2])
    R_ref = Rotation.from_euler("ZYX", e[:, ::-1]).as_matrix()
    np.testing.assert_allclose(R, R_ref, atol=1e-14)
    np.testing.assert_allclose(so3.rot_to_euler(R), e, atol=1e-12)


def test_gimbal_lock_is_consistent() -> None:
    R = so3.euler_to_rot(0.3, np.pi / 2, 0.5)
    np.testing.assert_allclose(so3.euler_to_rot(*so3.rot_to_euler(R)), R, atol=1e-12)


def test_attitude_error_small_angle_and_sign() -> None:
    rng = np.random.default_rng(0)
    R_d = so3.quat_to_rot(_random_quats(1)[0])
    theta = 1e-4 * rng.normal(size=3)
    R = R_d @ expm(so3.hat(theta))
    # First order: e_R = theta; the quadratic remainder is O(|theta|^2) ~ 1e-8.
    np.testing.assert_allclose(so3.attitude_error(R, R_d), theta, atol=1e-10)
    np.testing.assert_array_equal(so3.attitude_error(R_d, R_d), np.zeros(3))


def test_attitude_error_closed_form() -> None:
    # About a fixed axis: e_R = sin(angle) * axis exactly.
    axis = np.array([1.0, 2.0, -2.0]) / 3.0
    for a in (0.1, 1.0, 2.5):
        R = expm(so3.hat(a * axis))
        np.testing.assert_allclose(so3.attitude_error(R, np.eye(3)), np.sin(a) * axis, atol=1e-14)


def test_attitude_error_is_gradient_of_psi() -> None:
    # Psi = 1/2 tr(I - R_d^T R); its derivative along R -> R expm(hat(eta)) is e_R . eta.
    R = so3.quat_to_rot(_random_quats(3)[1])
    R_d = so3.quat_to_rot(_random_quats(3)[2])
    e_R = so3.attitude_error(R, R_d)

    def psi(M: np.ndarray) -> float:
        return 0.5 * float(np.trace(np.eye(3) - R_d.T @ M))

    h = 1e-6
    for k in range(3):
        eta = np.eye(3)[k]
        d = (psi(R @ expm(so3.hat(h * eta))) - psi(R @ expm(so3.hat(-h * eta)))) / (2 * h)
        assert d == pytest.approx(e_R[k], abs=1e-8)


def test_angular_velocity_error() -> None:
    R = so3.euler_to_rot(0.1, -0.2, 0.7)
    Omega = np.array([0.3, -0.1, 0.2])
    np.testing.assert_allclose(so3.angular_velocity_error(R, Omega, R, Omega), 0.0, atol=1e-15)
    R_d = so3.euler_to_rot(0.0, 0.0, np.pi / 2)
    e = so3.angular_velocity_error(np.eye(3), np.zeros(3), R_d, np.array([1.0, 0.0, 0.0]))
    # R^T R_d Omega_d with R = I is R_d Omega_d = +y.
    np.testing.assert_allclose(e, [0.0, -1.0, 0.0], atol=1e-15)
