"""Independent checks of the planner's certificates, shared by the planner's unit and property
tests."""

from __future__ import annotations

import numpy as np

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
    # speed, acceleration and jerk limits on the hodograph control points (to the solver's
    # tolerance), except the first points of segment 0, which the start state fixes
    limits = (planner.speed, cfg.planner.max_acc_mps2, cfg.planner.max_jerk_mps3)
    for m, seg in enumerate(traj.segments):
        for order, lim in enumerate(limits, start=1):
            h = np.abs(seg.hodograph(order))
            if m == 0:
                h = h[max(0, 3 - order) :]
            assert h.max() <= lim * 1.01 + 1e-6, (m, order, h.max(), lim)


def fly(planner: Planner, replans: int, start_xy) -> tuple[list[Plan], int]:
    """Receding-horizon replanning as the leader does it: each replan starts from the reference
    state of the plan in force one replan period later; a refused replan (PlanningError) keeps
    that plan, as the leader does. Returns the certified plans and the number refused."""
    dim = planner.dim
    start = np.zeros((3, dim))
    start[0] = start_xy
    size, t, plans, refused = None, 0.0, [], 0
    for k in range(replans):
        try:
            plan = planner.plan(t, start, size, k)
            check_plan(planner, plan, start)
            plans.append(plan)
        except PlanningError:
            if not plans:
                raise
            refused += 1
        t += planner.cfg.planner.replan_period_s
        in_force = plans[-1]
        p, _ = reference_derivatives(in_force.params.to_vector(), planner.layout, t, 2)
        start, size = p, in_force.params.size
        if in_force.final and np.linalg.norm(start[0] - planner.goal) < 1e-3:
            break
    return plans, refused
