"""Bezier core: basis, hodographs, exact jerk cost and evaluation against closed forms."""

from __future__ import annotations

from math import comb

import numpy as np
import pytest
from scipy import integrate

from companion.bezier import (
    BezierSegment,
    BezierTrajectory,
    bernstein,
    derivative_cost_matrix,
    derivative_matrix,
    endpoint_rows,
    interpolation_matrix,
    jerk_cost_matrix,
    piecewise_positions,
    third_difference_cost_matrix,
)


def _bezier_direct(cp: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """Textbook sum_j C(n, j) tau^j (1 - tau)^(n - j) P_j, independent of the module."""
    n = cp.shape[0] - 1
    out = np.zeros((tau.size, cp.shape[1]))
    for j in range(n + 1):
        out += comb(n, j) * (tau**j * (1 - tau) ** (n - j))[:, None] * cp[j]
    return out


def _central_difference(f, t: float, h: float) -> np.ndarray:
    return (f(t + h) - f(t - h)) / (2 * h)


# --- basis and matrices -----------------------------------------------------------------


@pytest.mark.parametrize("n", [0, 1, 3, 5, 9])
def test_bernstein_matches_binomial_formula_and_sums_to_one(n: int) -> None:
    tau = np.linspace(0.0, 1.0, 13)
    b = bernstein(n, tau)
    assert b.shape == (13, n + 1)
    np.testing.assert_allclose(b.sum(axis=1), 1.0, rtol=0, atol=1e-14)
    expected = _bezier_direct(np.eye(n + 1), tau)
    np.testing.assert_allclose(b, expected, rtol=0, atol=1e-14)
    # Interpolation of the end control points.
    assert b[0, 0] == 1.0 and b[-1, -1] == 1.0


def test_bernstein_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="degree"):
        bernstein(-1, np.array([0.5]))
    with pytest.raises(ValueError, match="shape"):
        bernstein(3, np.zeros((2, 2)))


def test_derivative_matrix_order_zero_is_identity() -> None:
    np.testing.assert_array_equal(derivative_matrix(5, 0, 2.0), np.eye(6))


def test_derivative_matrix_first_order_closed_form() -> None:
    # Hodograph of a cubic: 3/T (P_{j+1} - P_j).
    d = derivative_matrix(3, 1, 2.0)
    expected = 1.5 * np.array([[-1, 1, 0, 0], [0, -1, 1, 0], [0, 0, -1, 1]], dtype=float)
    np.testing.assert_allclose(d, expected, rtol=0, atol=1e-15)


@pytest.mark.parametrize(("n", "duration"), [(3, 0.7), (5, 2.0), (7, 1.3)])
def test_derivative_matrix_agrees_with_eval(n: int, duration: float) -> None:
    rng = np.random.default_rng(0)
    cp = rng.normal(size=(n + 1, 3))
    seg = BezierSegment(cp, duration)
    tau = np.linspace(0.0, 1.0, 11)
    for order in range(n + 1):
        hodo = derivative_matrix(n, order, duration) @ cp  # control points of p^(order)
        from_hodograph = bernstein(n - order, tau) @ hodo
        # Tolerance: power-basis evaluation of degree <= 7 with O(1) coefficients.
        np.testing.assert_allclose(
            seg.eval(tau * duration, order), from_hodograph, rtol=1e-10, atol=1e-10
        )


def test_derivative_matrix_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError, match="exceeds the degree"):
        derivative_matrix(3, 4, 1.0)
    with pytest.raises(ValueError, match="duration"):
        derivative_matrix(3, 1, 0.0)
    with pytest.raises(ValueError, match="order"):
        derivative_matrix(3, -1, 1.0)


@pytest.mark.parametrize("order", [0, 1, 2, 3, 4, 5])
def test_endpoint_rows_match_eval(order: int) -> None:
    rng = np.random.default_rng(1)
    n, duration = 5, 1.7
    cp = rng.normal(size=(n + 1, 2))
    seg = BezierSegment(cp, duration)
    r = endpoint_rows(n, order, duration)
    assert r.shape == (2, n + 1)
    np.testing.assert_allclose(r[0] @ cp, seg.eval(0.0, order), rtol=1e-11, atol=1e-11)
    np.testing.assert_allclose(r[1] @ cp, seg.eval(duration, order), rtol=1e-11, atol=1e-11)


