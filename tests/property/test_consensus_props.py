"""Invariants of the delayed consensus estimator and Theorem 1 on switching graphs with delays."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from companion import config
from companion.estimator import (
    EstimatorGains,
    consensus_target,
    consensus_target_from_history,
    step,
)
from companion.topology import Schedule, TopologyMode, check_assumption1, normalized_weights

PAPER = Path(__file__).resolve().parents[2] / "configs" / "paper.toml"
DT = 0.05
D_BAR = 0.1
DEPTH = math.ceil(D_BAR / DT) + 1  # delays 0..D steps, D = ceil(d_bar / dt) (Section 5)

finite = st.floats(-1e3, 1e3, allow_nan=False)
gains_st = st.builds(
    EstimatorGains,
    st.sampled_from(["tanh", "linear"]),
    st.floats(0.1, 10.0),
    st.floats(0.01, 2.0),
)


@settings(max_examples=60, deadline=None)
@given(
    x=st.lists(finite, min_size=1, max_size=8),
    shift=st.lists(finite, min_size=8, max_size=8),
    dt=st.floats(0.0, 1e4),
    gains=gains_st,
)
def test_step_stays_between_estimate_and_kappa(
    x: list[float], shift: list[float], dt: float, gains: EstimatorGains
) -> None:
    xa = np.array(x)
    k = xa + np.array(shift[: len(x)])
    out = step(xa, k, dt, gains)
    lo, hi = np.minimum(xa, k), np.maximum(xa, k)
    assert np.all(out >= lo - 1e-9 * (1 + np.abs(lo))) and np.all(
        out <= hi + 1e-9 * (1 + np.abs(hi))
    )


@settings(max_examples=60, deadline=None)
@given(
    data=st.data(),
    n_f=st.integers(1, 6),
    n=st.integers(1, 4),
)
def test_kappa_is_in_the_hull_of_what_is_heard(data: st.DataObject, n_f: int, n: int) -> None:
    """Lemma 3: kappa is a convex combination of delayed neighbour and leader values."""
    rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))
    values = rng.normal(size=(n_f + 1, n)) * 10
    mask = rng.random(n_f + 1) < 0.6
    own = rng.normal(size=n)
    kappa = consensus_target(own, mask, values)
    if not mask.any():
        np.testing.assert_array_equal(kappa, own)
        return
    heard = values[mask]
    assert np.all(kappa >= heard.min(axis=0) - 1e-12)
    assert np.all(kappa <= heard.max(axis=0) + 1e-12)


def _random_rooted_mode(rng: np.random.Generator, n_f: int) -> TopologyMode:
    """A random graph containing a spanning tree rooted at a follower with leader access."""
    order = rng.permutation(np.arange(1, n_f + 1))
    edges = [[int(order[rng.integers(k)]), int(order[k])] for k in range(1, n_f)]
    extra = rng.integers(1, n_f + 1, size=(n_f, 2))
    edges += [[int(a), int(b)] for a, b in extra if a != b]
    return TopologyMode.from_edges(n_f, edges, [int(order[0])])


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n_f=st.integers(1, 8), gains=gains_st)
def test_error_never_grows_and_shrinks_on_a_spanning_tree(
    seed: int, n_f: int, gains: EstimatorGains
) -> None:
    rng = np.random.default_rng(seed)
    mode = _random_rooted_mode(rng, n_f)
    s = rng.normal(size=3)
    est = s + rng.normal(size=(n_f, 3))
    w = normalized_weights(mode.receive[1:])
    e0 = float(np.abs(est - s).max())
    prev = e0
    for _ in range(400):  # 20 s at 20 Hz, undelayed
        values = np.vstack([s[None, :], est])
        kappa = w @ values
        est = step(est, kappa, DT, gains)
        e = float(np.abs(est - s).max())
        assert e <= prev * (1 + 1e-12) + 1e-15  # the hull around the leader never expands
        prev = e
    # Slowest case: linear k = 0.1 over depth <= 7 hops; the contraction is still visible.
    assert prev < 0.9 * e0 or prev < 1e-9


# --- Theorem 1 on the paper's schedule with random bounded delays ---------------------------


def _run(
    schedule: Schedule,
    gains: EstimatorGains,
    s: NDArray[np.float64],
    est0: NDArray[np.float64],
    t_end: float,
    rng: np.random.Generator,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Constant leader signal s; every active link delivers a value delayed by a uniform
    integer number of steps in [0, D]. Returns times (T,) and estimates (T, N, n)."""
    n_f, n = est0.shape
    steps = round(t_end / DT)
    history = np.repeat(np.vstack([s, est0])[None], DEPTH, axis=0)  # [d] = published d steps ago
    est = est0.copy()
    out = np.empty((steps + 1, n_f, n))
    out[0] = est
    stack = schedule.receive_stack
    for k in range(steps):
        t = k * DT
        active = stack[schedule.mode_index_at(t)][1:]  # (N, N+1)
        ages = np.where(active, rng.integers(0, DEPTH, size=active.shape), -1)
        kappa = consensus_target_from_history(est, ages, history)
        est = step(est, kappa, DT, gains)
        history = np.roll(history, 1, axis=0)
        history[0] = np.vstack([s, est])
        out[k + 1] = est
    return np.arange(steps + 1) * DT, out


