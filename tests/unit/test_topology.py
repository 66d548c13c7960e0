"""Switching topologies: conventions of (41)/(6), schedules, weights, the Assumption 1 check."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from companion import config
from companion.topology import (
    Schedule,
    TopologyMode,
    check_assumption1,
    normalized_weights,
    reached_from_leader,
)

PAPER = Path(__file__).resolve().parents[2] / "configs" / "paper.toml"

# Eq. (41)-(42): A[i, j] = 1 means i -> j (j receives from i); mu = follower with leader access.
A1 = np.array([[0, 1, 1, 0], [0, 0, 1, 0], [0, 0, 0, 1], [0, 0, 0, 0]], dtype=bool)
A2 = np.array([[0, 0, 0, 0], [1, 0, 1, 0], [0, 0, 0, 1], [0, 0, 0, 0]], dtype=bool)
A3 = np.array([[0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [1, 0, 0, 0]], dtype=bool)


@pytest.fixture(scope="module")
def paper() -> config.ScenarioConfig:
    return config.load(PAPER)


def test_paper_modes_match_eq_41_42(paper: config.ScenarioConfig) -> None:
    s = Schedule.from_config(paper.network, paper.n_followers)
    for mode, A, mu in zip(s.modes, (A1, A2, A3), (1, 2, 3), strict=True):
        np.testing.assert_array_equal(mode.follower_adjacency, A)
        # receive[i, j] (receiver i hears j) is the transpose of (41).
        np.testing.assert_array_equal(mode.receive[1:, 1:], A.T)
        expected_mu = np.zeros(4, dtype=bool)
        expected_mu[mu - 1] = True
        np.testing.assert_array_equal(mode.leader_access, expected_mu)
        assert not mode.receive[0].any()


def test_edge_direction_sender_receiver() -> None:
    m = TopologyMode.from_edges(3, [[1, 2]], [3])
    assert m.receive[2, 1] and not m.receive[1, 2]
    assert m.receive[3, 0] and not m.receive[1, 0]


def test_mode_validation() -> None:
    with pytest.raises(ValueError, match="edges"):
        TopologyMode.from_edges(3, [[1, 1]], [])
    with pytest.raises(ValueError, match="edges"):
        TopologyMode.from_edges(3, [[1, 4]], [])
    with pytest.raises(ValueError, match="leader_access"):
        TopologyMode.from_edges(3, [], [0])
    bad = np.zeros((3, 3), dtype=bool)
    bad[0, 1] = True
    with pytest.raises(ValueError, match="row 0"):
        TopologyMode(bad)


def test_normalized_weights_eq6() -> None:
    # Follower 3 in mode 1 hears 1 and 2: a_bar = 1/2 each, mu_bar = 0.
    row = np.array([False, True, True, False, False])
    np.testing.assert_allclose(normalized_weights(row), [0, 0.5, 0.5, 0, 0])
    # Leader plus one neighbour with weights 1 and 3.
    row = np.array([True, False, True, False, False])
    w = normalized_weights(row, [1.0, 9.0, 3.0, 9.0, 9.0])
    np.testing.assert_allclose(w, [0.25, 0, 0.75, 0, 0])
    # Nobody heard: all zero (kappa undefined), no division warning.
    np.testing.assert_array_equal(normalized_weights(np.zeros(5, dtype=bool)), np.zeros(5))
    batch = normalized_weights(np.eye(5, dtype=bool)[1:])
    assert batch.shape == (4, 5)
    np.testing.assert_allclose(batch.sum(axis=1), 1.0)
    with pytest.raises(ValueError, match="weights"):
        normalized_weights(row, [1.0, -1.0, 1.0, 1.0, 1.0])


def test_periodic_schedule(paper: config.ScenarioConfig) -> None:
    s = Schedule.from_config(paper.network, paper.n_followers)
    assert [s.mode_index_at(t) for t in (0.0, 1.19, 1.2, 2.5, 3.59, 3.6, 7.3)] == [
        0,
        0,
        1,
        2,
        2,
        0,
        0,
    ]
    assert s.mode_index_at(-1.0) == 0
    np.testing.assert_allclose(s.switch_times(5.0), [1.2, 2.4, 3.6, 4.8])
    np.testing.assert_array_equal(s.mode_indices_at([0.1, 1.3, 2.5]), [0, 1, 2])
    assert s.can_receive(0.1, 2, 1) and not s.can_receive(0.1, 1, 2)
    assert s.can_receive(0.1, 1, 0) and s.can_receive(1.3, 2, 0) and s.can_receive(2.5, 3, 0)
    with pytest.raises(ValueError, match="ids"):
        s.can_receive(0.0, 5, 0)


def test_random_schedule_dwell_and_seed(paper: config.ScenarioConfig) -> None:
    net = config.replace(paper.network, schedule="random", min_dwell_s=0.4)
    a = Schedule.from_config(net, 4, np.random.default_rng(3), horizon_s=50.0)
    b = Schedule.from_config(net, 4, np.random.default_rng(3), horizon_s=50.0)
    c = Schedule.from_config(net, 4, np.random.default_rng(4), horizon_s=50.0)
    np.testing.assert_array_equal(a.starts, b.starts)
    assert not np.array_equal(a.starts[:5], c.starts[:5])
    dwell = np.diff(np.append(a.starts, a.period))
    assert dwell.min() >= 0.4 and dwell.max() <= 0.8
    assert a.period is not None and a.period >= 50.0
    assert (np.diff(a.indices) != 0).all()  # each switch moves to another mode
    # Beyond the horizon the pattern repeats.
    assert a.mode_index_at(a.period + 0.01) == a.mode_index_at(0.01)
    assert check_assumption1(a).min_dwell_s >= 0.4


def test_explicit_schedule() -> None:
    modes = (TopologyMode.from_edges(2, [], [1, 2]), TopologyMode.from_edges(2, [[1, 2]], [1]))
    s = Schedule.explicit(modes, [[1.0, 1], [2.5, 0]])
    assert [s.mode_index_at(t) for t in (0.0, 0.99, 1.0, 2.4, 2.5, 100.0)] == [0, 0, 1, 1, 0, 0]
    np.testing.assert_allclose(s.switch_times(10.0), [1.0, 2.5])


def test_paper_satisfies_assumption1(paper: config.ScenarioConfig) -> None:
    rep = check_assumption1(Schedule.from_config(paper.network, paper.n_followers))
    # Every mode alone has a spanning tree rooted at the follower with leader access.
    assert rep.satisfied and rep.lambda_s == 0.0 and rep.unreached == ()
    assert rep.min_dwell_s == pytest.approx(1.2)


def test_lambda_needs_a_union() -> None:
    # Mode A: leader -> 1 -> 2; mode B: 2 -> 3 only. Neither alone reaches 3 (resp. anyone).
    a = TopologyMode.from_edges(3, [[1, 2]], [1])
    b = TopologyMode.from_edges(3, [[2, 3]], [])
    rep = check_assumption1(Schedule.periodic((a, b), 1.0))
    # The worst window starts with a piece and must reach into the next one: lambda > 1 s.
    assert rep.satisfied and rep.lambda_s == pytest.approx(1.0)
    # Uneven dwell via an explicit schedule: A for 1 s, B for 3 s, then A forever (which alone
    # fails: 3 unreached).
    rep = check_assumption1(Schedule.explicit((a, b), [[0.0, 0], [1.0, 1], [4.0, 0]]))
    assert not rep.satisfied and rep.unreached == (3,) and math.isinf(rep.lambda_s)
    rep = check_assumption1(Schedule.explicit((a, b, a), [[0.0, 0], [1.0, 1], [4.0, 0], [5.0, 1]]))
    assert not rep.satisfied  # ends in B forever: no leader access at all
    assert rep.unreached == (1, 2, 3)


def test_lambda_explicit_exact() -> None:
    a = TopologyMode.from_edges(3, [[1, 2]], [1])
    b = TopologyMode.from_edges(3, [[2, 3]], [])
    full = TopologyMode.from_edges(3, [[1, 2], [2, 3]], [1])
    s = Schedule.explicit((a, b, full), [[0.0, 1], [3.0, 0], [3.5, 1], [6.0, 2]])
    rep = check_assumption1(s)
    # B on [0,3) needs A at 3; A on [3,3.5) needs B at 3.5; B on [3.5,6) needs `full` at 6.
    assert rep.satisfied and rep.lambda_s == pytest.approx(3.0)
    assert rep.worst_window_start_s == pytest.approx(0.0)


def test_violation_names_cut_off_followers(paper: config.ScenarioConfig) -> None:
    # Nobody ever sends to follower 4.
    modes = [{"edges": [[1, 2], [2, 3]], "leader_access": [1]}]
    cfg = config.with_overrides(paper, network={"modes": modes})
    rep = check_assumption1(Schedule.from_config(cfg.network, 4))
    assert not rep.satisfied and rep.unreached == (4,)


def test_single_root_reading() -> None:
    # Two chains, each with its own leader access: the leader reaches everyone, but no single
    # follower root spans the graph.
    m = TopologyMode.from_edges(4, [[1, 2], [3, 4]], [1, 3])
    assert reached_from_leader(m.receive).all()
    assert reached_from_leader(m.receive, single_root=True).sum() == 2
    s = Schedule.periodic((m,), 1.0)
    assert check_assumption1(s).satisfied
    assert not check_assumption1(s, single_root=True).satisfied
