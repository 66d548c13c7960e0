"""Consensus estimator (17)-(18): exact step, overflow safety, kappa assembly and holding."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from companion.estimator import (
    EstimatorGains,
    consensus_target,
    consensus_target_from_history,
    phi,
    step,
)

TANH = EstimatorGains("tanh", 3.0, 0.18)
LINEAR = EstimatorGains("linear", 2.0, 1.0)


def test_phi_values() -> None:
    np.testing.assert_allclose(
        phi([0.0, 0.18, -1.0], TANH), [0.0, -3 * math.tanh(1), 3 * math.tanh(1 / 0.18)]
    )
    np.testing.assert_allclose(phi([0.5, -2.0], LINEAR), [-1.0, 4.0])


def test_linear_step_is_the_exponential() -> None:
    x = np.array([[1.0, -2.0], [0.0, 5.0]])
    k = np.array([[0.5, 0.5], [0.0, -1.0]])
    out = step(x, k, 0.3, LINEAR)
    np.testing.assert_allclose(out, k + (x - k) * math.exp(-2.0 * 0.3), rtol=1e-15)


@pytest.mark.parametrize("r0", [0.01, 0.3, -1.0, 4.0])
def test_tanh_step_matches_ode_solution(r0: float) -> None:
    # Reference: a tight adaptive integration of r' = -k tanh(r / eps).
    sol = solve_ivp(
        lambda _t, r: -3.0 * np.tanh(r / 0.18), (0.0, 0.4), [r0], rtol=1e-12, atol=1e-14
    )
    kappa = 0.7
    out = step(np.array([kappa + r0]), np.array([kappa]), 0.4, TANH)
    assert out[0] - kappa == pytest.approx(sol.y[0, -1], abs=1e-9)


def test_tanh_saturated_regime_moves_at_k() -> None:
    # Far from kappa tanh = 1: r decreases at exactly k per second.
    out = step(np.array([100.0]), np.array([0.0]), 2.0, TANH)
    assert out[0] == pytest.approx(94.0, abs=1e-9)


@pytest.mark.parametrize("gains", [TANH, LINEAR])
def test_no_overshoot_for_any_dt(gains: EstimatorGains) -> None:
    x = np.array([3.0, -3.0, 0.1, 1e-8])
    k = np.zeros(4)
    for dt in (1e-3, 0.05, 1.0, 100.0, 1e9):
        out = step(x, k, dt, gains)
        assert np.all(np.sign(out) * np.sign(x) >= 0)  # never crosses kappa
        assert np.all(np.abs(out) <= np.abs(x))


def test_tanh_huge_residuals_do_not_overflow() -> None:
    # sinh(1e6 / 0.18) overflows a double: the log branch must take over without warnings.
    x = np.array([1e6, -1e6, 200.0, 0.0, 1e-300])
    out = step(x, np.zeros(5), 0.05, TANH)
    np.testing.assert_allclose(out[:3], [1e6 - 0.15, -1e6 + 0.15, 200.0 - 0.15], rtol=1e-14)
    assert out[3] == 0.0
    assert 0 < out[4] < 1e-300
    out = step(np.array([1e6, 5.0]), np.zeros(2), 1e5, TANH)
    assert out[0] == pytest.approx(1e6 - 3e5, rel=1e-12)
    assert 0.0 <= out[1] < 1e-300


def test_step_identity_and_validation() -> None:
    x = np.array([[1.0, 2.0]])
    np.testing.assert_array_equal(step(x, x, 0.05, TANH), x)
    np.testing.assert_allclose(step(x, np.zeros((1, 2)), 0.0, TANH), x)
    with pytest.raises(ValueError, match="kappa"):
        step(x, np.zeros(2), 0.05, TANH)
    with pytest.raises(ValueError, match="dt"):
        step(x, x, -1.0, TANH)
    with pytest.raises(ValueError, match="phi"):
        EstimatorGains("cubic")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="gain"):
        EstimatorGains("tanh", 0.0)


def test_sector_gain_is_a_lower_bound() -> None:
    # Assumption 4 on |r| <= R: r phi(r) <= -k r^2 with k the chord slope.
    k = TANH.sector_gain(2.0)
    r = np.linspace(-2.0, 2.0, 401)
    assert np.all(r * phi(r, TANH) <= -k * r**2 + 1e-12)
    assert LINEAR.sector_gain(5.0) == 2.0


def test_consensus_target_eq18() -> None:
    own = np.array([[9.0, 9.0], [7.0, 7.0]])
    mask = np.array([[True, False, True], [False, False, False]])
    values = np.array(
        [[[1.0, 2.0], [np.nan, np.nan], [3.0, 6.0]], [[5.0, 5.0], [5.0, 5.0], [5.0, 5.0]]]
    )
    kappa = consensus_target(own, mask, values)
    # Receiver 1: leader and follower 2 at weight 1/2 each (the NaN row is not heard).
    np.testing.assert_allclose(kappa[0], [2.0, 4.0])
    # Receiver 2 hears nobody: kappa := own estimate, so the step holds it.
    np.testing.assert_array_equal(kappa[1], own[1])
    np.testing.assert_array_equal(step(own, kappa, 0.05, TANH)[1], own[1])
    # A single follower (one row, no leading axis) is the same call.
    np.testing.assert_allclose(consensus_target(own[0], mask[0], values[0]), [2.0, 4.0])
    with pytest.raises(ValueError, match="shapes"):
        consensus_target(own, mask, values[:, :2])


def test_history_form_equals_gathered_form() -> None:
    rng = np.random.default_rng(0)
    n_f, n, depth = 6, 5, 3
    history = rng.normal(size=(depth, n_f + 1, n))
    ages = rng.integers(-1, depth, size=(n_f, n_f + 1))
    ages[np.arange(n_f), np.arange(1, n_f + 1)] = -1  # nobody hears itself
    ages[2] = -1  # follower 3 hears nobody
    own = rng.normal(size=(n_f, n))
    weights = rng.uniform(0.5, 2.0, size=(n_f, n_f + 1))
    fast = consensus_target_from_history(own, ages, history, weights)
    mask = ages >= 0
    values = history[np.clip(ages, 0, None), np.arange(n_f + 1)[None, :]]
    slow = consensus_target(own, mask, values, weights)
    np.testing.assert_allclose(fast, slow, rtol=1e-13, atol=1e-14)
    np.testing.assert_array_equal(fast[2], own[2])


def test_adopt_newest_plan_adopts_and_masks_older_plans() -> None:
    from companion.estimator import adopt_newest_plan

    # coordinate 0 is the replan counter; 2 followers, senders: leader, f1, f2; depth 2
    history = np.zeros((2, 3, 3))
    history[0, 0] = [5.0, 1.0, 1.0]  # leader now: plan 5
    history[1, 0] = [4.0, 0.5, 0.5]  # leader one step ago: plan 4
    history[0, 1] = [4.0, 0.2, 0.2]  # follower 1: still plan 4
    history[0, 2] = [4.0, 0.3, 0.3]
    own = np.array([[4.0, 0.2, 0.2], [4.0, 0.3, 0.3]])
    ages = np.array(
        [[0, -1, 0], [1, 0, -1]]
    )  # f1 hears leader (fresh) + f2; f2 hears old leader + f1
    new_own, new_ages = adopt_newest_plan(own, ages, history)
    np.testing.assert_allclose(new_own[0], [5.0, 1.0, 1.0])  # adopted the newer plan
    assert new_ages[0].tolist() == [0, -1, -1]  # f2's plan-4 value no longer mixes in
    np.testing.assert_allclose(new_own[1], own[1])  # nothing newer than plan 4 reached f2
    assert new_ages[1].tolist() == [1, 0, -1]
