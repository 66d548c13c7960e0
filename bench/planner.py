"""Benchmark of the leader's replanning pipeline (issue 2): guidance path + eq. (12), corridor
(13)-(14) and the QP (16), as the leader runs it.

    .venv/bin/python -m bench.planner [--missions 20] [--repeats 3]

Each mission flies the scenario by receding horizon (replan every T_replan from the reference
state of the plan in force, keeping it when a replan is refused) from a start perturbed by a few
centimetres (seeded), with a fresh planner per mission so that route reuse and solver warm starts
are measured as flown, not as a best case. Scenarios: configs/paper.toml (2-D, 3 segments) and
configs/forest3d.toml (3-D, 8 segments); each planner is warmed up first (`Planner.warm_up`, as
the leader does before take-off). Reported per scenario: median and p99 of the total
replan latency, the median of each stage, refused replans, and the worst excursion of a control
point from its tightened cell (negative = inside). The roadmap build (once per scenario and
process) is reported on its own. Alongside, the host-stall probe (`bench.hoststall`) runs: the
latencies are given as measured and again without the replans that overlapped a stall of the
host, and the CPU time of each replan is given too. Planning is deterministic, so the same
missions are flown `--repeats` times in all and each replan's fastest run gives a third figure
(``*_best_of_repeats``, with ``*_deterministic`` saying the repeats replanned identically); the
as-measured figures are those of the first run. The last line of output is one JSON object
with at least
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

from bench import hoststall
from companion import config
from companion.cli_common import limit_math_threads
from companion.errors import PlanningError
from companion.params import reference_derivatives
from companion.planner import Planner

ROOT = Path(__file__).resolve().parents[1]
STALL_MARGIN_S = 0.0005  # a replan "meets" a host stall if its span overlaps it +- this


def fly_mission(
    planner: Planner, start: np.ndarray, walls: list[tuple[float, float]], max_replans: int = 60
) -> tuple[list, int, list[float]]:
    """Receding-horizon replanning until the plan in force ends at the goal: the stats of every
    plan, the refused replans, and the CPU time (ms) of every successful replan; the wall-clock
    span of each successful replan is appended to `walls`."""
    cfg = planner.cfg
    state = np.zeros((3, planner.dim))
    state[0] = start
    size, t, stats, refused, plan, cpu = None, 0.0, [], 0, None, []
    for k in range(max_replans):
        try:
            c0, w0 = time.thread_time(), time.time()
            plan = planner.plan(t, state, size, k)
            cpu.append((time.thread_time() - c0) * 1e3)
            stats.append(plan.stats)
            walls.append((w0, time.time()))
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


def fly_missions(
    cfg: config.ScenarioConfig, template: Planner, missions: int, walls: list
) -> tuple[list, int, list[float]]:
    """The benchmark's missions (seeded starts), each with a fresh planner."""
    rng = np.random.default_rng(0)
    stats, refused, cpu = [], 0, []
    for _ in range(missions):
        planner = Planner(cfg)
        # share the (static) roadmap: what one leader process has after its first replan
        planner.__dict__["roadmap"] = template.roadmap
        planner.__dict__["cost_to_go"] = template.cost_to_go
        planner.warm_up()  # what the leader does before take-off (OSQP set-ups)
        start = np.asarray(cfg.swarm.start, float) + rng.uniform(-0.05, 0.05, size=cfg.swarm.dim)
        s, r, c = fly_mission(planner, start, walls)
        stats += s
        refused += r
        cpu += c
    return stats, refused, cpu


def bench(name: str, path: Path, missions: int, repeats: int) -> dict[str, Any]:
    cfg = config.load(path)
    t0 = time.perf_counter()
    template = Planner(cfg)
    _ = template.roadmap, template.cost_to_go
    build_ms = (time.perf_counter() - t0) * 1e3
    walls: list = []
    probe = hoststall.start()
    stats, refused, cpu = fly_missions(cfg, template, missions, walls)
    host = hoststall.stop(probe)
    # Planning is deterministic (same replans, same ADMM iterations), so the same missions flown
    # again give each replan's time once more: the fastest of the repeats is what the code
    # costs with the host's noise mostly filtered out (timeit's rule), a separate figure.
    best = np.array([s.total_ms for s in stats])
    deterministic = True
    for _ in range(repeats - 1):
        again, _, _ = fly_missions(cfg, template, missions, [])
        same = [s.iterations for s in again] == [s.iterations for s in stats]
        deterministic &= same
        if same:
            best = np.minimum(best, [s.total_ms for s in again])
    total = np.array([s.total_ms for s in stats])
    span = np.array(walls).reshape(-1, 2)
    calm = total[~hoststall.overlapping(span[:, 0], span[:, 1], host["stalls"], STALL_MARGIN_S)]
    out = {
        f"{name}_replans": len(stats),
        f"{name}_refused": refused,
        f"{name}_replan_median_ms": float(np.median(total)),
        f"{name}_replan_p99_ms": float(np.percentile(total, 99)),
        # without the replans that overlapped a host stall (`bench.hoststall`): a separate figure
        f"{name}_replan_median_ms_without_host_stalls": float(np.median(calm)),
        f"{name}_replan_p99_ms_without_host_stalls": float(np.percentile(calm, 99)),
        f"{name}_replans_during_host_stalls": int(len(total) - len(calm)),
        f"{name}_replan_median_ms_best_of_repeats": float(np.median(best)),
        f"{name}_replan_p99_ms_best_of_repeats": float(np.percentile(best, 99)),
        f"{name}_deterministic": deterministic,
        f"{name}_host_stall_s": hoststall.stalled_seconds(host),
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
        f"(without the {out[f'{name}_replans_during_host_stalls']} during host stalls: "
        f"{out[f'{name}_replan_median_ms_without_host_stalls']:.2f} / "
        f"{out[f'{name}_replan_p99_ms_without_host_stalls']:.2f} ms; best of {repeats} runs: "
        f"{out[f'{name}_replan_median_ms_best_of_repeats']:.2f} / "
        f"{out[f'{name}_replan_p99_ms_best_of_repeats']:.2f} ms) "
        f"(path {out[f'{name}_path_median_ms']:.2f}, "
        f"corridor {out[f'{name}_corridor_median_ms']:.2f}, "
        f"QP {out[f'{name}_qp_median_ms']:.2f} ms / {out[f'{name}_qp_iterations_median']:.0f} it); "
        f"roadmap build {build_ms:.0f} ms; worst excursion {out[f'{name}_max_excursion_mm']:.3f} mm"
    )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--missions", type=int, default=20, help="missions per scenario")
    parser.add_argument(
        "--repeats", type=int, default=3, help="runs of the same missions for the best-of figures"
    )
    args = parser.parse_args()
    if args.missions < 1 or args.repeats < 1:
        parser.error("--missions and --repeats must be at least 1")
    limit_math_threads()  # as the CLIs do: the figures are those of a real process
    results: dict[str, Any] = {}
    results["repeats"] = args.repeats
    results.update(bench("paper", ROOT / "configs" / "paper.toml", args.missions, args.repeats))
    results.update(bench("3d", ROOT / "configs" / "forest3d.toml", args.missions, args.repeats))
    results["max_excursion_mm"] = max(
        results["paper_max_excursion_mm"], results["3d_max_excursion_mm"]
    )
    print(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in results.items()}))


if __name__ == "__main__":
    main()
