"""s(t) invariants: exact round trip of the layout, and the Lipschitz bound of Lemma 6."""

from __future__ import annotations

from math import factorial

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.formation import FilterSizeTransition, PolynomialSizeTransition
from companion.params import (
    MIN_SEGMENT_S,
    MIN_TAU_S,
    MIN_TRANSITION_S,
    Layout,
    PlanParams,
    reference_derivatives,
    reference_derivatives_many,
)

SETTINGS = settings(max_examples=60, deadline=None)
FINITE = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)
POSITIVE = st.floats(1e-6, 1e6, allow_nan=False, allow_infinity=False)


@st.composite
def plans(draw: st.DrawFn) -> PlanParams:
    m = draw(st.integers(1, 4))
    n = draw(st.integers(1, 7))
    dim = draw(st.integers(1, 3))
    cp = draw(st.lists(FINITE, min_size=m * (n + 1) * dim, max_size=m * (n + 1) * dim))
    durations = draw(st.lists(POSITIVE, min_size=m, max_size=m))
    if draw(st.booleans()):
        size: FilterSizeTransition | PolynomialSizeTransition = FilterSizeTransition(
            draw(FINITE), draw(POSITIVE), draw(POSITIVE), draw(POSITIVE)
        )
    else:
        coeffs = [draw(POSITIVE), *draw(st.lists(FINITE, min_size=9, max_size=9))]
        coeffs[-1] = draw(POSITIVE) - sum(coeffs[:-1])  # end value > 0
        size = PolynomialSizeTransition(draw(FINITE), draw(POSITIVE), np.array(coeffs))
    return PlanParams(
        replan=draw(st.integers(0, 2**40)),
        t0=draw(FINITE),
        durations=np.array(durations),
        control_points=np.array(cp).reshape(m, n + 1, dim),
        size=size,
    )


@SETTINGS
@given(plans())
def test_from_vector_to_vector_round_trip_is_exact(plan: PlanParams) -> None:
    v = plan.to_vector()
    assert v.shape == (plan.layout.size,)
    back = PlanParams.from_vector(v, plan.layout)
    np.testing.assert_array_equal(back.to_vector(), v)
    assert back.replan == plan.replan and back.layout == plan.layout


# --- Lipschitz bound ----------------------------------------------------------------------


def _bezier_bound(n: int, dim: int, m: int, T: float, pmax: float, orders: int) -> float:
    """Upper bound of ||d p^(r) / d s||_F over r < orders, from the structure of the map.

    p^(r) = T^-r g_r(tau), g_r the tau-derivative with |g_r| <= n^r 2^r pmax per axis;
    d/dP has l1 norm <= T^-r n^r 2^r; d/dt0 and d/dT_i (i < m) act through tau = ../T with
    |d tau| = 1/T; d/dT_m adds the T^-r factor: <= T^-(r+1) (r |g_r| + |g_(r+1)|).
    """
    total = 0.0
    for r in range(orders):
        g_r = n**r * 2**r * pmax if r <= n else 0.0
        g_r1 = n ** (r + 1) * 2 ** (r + 1) * pmax if r + 1 <= n else 0.0
        row = T**-r * n**r * 2**r if r <= n else 0.0
        row += np.sqrt(m + 2) * T ** -(r + 1) * (r * g_r + g_r1)
        total += dim * row**2
    return float(np.sqrt(total))


def _filter_bound(tau: float, delta: float, orders: int) -> float:
    """d^(r) = Delta (-1)^r tau^-r e^(-x/tau) (+ d_to): gradients in d_from, d_to, t_start,
    tau bounded by tau^-r, tau^-r + 1, |Delta| tau^-(r+1), |Delta| (r + 1) tau^-(r+1)
    (x/tau e^(-x/tau) <= 1/e)."""
    total = 0.0
    for r in range(orders):
        total += (2 * tau**-r + 1 + (r + 2) * abs(delta) * tau ** -(r + 1)) ** 2
    return float(np.sqrt(total))


def _poly_bound(D: float, cmax: float, orders: int) -> float:
    """d^(r) = D^-r q_r(u), |q_r| <= cmax A_r, A_r = sum_k k!/(k-r)!; gradients in c, t_start,
    D bounded by D^-r A_r, D^-(r+1) cmax A_(r+1), D^-(r+1) cmax (r A_r + A_(r+1))."""
    A = [sum(factorial(k) / factorial(k - r) for k in range(r, 10)) for r in range(orders + 1)]
    total = 0.0
    for r in range(orders):
        row = D**-r * A[r] + D ** -(r + 1) * cmax * (r * A[r] + 2 * A[r + 1])
        total += row**2
    return float(np.sqrt(total))