def test_endpoint_rows_beyond_degree_are_zero() -> None:
    np.testing.assert_array_equal(endpoint_rows(3, 4, 1.0), np.zeros((2, 4)))


@pytest.mark.parametrize(("n", "duration"), [(3, 1.0), (4, 0.35), (5, 2.0), (6, 3.1), (8, 0.9)])
def test_jerk_cost_matrix_matches_quadrature(n: int, duration: float) -> None:
    rng = np.random.default_rng(n)
    cp = rng.normal(size=(n + 1, 2))
    seg = BezierSegment(cp, duration)
    h = jerk_cost_matrix(n, duration)
    exact = sum(cp[:, d] @ h @ cp[:, d] for d in range(2))
    numeric, _ = integrate.quad(
        lambda t: float(np.sum(seg.eval(t, 3) ** 2)), 0.0, duration, epsabs=0, epsrel=1e-13
    )
    # quad is exact to ~1e-13 on these low-degree polynomial integrands.
    assert exact == pytest.approx(numeric, rel=1e-9)
    assert seg.jerk_cost() == pytest.approx(numeric, rel=1e-9)


@pytest.mark.parametrize("order", [1, 2, 4])
def test_derivative_cost_matrix_matches_quadrature(order: int) -> None:
    rng = np.random.default_rng(order)
    n, duration = 6, 1.4
    cp = rng.normal(size=(n + 1, 1))
    seg = BezierSegment(cp, duration)
    exact = cp[:, 0] @ derivative_cost_matrix(n, order, duration) @ cp[:, 0]
    numeric, _ = integrate.quad(
        lambda t: float(seg.eval(t, order)[0] ** 2), 0.0, duration, epsabs=0, epsrel=1e-13
    )
    assert exact == pytest.approx(numeric, rel=1e-9)


@pytest.mark.parametrize("n", [3, 5, 7])
def test_jerk_cost_matrix_is_symmetric_psd(n: int) -> None:
    h = jerk_cost_matrix(n, 1.3)
    np.testing.assert_array_equal(h, h.T)
    eig = np.linalg.eigvalsh(h)
    assert eig.min() > -1e-9 * eig.max()
    # Null space: polynomials of degree <= 2 (3 dimensions) have zero jerk.
    assert np.sum(eig < 1e-9 * eig.max()) == 3


def test_jerk_cost_scales_with_duration() -> None:
    # p'''(t) scales as T^-3 and the integral as T: the cost scales as T^-5.
    np.testing.assert_allclose(jerk_cost_matrix(5, 2.0), jerk_cost_matrix(5, 1.0) / 32, rtol=1e-12)


def test_jerk_cost_matrix_below_cubic_is_zero() -> None:
    np.testing.assert_array_equal(jerk_cost_matrix(2, 1.0), np.zeros((3, 3)))


@pytest.mark.parametrize("n", [3, 5, 8])
def test_third_difference_cost_matches_direct_loop(n: int) -> None:
    rng = np.random.default_rng(n)
    cp = rng.normal(size=(n + 1, 3))
    h = third_difference_cost_matrix(n)
    direct = sum(
        float(np.sum((cp[j + 3] - 3 * cp[j + 2] + 3 * cp[j + 1] - cp[j]) ** 2))
        for j in range(n - 2)
    )
    assert sum(cp[:, d] @ h @ cp[:, d] for d in range(3)) == pytest.approx(direct, rel=1e-12)
    np.testing.assert_array_equal(h, h.T)


# --- segments -----------------------------------------------------------------------------


