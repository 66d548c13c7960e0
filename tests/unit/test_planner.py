"""The planner QP (16) on the paper scenario and on gaps: certified plans only."""

from __future__ import annotations

import numpy as np
import pytest

from companion.bezier import BezierSegment
from companion.config import ScenarioConfig, parse, to_table
from companion.errors import PlanningError
from companion.planner import MAX_EXCURSION_M, SCREENED, Planner, TightenedCells, TrajectoryQp
from tests.plan_checks import check_plan, fly


def test_paper_scenario_reaches_the_goal_with_certified_plans(paper_config) -> None:
    planner = Planner(paper_config)
    plans, refused = fly(planner, 30, paper_config.swarm.start)
    assert refused <= len(plans) // 3  # a refused replan keeps the last plan; rare, not the rule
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


# 1.02 m: d_min fits, with zeta d_min + margin = 0.505 m on each side (0.5 mm to spare)
@pytest.mark.parametrize("gap_m", [1.6, 1.02])
def test_a_gap_shrinks_the_formation(paper_config, gap_m: float) -> None:
    cfg = gap_config(paper_config, gap_m)
    planner = Planner(cfg)
    plan = planner.plan(0.0, np.zeros((3, 2)), None, 0)
    check_plan(planner, plan, np.zeros((3, 2)))
    zeta, d_min, margin = cfg.planner.zeta, cfg.formation.d_min_m, cfg.planner.margin_m
    # the cell through the gap is at most the gap wide: zeta d_k + margin <= gap / 2
    d_fit = (gap_m / 2 - margin) / zeta
    assert plan.d_k <= d_fit + MAX_EXCURSION_M / zeta  # what the certificate allows
    if d_fit < d_min + 0.01:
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


@pytest.mark.parametrize(("segments", "degree", "dim"), [(3, 5, 2), (8, 5, 3), (1, 7, 3)])
def test_exact_equalities_is_the_least_norm_projection(segments, degree, dim) -> None:
    """The per-axis projection equals the dense least-norm projection onto E x = target."""
    rng = np.random.default_rng(segments)
    qp = TrajectoryQp(segments, degree, dim, faces=8)
    pat = qp.pattern
    values = qp.values(
        rng.uniform(0.3, 2.0, segments), rng.normal(size=(3, dim)), rng.normal(size=dim),
        rng.normal(size=(segments, 8, dim)), rng.uniform(1, 2, (segments, 8)),
        rng.uniform(0, 1, (segments, 3)), rng.uniform(0, 1, (segments, 3)), (1.0, 2.0, 3.0),
        (0.45, 1.0), 1.0, 1.0, 10.0, True,
    )  # fmt: skip
    a_values, target = values[2], values[3][: qp.n_eq]
    x = rng.normal(size=pat.n)
    eq = pat.a_rows < qp.n_eq
    E = np.zeros((qp.n_eq, qp.n_p))
    E[pat.a_rows[eq], pat.a_cols[eq]] = a_values[eq]
    dense = x.copy()
    dense[: qp.n_p] -= E.T @ np.linalg.solve(E @ E.T, E @ x[: qp.n_p] - target)
    out = qp.exact_equalities(x, a_values, target)
    np.testing.assert_allclose(out, dense, atol=1e-9)
    np.testing.assert_allclose(E @ out[: qp.n_p], target, atol=1e-9)


def test_hodograph_excess_matches_the_segments_hodographs() -> None:
    rng = np.random.default_rng(3)
    qp = TrajectoryQp(4, 5, 3, faces=8)
    P, T = rng.normal(size=(4, 6, 3)), rng.uniform(0.5, 2.0, 4)
    limits = (1.5, 2.0, 6.0)
    for orders in [(1,), (2, 3), (1, 2, 3)]:
        worst = -np.inf
        for m in range(4):
            for r in orders:
                h = np.abs(BezierSegment(P[m], T[m]).hodograph(r)) / limits[r - 1]
                if m == 0:
                    h = h[max(0, 3 - r) :]  # fixed by the start state: not judged
                worst = max(worst, h.max() - 1.0)
        assert qp.hodograph_excess(P, T, limits, orders) == pytest.approx(worst, abs=1e-12)


