"""Unit tests of sitl.dynamics: closed forms of eq. (1)-(2), conservation laws, ground contact."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.so3 import euler_to_quat, quat_to_rot
from sitl.dynamics import (
    GRAVITY,
    FleetState,
    QuadrotorParams,
    angular_momentum,
    gust_step,
    mechanical_energy,
    step,
)

DT = 1e-3


def _run(
    state: FleetState, throttle: np.ndarray, seconds: float, params: QuadrotorParams, **kw
) -> FleetState:
    for _ in range(round(seconds / DT)):
        state = step(state, throttle, DT, params, **kw)
    return state


def test_hover_thrust_equals_weight() -> None:
    p = QuadrotorParams()
    # Closed form: the hover command gives exactly m g of collective thrust.
    assert p.hover_throttle * p.max_thrust_n == pytest.approx(p.mass_kg * GRAVITY, rel=1e-12)
    assert p.thrust_coeff * p.hover_rotor_speed_rad_s**2 * 4 == pytest.approx(
        p.mass_kg * GRAVITY, rel=1e-12
    )
    s = FleetState.from_arrays(
        [[0.0, 0.0, -10.0]], rotor_speed=np.full(4, p.hover_rotor_speed_rad_s)
    )
    s = _run(s, np.full((1, 4), p.hover_throttle), 2.0, p)
    # Balanced forces and moments: nothing moves (round-off only).
    np.testing.assert_allclose(s.position[0], [0.0, 0.0, -10.0], atol=1e-9)
    np.testing.assert_allclose(s.velocity[0], 0.0, atol=1e-9)
    np.testing.assert_allclose(s.rates[0], 0.0, atol=1e-9)


def test_free_fall_matches_g() -> None:
    p = QuadrotorParams(drag_coeff_ns_m=0.0)
    s = FleetState.from_arrays([[1.0, 2.0, -100.0]], velocity=[0.5, 0.0, 0.0])
    s = _run(s, np.zeros((1, 4)), 3.0, p)
    # RK4 is exact for this polynomial trajectory: z = z0 + g t^2 / 2.
    np.testing.assert_allclose(
        s.position[0], [1.0 + 0.5 * 3.0, 2.0, -100.0 + 0.5 * GRAVITY * 9.0], atol=1e-9
    )
    np.testing.assert_allclose(s.velocity[0], [0.5, 0.0, GRAVITY * 3.0], atol=1e-9)


def test_linear_drag_closed_form_and_wind() -> None:
    p = QuadrotorParams(drag_coeff_ns_m=0.4)
    c_m = 0.4 / p.mass_kg
    wind = np.array([[3.0, -1.0, 0.0]])
    s = FleetState.from_arrays([[0.0, 0.0, -1000.0]])
    s = _run(s, np.zeros((1, 4)), 5.0, p, wind=wind)
    decay = 1.0 - math.exp(-c_m * 5.0)
    # m v' = m g e3 - c (v - w): each axis relaxes exponentially toward w + (m g / c) e3.
    expected = np.array([3.0 * decay, -1.0 * decay, GRAVITY / c_m * decay])
    np.testing.assert_allclose(s.velocity[0], expected, rtol=1e-9)


def test_energy_and_angular_momentum_conserved_torque_free() -> None:
    # Asymmetric body, tumbling, motors off, no drag: a torque-free rigid body in free fall.
    p = QuadrotorParams(inertia_kg_m2=np.array([0.02, 0.03, 0.05]), drag_coeff_ns_m=0.0)
    s = FleetState.from_arrays(
        [[0.0, 0.0, -1000.0]],
        velocity=[1.0, -2.0, 0.5],
        quaternion=euler_to_quat(0.3, -0.2, 1.0),
        rates=[3.0, 1.0, 2.0],
    )
    e0, h0 = mechanical_energy(s, p)[0], angular_momentum(s, p)[0]
    s = _run(s, np.zeros((1, 4)), 10.0, p)
    e1, h1 = mechanical_energy(s, p)[0], angular_momentum(s, p)[0]
    # Stated bound: relative drift below 1e-6 over 10 s at 1 kHz (RK4 + renormalisation).
    assert abs(e1 - e0) / abs(e0) < 1e-6
    assert np.linalg.norm(h1 - h0) / np.linalg.norm(h0) < 1e-6
    # The motion is a real tumble, not a trivial spin about a principal axis.
    assert not np.allclose(s.rates[0], [3.0, 1.0, 2.0], atol=0.1)


def test_motor_first_order_response() -> None:
    p = QuadrotorParams()
    s = FleetState.from_arrays([[0.0, 0.0, -100.0]])
    u = np.full((1, 4), 0.49)
    target = p.rotor_speed_max_rad_s * math.sqrt(0.49)
    s = _run(s, u, p.motor_tau_s * 10, p)  # 10 time constants
    np.testing.assert_allclose(s.rotor_speed[0], target * (1 - math.exp(-10.0)), rtol=1e-6)


def test_allocation_signs_px4_quad_x() -> None:
    p = QuadrotorParams()
    B = p.allocation
    a = p.arm_length_m / math.sqrt(2.0)
    # Motor 1, front right, counter-clockwise: rolls left (-), pitches nose up (+), yaws right (+).
    np.testing.assert_allclose(B[:, 0], [1.0, -a, a, p.torque_coeff_m], rtol=1e-12)
    # Motor 3, front left, clockwise.
    np.testing.assert_allclose(B[:, 2], [1.0, a, a, -p.torque_coeff_m], rtol=1e-12)
    np.testing.assert_allclose(B @ p.allocation_inverse, np.eye(4), atol=1e-12)


@pytest.mark.parametrize(
    ("motors", "axis", "sign"),
    [((2, 1), 0, 1.0), ((0, 3), 0, -1.0), ((0, 2), 1, 1.0), ((0, 1), 2, 1.0), ((2, 3), 2, -1.0)],
)
def test_differential_thrust_turns_the_body(
    motors: tuple[int, int], axis: int, sign: float
) -> None:
    p = QuadrotorParams()
    h = p.hover_rotor_speed_rad_s
    u = np.full((1, 4), p.hover_throttle)
    u[0, list(motors)] += 0.05
    s = FleetState.from_arrays([[0.0, 0.0, -100.0]], rotor_speed=np.full(4, h))
    s = _run(s, u, 0.1, p)
    # Left motors (rear left 2, front left 3) up -> roll right; front (1, 3) -> pitch up;
    # counter-clockwise (1, 2) -> yaw right.
    assert sign * s.rates[0, axis] > 0.01  # yaw authority is the weakest (k_m = 0.016 m)
    others = [k for k in range(3) if k != axis]
    assert np.all(np.abs(s.rates[0, others]) < 1e-6)


def test_tilted_thrust_accelerates_along_minus_body_z() -> None:
    p = QuadrotorParams(drag_coeff_ns_m=0.0)
    q = euler_to_quat(0.0, -0.3, 0.0)  # nose down
    h = p.hover_rotor_speed_rad_s
    s = FleetState.from_arrays([[0.0, 0.0, -100.0]], quaternion=q, rotor_speed=np.full(4, h))
    s = step(s, np.full((1, 4), p.hover_throttle), DT, p)
    R = quat_to_rot(q)
    a_expected = GRAVITY * np.array([0.0, 0.0, 1.0]) - GRAVITY * R @ [0.0, 0.0, 1.0]
    np.testing.assert_allclose(s.velocity[0] / DT, a_expected, rtol=1e-6)
    assert a_expected[0] > 0  # nose down flies north


def test_resting_on_the_ground() -> None:
    p = QuadrotorParams()
    s = FleetState.at_rest(2, yaw_rad=[0.0, 1.0])
    s = _run(s, np.zeros((2, 4)), 1.0, p)
    np.testing.assert_array_equal(s.position, 0.0)
    np.testing.assert_array_equal(s.velocity, 0.0)
    assert s.contact.all()
    # Idle spin does not lift it either.
    s = _run(s, np.full((2, 4), 0.1), 0.5, p)
    np.testing.assert_array_equal(s.position[:, 2], 0.0)


def test_drop_lands_levels_and_keeps_heading() -> None:
    p = QuadrotorParams()
    q = euler_to_quat(0.2, -0.1, 0.7)
    s = FleetState.from_arrays([[0.0, 0.0, -1.0]], quaternion=q, rates=[0.5, 0.0, 0.2])
    max_z = -np.inf
    for _ in range(1000):
        s = step(s, np.zeros((1, 4)), DT, p)
        max_z = max(max_z, s.position[0, 2])
    assert max_z <= 0.0  # never below the floor
    assert s.contact[0]
    np.testing.assert_array_equal(s.velocity[0], 0.0)
    w, x, y, z = s.quaternion[0]
    assert x == 0.0 and y == 0.0
    # Heading kept: the yaw at touchdown (0.7 rad plus the spin during the fall).
    assert 0.7 < 2 * math.atan2(z, w) < 0.7 + 0.2 * 0.46


def test_lift_off_under_full_throttle() -> None:
    p = QuadrotorParams()
    s = FleetState.at_rest(1)
    s = _run(s, np.full((1, 4), 0.8), 1.0, p)
    assert s.position[0, 2] < -0.5
    assert not s.contact[0]


def test_scalar_and_vectorised_paths_agree() -> None:
    rng = np.random.default_rng(0)
    p = QuadrotorParams()
    n = 20  # above the float-path threshold: numpy rows
    s = FleetState.from_arrays(
        rng.uniform(-5, 0, (n, 3)) - [0, 0, 1],
        velocity=rng.normal(size=(n, 3)),
        quaternion=rng.normal(size=(n, 4)),
        rates=rng.normal(size=(n, 3)),
        rotor_speed=rng.uniform(300, 900, (n, 4)),
    )
    u = rng.uniform(0, 1, (n, 4))
    wind = rng.normal(size=(n, 3))
    both = step(s, u, DT, p, wind=wind)
    for i in range(n):
        one = FleetState.from_arrays(
            s.position[i : i + 1], s.velocity[i], s.quaternion[i], s.rates[i], s.rotor_speed[i]
        )
        alone = step(one, u[i : i + 1], DT, p, wind=wind[i : i + 1])
        np.testing.assert_allclose(alone.x[:, 0], both.x[:, i], rtol=1e-12, atol=1e-12)


def test_ground_contact_paths_agree() -> None:
    p = QuadrotorParams()
    n = 16
    q = euler_to_quat(np.linspace(-0.3, 0.3, n), 0.1, np.linspace(0, 3, n))
    s = FleetState.from_arrays(
        np.zeros((n, 3)) + [0, 0, -1e-4], velocity=[0.0, 0.2, 1.0], quaternion=q
    )
    u = np.tile(np.linspace(0, 1, n)[:, None], (1, 4))
    both = step(s, u, DT, p)
    for i in range(n):
        one = FleetState.from_arrays(s.position[i : i + 1], s.velocity[i], s.quaternion[i])
        alone = step(one, u[i : i + 1], DT, p)
        np.testing.assert_allclose(alone.x[:, 0], both.x[:, i], atol=1e-12)
        assert alone.contact[0] == both.contact[i]


def test_moment_disturbance_spins_the_body() -> None:
    p = QuadrotorParams()
    s = FleetState.from_arrays([[0.0, 0.0, -100.0]])
    s = step(s, np.zeros((1, 4)), DT, p, moment_disturbance=[[0.0, 0.0, 0.04]])
    assert s.rates[0, 2] == pytest.approx(0.04 / p.inertia_kg_m2[2] * DT, rel=1e-9)


def test_bad_inputs_raise() -> None:
    p = QuadrotorParams()
    s = FleetState.at_rest(2)
    with pytest.raises(ValueError, match="throttle"):
        step(s, np.zeros((1, 4)), DT, p)
    with pytest.raises(ValueError, match="dt"):
        step(s, np.zeros((2, 4)), 0.0, p)
    with pytest.raises(ValueError, match="mass_kg"):
        QuadrotorParams(mass_kg=-1.0)
    with pytest.raises(ValueError, match="inertia"):
        QuadrotorParams(inertia_kg_m2=np.array([0.1, 0.0, 0.1]))
    with pytest.raises(ValueError, match="at least one"):
        FleetState.at_rest(0)
    with pytest.raises(ValueError, match="shape"):
        FleetState(np.zeros((16, 2)), np.zeros(2, dtype=bool))


def test_state_is_frozen() -> None:
    s = FleetState.at_rest(1)
    with pytest.raises(ValueError):
        s.x[0, 0] = 1.0


def test_gust_is_seeded_ornstein_uhlenbeck() -> None:
    rng = np.random.default_rng(0)
    g = np.zeros((2000, 3))
    for _ in range(400):  # 40 tau: stationary
        g = gust_step(g, 0.1, 1.0, 0.5, rng)
    # Stationary standard deviation is sigma (4000-sample estimate: a few percent).
    assert np.std(g) == pytest.approx(0.5, rel=0.05)
    a = gust_step(np.ones(3), 0.1, 1.0, 0.5, np.random.default_rng(1))
    b = gust_step(np.ones(3), 0.1, 1.0, 0.5, np.random.default_rng(1))
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(gust_step(np.ones(3), 0.1, 1.0, 0.0, rng), 0.0)