@pytest.mark.parametrize(("n", "dim", "duration"), [(4, 1, 0.8), (5, 2, 2.0), (7, 3, 1.2)])
def test_segment_derivatives_match_central_differences(n: int, dim: int, duration: float) -> None:
    rng = np.random.default_rng(2)
    seg = BezierSegment(rng.normal(size=(n + 1, dim)), duration)
    h = 1e-5 * duration
    for t in np.linspace(0.1, 0.9, 5) * duration:
        for order in range(1, 5):
            fd = _central_difference(lambda x, o=order: seg.eval(x, o - 1), t, h)
            scale = 1.0 + np.max(np.abs(seg.eval(t, order)))
            # h^2 truncation (~1e-10 relative) plus rounding eps/h (~1e-11 relative).
            np.testing.assert_allclose(fd, seg.eval(t, order), rtol=0, atol=2e-6 * scale)


def test_segment_eval_matches_bernstein_sum_and_shapes() -> None:
    rng = np.random.default_rng(3)
    cp = rng.normal(size=(6, 2))
    seg = BezierSegment(cp, 2.5)
    t = np.linspace(0.0, 2.5, 17)
    np.testing.assert_allclose(seg.eval(t), _bezier_direct(cp, t / 2.5), rtol=0, atol=1e-13)
    assert seg.eval(1.0).shape == (2,)
    assert seg.eval(t, 2).shape == (17, 2)
    assert seg.eval(1.0, 6).shape == (2,) and not np.any(seg.eval(1.0, 6))
    np.testing.assert_array_equal(seg.eval(0.0), cp[0])
    np.testing.assert_allclose(seg.eval(2.5), cp[-1], rtol=0, atol=1e-13)
    assert seg.degree == 5 and seg.dim == 2
    assert seg.derivatives(1.0).shape == (5, 2)


def test_segment_is_frozen_and_validated() -> None:
    cp = np.zeros((4, 3))
    seg = BezierSegment(cp, 1.0)
    cp[0, 0] = 5.0  # the segment holds a copy
    assert seg.control_points[0, 0] == 0.0
    with pytest.raises(ValueError):
        seg.control_points[0, 0] = 1.0
    with pytest.raises(ValueError, match="duration"):
        BezierSegment(cp, 0.0)
    with pytest.raises(ValueError, match="duration"):
        BezierSegment(cp, float("nan"))
    with pytest.raises(ValueError, match="shape"):
        BezierSegment(np.zeros(4), 1.0)
    with pytest.raises(ValueError, match="finite"):
        BezierSegment(np.full((4, 2), np.inf), 1.0)
    with pytest.raises(ValueError, match="lie in"):
        seg.eval(1.5)


def test_segment_hodograph_matches_derivative_matrix() -> None:
    cp = np.arange(12, dtype=float).reshape(6, 2) ** 2
    seg = BezierSegment(cp, 0.5)
    np.testing.assert_allclose(seg.hodograph(2), derivative_matrix(5, 2, 0.5) @ cp)


# --- trajectories -------------------------------------------------------------------------


def _trajectory(rng: np.random.Generator, n: int = 5, dim: int = 2) -> BezierTrajectory:
    durations = (1.0, 2.0, 0.7)
    segments = tuple(BezierSegment(rng.normal(size=(n + 1, dim)), T) for T in durations)
    return BezierTrajectory(segments, t0=10.0)


def test_trajectory_timing_and_control_points() -> None:
    traj = _trajectory(np.random.default_rng(4))
    np.testing.assert_array_equal(traj.durations, [1.0, 2.0, 0.7])
    assert traj.t_end == pytest.approx(13.7)
    assert traj.control_points.shape == (3, 6, 2)
    np.testing.assert_array_equal(traj.control_points[1], traj.segments[1].control_points)


def test_trajectory_eval_dispatches_to_segments_and_clamps() -> None:
    traj = _trajectory(np.random.default_rng(5))
    seg = traj.segments
    for order in range(6):
        np.testing.assert_allclose(traj.eval(10.4, order), seg[0].eval(0.4, order), atol=1e-12)
        np.testing.assert_allclose(traj.eval(12.5, order), seg[1].eval(1.5, order), atol=1e-12)
        # A breakpoint belongs to the later segment.
        np.testing.assert_allclose(traj.eval(11.0, order), seg[1].eval(0.0, order), atol=1e-12)
        # Clamped outside the span.
        np.testing.assert_allclose(traj.eval(5.0, order), seg[0].eval(0.0, order), atol=1e-12)
        np.testing.assert_allclose(traj.eval(99.0, order), seg[2].eval(0.7, order), atol=1e-12)
    t = np.array([5.0, 10.4, 11.0, 12.5, 13.7, 99.0])
    batch = traj.eval(t, 2)
    assert batch.shape == (6, 2)
    for row, ti in zip(batch, t, strict=True):
        np.testing.assert_allclose(row, traj.eval(ti, 2), atol=1e-12)


