"""Channel model of one link (sitl.impairments): rates, bounds, ordering, determinism."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from sitl.impairments import Decision, GilbertElliott, Impairments, LinkState, decide

D_BAR = 0.1
COUNT = 20_000


def run(model: Impairments, count: int = COUNT, seed: int = 0, dt: float = 0.01) -> list[Decision]:
    """Offer `count` messages, one every dt, to one link; the decisions in order."""
    rng = np.random.default_rng(seed)
    state = LinkState()
    out = []
    for k in range(count):
        d = decide(model, state, k * dt, rng)
        state = d.state
        out.append(d)
    return out


def binomial_bound(p: float, n: int) -> float:
    """Five standard deviations of a measured rate: a false alarm is ~1e-6."""
    return 5.0 * math.sqrt(p * (1.0 - p) / n)


def test_no_impairment_delivers_everything_at_once() -> None:
    for k, d in enumerate(run(Impairments(0.0), 100)):
        assert d.times == (k * 0.01,) and d.reason is None and d.delivered


def test_uniform_delays_lie_in_the_bound_and_fill_it() -> None:
    decisions = run(Impairments(D_BAR))
    delays = np.array([d.times[0] - k * 0.01 for k, d in enumerate(decisions)])
    assert delays.min() >= 0.0 and delays.max() <= D_BAR
    # Uniform on [0, d_bar]: mean d_bar / 2 (sd d_bar / sqrt(12 n)); every tenth about equal.
    assert abs(delays.mean() - D_BAR / 2) < 5 * D_BAR / math.sqrt(12 * COUNT)
    hist, _ = np.histogram(delays, bins=10, range=(0.0, D_BAR))
    assert np.all(np.abs(hist / COUNT - 0.1) < binomial_bound(0.1, COUNT))


def test_fixed_delay_is_exactly_d_bar() -> None:
    for k, d in enumerate(run(Impairments(D_BAR, "fixed"), 50)):
        assert d.times == (k * 0.01 + D_BAR,)


def test_trace_is_used_cyclically_and_values_beyond_d_bar_are_dropped() -> None:
    model = Impairments(D_BAR, "trace", trace_s=np.array([0.01, 0.2, 0.05]))
    decisions = run(model, 6, dt=1.0)
    assert [d.reason for d in decisions] == [None, "beyond_d_bar", None] * 2
    assert decisions[0].times == pytest.approx((0.01,))
    assert decisions[2].times == pytest.approx((2.05,))
    assert decisions[3].times == pytest.approx((3.01,))
    assert decisions[-1].state.trace_pos == 0


def test_bernoulli_loss_rate() -> None:
    p = 0.1
    decisions = run(Impairments(D_BAR, loss=p))
    lost = np.array([not d.delivered for d in decisions])
    assert abs(lost.mean() - p) < binomial_bound(p, COUNT)
    assert {d.reason for d in decisions if not d.delivered} == {"loss"}


def test_gilbert_elliott_loss_rate_and_burst_length() -> None:
    ge = GilbertElliott(p_good_to_bad=0.02, p_bad_to_good=0.25, loss_good=0.0, loss_bad=1.0)
    model = Impairments(D_BAR, burst=ge)
    decisions = run(model, 50_000)
    lost = np.array([not d.delivered for d in decisions])
    assert ge.stationary_bad == pytest.approx(0.02 / 0.27)
    assert model.expected_loss == pytest.approx(ge.mean_loss)
    # Bursts are correlated, so the rate's spread is larger than binomial: allow 1.5 points.
    assert abs(lost.mean() - ge.mean_loss) < 0.015
    # Runs of losses are geometric with mean 1 / p_bad_to_good = 4.
    edges = np.diff(np.concatenate([[0], lost.astype(int), [0]]))
    runs = np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)
    assert abs(runs.mean() - 4.0) < 0.4
    assert {d.reason for d in decisions if not d.delivered} == {"burst_loss"}
    assert any(d.state.bad for d in decisions) and not all(d.state.bad for d in decisions)


def test_burst_and_bernoulli_losses_combine_independently() -> None:
    ge = GilbertElliott(0.05, 0.5, loss_good=0.01, loss_bad=0.6)
    model = Impairments(D_BAR, loss=0.05, burst=ge)
    lost = np.array([not d.delivered for d in run(model, 40_000)])
    assert model.expected_loss == pytest.approx(1 - (1 - ge.mean_loss) * 0.95)
    assert abs(lost.mean() - model.expected_loss) < 0.015


def test_duplication_rate_and_bounds() -> None:
    p = 0.2
    decisions = run(Impairments(D_BAR, duplicate=p))
    doubles = [d for d in decisions if len(d.times) == 2]
    assert abs(len(doubles) / COUNT - p) < binomial_bound(p, COUNT)
    for k, d in enumerate(decisions):
        t = k * 0.01
        assert list(d.times) == sorted(d.times)
        assert all(t <= x <= t + D_BAR for x in d.times)


def test_independent_delays_reorder_fifo_links_do_not() -> None:
    free = [d.times[0] for d in run(Impairments(D_BAR), 2000)]
    assert np.any(np.diff(free) < 0)  # later messages overtake earlier ones
    fifo_model = Impairments(D_BAR, duplicate=0.3, reorder=False)
    fifo = run(fifo_model, 2000)
    times = [t for d in fifo for t in d.times]
    assert np.all(np.diff(times) >= 0)
    # FIFO only ever holds a message back to the previous delivery, within (7).
    for k, d in enumerate(fifo):
        assert all(k * 0.01 <= x <= k * 0.01 + D_BAR for x in d.times)


def test_same_seed_same_decisions() -> None:
    model = Impairments(D_BAR, loss=0.2, burst=GilbertElliott(0.1, 0.3), duplicate=0.1)
    a = run(model, 500, seed=3)
    b = run(model, 500, seed=3)
    c = run(model, 500, seed=4)
    assert [(d.times, d.reason) for d in a] == [(d.times, d.reason) for d in b]
    assert [(d.times, d.reason) for d in a] != [(d.times, d.reason) for d in c]


def test_decide_is_pure() -> None:
    model = Impairments(D_BAR, loss=0.5)
    state = LinkState(bad=False, trace_pos=0, last_delivery=-math.inf)
    decide(model, state, 0.0, np.random.default_rng(0))
    assert state == LinkState()  # the input state is unchanged (frozen)


def test_from_config(paper_config) -> None:
    from companion.config import with_overrides

    cfg = with_overrides(
        paper_config,
        network={"loss": 0.05, "burst_loss": [0.1, 0.4, 0.0, 0.8], "duplicate": 0.02},
    )
    model = Impairments.from_config(cfg.network)
    assert model.delay_max_s == 0.1 and model.delay_model == "uniform"
    assert model.loss == 0.05 and model.duplicate == 0.02 and model.reorder
    assert model.burst == GilbertElliott(0.1, 0.4, 0.0, 0.8)
    fixed = with_overrides(paper_config, network={"delay_model": "fixed", "reorder": False})
    assert not Impairments.from_config(fixed.network).reorder


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"delay_max_s": -0.1}, "delay_max_s"),
        ({"delay_max_s": math.inf}, "delay_max_s"),
        ({"loss": 1.5}, "loss"),
        ({"duplicate": -0.1}, "duplicate"),
        ({"delay_model": "gamma"}, "delay_model"),
        ({"delay_model": "trace"}, "trace_s"),
        ({"delay_model": "trace", "trace_s": np.array([])}, "trace_s"),
        ({"delay_model": "trace", "trace_s": np.array([0.1, -0.01])}, "trace_s"),
        ({"delay_model": "trace", "trace_s": np.array([math.nan])}, "trace_s"),
    ],
)
def test_bad_models_are_refused(kwargs: dict, match: str) -> None:
    args = {"delay_max_s": D_BAR, **kwargs}
    with pytest.raises(ValueError, match=match):
        Impairments(**args)


def test_bad_burst_model_is_refused() -> None:
    with pytest.raises(ValueError, match="p_bad_to_good"):
        GilbertElliott(0.1, 1.2)
    assert replace(GilbertElliott(0.0, 0.0), loss_bad=0.4).stationary_bad == 0.5
