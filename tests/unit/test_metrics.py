"""Unit tests of sitl.metrics on synthetic runs with known answers (see test_runlog.synthetic_log:
leader on y = 0 at 1 m/s to x = 10, followers at y = +-1, a circle at (5, 2) r 0.5, dt = 0.1 s)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_runlog import box, small_config, synthetic_log

from sitl.metrics import CORRIDOR_TOLERANCE_M, TRANSIENT_S, _episodes, compute_metrics
from sitl.runlog import ReplanRecord

DESIGN_KEYS = {
    "reached_goal",
    "time_to_goal_s",
    "collisions",
    "min_obstacle_clearance_m",
    "min_inter_vehicle_distance_m",
    "corridor_violations",
    "corridor_worst_depth_m",
    "formation_size_min_m",
    "formation_size_max_m",
    "formation_error_rms_m",
    "formation_error_max_m",
    "formation_error_final_m",
    "estimator_error_max_m",
    "estimator_error_final_m",
    "deadline_misses",
    "messages",
}
T = np.arange(121) * 0.1  # the synthetic time grid, 0..12 s


def window(t0: float, t1: float, value: np.ndarray) -> object:
    """An offsets function: `value` (N, 2) for t in [t0, t1], zero elsewhere."""
    return lambda t: value if t0 - 1e-9 <= t <= t1 + 1e-9 else np.zeros_like(value)


def test_straight_flight_past_a_circle() -> None:
    cfg = small_config()
    m = compute_metrics(synthetic_log(cfg), cfg)
    assert m.keys() >= DESIGN_KEYS
    json.dumps(m, allow_nan=False)  # plain JSON, no NaN or infinities
    assert m["reached_goal"] is True and m["success"] is True
    assert m["time_to_goal_s"] == pytest.approx(10.0)
    # Closest approach at x = 5: follower 1 at (5, 1) is 1 m from the centre (5, 2), r = 0.5.
    assert m["min_obstacle_clearance_m"] == pytest.approx(0.5)
    assert m["min_obstacle_clearance_by_vehicle_m"] == pytest.approx([1.5, 0.5, 2.5])
    assert m["collisions"] == 0 and m["collision_episodes"] == []
    assert m["min_inter_vehicle_distance_m"] == pytest.approx(1.0)
    assert m["corridor_violations"] == 0 and m["corridor_worst_depth_m"] == 0.0
    assert m["corridor_first_violation_s"] is None
    assert m["corridor_checked_samples"] == len(T)
    assert m["formation_size_min_m"] == m["formation_size_max_m"] == 1.0
    for key in (
        "formation_error_max_m",
        "estimator_error_max_m",
        "leader_error_max_m",
        "formation_error_final_m",
        "estimator_error_final_m",
    ):
        assert m[key] == pytest.approx(0.0, abs=1e-12), key
    assert m["deadline_misses"] == 3
    assert m["messages"] == {"sent": 10, "delivered": 8, "dropped": 2, "rejected": {"stale": 1}}
    assert m["delivery_ratio"] == pytest.approx(0.8)
    assert m["mode_switches"] == 12 and m["replans"] == 1 and m["samples"] == len(T)


def test_vehicle_leaving_a_box_corridor_by_a_known_depth() -> None:
    cfg = small_config()
    # Follower 2 (y = -1) steps out to y = -1.8 for t in [4, 6]: 0.3 m outside the y >= -1.5 face.
    out = np.array([[0.0, 0.0], [0.0, -0.8]])
    m = compute_metrics(synthetic_log(cfg, offsets=window(4.0, 6.0, out)), cfg)
    assert m["corridor_violations"] == 21  # samples t = 4.0, 4.1, ..., 6.0
    assert m["corridor_violations_by_vehicle"] == [0, 0, 21]
    assert m["corridor_first_violation_s"] == pytest.approx(4.0)
    assert m["corridor_worst_depth_m"] == pytest.approx(0.3)
    assert m["success"] is False and m["collisions"] == 0


def test_corridor_tolerance_absorbs_tiny_excursions_but_reports_their_depth() -> None:
    cfg = small_config()
    depth = 0.5 * CORRIDOR_TOLERANCE_M
    out = np.array([[0.0, 0.0], [0.0, -(0.5 + depth)]])
    log = synthetic_log(cfg, offsets=window(4.0, 6.0, out))
    m = compute_metrics(log, cfg)
    assert m["corridor_violations"] == 0
    assert m["corridor_worst_depth_m"] == pytest.approx(depth)
    strict = compute_metrics(log, cfg, corridor_tolerance_m=0.0)
    assert strict["corridor_violations"] == 21 and strict["corridor_tolerance_m"] == 0.0


def test_active_corridor_follows_adopted_replans_only() -> None:
    cfg = small_config()
    replans = [
        ReplanRecord(1.0, 0, 1.0, (box(-1, 4, -1.5, 1.5),), np.zeros((2, 2))),
        ReplanRecord.failed(3.0, 1, "OSQP status primal infeasible"),
        ReplanRecord(5.0, 2, 1.0, (box(3, 11, -1.5, 1.5),), np.zeros((2, 2))),
    ]
    m = compute_metrics(synthetic_log(cfg, replans=replans), cfg)
    # Plan 0 stays active through the failed attempt; everyone is past x = 4 for t in (4, 5).
    assert m["corridor_violations"] == 9  # t = 4.1 .. 4.9
    assert m["corridor_violations_by_vehicle"] == [9, 9, 9]
    assert m["corridor_worst_depth_m"] == pytest.approx(0.9)
    assert m["corridor_checked_samples"] == len(T) - 10  # nothing is checked before t = 1
    assert m["replans"] == 2 and m["replans_failed"] == 1


def test_collisions_are_counted_as_episodes() -> None:
    cfg = small_config()
    # Follower 1 at y = 1.6 is in contact with the circle when |x - 5| < sqrt(0.6^2 - 0.4^2):
    # twice, separated by samples at y = 1. Follower 2 comes within 0.15 m of the leader once.
    bump = np.array([[0.0, 0.6], [0.0, 0.0]])
    near = np.array([[0.0, 0.0], [0.0, 0.85]])
    first, second, third = window(4.6, 5.0, bump), window(5.3, 5.4, bump), window(7.0, 8.0, near)

    def offsets(t: float) -> np.ndarray:
        return first(t) + second(t) + third(t)

    m = compute_metrics(synthetic_log(cfg, offsets=offsets), cfg)
    assert m["collisions_obstacle"] == 2 and m["collisions_vehicle"] == 1
    assert m["collisions"] == 3
    eps = m["collision_episodes"]
    assert [(e["kind"], e.get("vehicle"), e.get("vehicles")) for e in eps] == [
        ("obstacle", 1, None),
        ("obstacle", 1, None),
        ("vehicle", None, [0, 2]),
    ]
    assert (eps[0]["t_start_s"], eps[0]["t_end_s"]) == pytest.approx((4.6, 5.0))
    assert (eps[1]["t_start_s"], eps[1]["t_end_s"]) == pytest.approx((5.3, 5.4))
    assert (eps[2]["t_start_s"], eps[2]["t_end_s"]) == pytest.approx((7.0, 8.0))
    assert eps[0]["min_clearance_m"] == pytest.approx(-0.1)  # (5, 1.6): 0.4 from the centre
    assert m["min_obstacle_clearance_m"] == pytest.approx(-0.1)
    assert m["min_inter_vehicle_distance_m"] == pytest.approx(0.15)
    assert m["success"] is False


def test_formation_and_estimator_errors_after_the_transient() -> None:
    cfg = small_config()

    def offsets(t: float) -> np.ndarray:
        return np.array([[0.2, 0.0], [0.0, np.exp(-t)]])

    log = synthetic_log(cfg, offsets=offsets, estimator_error=lambda t: 0.5 * np.exp(-t))
    m = compute_metrics(log, cfg)
    settled = T >= TRANSIENT_S - 1e-9
    e = np.stack([np.full(len(T), 0.2), np.exp(-T)], axis=1)[settled]
    assert m["formation_error_max_m"] == pytest.approx(0.2)
    assert m["formation_error_rms_m"] == pytest.approx(np.sqrt(np.mean(e**2)))
    assert m["formation_error_final_m"] == pytest.approx(0.2)
    assert m["formation_error_max_by_follower_m"] == pytest.approx([0.2, np.exp(-5.0)])
    assert m["estimator_error_max_m"] == pytest.approx(0.5 * np.exp(-5.0))
    assert m["estimator_error_final_m"] == pytest.approx(0.5 * np.exp(-12.0))
    assert m["estimator_error_initial_m"] == pytest.approx(0.5)
    # The transient counts from the start of formation flight.
    log.formation_start_s = 2.0
    late = compute_metrics(log, cfg)
    assert late["estimator_error_max_m"] == pytest.approx(0.5 * np.exp(-7.0))
    assert late["formation_error_max_by_follower_m"] == pytest.approx([0.2, np.exp(-7.0)])
    assert late["time_to_goal_s"] == pytest.approx(8.0)


def test_formation_size_range() -> None:
    cfg = small_config()
    log = synthetic_log(cfg, size=lambda t: 1.0 - 0.05 * min(t, 10.0))  # shrinks to 0.5
    m = compute_metrics(log, cfg)
    assert (m["formation_size_min_m"], m["formation_size_max_m"]) == pytest.approx((0.5, 1.0))
    assert m["formation_size_final_m"] == pytest.approx(0.5)


def test_missing_samples_are_skipped() -> None:
    cfg = small_config()
    log = synthetic_log(cfg)
    log.positions[40:61, 1] = np.nan  # follower 1 silent for t in [4, 6], around x = 5
    m = compute_metrics(log, cfg)
    json.dumps(m, allow_nan=False)
    assert m["min_obstacle_clearance_m"] == pytest.approx(np.hypot(1.1, 1.0) - 0.5)
    assert m["corridor_violations"] == 0 and m["collisions"] == 0


def test_undefined_values_are_null() -> None:
    cfg = small_config(obstacles=[])
    m = compute_metrics(synthetic_log(cfg, duration_s=4.0, replans=[]), cfg)
    json.dumps(m, allow_nan=False)
    assert m["reached_goal"] is False and m["time_to_goal_s"] is None
    assert m["min_obstacle_clearance_m"] is None and m["collisions"] == 0
    assert m["corridor_worst_depth_m"] is None and m["corridor_checked_samples"] == 0
    assert m["formation_error_max_m"] is None  # no sample after the 5 s transient
    assert m["formation_error_final_m"] == pytest.approx(0.0)


def test_mismatched_config_is_rejected() -> None:
    cfg = small_config()
    log = synthetic_log(cfg, duration_s=1.0)
    three = small_config().__class__(
        cfg.swarm, cfg.formation.__class__(angles_deg=(0.0, 120.0, 240.0)), cfg.network
    )
    with pytest.raises(ValueError, match="followers"):
        compute_metrics(log, three)
    with pytest.raises(ValueError, match="tolerance"):
        compute_metrics(log, cfg, corridor_tolerance_m=-1.0)


def test_episodes_are_maximal_runs_per_column() -> None:
    mask = np.array([[1, 0], [1, 1], [0, 1], [1, 0], [1, 1]], dtype=bool)
    assert _episodes(mask) == [(0, 0, 1), (0, 3, 4), (1, 1, 2), (1, 4, 4)]
    assert _episodes(np.zeros((3, 0), dtype=bool)) == []