def test_pinned_size_limit_is_where_the_pinned_points_touch_their_cells(paper_planner) -> None:
    """The bound on d_k that replaces the pinned control points' corridor rows is exact."""
    rng = np.random.default_rng(11)
    qp = TrajectoryQp(3, 5, 2, faces=5)
    A = rng.normal(size=(3, 5, 2))
    A /= np.linalg.norm(A, axis=2, keepdims=True)
    b = rng.uniform(1.0, 2.0, (3, 5))
    b[:, -1] = 1e30  # a padding row never binds
    A[:, -1] = 0.0
    start = np.array([[0.1, -0.2], [0.3, 0.2], [0.1, 0.0]])
    goal, durations = np.array([0.2, 0.1]), np.array([1.0, 1.2, 0.9])
    alpha, beta = rng.uniform(0, 0.1, (3, 3)), rng.uniform(0.2, 1.1, (3, 3))
    cells = TightenedCells(A, b, alpha, beta)
    limit = paper_planner._pinned_size_limit(qp, start, goal, durations, cells)

    def worst(d: float) -> float:
        shrink = (alpha + beta * d).max(axis=1)
        pinned = [(0, qp.start_points(start, durations[0])), (2, goal[None])]
        return max(float((p @ A[m, :-1].T - (b[m, :-1] - shrink[m])).max()) for m, p in pinned)

    assert 0.0 < limit < 5.0
    assert worst(limit) == pytest.approx(0.0, abs=1e-9)
    assert worst(limit + 1e-6) > 0.0
    b[0, 0] = A[0, 0] @ start[0] + alpha[0].max() - 1e-3  # no size fits: beyond even d = 0
    limit = paper_planner._pinned_size_limit(qp, start, goal, durations, cells)
    assert limit < 0.0


def test_limits_left_out_of_the_first_solve_still_hold(paper_config, monkeypatch) -> None:
    """Tight acceleration and jerk limits: the screened first solve breaks them, and the plan
    handed out is the full QP's, within every limit (check_plan)."""
    table = to_table(paper_config)
    table["planner"].update(max_acc_mps2=0.4, max_jerk_mps3=0.5)
    planner = Planner(parse(table))
    full = []
    solve = Planner._solve
    monkeypatch.setattr(
        Planner,
        "_solve",
        lambda self, qp, *a: full.append(qp.hodographs == (1, 2, 3)) or solve(self, qp, *a),
    )
    assert set(SCREENED) == {2, 3}
    plans, refused = fly(planner, 6, paper_config.swarm.start)
    assert any(full) and not all(full)
    assert len(plans) >= 4


def test_tightened_cells_excursion_matches_the_polytopes(paper_config) -> None:
    """The padded cells' excursion equals the worst excursion of each control point from its
    polytope shrunk by max_s alpha + beta d (padding rows never count)."""
    planner = Planner(paper_config)
    plan = planner.plan(0.0, np.zeros((3, 2)), None, 0)
    rng = np.random.default_rng(5)
    alpha, beta = rng.uniform(0, 0.1, (3, 3)), rng.uniform(0, 1.1, (3, 3))
    cells = TightenedCells.of(plan.corridor, plan.corridor.max_faces + 2, alpha, beta)
    P = plan.params.control_points + rng.normal(scale=0.3, size=plan.params.control_points.shape)
    d = 0.7
    direct = max(
        float(cell.shrunk(cells.shrink(d)[m]).excursion(P[m]).max())
        for m, cell in enumerate(plan.corridor.polytopes)
    )
    assert cells.excursion(P, d) == pytest.approx(direct, abs=1e-12)
