"""s(t) layout (DESIGN.md section 3), PlanParams and the reference maps of Lemma 6."""

from __future__ import annotations

import timeit

import numpy as np
import pytest

from companion.errors import CompanionError
from companion.formation import FilterSizeTransition, PolynomialSizeTransition
from companion.params import (
    MIN_SEGMENT_S,
    MIN_TAU_S,
    MIN_TRANSITION_S,
    Layout,
    ParamsError,
    PlanParams,
    reference_derivatives,
    reference_derivatives_many,
)


def _plan(model: str, rng: np.random.Generator, m: int = 3, n: int = 5, dim: int = 2) -> PlanParams:
    size = (
        FilterSizeTransition(t_start=10.4, tau=0.6, d_from=1.0, d_to=0.45)
        if model == "filter"
        else PolynomialSizeTransition.from_boundary(10.4, 2.5, [1.0, -0.1, 0.02, 0.0, 0.1], 0.5)
    )
    return PlanParams(
        replan=7,
        t0=10.0,
        durations=rng.uniform(0.5, 2.0, size=m),
        control_points=rng.normal(size=(m, n + 1, dim)),
        size=size,
    )


# --- layout -------------------------------------------------------------------------------


@pytest.mark.parametrize(("model", "n_size"), [("filter", 4), ("polynomial", 12)])
def test_layout_size_and_slices(model: str, n_size: int) -> None:
    layout = Layout(segments=3, degree=5, dim=2, size_model=model)
    assert layout.size == 2 + 3 + 3 * 6 * 2 + n_size
    assert layout.durations == slice(2, 5)
    assert layout.control_points == slice(5, 41)
    assert layout.size_params == slice(41, 41 + n_size)
    assert layout.control_points_shape == (3, 6, 2)
    assert len(layout.size_fields) == n_size


def test_layout_indices_follow_c_order() -> None:
    layout = Layout(3, 5, 2, "polynomial")
    flat = np.arange(layout.size, dtype=float)
    cp = flat[layout.control_points].reshape(layout.control_points_shape)
    for m, j, axis in [(0, 0, 0), (1, 3, 1), (2, 5, 1)]:
        assert layout.control_point_index(m, j, axis) == cp[m, j, axis]
    assert layout.size_index("t_start") == 41 and layout.size_index("c9") == 52
    assert Layout(3, 5, 2, "filter").size_index("tau") == 42
    assert layout.coordinate_name(0) == "replan" and layout.coordinate_name(1) == "t0"
    assert layout.coordinate_name(3) == "durations[1]"
    assert layout.coordinate_name(layout.control_point_index(1, 3, 1)) == "control_points[1,3,1]"
    assert layout.coordinate_name(44) == "size.c1"
    with pytest.raises(KeyError, match="tau"):
        layout.size_index("tau")
    with pytest.raises(IndexError):
        layout.control_point_index(3, 0, 0)


def test_layout_validation() -> None:
    with pytest.raises(ValueError, match="segments"):
        Layout(0, 5, 2, "filter")
    with pytest.raises(ValueError, match="degree"):
        Layout(3, 0, 2, "filter")
    with pytest.raises(ValueError, match="size_model"):
        Layout(3, 5, 2, "spline")  # type: ignore[arg-type]


# --- PlanParams ---------------------------------------------------------------------------


@pytest.mark.parametrize("model", ["filter", "polynomial"])
def test_vector_places_every_field(model: str) -> None:
    plan = _plan(model, np.random.default_rng(0))
    layout = plan.layout
    v = plan.to_vector()
    assert v.shape == (layout.size,)
    assert v[0] == 7.0 and v[1] == 10.0
    np.testing.assert_array_equal(v[layout.durations], plan.durations)
    np.testing.assert_array_equal(
        v[layout.control_points].reshape(layout.control_points_shape), plan.control_points
    )
    assert v[layout.size_index("t_start")] == 10.4
    back = PlanParams.from_vector(v, layout)
    np.testing.assert_array_equal(back.to_vector(), v)
    assert back.replan == 7 and isinstance(back.size, type(plan.size))


def test_from_vector_rejects_wrong_length() -> None:
    plan = _plan("filter", np.random.default_rng(1))
    v = plan.to_vector()
    with pytest.raises(ParamsError, match="shape"):
        PlanParams.from_vector(v[:-1], plan.layout)
    with pytest.raises(ParamsError, match="shape"):
        PlanParams.from_vector(v[None, :], plan.layout)
    # ParamsError is both a CompanionError and a ValueError.
    with pytest.raises(CompanionError):
        PlanParams.from_vector(np.r_[v, 0.0], plan.layout)
    with pytest.raises(ValueError):
        PlanParams.from_vector(np.r_[v, 0.0], plan.layout)


