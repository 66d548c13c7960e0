"""Reference reconstruction (21) in both estimation modes, the leader signal and shifts."""

from __future__ import annotations

import numpy as np
import pytest

from companion.formation import FilterSizeTransition, PolynomialSizeTransition
from companion.params import Layout, PlanParams, reference_derivatives
from companion.reference import (
    follower_references,
    leader_signal,
    point_propagator,
    point_size,
    point_vector,
    propagate_point,
    reconstruct,
    reference_from_point,
    shift_position,
    signal_size,
)

C = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])


def _plan(rng: np.random.Generator, polynomial: bool = False) -> PlanParams:
    cps = np.cumsum(rng.normal(size=(3, 6, 2)) * 0.3, axis=1)
    cps[1:, 0] = cps[:-1, -1]  # C0 joints, as the planner makes them
    size = (
        PolynomialSizeTransition.from_boundary(1.0, 2.0, [1.0, 0, 0, 0, 0], 0.6)
        if polynomial
        else FilterSizeTransition(1.0, 0.6, 1.0, 0.6)
    )
    return PlanParams(3, 10.0, np.array([1.0, 1.5, 2.0]), cps, size)


def test_point_vector_round_trip() -> None:
    rng = np.random.default_rng(0)
    p = rng.normal(size=(5, 2))
    d = rng.normal(size=5)
    v = point_vector(p, d)
    assert v.shape == (point_size(2),) == (9,)
    np.testing.assert_array_equal(v, [*p[0], *p[1], *p[2], *d[:3]])
    p2, d2 = reference_from_point(v, 2)
    np.testing.assert_array_equal(p2[:3], p[:3])
    np.testing.assert_array_equal(p2[3:], 0.0)  # not carried: zero jerk and snap
    np.testing.assert_array_equal(d2[:3], d[:3])
    with pytest.raises(ValueError, match="length"):
        reference_from_point(v[:-1], 2)


def test_eq21_offsets_every_derivative() -> None:
    rng = np.random.default_rng(1)
    p = rng.normal(size=(4, 5, 2))
    d = rng.normal(size=(4, 5))
    out = follower_references(p, d, C)
    for i in range(4):
        for j in range(5):
            np.testing.assert_allclose(out[i, j], p[i, j] + C[i] * d[i, j])


@pytest.mark.parametrize("polynomial", [False, True])
def test_params_mode_reconstructs_the_plan(polynomial: bool) -> None:
    rng = np.random.default_rng(2)
    plan = _plan(rng, polynomial)
    layout = plan.layout
    s = plan.to_vector()
    est = np.stack([s, s, s, s])
    for t in (9.0, 10.3, 12.0, 14.4, 20.0):
        p_hat, d_hat, ref = reconstruct("params", est, t, layout, C)
        p_true, d_true = reference_derivatives(s, layout, t)
        for i in range(4):
            np.testing.assert_allclose(p_hat[i], p_true, atol=1e-12)
            np.testing.assert_allclose(d_hat[i], d_true, atol=1e-12)
            np.testing.assert_allclose(ref[i], p_true + C[i] * d_true[:, None], atol=1e-12)
    assert signal_size("params", layout) == layout.size
    np.testing.assert_array_equal(leader_signal("params", s, layout, 11.0), s)


def test_point_mode_signal_is_the_reference_point() -> None:
    rng = np.random.default_rng(3)
    plan = _plan(rng)
    layout = plan.layout
    s = plan.to_vector()
    v = leader_signal("point", s, layout, 11.2)
    p, d = reference_derivatives(s, layout, 11.2)
    np.testing.assert_allclose(v, point_vector(p, d), atol=1e-12)
    p_hat, d_hat, ref = reconstruct("point", np.stack([v, v]), 11.2, layout, C[:2])
    np.testing.assert_allclose(p_hat[:, :3], np.broadcast_to(p[:3], (2, 3, 2)), atol=1e-12)
    np.testing.assert_allclose(ref[1, 0], p[0] + C[1] * d[0], atol=1e-12)
    assert signal_size("point", layout) == 9


def test_shift_position_translates_the_curve() -> None:
    rng = np.random.default_rng(4)
    plan = _plan(rng)
    layout = plan.layout
    s = plan.to_vector()
    off = np.array([0.3, -0.2])
    shifted = shift_position("params", s, layout, off)
    for t in (10.0, 11.7, 13.9):
        p0, d0 = reference_derivatives(s, layout, t)
        p1, d1 = reference_derivatives(shifted, layout, t)
        np.testing.assert_allclose(p1[0], p0[0] + off, atol=1e-12)
        np.testing.assert_allclose(p1[1:], p0[1:], atol=1e-12)
        np.testing.assert_allclose(d1, d0)
    v = leader_signal("point", s, layout, 11.0)
    moved = shift_position("point", np.stack([v, v]), layout, np.stack([off, -off]))
    np.testing.assert_allclose(moved[0, :2], v[:2] + off)
    np.testing.assert_allclose(moved[1, :2], v[:2] - off)
    np.testing.assert_array_equal(moved[:, 2:], np.stack([v[2:], v[2:]]))


def test_bad_mode() -> None:
    layout = Layout(3, 5, 2, "filter")
    with pytest.raises(ValueError, match="mode"):
        signal_size("pose", layout)  # type: ignore[arg-type]


def test_propagate_point_is_exact_for_constant_acceleration() -> None:
    p0, v0, a = np.array([1.0, -2.0]), np.array([0.5, 0.3]), np.array([-0.2, 0.4])
    d = np.array([0.8, -0.1, 0.05])
    v = point_vector(np.stack([p0, v0, a]), d)
    for tau in (0.0, 0.05, 0.37):
        out = propagate_point(v, tau, 2)
        np.testing.assert_allclose(out[:2], p0 + v0 * tau + 0.5 * a * tau**2, rtol=1e-14)
        np.testing.assert_allclose(out[2:4], v0 + a * tau, rtol=1e-14)
        np.testing.assert_allclose(out[4:6], a)
        np.testing.assert_allclose(
            out[6:], [d[0] + d[1] * tau + 0.5 * d[2] * tau**2, d[1] + d[2] * tau, d[2]]
        )
        np.testing.assert_allclose(v @ point_propagator(tau, 2).T, out, rtol=1e-14, atol=1e-15)
    # Batched over values with one tau each.
    both = propagate_point(np.stack([v, v]), np.array([0.0, 0.1]), 2)
    np.testing.assert_allclose(both[0], v)
    np.testing.assert_allclose(both[1], propagate_point(v, 0.1, 2))
