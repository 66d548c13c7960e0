"""Formation geometry (eq. 3, 4, 21, 40) and the size transitions d_r(t)."""

from __future__ import annotations

import numpy as np
import pytest

from companion.formation import (
    REST_TO_REST_PEAK_RATE,
    FilterSizeTransition,
    PolynomialSizeTransition,
    continue_transition,
    direction_2d,
    direction_3d,
    formation_directions,
    formation_reference,
    transition_duration,
)


def _central_difference(f, t: float, h: float) -> float:
    return (f(t + h) - f(t - h)) / (2 * h)


# --- geometry ---------------------------------------------------------------------------


def test_direction_3d_closed_form() -> None:
    np.testing.assert_allclose(direction_3d(0.0, 0.0), [0.0, 0.0, 1.0], atol=1e-15)
    np.testing.assert_allclose(direction_3d(0.0, np.pi / 2), [1.0, 0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(direction_3d(np.pi / 2, np.pi / 2), [0.0, 1.0, 0.0], atol=1e-15)
    phi, theta = 0.3, 1.1
    expected = [np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)]
    np.testing.assert_allclose(direction_3d(phi, theta), expected, atol=1e-15)
    assert np.linalg.norm(direction_3d(2.0, -0.4)) == pytest.approx(1.0, abs=1e-15)


def test_direction_2d_closed_form() -> None:
    np.testing.assert_allclose(direction_2d(np.pi / 2), [0.0, 1.0], atol=1e-15)
    np.testing.assert_allclose(direction_2d(0.7), [np.cos(0.7), np.sin(0.7)], atol=1e-15)


def test_paper_formation_directions() -> None:
    c = formation_directions([0, 90, 180, 270], dim=2)
    np.testing.assert_allclose(c, [[1, 0], [0, 1], [-1, 0], [0, -1]], atol=1e-15)


def test_3d_formation_directions_use_polar_and_azimuth() -> None:
    c = formation_directions([90, 90, 0], dim=3, azimuth_deg=[0, 90, 45])
    np.testing.assert_allclose(c, [[1, 0, 0], [0, 1, 0], [0, 0, 1]], atol=1e-15)
    # The 3-D ring at theta = 90 deg is the 2-D formation in the horizontal plane.
    ring = formation_directions([90] * 4, dim=3, azimuth_deg=[0, 90, 180, 270])
    np.testing.assert_allclose(ring[:, :2], formation_directions([0, 90, 180, 270], 2), atol=1e-15)


def test_formation_directions_reject_bad_input() -> None:
    with pytest.raises(ValueError, match="azimuth_deg"):
        formation_directions([0, 90], dim=3)
    with pytest.raises(ValueError, match="only used in 3-D"):
        formation_directions([0, 90], dim=2, azimuth_deg=[0, 0])
    with pytest.raises(ValueError, match="azimuth_deg must be 2"):
        formation_directions([0, 90], dim=3, azimuth_deg=[0])
    with pytest.raises(ValueError, match="dim"):
        formation_directions([0, 90], dim=4)
    with pytest.raises(ValueError, match="non-empty"):
        formation_directions([], dim=2)
    with pytest.raises(ValueError, match="finite"):
        formation_directions([0.0, float("nan")], dim=2)


def test_formation_reference_adds_scaled_offsets() -> None:
    rng = np.random.default_rng(0)
    p = rng.normal(size=(5, 2))
    d = np.array([0.8, -0.1, 0.02, 0.0, 0.3])
    c = formation_directions([0, 90, 180, 270], 2)
    ref = formation_reference(p, d, c)
    assert ref.shape == (4, 5, 2)
    for i in range(4):
        for j in range(5):
            np.testing.assert_allclose(ref[i, j], p[j] + c[i] * d[j], atol=1e-15)
    with pytest.raises(ValueError, match="expected"):
        formation_reference(p, d[:3], c)
    with pytest.raises(ValueError, match="expected"):
        formation_reference(p, d, np.zeros((4, 3)))


# --- polynomial transition --------------------------------------------------------------


@pytest.mark.parametrize("duration", [0.3, 2.0, 7.5])
def test_polynomial_boundary_derivatives_match(duration: float) -> None:
    start = np.array([1.0, -0.2, 0.05, 0.3, -1.1])
    poly = PolynomialSizeTransition.from_boundary(4.0, duration, start, 0.55)
    # 1e-9 in normalised time u: the monomial coefficients reach ~1e3 (times k!/(k-j)!), so
    # rounding leaves ~1e-11 in d^j/du^j, which d/dt = (1/T) d/du amplifies for short T.
    atol = 1e-9 * np.maximum(1.0, duration ** -np.arange(5.0))
    np.testing.assert_array_less(np.abs(poly.derivatives(4.0) - start), atol)
    end = poly.derivatives(4.0 + duration)
    np.testing.assert_array_less(np.abs(end - [0.55, 0, 0, 0, 0]), atol)
    assert poly.d_start == 1.0 and poly.d_target == pytest.approx(0.55, abs=1e-12)
    assert poly.coefficients.shape == (10,)


def test_polynomial_outside_its_span() -> None:
    start = np.array([1.0, -0.2, 0.05, 0.3, -1.1])
    poly = PolynomialSizeTransition.from_boundary(4.0, 2.0, start, 0.55)
    np.testing.assert_allclose(poly.derivatives(1.0), poly.derivatives(4.0), atol=1e-15)
    np.testing.assert_allclose(poly.derivatives(9.0), [0.55, 0, 0, 0, 0], atol=1e-12)
    assert poly.eval(9.0, 7) == 0.0


def test_polynomial_derivatives_match_central_differences() -> None:
    poly = PolynomialSizeTransition.from_boundary(0.0, 3.0, [1.0, 0.3, -0.1, 0.2, 0.0], 0.45)
    h = 1e-5
    for t in (0.4, 1.3, 2.2, 2.9):
        for order in range(1, 5):
            fd = _central_difference(lambda x, o=order: poly.eval(x, o - 1), t, h)
            scale = 1.0 + abs(poly.eval(t, order))
            assert fd == pytest.approx(poly.eval(t, order), abs=1e-6 * scale)


def test_polynomial_eval_is_vectorised() -> None:
    poly = PolynomialSizeTransition.from_boundary(1.0, 2.0, [1.0, 0, 0, 0, 0], 0.5)
    t = np.array([0.0, 1.5, 2.0, 3.0, 4.0])
    for order in range(5):
        values = poly.eval(t, order)
        assert values.shape == (5,)
        np.testing.assert_allclose(values, [poly.eval(float(x), order) for x in t], atol=1e-15)


def test_rest_to_rest_polynomial_is_the_smoothstep() -> None:
    # From rest: d = d0 + (d1 - d0)(126u^5 - 420u^6 + 540u^7 - 315u^8 + 70u^9).
    poly = PolynomialSizeTransition.from_boundary(0.0, 1.0, [1.0, 0, 0, 0, 0], 0.5)
    blend = np.array([0, 0, 0, 0, 0, 126, -420, 540, -315, 70], dtype=float)
    np.testing.assert_allclose(poly.coefficients, np.eye(10)[0] - 0.5 * blend, atol=1e-9)
    assert abs(poly.eval(0.5, 1)) == pytest.approx(0.5 * REST_TO_REST_PEAK_RATE, rel=1e-12)


def test_polynomial_hold_is_constant() -> None:
    poly = PolynomialSizeTransition.hold(0.8, t_start=2.0)
    np.testing.assert_array_equal(poly.coefficients, [0.8] + [0.0] * 9)
    np.testing.assert_allclose(poly.derivatives(2.5), [0.8, 0, 0, 0, 0], atol=0)


def test_polynomial_validation_names_the_value() -> None:
    with pytest.raises(ValueError, match=r"duration must be finite and > 0, got 0\.0"):
        PolynomialSizeTransition.from_boundary(0.0, 0.0, [1, 0, 0, 0, 0], 0.5)
    with pytest.raises(ValueError, match=r"d_target must be finite and > 0, got -0\.5"):
        PolynomialSizeTransition.from_boundary(0.0, 1.0, [1, 0, 0, 0, 0], -0.5)
    with pytest.raises(ValueError, match="start size"):
        PolynomialSizeTransition.from_boundary(0.0, 1.0, [0, 0, 0, 0, 0], 0.5)
    with pytest.raises(ValueError, match="5 finite values"):
        PolynomialSizeTransition.from_boundary(0.0, 1.0, [1, 0, 0], 0.5)
    with pytest.raises(ValueError, match="shape"):
        PolynomialSizeTransition(0.0, 1.0, np.ones(9))
    with pytest.raises(ValueError, match="c_0"):
        PolynomialSizeTransition(0.0, 1.0, np.r_[-1.0, np.ones(9)])
    with pytest.raises(ValueError, match="t_start"):
        PolynomialSizeTransition(float("nan"), 1.0, np.ones(10))


# --- filter transition ------------------------------------------------------------------


def test_filter_closed_form() -> None:
    f = FilterSizeTransition(t_start=2.0, tau=0.6, d_from=1.0, d_to=0.45)
    for t in (2.0, 2.3, 3.0, 8.0):
        e = np.exp(-(t - 2.0) / 0.6)
        assert f.eval(t) == pytest.approx(0.45 + 0.55 * e, abs=1e-15)
        for order in range(1, 5):
            assert f.eval(t, order) == pytest.approx(0.55 * (-1 / 0.6) ** order * e, rel=1e-13)
    np.testing.assert_array_equal(f.derivatives(1.0), [1.0, 0, 0, 0, 0])
    assert f.d_target == 0.45
    values = f.eval(np.array([1.0, 2.0, 2.6]))
    np.testing.assert_allclose(values, [1.0, 1.0, 0.45 + 0.55 * np.exp(-1.0)], atol=1e-15)


def test_filter_derivatives_match_central_differences() -> None:
    f = FilterSizeTransition(t_start=0.0, tau=0.6, d_from=0.5, d_to=1.0)
    h = 1e-5
    for t in (0.1, 0.7, 2.0):
        for order in range(1, 5):
            fd = _central_difference(lambda x, o=order: f.eval(x, o - 1), t, h)
            assert fd == pytest.approx(f.eval(t, order), abs=1e-6 * (1 + abs(f.eval(t, order))))


def test_filter_validation_names_the_value() -> None:
    with pytest.raises(ValueError, match=r"tau must be finite and > 0, got 0\.0"):
        FilterSizeTransition(0.0, 0.0, 1.0, 0.5)
    with pytest.raises(ValueError, match=r"d_from must be finite and > 0, got -1\.0"):
        FilterSizeTransition(0.0, 0.6, -1.0, 0.5)
    with pytest.raises(ValueError, match=r"d_to must be finite and > 0, got 0\.0"):
        FilterSizeTransition(0.0, 0.6, 1.0, 0.0)


# --- continuation -------------------------------------------------------------------------


def test_polynomial_continuation_is_c4() -> None:
    first = PolynomialSizeTransition.from_boundary(0.0, 3.0, [1.0, 0, 0, 0, 0], 0.45)
    second = continue_transition(first, 1.2, 0.8, max_rate=0.3)  # mid-transition
    assert isinstance(second, PolynomialSizeTransition)
    np.testing.assert_allclose(second.derivatives(1.2), first.derivatives(1.2), atol=1e-9)
    assert second.d_target == pytest.approx(0.8, abs=1e-12)
    # The switched curve d(t) = first for t < 1.2, second after: C^4, not C^5.
    third = second.continued(2.0, 1.0, duration=1.5)
    np.testing.assert_allclose(third.derivatives(2.0), second.derivatives(2.0), atol=1e-9)


def test_filter_continuation_is_c0() -> None:
    first = FilterSizeTransition(0.0, 0.6, 1.0, 0.45)
    second = continue_transition(first, 1.2, 0.8)
    assert isinstance(second, FilterSizeTransition)
    assert second.eval(1.2) == pytest.approx(first.eval(1.2), abs=1e-15)
    assert second.tau == first.tau and second.d_to == 0.8
    # Only C^0: the slope jumps from shrinking to growing.
    assert first.eval(1.2, 1) < 0 < second.eval(1.2, 1)


def test_continue_polynomial_needs_rate_or_duration() -> None:
    first = PolynomialSizeTransition.hold(1.0)
    with pytest.raises(ValueError, match="max_rate or duration"):
        continue_transition(first, 0.5, 0.6)
    second = continue_transition(first, 0.5, 0.6, duration=2.0)
    assert second.duration == 2.0


# --- duration rule ------------------------------------------------------------------------


def test_transition_duration_rest_rule_is_tight() -> None:
    rate = 0.2
    duration = transition_duration(1.0, 0.45, rate)
    assert duration == pytest.approx(REST_TO_REST_PEAK_RATE * 0.55 / rate)
    poly = PolynomialSizeTransition.from_boundary(0.0, duration, [1.0, 0, 0, 0, 0], 0.45)
    peak = np.max(np.abs(poly.eval(np.linspace(0.0, duration, 2001), 1)))
    assert peak == pytest.approx(rate, rel=1e-6)
    assert transition_duration(1.0, 0.99, rate, min_duration=0.7) == 0.7


def test_transition_duration_with_moving_start_respects_rate() -> None:
    rate = 0.3
    start = np.array([0.8, -0.25, 0.2, 0.0, 0.0])
    duration = transition_duration(0.8, 1.0, rate, start_derivs=start)
    poly = PolynomialSizeTransition.from_boundary(0.0, duration, start, 1.0)
    peak = np.max(np.abs(poly.eval(np.linspace(0.0, duration, 4001), 1)))
    # The rule checks a 65-point grid; the true peak can sit slightly between grid points.
    assert peak <= rate * 1.01
    assert duration >= transition_duration(0.8, 1.0, rate)


def test_transition_duration_validation() -> None:
    with pytest.raises(ValueError, match=r"max_rate must be finite and > 0, got 0"):
        transition_duration(1.0, 0.5, 0)
    with pytest.raises(ValueError, match=r"d_from must be finite and > 0, got -1"):
        transition_duration(-1, 0.5, 0.2)
    with pytest.raises(ValueError, match="5 finite values"):
        transition_duration(1.0, 0.5, 0.2, start_derivs=[1.0])
