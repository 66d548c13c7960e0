"""The host-stall probe's interval arithmetic (bench.hoststall), which the benchmarks and the
router's timing tests use to set aside samples the host froze."""

from __future__ import annotations

import numpy as np

from bench import hoststall


def test_merged_joins_overlapping_and_nested_intervals_in_order() -> None:
    got = hoststall.merged([(3.5, 3.6), (0.5, 2.0), (3.0, 4.0), (0.0, 1.0), (5.0, 5.0)])
    assert got == [(0.0, 2.0), (3.0, 4.0), (5.0, 5.0)]
    assert hoststall.merged([]) == []


def test_overlapping_matches_a_brute_force_check_on_overlapping_stalls() -> None:
    # Late wake-ups and steal intervals overlap each other: the check merges them first.
    rng = np.random.default_rng(7)
    t0 = rng.uniform(0.0, 10.0, 40)
    stalls = list(zip(t0, t0 + rng.uniform(0.0, 0.5, 40), strict=True))
    begin = rng.uniform(0.0, 10.0, 500)
    end = begin + rng.uniform(0.0, 0.2, 500)
    margin = 0.01
    want = [any(a - margin <= e and b + margin >= s for a, b in stalls) for s, e in
            zip(begin, end, strict=True)]  # fmt: skip
    assert hoststall.overlapping(begin, end, stalls, margin).tolist() == want
    assert not hoststall.overlapping(begin, end, [], margin).any()