def test_from_vector_names_the_bad_coordinate() -> None:
    plan = _plan("polynomial", np.random.default_rng(2))
    layout = plan.layout
    v = plan.to_vector()
    cases = [
        (0, 2.5, r"s\[0\] \(replan\) must be a non-negative integer"),
        (0, -1.0, r"s\[0\] \(replan\)"),
        (3, 0.0, r"s\[3\] \(durations\[1\]\) must be > 0"),
        (layout.control_point_index(2, 1, 0), np.nan, r"control_points\[2,1,0\]\) is not finite"),
        (1, np.inf, r"s\[1\] \(t0\) is not finite"),
        (layout.size_index("duration"), -2.0, "duration must be finite and > 0, got -2.0"),
        (layout.size_index("c0"), 0.0, "c_0 must be > 0"),
    ]
    for index, value, message in cases:
        bad = v.copy()
        bad[index] = value
        with pytest.raises(ParamsError, match=message):
            PlanParams.from_vector(bad, layout)
    filt = _plan("filter", np.random.default_rng(2))
    bad = filt.to_vector()
    bad[filt.layout.size_index("tau")] = 0.0
    with pytest.raises(ParamsError, match="tau must be finite and > 0"):
        PlanParams.from_vector(bad, filt.layout)


def test_plan_params_validation() -> None:
    size = FilterSizeTransition.hold(1.0)
    cp = np.zeros((2, 6, 2))
    with pytest.raises(ValueError, match="durations"):
        PlanParams(0, 0.0, np.array([1.0, 0.0]), cp, size)
    with pytest.raises(ValueError, match="shape"):
        PlanParams(0, 0.0, np.array([1.0, 1.0, 1.0]), cp, size)
    with pytest.raises(ValueError, match="replan"):
        PlanParams(-1, 0.0, np.array([1.0, 1.0]), cp, size)
    with pytest.raises(ValueError, match="size"):
        PlanParams(0, 0.0, np.array([1.0, 1.0]), cp, 1.0)  # type: ignore[arg-type]
    plan = PlanParams(0, 0.0, np.array([1.0, 1.0]), cp, size)
    with pytest.raises(ValueError):
        plan.durations[0] = 3.0  # frozen array


def test_trajectory_of_a_plan() -> None:
    plan = _plan("filter", np.random.default_rng(3))
    traj = plan.trajectory()
    assert traj.t0 == plan.t0 and traj.t_end == pytest.approx(plan.t_end)
    np.testing.assert_array_equal(traj.control_points, plan.control_points)
    np.testing.assert_array_equal(traj.durations, plan.durations)


# --- reference maps -------------------------------------------------------------------------


@pytest.mark.parametrize("model", ["filter", "polynomial"])
def test_reference_derivatives_equal_trajectory_and_transition(model: str) -> None:
    plan = _plan(model, np.random.default_rng(4))
    traj, v = plan.trajectory(), plan.to_vector()
    for t in np.linspace(plan.t0, plan.t_end, 23):
        p, d = reference_derivatives(v, plan.layout, float(t))
        assert p.shape == (5, 2) and d.shape == (5,)
        # Both paths use the power basis; differences are rounding of O(1/T^4) values.
        np.testing.assert_allclose(p, traj.derivatives(float(t)), rtol=1e-12, atol=1e-10)
        np.testing.assert_allclose(d, plan.size.derivatives(float(t)), rtol=1e-12, atol=1e-10)


def test_reference_holds_the_end_point_after_the_plan() -> None:
    plan = _plan("polynomial", np.random.default_rng(5))
    v, traj = plan.to_vector(), plan.trajectory()
    p, d = reference_derivatives(v, plan.layout, plan.t_end + 5.0)
    np.testing.assert_allclose(p[0], traj.eval(traj.t_end), atol=1e-12)
    np.testing.assert_array_equal(p[1:], 0.0)
    np.testing.assert_allclose(d, [0.5, 0, 0, 0, 0], atol=1e-9)  # transition over too
    before, _ = reference_derivatives(v, plan.layout, plan.t0 - 1.0)
    np.testing.assert_allclose(before, traj.derivatives(plan.t0), atol=1e-10)


def test_reference_orders_above_degree_are_zero() -> None:
    plan = _plan("filter", np.random.default_rng(6), n=3)
    p, d = reference_derivatives(plan.to_vector(), plan.layout, 11.0, max_order=6)
    assert p.shape == (7, 2) and d.shape == (7,)
    np.testing.assert_array_equal(p[4:], 0.0)


