"""Run metrics: did the mission succeed, safely, and how well did the formation and estimator work.

Computed from a `RunLog` (batch or `sitl up`, same code) against the scenario config. The keys and
meanings are those of DESIGN.md section 4, measured against the paper's objectives:

- safety, eq. (8): every vehicle inside the untightened corridor chi_free(t, k) of the replan active
  at t, no contact with obstacles or other vehicles;
- leader tracking, eq. (9): ||p_0 - p_r||; formation tracking, eq. (10): ||p_i - p_r,i|| with the
  ideal reference p_r,i = p_r + c_i d_r (eq. 4/40);
- estimation, Theorem 1 / Section 5: ||p_hat_r,i - p_r||, and |d_hat_r,i - d_r|;
- the adaptive size d_r(t) of Section 3.2;
- the goal: the leader within `swarm.goal_tolerance_m` of p_g.

Definitions fixed here:

- "after transient" = samples with t >= formation_start_s + TRANSIENT_S (5 s of formation flight);
  "final" = the last sample (the worst follower there).
- A contact *episode* is a maximal run of consecutive samples in contact, counted per
  (vehicle, obstacle) pair (centre clearance < vehicle radius) and per vehicle pair (centres closer
  than two radii); `collisions` is their total. Clearances are measured from the vehicle centre
  to the obstacle surface.
- `corridor_violations` counts samples (ticks) at which some vehicle is outside the corridor by
  more than `corridor_tolerance_m` (default CORRIDOR_TOLERANCE_M = 1 cm; it absorbs the planner's
  solver tolerance and float32 telemetry, far below the zeta d tightening margin of eq. 14, which
  is >= 4.5 cm in Section 5). Only samples of formation flight with an adopted plan are checked.
  `corridor_worst_depth_m` is the largest distance outside over the checked samples, even when it
  is within the tolerance (0 when every vehicle stayed inside).

Undefined values (nothing to measure) are None so that the result is plain JSON. Pure: no I/O.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from sitl.world import World, corridor_depth

if TYPE_CHECKING:
    from companion.config import ScenarioConfig
    from sitl.runlog import RunLog

TRANSIENT_S = 5.0  # s of formation flight after which tracking and estimation errors are judged
CORRIDOR_TOLERANCE_M = 0.01
MAX_LISTED_EPISODES = 100  # contact episodes listed individually in the metrics (all are counted)


def _num(x: float | np.floating[Any]) -> float | None:
    """A JSON number, or None for NaN and infinities."""
    v = float(x)
    return v if math.isfinite(v) else None


def _min(a: NDArray[np.float64]) -> float | None:
    f = a[np.isfinite(a)]
    return float(f.min()) if f.size else None


def _max(a: NDArray[np.float64]) -> float | None:
    f = a[np.isfinite(a)]
    return float(f.max()) if f.size else None


def _rms(a: NDArray[np.float64]) -> float | None:
    f = a[np.isfinite(a)]
    return float(np.sqrt(np.mean(f**2))) if f.size else None


def _per_column(a: NDArray[np.float64], fn: Any) -> list[float | None]:
    return [fn(a[:, j]) for j in range(a.shape[1])]


def _final(a: NDArray[np.float64]) -> float | None:
    """Worst value at the last sample that has any data, a (T, K)."""
    rows = np.nonzero(np.any(np.isfinite(a), axis=1))[0]
    return _max(a[rows[-1]]) if rows.size else None


def _episodes(contact: NDArray[np.bool_]) -> list[tuple[int, int, int]]:
    """Runs of True along axis 0 of a (T, K) mask: (column, first sample, last sample)."""
    padded = np.zeros((contact.shape[0] + 2, contact.shape[1]), dtype=np.int8)
    padded[1:-1] = contact
    edges = np.diff(padded, axis=0)  # +1 where a run starts, -1 one past where it ends
    starts = np.argwhere(edges == 1)
    ends = np.argwhere(edges == -1)
    # argwhere sorts by (row, column); order both by (column, row) to pair starts with ends.
    starts = starts[np.lexsort((starts[:, 0], starts[:, 1]))]
    ends = ends[np.lexsort((ends[:, 0], ends[:, 1]))]
    return [(int(s[1]), int(s[0]), int(e[0]) - 1) for s, e in zip(starts, ends, strict=True)]


def _first_runs(contact: NDArray[np.bool_]) -> list[tuple[int, int, int]]:
    """`_episodes` ordered by start sample (only the first few are described in detail)."""
    return sorted(_episodes(contact), key=lambda run: (run[1], run[0]))


def _goal_metrics(log: RunLog, cfg: ScenarioConfig) -> dict[str, Any]:
    dim = cfg.swarm.dim
    goal = np.asarray(cfg.swarm.goal, dtype=np.float64)
    dist = np.linalg.norm(log.positions[:, 0, :dim] - goal, axis=1)
    reached = np.nonzero(dist <= cfg.swarm.goal_tolerance_m)[0]
    t_reach = float(log.t[reached[0]]) if reached.size else None
    return {
        "reached_goal": bool(reached.size),
        "time_to_goal_s": None if t_reach is None else t_reach - log.formation_start_s,
        "goal_reached_at_s": t_reach,
        "goal_distance_final_m": _final(dist[:, None]),
        "goal_distance_min_m": _min(dist),
    }


def _obstacle_metrics(log: RunLog, world: World) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    T, V = log.positions.shape[:2]
    per = world.obstacle_clearances(log.positions.reshape(T * V, 3))  # (T V, n_obs)
    n_obs = per.shape[1]
    per = per.reshape(T, V, n_obs)
    nearest = np.min(per, axis=2) if n_obs else np.full((T, V), np.inf)
    contact = (per < world.vehicle_radius).reshape(T, V * n_obs)  # NaN compares False
    runs = _first_runs(contact)
    episodes = []
    for col, s, e in runs[:MAX_LISTED_EPISODES]:
        v, ob = divmod(col, n_obs)
        episodes.append(
            {
                "kind": "obstacle",
                "vehicle": v,
                "obstacle": ob,
                "t_start_s": float(log.t[s]),
                "t_end_s": float(log.t[e]),
                "min_clearance_m": float(np.min(per[s : e + 1, v, ob])),
            }
        )
    out = {
        "min_obstacle_clearance_m": _min(nearest),
        "min_obstacle_clearance_by_vehicle_m": _per_column(nearest, _min),
        "collisions_obstacle": len(runs),
    }
    return out, episodes


def _vehicle_metrics(
    log: RunLog, world: World, chunk: int = 256
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    p = log.positions
    T, V = p.shape[:2]
    iu, ju = np.triu_indices(V, k=1)
    dmin = np.full(T, np.inf)
    contact = np.zeros((T, iu.size), dtype=bool)
    # Chunked over time: a (T, P) float array would be large for a 100-vehicle swarm.
    for s in range(0, T, chunk):
        d = np.linalg.norm(p[s : s + chunk, iu] - p[s : s + chunk, ju], axis=2)
        contact[s : s + chunk] = d < 2.0 * world.vehicle_radius
        d = np.where(np.isnan(d), np.inf, d)
        dmin[s : s + chunk] = np.min(d, axis=1)
    runs = _first_runs(contact)
    episodes = []
    for col, s, e in runs[:MAX_LISTED_EPISODES]:
        seg = np.linalg.norm(p[s : e + 1, iu[col]] - p[s : e + 1, ju[col]], axis=1)
        episodes.append(
            {
                "kind": "vehicle",
                "vehicles": [int(iu[col]), int(ju[col])],
                "t_start_s": float(log.t[s]),
                "t_end_s": float(log.t[e]),
                "min_distance_m": float(np.nanmin(seg)),
            }
        )
    out = {"min_inter_vehicle_distance_m": _min(dmin), "collisions_vehicle": len(runs)}
    return out, episodes


def _corridor_metrics(log: RunLog, tolerance_m: float) -> dict[str, Any]:
    T, V = log.positions.shape[:2]
    active = log.active_replans()
    active = np.where(log.t >= log.formation_start_s, active, -1)
    depth = np.full((T, V), np.nan)  # NaN = not checked
    for r in np.unique(active[active >= 0]):
        rows = np.nonzero(active == r)[0]
        cells = log.replans[r].polytopes
        cdim = cells[0][0].shape[1]
        pts = log.positions[rows][:, :, :cdim].reshape(-1, cdim)
        ok = np.all(np.isfinite(pts), axis=1)
        dep = np.full(len(pts), np.nan)
        if ok.any():
            dep[ok] = corridor_depth(pts[ok], cells)
        depth[rows] = dep.reshape(len(rows), V)
    checked = np.isfinite(depth)
    outside = checked & (depth > tolerance_m)
    worst = _max(depth)
    bad = np.nonzero(np.any(outside, axis=1))[0]
    return {
        "corridor_violations": int(bad.size),
        "corridor_first_violation_s": float(log.t[bad[0]]) if bad.size else None,
        "corridor_worst_depth_m": worst if worst is not None else (0.0 if checked.any() else None),
        "corridor_violations_by_vehicle": [int(c) for c in np.count_nonzero(outside, axis=0)],
        "corridor_checked_samples": int(np.count_nonzero(np.any(checked, axis=1))),
        "corridor_tolerance_m": tolerance_m,
    }


def _tracking_metrics(log: RunLog, transient_s: float) -> dict[str, Any]:
    flying = log.t >= log.formation_start_s
    settled = log.t >= log.formation_start_s + transient_s
    e_form = np.linalg.norm(log.positions[:, 1:] - log.ref_followers, axis=2)  # (T, N)
    e_lead = np.linalg.norm(log.positions[:, 0] - log.p_r, axis=1)[:, None]  # (T, 1)
    e_est = np.linalg.norm(log.p_hat - log.p_r[:, None, :], axis=2)  # (T, N)
    e_size = np.abs(log.d_hat - log.d_r[:, None])  # (T, N)
    e_ref = np.linalg.norm(log.ref_hat - log.ref_followers, axis=2)  # (T, N)
    d_r = log.d_r[flying]
    return {
        "formation_size_min_m": _min(d_r),
        "formation_size_max_m": _max(d_r),
        "formation_size_final_m": _final(log.d_r[:, None]),
        "formation_error_rms_m": _rms(e_form[settled]),
        "formation_error_max_m": _max(e_form[settled]),
        "formation_error_final_m": _final(e_form),
        "formation_error_rms_by_follower_m": _per_column(e_form[settled], _rms),
        "formation_error_max_by_follower_m": _per_column(e_form[settled], _max),
        "leader_error_rms_m": _rms(e_lead[settled]),
        "leader_error_max_m": _max(e_lead[settled]),
        "leader_error_final_m": _final(e_lead),
        "estimator_error_max_m": _max(e_est[settled]),
        "estimator_error_final_m": _final(e_est),
        "estimator_error_initial_m": _max(e_est[flying][:1]) if flying.any() else None,
        "estimator_error_max_by_follower_m": _per_column(e_est[settled], _max),
        "estimator_error_final_by_follower_m": [
            _final(e_est[:, j : j + 1]) for j in range(e_est.shape[1])
        ],
        "size_estimator_error_max_m": _max(e_size[settled]),
        "size_estimator_error_final_m": _final(e_size),
        "reference_error_max_m": _max(e_ref[settled]),
    }


def _planner_metrics(log: RunLog) -> dict[str, Any]:
    adopted = [r for r in log.replans if r.adopted]
    ms = np.array([r.total_ms for r in log.replans], dtype=np.float64)
    d_k = np.array([r.d_k for r in adopted], dtype=np.float64)
    return {
        "replans": len(adopted),
        "replans_failed": len(log.replans) - len(adopted),
        "planner_ms_mean": _num(np.mean(ms[np.isfinite(ms)])) if np.isfinite(ms).any() else None,
        "planner_ms_max": _max(ms),
        "d_k_min_m": _min(d_k),
    }


def compute_metrics(
    log: RunLog,
    cfg: ScenarioConfig,
    *,
    corridor_tolerance_m: float = CORRIDOR_TOLERANCE_M,
    transient_s: float = TRANSIENT_S,
) -> dict[str, Any]:
    """The metrics of a run (DESIGN.md section 4 keys, plus per-vehicle breakdowns), JSON-ready."""
    if log.n_followers != cfg.n_followers:
        raise ValueError(f"the log has {log.n_followers} followers, the config {cfg.n_followers}")
    if log.dim != cfg.swarm.dim:
        raise ValueError(f"the log is {log.dim}-D, the config {cfg.swarm.dim}-D")
    if not corridor_tolerance_m >= 0:
        raise ValueError(f"corridor_tolerance_m must be >= 0, got {corridor_tolerance_m}")
    world = World.from_config(cfg)
    goal = _goal_metrics(log, cfg)
    obstacle, ob_episodes = _obstacle_metrics(log, world)
    vehicle, v_episodes = _vehicle_metrics(log, world)
    corridor = _corridor_metrics(log, corridor_tolerance_m)
    collisions = obstacle["collisions_obstacle"] + vehicle["collisions_vehicle"]
    episodes = sorted(ob_episodes + v_episodes, key=lambda e: e["t_start_s"])
    switches = int(np.count_nonzero(np.diff(log.mode[log.mode >= 0]))) if log.n_samples else 0
    msgs = log.messages
    return {
        **goal,
        "collisions": collisions,
        **obstacle,
        **vehicle,
        "collision_episodes": episodes[:MAX_LISTED_EPISODES],
        **corridor,
        **_tracking_metrics(log, transient_s),
        "deadline_misses": log.deadline_misses,
        "messages": msgs,
        "delivery_ratio": _num(msgs["delivered"] / msgs["sent"]) if msgs["sent"] else None,
        **_planner_metrics(log),
        "mode_switches": switches,
        "duration_s": float(log.t[-1] - log.t[0]),
        "samples": log.n_samples,
        "n_followers": log.n_followers,
        "transient_s": transient_s,
        "vehicle_radius_m": world.vehicle_radius,
        "success": bool(
            goal["reached_goal"] and collisions == 0 and not corridor["corridor_violations"]
        ),
    }


__all__ = ["CORRIDOR_TOLERANCE_M", "TRANSIENT_S", "compute_metrics"]
