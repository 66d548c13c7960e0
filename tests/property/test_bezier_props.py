"""Bezier invariants: convex hull (the SFC containment argument of eq. 16), hodograph hull."""

from __future__ import annotations

import numpy as np
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from companion.bezier import BezierSegment, BezierTrajectory, bernstein, derivative_matrix

SETTINGS = settings(max_examples=60, deadline=None)
TAU = np.linspace(0.0, 1.0, 201)


@st.composite
def curve_in_polytope(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Control points, and a random polytope {x : A x <= b} containing all of them.

    The polytope's faces have random outward normals; each face is placed at or beyond the
    farthest control point along its normal (random slack), so the points lie inside.
    """
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    dim = draw(st.integers(1, 3))
    n = draw(st.integers(1, 9))
    faces = draw(st.integers(dim + 1, 12))
    cp = rng.uniform(-5.0, 5.0, size=(n + 1, dim))
    a = rng.normal(size=(faces, dim))
    slack = rng.uniform(0.0, 1.0, size=faces) * draw(st.sampled_from([0.0, 1e-3, 1.0]))
    b = np.max(cp @ a.T, axis=0) + slack
    duration = draw(st.floats(0.05, 10.0))
    return cp, a, b, duration


@SETTINGS
@given(curve_in_polytope())
def test_curve_stays_in_polytope_of_its_control_points(case) -> None:
    cp, a, b, duration = case
    seg = BezierSegment(cp, duration)
    samples = seg.eval(TAU * duration)
    # Rounding of the power-basis evaluation only: coordinates are O(5).
    tol = 1e-10 * (1.0 + np.abs(b))
    assert np.all(samples @ a.T <= b + tol)


@SETTINGS
@given(curve_in_polytope(), st.integers(1, 3))
def test_derivative_stays_in_hull_of_its_hodograph(case, order: int) -> None:
    cp, _, _, duration = case
    n, dim = cp.shape[0] - 1, cp.shape[1]
    assume(order <= n)
    seg = BezierSegment(cp, duration)
    hodo = derivative_matrix(n, order, duration) @ cp
    samples = seg.eval(TAU * duration, order)
    # Per-axis box of the hodograph control points bounds the derivative (velocity limits).
    scale = 1.0 + np.max(np.abs(hodo))
    assert np.all(samples <= hodo.max(axis=0) + 1e-9 * scale)
    assert np.all(samples >= hodo.min(axis=0) - 1e-9 * scale)
    assert samples.shape == (TAU.size, dim)


@SETTINGS
@given(st.integers(0, 2**32 - 1), st.integers(0, 10), st.integers(1, 3))
def test_power_basis_evaluation_equals_bernstein_sum(seed: int, n: int, dim: int) -> None:
    rng = np.random.default_rng(seed)
    cp = rng.uniform(-3.0, 3.0, size=(n + 1, dim))
    duration = float(rng.uniform(0.1, 5.0))
    seg = BezierSegment(cp, duration)
    expected = bernstein(n, TAU) @ cp
    # Degree-10 power coefficients reach C(10,5)^2 ~ 6e4 times |P|: cancellation ~1e-11.
    np.testing.assert_allclose(seg.eval(TAU * duration), expected, rtol=0, atol=1e-9)


@SETTINGS
@given(st.integers(0, 2**32 - 1), st.integers(1, 4))
def test_trajectory_position_is_continuous_when_segments_join(seed: int, segments: int) -> None:
    rng = np.random.default_rng(seed)
    n, dim = 5, 2
    cps = rng.uniform(-3.0, 3.0, size=(segments, n + 1, dim))
    cps[1:, 0] = cps[:-1, -1]  # P_{m+1,0} = P_{m,n}: the C^0 joint constraint
    durations = rng.uniform(0.1, 3.0, size=segments)
    traj = BezierTrajectory(
        tuple(BezierSegment(c, float(T)) for c, T in zip(cps, durations, strict=True)), t0=2.0
    )
    joints = 2.0 + np.cumsum(durations)[:-1]
    eps = 1e-9
    left, right = traj.eval(joints - eps), traj.eval(joints + eps)
    # |p'| <= n * 6 / T_min bounds the change over 2 eps.
    assert np.all(np.abs(left - right) <= 2 * eps * n * 6.0 / durations.min() + 1e-12)
