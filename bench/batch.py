"""Benchmark of the batch simulator and the consensus estimator (issue 3).

    .venv/bin/python -m bench.batch [--repeat 3]

- paper scenario (configs/paper.toml, 70 s simulated), figures excluded: wall time and real-time
  factor, both estimation modes; "warm" reuses a Planner whose roadmap is already built (what a
  sweep does), "cold" includes building it;
- scale: 1 leader + 100 followers on a random switching schedule that satisfies Assumption 1;
- one estimator step (eq. 17, exact tanh flow) for 100 followers with the full s layout of the
  paper (n_s = 45), and the kappa assembly (eq. 18) for the same.

Timings are the best of ``--repeat`` runs (the machine is shared). The last line of output is one
JSON object with at least ``paper_rtf``, ``swarm100_rtf`` and ``estimator_step_100_us``.
"""

from __future__ import annotations

import argparse
import json
import math
import time
import timeit
from pathlib import Path
from typing import Any

import numpy as np

from companion import config
from companion.cli_common import limit_math_threads
from companion.estimator import EstimatorGains, consensus_target_from_history, step
from companion.planner import Planner
from companion.topology import check_assumption1
from sitl.batch import _schedule, delay_steps, scaled_config, simulate

ROOT = Path(__file__).resolve().parents[1]


def _best_wall(cfg: config.ScenarioConfig, planner: Planner | None, repeat: int) -> float:
    best = math.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        simulate(cfg, np.random.default_rng(cfg.swarm.seed), planner=planner)
        best = min(best, time.perf_counter() - t0)
    return best


def _warm_planner(cfg: config.ScenarioConfig) -> Planner:
    planner = Planner(cfg)
    _ = planner.roadmap, planner.cost_to_go  # built once, cached on the instance
    return planner


def bench_paper(repeat: int) -> dict[str, Any]:
    cfg = config.load(ROOT / "configs" / "paper.toml")
    out: dict[str, Any] = {}
    for mode in ("point", "params"):
        c = config.with_overrides(cfg, estimator={"mode": mode})
        warm = _best_wall(c, _warm_planner(c), repeat)
        t0 = time.perf_counter()
        simulate(c, np.random.default_rng(c.swarm.seed))
        cold = time.perf_counter() - t0
        key = "paper" if mode == "point" else "paper_params"
        out[f"{key}_wall_s"] = warm
        out[f"{key}_rtf"] = c.swarm.t_end_s / warm
        out[f"{key}_cold_wall_s"] = cold
        out[f"{key}_cold_rtf"] = c.swarm.t_end_s / cold
        print(
            f"paper, {mode:6s}: {warm:.3f} s warm ({c.swarm.t_end_s / warm:.0f}x real time), "
            f"{cold:.3f} s cold ({c.swarm.t_end_s / cold:.0f}x)"
        )
    return out


def bench_swarm(repeat: int, n: int = 100) -> dict[str, Any]:
    base = config.load(ROOT / "configs" / "paper.toml")
    cfg = scaled_config(base, n)
    report = check_assumption1(_schedule(cfg))
    assert report.satisfied, report
    out: dict[str, Any] = {"swarm100_assumption1_lambda_s": report.lambda_s}
    planner = _warm_planner(cfg)
    for mode in ("point", "params"):
        c = config.with_overrides(cfg, estimator={"mode": mode})
        wall = _best_wall(c, planner, max(1, repeat - 1))
        key = "swarm100" if mode == "point" else "swarm100_params"
        out[f"{key}_wall_s"] = wall
        out[f"{key}_rtf"] = c.swarm.t_end_s / wall
        print(
            f"1 + {n} followers, {mode:6s}: {wall:.3f} s ({c.swarm.t_end_s / wall:.1f}x real time)"
        )
    return out


def bench_estimator() -> dict[str, Any]:
    cfg = config.load(ROOT / "configs" / "paper.toml")
    layout = Planner(cfg).layout
    n, ns = 100, layout.size
    rng = np.random.default_rng(0)
    s = rng.normal(size=ns) * 3.0
    est = s + rng.normal(size=(n, ns)) * 0.05  # near agreement, as in flight
    kappa = s + rng.normal(size=(n, ns)) * 0.05
    gains = EstimatorGains.from_config(cfg.estimator)
    depth = delay_steps(cfg.network.delay_max_s, cfg.swarm.dt_s) + 1
    history = s + rng.normal(size=(depth, n + 1, ns)) * 0.05
    # A sparse random graph: each follower hears ~3 others, ages 0..D.
    ages = np.where(rng.random((n, n + 1)) < 0.03, rng.integers(0, depth, size=(n, n + 1)), -1)

    def best_us(fn: Any, number: int = 200) -> float:
        return min(timeit.repeat(fn, number=number, repeat=15)) / number * 1e6

    step_us = best_us(lambda: step(est, kappa, cfg.swarm.dt_s, gains))
    linear_us = best_us(lambda: step(est, kappa, cfg.swarm.dt_s, EstimatorGains("linear", 3.0)))
    kappa_us = best_us(lambda: consensus_target_from_history(est, ages, history))
    print(
        f"estimator step, 100 followers x n_s = {ns}: {step_us:.1f} us (tanh), "
        f"{linear_us:.1f} us (linear); kappa assembly {kappa_us:.1f} us"
    )
    return {
        "estimator_step_100_us": step_us,
        "estimator_step_100_linear_us": linear_us,
        "estimator_kappa_100_us": kappa_us,
        "estimator_n_s": ns,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3, help="runs per timing (best is kept)")
    args = parser.parse_args()
    limit_math_threads()  # as the CLIs do: the figures are those of a real process
    results: dict[str, Any] = {}
    results.update(bench_paper(args.repeat))
    results.update(bench_swarm(args.repeat))
    results.update(bench_estimator())
    print(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in results.items()}))


if __name__ == "__main__":
    main()
