"""The planner QP (16) on the paper scenario and on gaps: certified plans only."""

from __future__ import annotations

import numpy as np
import pytest

from companion.config import ScenarioConfig, parse, to_table
from companion.errors import PlanningError
from companion.formation import formation_directions
from companion.params import reference_derivatives
from companion.planner import MAX_EXCURSION_M, Plan, Planner


def check_plan(planner: Planner, plan: Plan, start: np.ndarray) -> None:
    """Every certificate the planner promises, checked independently of its own bookkeeping."""
    cfg = planner.cfg
    traj = plan.params.trajectory()
    P = plan.params.control_points
    # control points inside their tightened cells (eq. 14), to 1 mm
    for m, cell in enumerate(plan.tightened.polytopes):
        assert cell.excursion(P[m]).max() <= MAX_EXCURSION_M
    # starts at the given state (C2 across replans), ends at the local goal at rest
    t0 = plan.params.t0
    np.testing.assert_allclose(traj.derivatives(t0, 2), start, atol=1e-5)
    end = traj.derivatives(traj.t_end, 2)
    np.testing.assert_allclose(end[0], plan.local_goal, atol=1e-5)
    np.testing.assert_allclose(end[1:], 0.0, atol=1e-5)
    # C3 at the joints
    for seg_a, seg_b in zip(traj.segments[:-1], traj.segments[1:]):
        for r in range(4):
            scale = max(1.0, float(np.abs(seg_a.eval(seg_a.duration, r)).max()))
            np.testing.assert_allclose(
                seg_a.eval(seg_a.duration, r), seg_b.eval(0.0, r), atol=1e-5 * scale
            )
    # every follower's p_r(t) + c_i d inside the untightened cell and outside every obstacle, for
    # d = d_k (the certificate) and for the size actually flown, d_r(t) (eq. 8 from t_k)
    c = formation_directions(cfg.formation.angles_deg, cfg.swarm.dim, cfg.formation.azimuth_deg)
    t_start = t0
    for m, seg in enumerate(traj.segments):
        s = np.linspace(0.0, seg.duration, 60)
        pts = seg.eval(s)  # (60, dim)
        d_r = np.asarray(plan.params.size.eval(t_start + s))
        for d in (np.full(len(s), plan.d_k), d_r):
            followers = (pts[:, None, :] + d[:, None, None] * c[None]).reshape(-1, cfg.swarm.dim)
            assert plan.corridor.polytopes[m].excursion(followers).max() <= MAX_EXCURSION_M
            assert planner.field.clearance(followers).min() > 0.0
        t_start += seg.duration
    assert cfg.formation.d_min_m - 1e-9 <= plan.d_k <= cfg.formation.d_nom_m + 1e-9


def fly(planner: Planner, replans: int, start_xy) -> list[Plan]:
    """Receding-horizon replanning as the leader does it: each plan starts from the previous
    plan's reference state one replan period later."""
    dim = planner.dim
    start = np.zeros((3, dim))
    start[0] = start_xy
    size, t, plans = None, 0.0, []
    for k in range(replans):
        plan = planner.plan(t, start, size, k)
        check_plan(planner, plan, start)
        plans.append(plan)
        t += planner.cfg.planner.replan_period_s
        p, _ = reference_derivatives(plan.params.to_vector(), planner.layout, t, 2)
        start, size = p, plan.params.size
        if plan.final and np.linalg.norm(start[0] - planner.goal) < 1e-3:
            break
    return plans


def test_paper_scenario_reaches_the_goal_with_certified_plans(paper_config) -> None:
    planner = Planner(paper_config)
    plans = fly(planner, 30, paper_config.swarm.start)
    assert plans[-1].final
    np.testing.assert_allclose(plans[-1].local_goal, paper_config.swarm.goal)
    sizes = np.array([p.d_k for p in plans])
    assert sizes.min() < paper_config.formation.d_nom_m  # the formation shrinks somewhere
    assert sizes.max() > sizes.min() + 0.1  # and grows back


def gap_config(paper_config: ScenarioConfig, gap_m: float) -> ScenarioConfig:
    """A wall across the straight line start -> goal with one gap of `gap_m` in it; vehicles of
    zero radius, so the gap alone decides the formation size."""
    table = to_table(paper_config)
    table["obstacles"] = [
        {"box": [4.5, gap_m / 2, 5.5, 4.5]},
        {"box": [4.5, -4.5, 5.5, -gap_m / 2]},
        {"box": [-3.0, 4.0, 13.0, 5.0]},  # an enclosure: no way around
        {"box": [-3.0, -5.0, 13.0, -4.0]},
        {"box": [-3.0, -5.0, -2.0, 5.0]},
        {"box": [12.0, -5.0, 13.0, 5.0]},
    ]
    table["swarm"].update(goal=[10.0, 0.0], vehicle_radius_m=0.0)
    table["planner"].update(horizon_m=10.0, segments=3, grid_resolution_m=0.1)
    return parse(table)


@pytest.mark.parametrize("gap_m", [1.6, 1.0])
def test_a_gap_shrinks_the_formation(paper_config, gap_m: float) -> None:
    cfg = gap_config(paper_config, gap_m)
    planner = Planner(cfg)
    plan = planner.plan(0.0, np.zeros((3, 2)), None, 0)
    check_plan(planner, plan, np.zeros((3, 2)))
    zeta, d_min = cfg.planner.zeta, cfg.formation.d_min_m
    # the cell through the gap is at most the gap wide: d_k <= (gap / 2) / zeta
    assert plan.d_k <= gap_m / 2 / zeta + 1e-6
    if gap_m / 2 / zeta < d_min + 0.01:
        assert plan.d_k == pytest.approx(d_min, abs=5e-3)
    else:
        assert d_min + 0.1 < plan.d_k < cfg.formation.d_nom_m


def test_a_gap_too_narrow_for_d_min_is_refused(paper_config) -> None:
    planner = Planner(gap_config(paper_config, 0.8))  # needs d <= 0.36 < d_min
    with pytest.raises(PlanningError, match="no collision-free path"):
        planner.plan(0.0, np.zeros((3, 2)), None, 0)


def test_bad_start_state_is_refused(paper_planner) -> None:
    with pytest.raises(PlanningError, match="finite"):
        paper_planner.plan(0.0, np.full((3, 2), np.nan), None, 0)
    with pytest.raises(PlanningError, match="inside an obstacle"):
        paper_planner.plan(0.0, np.array([[3.5, 0.0], [0, 0], [0, 0]]), None, 0)
