"""Guidance path (roadmap + string pulling), waypoint optimisation (12), horizon cutting."""

from __future__ import annotations

import numpy as np
import pytest

from companion.errors import PlanningError
from companion.obstacles import Circle, ObstacleField
from companion.path import (
    CostToGo,
    Roadmap,
    cut_horizon,
    guidance_path,
    optimize_waypoints,
    reuse_route,
    truncate,
)


def test_paper_path_is_collision_free_and_short(paper_planner) -> None:
    pl = paper_planner
    for start in ([0.0, 0.0], [3.0, 1.2], [6.0, -3.0], [9.5, 1.0]):
        path = guidance_path(pl.roadmap, pl.cost_to_go, np.array(start))
        np.testing.assert_allclose(path[0], start)
        np.testing.assert_allclose(path[-1], pl.goal)
        legs = pl.field.segment_clearance(path[:-1], path[1:])
        assert np.all(legs[1:] >= pl.path_clearance - 1e-9)
        # string pulling only shortens the roadmap route (whose cost is >= its length)
        length = np.linalg.norm(np.diff(path, axis=0), axis=1).sum()
        nearest = np.argmin(np.linalg.norm(pl.roadmap.nodes - start, axis=1))
        assert (
            length
            <= pl.cost_to_go.cost[nearest]
            + np.linalg.norm(pl.roadmap.nodes[nearest] - start)
            + 1e-9
        )


def test_start_in_obstacle_and_walled_goal_are_planning_errors() -> None:
    field = ObstacleField.of((Circle(np.array([5.0, 0.0]), 1.0),))
    rm = Roadmap.build(field, np.array([-1.0, -3.0]), np.array([11.0, 3.0]), 0.25, 0.5, 1.0)
    to_go = CostToGo.build(rm, np.array([10.0, 0.0]))
    with pytest.raises(PlanningError, match="inside an obstacle"):
        guidance_path(rm, to_go, np.array([5.0, 0.2]))
    ring = tuple(Circle(np.array([10 + 1.2 * np.cos(a), 1.2 * np.sin(a)]), 0.6)
                 for a in np.linspace(0, 2 * np.pi, 12, endpoint=False))  # fmt: skip
    walled = ObstacleField.of(ring)
    rm2 = Roadmap.build(walled, np.array([-1.0, -4.0]), np.array([13.0, 4.0]), 0.25, 0.5, 1.0)
    with pytest.raises(PlanningError, match="no collision-free path"):
        guidance_path(rm2, CostToGo.build(rm2, np.array([10.0, 0.0])), np.array([0.0, 0.0]))


def test_waypoint_optimisation_lowers_eq12_and_keeps_clearance() -> None:
    field = ObstacleField.of((Circle(np.array([5.0, 0.6]), 0.8),))
    w = np.array([[0.0, 0.0], [2.0, -1.0], [4.0, -1.2], [7.0, -0.6], [10.0, 0.0]])

    def eq12(p: np.ndarray) -> float:
        second = 2 * p[1:-1] - p[:-2] - p[2:]
        short = np.maximum(0.0, 1.2 - field.clearance(p[1:-1])) / 1.2
        return float(np.sum(second**2) / 100.0 + np.sum(short**2))

    out = optimize_waypoints(w, field, 1.0, 1.0, 1.2, 0.5)
    np.testing.assert_allclose(out[[0, -1]], w[[0, -1]])
    assert eq12(out) < eq12(w)
    assert np.all(field.segment_clearance(out[:-1], out[1:]) >= 0.5)


def test_cut_horizon_gives_exactly_m_legs() -> None:
    path = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [10.0, 4.0]])
    legs, final = cut_horizon(path, 6.0, 3)
    assert legs.shape == (4, 2) and not final
    np.testing.assert_allclose(legs[-1], [4.0, 2.0])
    assert np.linalg.norm(np.diff(legs, axis=0), axis=1).sum() == pytest.approx(6.0)
    legs, final = cut_horizon(path, 100.0, 5)
    assert legs.shape == (6, 2) and final
    np.testing.assert_allclose(legs[-1], path[-1])
    short, final = cut_horizon(np.array([[0.0, 0.0], [0.0, 0.0]]), 6.0, 3)
    assert short.shape == (4, 2) and final  # at the goal: degenerate legs, still M of them
    np.testing.assert_allclose(truncate(path, 5.0), path[:3])


def test_cut_horizon_leaves_no_stub_past_a_vertex() -> None:
    """A horizon ending 5 cm past a corner reaches on to half an average leg (1 m here): a stub
    would be a last segment with a tiny duration and a huge jerk weight."""
    path = np.array([[0.0, 0.0], [5.95, 0.0], [5.95, 4.0]])
    legs, final = cut_horizon(path, 6.0, 3)
    assert not final
    np.testing.assert_allclose(legs[-1], [5.95, 1.0])
    assert np.linalg.norm(np.diff(legs, axis=0), axis=1).min() >= 1.0 - 1e-12
    legs, final = cut_horizon(np.array([[0.0, 0.0], [5.95, 0.0], [5.95, 0.3]]), 6.0, 3)
    np.testing.assert_allclose(legs[-1], [5.95, 0.3])  # at most to the next vertex: the goal
    assert final


def test_reuse_route_continues_from_a_new_start() -> None:
    field = ObstacleField.of((Circle(np.array([5.0, 0.0]), 1.0),))
    route = np.array([[0.0, 0.0], [3.0, 2.0], [7.0, 2.0], [10.0, 0.0]])
    out = reuse_route(route, np.array([3.5, 2.1]), field, 0.5)
    assert out is not None
    np.testing.assert_allclose(out[0], [3.5, 2.1])
    np.testing.assert_allclose(out[-1], [10.0, 0.0])
    assert reuse_route(route, np.array([5.0, 0.5]), field, 0.5) is None  # start inside
