"""Benchmark of the leader's replanning pipeline (issue 2): guidance path + eq. (12), corridor
(13)-(14) and the QP (16), as the leader runs it.

    .venv/bin/python -m bench.planner [--missions 20]

Each mission flies the scenario by receding horizon (replan every T_replan from the reference
state of the plan in force, keeping it when a replan is refused) from a start perturbed by a few
centimetres (seeded), with a fresh planner per mission so that route reuse and solver warm starts
are measured as flown, not as a best case. Scenarios: configs/paper.toml (2-D, 3 segments) and
configs/forest3d.toml (3-D, 8 segments); each planner is warmed up first (`Planner.warm_up`, as
the leader does before take-off). Reported per scenario: median and p99 of the total
replan latency, the median of each stage, refused replans, and the worst excursion of a control
point from its tightened cell (negative = inside). The roadmap build (once per scenario and
process) is reported on its own. The last line of output is one JSON object with at least
``paper_replan_median_ms``, ``paper_replan_p99_ms``, ``3d_replan_median_ms``, ``3d_replan_p99_ms``
and ``max_excursion_mm``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from companion import config
from companion.cli_common import limit_math_threads
from companion.errors import PlanningError
from companion.params import reference_derivatives
from companion.planner import Planner

ROOT = Path(__file__).resolve().parents[1]


def fly_mission(
    planner: Planner, start: np.ndarray, max_replans: int = 60
) -> tuple[list, int, list[float]]:
    """Receding-horizon replanning until the plan in force ends at the goal: the stats of every
    plan, the refused replans, and the CPU time (ms) of every successful replan."""
    cfg = planner.cfg
    state = np.zeros((3, planner.dim))
    state[0] = start
    size, t, stats, refused, plan, cpu = None, 0.0, [], 0, None, []
    for k in range(max_replans):
        try:
            c0 = time.thread_time()
            plan = planner.plan(t, state, size, k)
            cpu.append((time.thread_time() - c0) * 1e3)
            stats.append(plan.stats)
        except PlanningError:
            if plan is None:
                raise
            refused += 1
        t += cfg.planner.replan_period_s
        assert plan is not None
        p, _ = reference_derivatives(plan.params.to_vector(), planner.layout, t, 2)
        state, size = p, plan.params.size
        if plan.final and np.linalg.norm(state[0] - planner.goal) < 1e-3:
            break
    return stats, refused, cpu


def bench(name: str, path: Path, missions: int) -> dict[str, Any]:
    cfg = config.load(path)
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    template = Planner(cfg)
    _ = template.roadmap, template.cost_to_go
    build_ms = (time.perf_counter() - t0) * 1e3
    stats, refused, cpu = [], 0, []
    for _ in range(missions):
        planner = Planner(cfg)
        # share the (static) roadmap: what one leader process has after its first replan
        planner.__dict__["roadmap"] = template.roadmap
        planner.__dict__["cost_to_go"] = template.cost_to_go
        planner.warm_up()  # what the leader does before take-off (OSQP set-ups)
        start = np.asarray(cfg.swarm.start, float) + rng.uniform(-0.05, 0.05, size=cfg.swarm.dim)
        s, r, c = fly_mission(planner, start)
        stats += s
        refused += r
        cpu += c
    total = np.array([s.total_ms for s in stats])
    out = {
        f"{name}_replans": len(stats),
        f"{name}_refused": refused,
        f"{name}_replan_median_ms": float(np.median(total)),
        f"{name}_replan_p99_ms": float(np.percentile(total, 99)),
        # CPU time of the replanning thread: what the machine's other load does not inflate
        f"{name}_replan_cpu_median_ms": float(np.median(cpu)),
        f"{name}_replan_cpu_p99_ms": float(np.percentile(cpu, 99)),
        f"{name}_path_median_ms": float(np.median([s.path_ms for s in stats])),
        f"{name}_corridor_median_ms": float(np.median([s.corridor_ms for s in stats])),
        f"{name}_qp_median_ms": float(np.median([s.qp_ms for s in stats])),
        f"{name}_qp_iterations_median": float(np.median([s.iterations for s in stats])),
        f"{name}_roadmap_build_ms": build_ms,
        f"{name}_max_excursion_mm": 1e3 * max(s.max_excursion_m for s in stats),
    }
    print(
        f"{name}: {len(stats)} replans ({refused} refused), total median "
        f"{out[f'{name}_replan_median_ms']:.2f} ms, p99 {out[f'{name}_replan_p99_ms']:.2f} ms "
        f"(CPU {out[f'{name}_replan_cpu_median_ms']:.2f} / {out[f'{name}_replan_cpu_p99_ms']:.2f}) "
        f"(path {out[f'{name}_path_median_ms']:.2f}, "
        f"corridor {out[f'{name}_corridor_median_ms']:.2f}, "
        f"QP {out[f'{name}_qp_median_ms']:.2f} ms / {out[f'{name}_qp_iterations_median']:.0f} it); "
        f"roadmap build {build_ms:.0f} ms; worst excursion {out[f'{name}_max_excursion_mm']:.3f} mm"
    )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--missions", type=int, default=20, help="missions per scenario")
    args = parser.parse_args()
    limit_math_threads()  # as the CLIs do: the figures are those of a real process
    results: dict[str, Any] = {}
    results.update(bench("paper", ROOT / "configs" / "paper.toml", args.missions))
    results.update(bench("3d", ROOT / "configs" / "forest3d.toml", args.missions))
    results["max_excursion_mm"] = max(
        results["paper_max_excursion_mm"], results["3d_max_excursion_mm"]
    )
    print(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in results.items()}))


if __name__ == "__main__":
    main()