def test_trajectory_derivatives_match_central_differences() -> None:
    traj = _trajectory(np.random.default_rng(6), n=7, dim=3)
    h = 1e-5
    # Interior points of all three segments (finite differences must not straddle a joint).
    for t in (10.2, 10.77, 11.5, 12.9, 13.4):
        derivs = traj.derivatives(t, max_order=4)
        assert derivs.shape == (5, 3)
        for order in range(1, 5):
            fd = _central_difference(lambda x, o=order: traj.eval(x, o - 1), t, h)
            scale = 1.0 + np.max(np.abs(derivs[order]))
            np.testing.assert_allclose(fd, derivs[order], rtol=0, atol=2e-6 * scale)
        for order in range(5):
            np.testing.assert_allclose(derivs[order], traj.eval(t, order), atol=1e-12)


def test_trajectory_derivatives_beyond_degree_are_zero() -> None:
    rng = np.random.default_rng(7)
    traj = BezierTrajectory((BezierSegment(rng.normal(size=(4, 2)), 1.0),))
    d = traj.derivatives(0.5, max_order=6)
    assert d.shape == (7, 2)
    np.testing.assert_array_equal(d[4:], 0.0)
    assert np.any(d[3] != 0.0)


def test_trajectory_jerk_cost_matches_quadrature() -> None:
    traj = _trajectory(np.random.default_rng(8))
    numeric = 0.0
    for start, seg in zip(10.0 + np.array([0.0, 1.0, 3.0]), traj.segments, strict=True):
        value, _ = integrate.quad(
            lambda t: float(np.sum(traj.eval(t, 3) ** 2)),
            start + 1e-12,
            start + seg.duration - 1e-12,
            epsabs=0,
            epsrel=1e-13,
        )
        numeric += value
    # The 1e-12 s trimmed at the joints changes the integral by ~1e-11 relative.
    assert traj.jerk_cost() == pytest.approx(numeric, rel=1e-9)


def test_trajectory_rejects_mixed_segments() -> None:
    a = BezierSegment(np.zeros((6, 2)), 1.0)
    with pytest.raises(ValueError, match="segment 1"):
        BezierTrajectory((a, BezierSegment(np.zeros((4, 2)), 1.0)))
    with pytest.raises(ValueError, match="segment 1"):
        BezierTrajectory((a, BezierSegment(np.zeros((6, 3)), 1.0)))
    with pytest.raises(ValueError, match="at least one"):
        BezierTrajectory(())
    with pytest.raises(ValueError, match="t0"):
        BezierTrajectory((a,), t0=float("inf"))


@pytest.mark.parametrize("n", [1, 4, 5, 9])
def test_interpolation_matrix_recovers_control_points_from_equispaced_samples(n: int) -> None:
    cp = np.random.default_rng(n).normal(size=(n + 1, 3))
    samples = _bezier_direct(cp, np.linspace(0.0, 1.0, n + 1))
    np.testing.assert_allclose(interpolation_matrix(n) @ samples, cp, atol=1e-9)


def test_piecewise_positions_match_the_trajectory_inside_and_beyond_its_span() -> None:
    rng = np.random.default_rng(7)
    cp = rng.normal(size=(3, 6, 2))
    durations = np.array([0.7, 1.3, 0.4])
    traj = BezierTrajectory(tuple(BezierSegment(c, T) for c, T in zip(cp, durations)), t0=2.0)
    t = np.concatenate([[1.0, 2.0, 2.7, 4.0, 4.4, 9.0], rng.uniform(2.0, 4.4, 50)])
    np.testing.assert_allclose(piecewise_positions(cp, durations, 2.0, t), traj.eval(t), atol=1e-12)