@pytest.mark.parametrize("model", ["filter", "polynomial"])
def test_reference_clips_degenerate_timing(model: str) -> None:
    """Durations, tau and the transition length at or below their floors evaluate as the floor:
    finite outputs, and no sensitivity to how far below the floor the estimate went."""
    plan = _plan(model, np.random.default_rng(7))
    layout = plan.layout
    floor = plan.to_vector()
    floor[layout.durations] = MIN_SEGMENT_S
    timing = layout.size_index("tau" if model == "filter" else "duration")
    floor[timing] = MIN_TAU_S if model == "filter" else MIN_TRANSITION_S
    t = 10.07  # inside segment 1 at the floor durations, inside the size transition
    floor[layout.size_index("t_start")] = 10.03
    ref_p, ref_d = reference_derivatives(floor, layout, t)
    for value in (0.0, -1.0, 1e-300, 1e-12, MIN_SEGMENT_S / 2):
        v = floor.copy()
        v[layout.durations] = value
        v[timing] = value
        p, d = reference_derivatives(v, layout, t)
        assert np.all(np.isfinite(p)) and np.all(np.isfinite(d))
        np.testing.assert_array_equal(p, ref_p)
        np.testing.assert_array_equal(d, ref_d)


def test_reference_lipschitz_at_tiny_durations() -> None:
    """Difference quotients stay bounded when the estimate's durations collapse to 0."""
    plan = _plan("filter", np.random.default_rng(8))
    layout = plan.layout
    v = plan.to_vector()
    v[layout.durations] = 0.0  # clipped to MIN_SEGMENT_S
    rng = np.random.default_rng(9)
    t = 10.0 + 0.5 * MIN_SEGMENT_S  # mid first segment
    base = np.concatenate(reference_derivatives(v, layout, t), axis=None)
    ratios = []
    for _ in range(50):
        delta = rng.normal(size=v.size)
        delta *= 1e-7 / np.linalg.norm(delta)
        out = np.concatenate(reference_derivatives(v + delta, layout, t), axis=None)
        ratios.append(np.linalg.norm(out - base) / 1e-7)
    # Crude bound for order 4: n^5 2^5 max|P| / MIN^5 times a few coordinates (~1e11).
    bound = 5**5 * 2**5 * np.max(np.abs(plan.control_points)) / MIN_SEGMENT_S**5 * 10
    assert np.all(np.isfinite(ratios)) and max(ratios) < bound


@pytest.mark.parametrize("model", ["filter", "polynomial"])
def test_reference_many_equals_loop(model: str) -> None:
    rng = np.random.default_rng(10)
    plans = [_plan(model, rng) for _ in range(3)]
    layout = plans[0].layout
    vectors = np.stack([p.to_vector() for p in plans])
    # Convex combinations, as consensus produces, plus garbage timing and a plan in the past.
    weights = rng.dirichlet(np.ones(3), size=20)
    S = np.vstack([vectors, weights @ vectors])
    S[5, layout.durations] = [0.0, -1.0, 1e-9]
    S[6, 1] = -100.0
    for t in (9.0, 10.0, 10.9, 12.3, 20.0):
        P, D = reference_derivatives_many(S, layout, t)
        assert P.shape == (23, 5, 2) and D.shape == (23, 5)
        for k in range(S.shape[0]):
            p, d = reference_derivatives(S[k], layout, t)
            np.testing.assert_allclose(P[k], p, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(D[k], d, rtol=1e-12, atol=1e-12)


def test_reference_rejects_wrong_shapes() -> None:
    layout = Layout(3, 5, 2, "filter")
    with pytest.raises(ParamsError, match="length"):
        reference_derivatives(np.zeros(layout.size + 1), layout, 0.0)
    with pytest.raises(ParamsError, match="shape"):
        reference_derivatives(np.zeros((2, layout.size)), layout, 0.0)
    with pytest.raises(ParamsError, match="shape"):
        reference_derivatives_many(np.zeros(layout.size), layout, 0.0)
    with pytest.raises(ValueError, match="max_order"):
        reference_derivatives(np.zeros(layout.size), layout, 0.0, max_order=-1)
    with pytest.raises(ValueError, match="t must be finite"):
        reference_derivatives(np.zeros(layout.size), layout, float("nan"))


def test_reference_many_speed_printout() -> None:
    """K = 100 estimates, M = 3, n = 5, dim = 2 (the batch simulator's per-step load)."""
    rng = np.random.default_rng(11)
    for model in ("filter", "polynomial"):
        plan = _plan(model, rng)
        S = plan.to_vector() + 1e-3 * rng.normal(size=(100, plan.layout.size))
        calls = 500
        best = min(
            timeit.repeat(
                lambda S=S, plan=plan: reference_derivatives_many(S, plan.layout, 11.3),
                number=calls,
                repeat=5,
            )
        )
        print(f"\nreference_derivatives_many K=100 ({model}): {best / calls * 1e6:.0f} us")
        P, _ = reference_derivatives_many(S, plan.layout, 11.3)
        np.testing.assert_allclose(
            P[0], reference_derivatives(S[0], plan.layout, 11.3)[0], rtol=1e-12, atol=1e-12
        )