@st.composite
def lipschitz_cases(draw: st.DrawFn):
    """A vector from a bounded box (timing allowed to collapse to <= 0) and a time away from
    the model's switching instants (segment joints, filter start, transition end), where the
    reference is smooth in s."""
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    m, n, dim = draw(st.integers(1, 3)), draw(st.integers(1, 6)), draw(st.integers(1, 3))
    model = draw(st.sampled_from(["filter", "polynomial"]))
    layout = Layout(m, n, dim, model)
    v = np.zeros(layout.size)
    v[1] = rng.uniform(0.0, 10.0)
    raw = rng.uniform(-1.0, 3.0, size=m)
    raw[rng.random(m) < 0.3] = draw(st.sampled_from([0.0, 1e-12, -0.5, MIN_SEGMENT_S]))
    v[layout.durations] = raw
    v[layout.control_points] = rng.uniform(-10.0, 10.0, size=m * (n + 1) * dim)
    durations = np.maximum(raw, MIN_SEGMENT_S)
    seg = draw(st.integers(0, m - 1))
    t = v[1] + durations[:seg].sum() + rng.uniform(0.1, 0.9) * durations[seg]
    sp = layout.size_params
    where = draw(st.sampled_from(["before", "inside", "after"]))
    if model == "filter":
        tau = draw(st.sampled_from([rng.uniform(0.05, 3.0), 0.0, 1e-9, -1.0]))
        start = {"before": t + 0.2, "inside": t - rng.uniform(0.1, 5.0), "after": t - 50.0}[where]
        v[sp] = [start, tau, rng.uniform(0.1, 3.0), rng.uniform(0.1, 3.0)]
    else:
        length = draw(st.sampled_from([rng.uniform(0.05, 5.0), 0.0, -2.0]))
        D = max(length, MIN_TRANSITION_S)
        start = {
            "before": t + 0.2,
            "inside": t - rng.uniform(0.1, 0.9) * D,
            "after": t - D - 0.2,
        }[where]
        v[sp] = [start, length, *rng.uniform(-3.0, 3.0, size=10)]
    return layout, v, float(t)


@SETTINGS
@given(lipschitz_cases(), st.integers(0, 2**32 - 1))
def test_reference_is_lipschitz_in_s(case, seed: int) -> None:
    layout, v, t = case
    rng = np.random.default_rng(seed)
    eps = 1e-7
    delta = rng.normal(size=v.size)
    delta *= rng.uniform(0.01, 1.0) * eps / np.linalg.norm(delta)
    p0, d0 = reference_derivatives(v, layout, t)
    p1, d1 = reference_derivatives(v + delta, layout, t)
    assert np.all(np.isfinite(p0)) and np.all(np.isfinite(d0))
    # Local bounds at the clipped timing, with eps slack for the perturbation itself.
    seg_min = max(float(np.min(v[layout.durations])) - eps, MIN_SEGMENT_S)
    pmax = float(np.max(np.abs(v[layout.control_points]))) + eps
    L_p = _bezier_bound(layout.degree, layout.dim, layout.segments, seg_min, pmax, 5)
    sp = v[layout.size_params]
    if layout.size_model == "filter":
        L_d = _filter_bound(max(sp[1] - eps, MIN_TAU_S), abs(sp[2]) + abs(sp[3]) + eps, 5)
    else:
        L_d = _poly_bound(max(sp[1] - eps, MIN_TRANSITION_S), np.max(np.abs(sp[2:])) + eps, 5)
    norm = np.linalg.norm(delta)
    # Rounding of O(|p^(4)|) values adds ~1e-16 relative: a few ulps on top of L ||delta||.
    slack_p = 1e-12 * (1.0 + np.max(np.abs(p0)))
    slack_d = 1e-12 * (1.0 + np.max(np.abs(d0)))
    assert np.linalg.norm(p1 - p0) <= L_p * norm + slack_p
    assert np.linalg.norm(d1 - d0) <= L_d * norm + slack_d


@SETTINGS
@given(lipschitz_cases(), st.floats(-5.0, 30.0), st.integers(1, 8))
def test_reference_many_equals_loop_on_any_vectors(case, t: float, k: int) -> None:
    layout, v, _ = case
    rng = np.random.default_rng(k)
    S = v + rng.uniform(-0.5, 0.5, size=(k, v.size))
    P, D = reference_derivatives_many(S, layout, t)
    for i in range(k):
        p, d = reference_derivatives(S[i], layout, t)
        np.testing.assert_allclose(P[i], p, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(D[i], d, rtol=1e-12, atol=1e-9)