def _windowed(values: NDArray[np.float64], reducer: str) -> NDArray[np.float64]:
    """max / min over the delay window [t - d_bar, t] (DEPTH samples), per time."""
    f = np.maximum if reducer == "max" else np.minimum
    acc = values.copy()
    for d in range(1, DEPTH):
        shifted = np.concatenate([values[:1].repeat(d, axis=0), values[:-d]])
        acc = f(acc, shifted)
    return acc


def test_theorem1_paper_schedule_converges_and_contracts_per_window() -> None:
    cfg = config.load(PAPER)
    schedule = Schedule.from_config(cfg.network, cfg.n_followers)
    report = check_assumption1(schedule)
    assert report.satisfied
    rng = np.random.default_rng(0)
    s = np.array([1.0, -2.0, 0.5])
    est0 = s + rng.uniform(-2.0, 2.0, size=(4, 3))
    for gains in (EstimatorGains("tanh", 3.0, 0.18), EstimatorGains("linear", 3.0, 1.0)):
        t, est = _run(schedule, gains, s, est0, 30.0, rng)
        e = est - s  # (T, N, n)
        W = e.max(axis=1) - e.min(axis=1)  # follower disagreement W_l(t)
        assert W[-1].max() < 1e-6
        assert np.abs(e[-1]).max() < 1e-6

        # Window recursion (19)-(20) with s constant (osc_L = 0). The envelope includes the
        # leader value: with followers-only W, W = 0 at a common value != s grows again (the
        # follower that hears the leader moves first), so (20) can only hold for the hull that
        # contains s. Window length: the proof propagates the root's margin along a tree of
        # depth <= N - 1, one lambda_D per edge, so lambda = N lambda_D.
        lam_d = report.min_dwell_s
        lam = cfg.n_followers * lam_d
        upper = np.maximum(_windowed(e.max(axis=1), "max"), 0.0)
        lower = np.minimum(_windowed(e.min(axis=1), "min"), 0.0)
        hull = (upper - lower).max(axis=1)  # worst coordinate
        # Assumption 4 sector constant of phi on the domain the estimates live in.
        k = gains.sector_gain(float(hull[0]))
        a_star = 0.5  # smallest non-zero a_bar_ij over the three modes (follower 3 in mode 1)
        mu_star = 0.5  # smallest non-zero mu_bar_i (follower 3 in mode 3)
        rho = (1 - math.exp(-k * lam_d)) * a_star ** (cfg.n_followers - 1) * mu_star
        assert 0 < rho < 1
        shift = round(lam / DT)
        live = hull[:-shift] > 1e-12  # above the round-off floor
        ratio = hull[shift:][live] / hull[:-shift][live]
        assert ratio.max() <= 1 - rho
        assert live.sum() > 20


def test_violating_schedule_leaves_cut_off_followers_unconverged() -> None:
    # Followers 3 and 4 only ever hear each other: the checker names them, and although they
    # agree with each other they never learn s.
    modes = (
        TopologyMode.from_edges(4, [[1, 2], [3, 4], [4, 3]], [1]),
        TopologyMode.from_edges(4, [[2, 1], [3, 4]], [2]),
    )
    schedule = Schedule.periodic(modes, 1.2)
    report = check_assumption1(schedule)
    assert not report.satisfied and report.unreached == (3, 4)
    rng = np.random.default_rng(1)
    s = np.array([0.0])
    est0 = np.array([[1.0], [-1.0], [2.0], [3.0]])
    _, est = _run(schedule, EstimatorGains(), s, est0, 20.0, rng)
    final = est[-1, :, 0]
    assert abs(final[0]) < 1e-6 and abs(final[1]) < 1e-6  # reached: converge to s
    assert abs(final[2] - final[3]) < 1e-6  # cut off: they agree with each other ...
    assert min(abs(final[2]), abs(final[3])) > 1.9  # ... inside their initial hull [2, 3], not 0
