"""`sitl up` end to end over loopback: real processes (router, SITL fleet, one companion per
vehicle), real Zenoh through the lossy router, real MAVLink over UDP.

Stated bounds (DESIGN.md section 4 metrics, "after transient" = 5 s into formation flight):

- the leader reaches the goal, zero collisions, zero corridor violations on `configs/short.toml`;
  on `configs/paper.toml` no more corridor violations than the batch run of the same seed (zero
  with the current planner; the check stays relative so that it judges the transport, the
  vehicles and the companions, not the planner);
- every follower's formation error after the transient <= FORMATION_MAX_M, the final estimator
  error <= ESTIMATOR_FINAL_M (the estimators converge);
- against `sitl batch` of the same scenario and seed, over the same window of formation flight
  (the batch run is truncated to the `sitl up` run's length): time to goal within 1.5 s; RMS
  formation and leader tracking errors within 0.1 m; max estimator error within 0.1 m; min size
  within 0.05 m; min obstacle clearance within 0.06 m. The differences come from the quadrotor
  dynamics and the PX4-like velocity loop (batch: single integrators) and the real network's
  timing (batch: delays on the tick grid).

Faults: a companion killed with SIGKILL mid-flight -> its SITL vehicle holds, then lands, while
the others finish; the router killed -> the followers hold within T_stale, then land; a bad
config -> one line, exit 2.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from companion.config import ScenarioConfig, load, with_overrides
from companion.sched import current_slice_s
from sitl.batch import simulate
from sitl.launch import write_scenario
from sitl.metrics import compute_metrics
from sitl.ports import loopback_overrides
from sitl.runlog import RunLog, read_run
from sitl.serve import read_truth

pytestmark = [pytest.mark.integration, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[2]
SHORT = ROOT / "configs" / "short.toml"
PAPER = ROOT / "configs" / "paper.toml"
FORMATION_MAX_M = 0.7
ESTIMATOR_FINAL_M = 0.05
SLICES = current_slice_s() is not None  # this kernel honours custom time slices (6.12+)
TOLERANCES = {  # |up - batch| over the same window
    "time_to_goal_s": 1.5,
    "formation_error_rms_m": 0.1,
    "leader_error_rms_m": 0.1,
    "estimator_error_max_m": 0.1,
    "formation_size_min_m": 0.05,
    "min_obstacle_clearance_m": 0.06,
}


def up_config(tmp: Path, src: Path, **sections: dict[str, Any]) -> tuple[Path, ScenarioConfig]:
    """An override file of `src` on free ports (so parallel test runs never collide)."""
    cfg = load(src)
    n = cfg.n_followers + 1
    over = loopback_overrides(n)
    for name, values in sections.items():
        over[name] = {**over.get(name, {}), **values}
    cfg = with_overrides(cfg, **over)
    return write_scenario(cfg, tmp / f"{src.stem}.toml"), cfg


def _argv(cfg_path: Path, out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "sitl.cli", "up", str(cfg_path), "--out", str(out), *extra]


def sitl_up(
    cfg_path: Path, out: Path, *extra: str, timeout: float = 300.0
) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        _argv(cfg_path, out, *extra), capture_output=True, text=True, timeout=timeout, cwd=ROOT
    )


def world_fell_behind(run: Path) -> bool:
    """Whether the SITL lost real time in this run (its ``overruns``: `sitl.serve` re-anchors
    after a lag, so the vehicles froze while the wall-clock references moved on): the host, not
    the swarm."""
    stats = run / "sitl" / "sitl_stats.json"
    return stats.exists() and json.loads(stats.read_text(encoding="utf-8"))["overruns"] > 0


def sitl_up_in_real_time(
    cfg_path: Path, out: Path, *extra: str
) -> tuple[subprocess.CompletedProcess[str], Path]:
    """`sitl up`, run once more (into a new folder) if the simulated world could not keep real
    time: its metrics then judge the host's stalls, not the swarm. The second run counts."""
    res = sitl_up(cfg_path, out, *extra)
    if res.returncode != 2 and world_fell_behind(out):
        print(f"{out}: the SITL fell behind real time (host stall); running once more")
        out = out.with_name(out.name + "-again")
        res = sitl_up(cfg_path, out, *extra)
    return res, out


def _metrics(run: Path) -> dict[str, Any]:
    return json.loads((run / "metrics.json").read_text())


def _truncated(log: RunLog, t_end: float) -> RunLog:
    k = log.t <= t_end + 1e-9
    return RunLog(
        log.name, log.dim, log.t[k], log.positions[k], log.velocities[k], log.p_r[k], log.d_r[k],
        log.p_hat[k], log.d_hat[k], log.ref_followers[k], log.ref_hat[k], log.mode[k],
        log.formation_start_s, [r for r in log.replans if r.t <= t_end], log.events, log.messages,
        log.deadline_misses,
    )  # fmt: skip


def _compare_with_batch(cfg: ScenarioConfig, run: Path) -> dict[str, tuple[Any, Any]]:
    up = read_run(run)
    batch = simulate(cfg, np.random.default_rng(cfg.swarm.seed))
    a = compute_metrics(up, cfg)
    b = compute_metrics(_truncated(batch, float(up.t[-1])), cfg)
    pairs = {k: (a[k], b[k]) for k in TOLERANCES}
    for key, tol in TOLERANCES.items():
        x, y = pairs[key]
        assert x is not None and y is not None, key
        assert abs(x - y) <= tol, f"{key}: sitl up {x:.3f}, batch {y:.3f} (tolerance {tol})"
    return pairs


def _check_bounds(m: dict[str, Any]) -> None:
    assert m["reached_goal"], m["goal_distance_min_m"]
    assert m["collisions"] == 0, m["collision_episodes"]
    assert max(m["formation_error_max_by_follower_m"]) <= FORMATION_MAX_M
    assert m["estimator_error_final_m"] <= ESTIMATOR_FINAL_M


def test_bad_config_is_one_line_and_exit_2(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(SHORT.read_text().replace("circle = [3.5, 1.6, 0.6]", "circle = [3.5, 1.6, -1]"))
    for path in (bad, tmp_path / "missing.toml"):
        res = sitl_up(path, tmp_path / "run", timeout=60)
        assert res.returncode == 2, res.stderr
        lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith("error:"), res.stderr
    cfg_path, _ = up_config(tmp_path, SHORT)
    res = sitl_up(cfg_path, tmp_path / "run", "--mavsdk-vehicles", "9", timeout=60)
    assert res.returncode == 2 and "--mavsdk-vehicles" in res.stderr
    res = sitl_up(cfg_path, tmp_path / "run", "--slice-ms", "0.01", timeout=60)
    assert res.returncode == 2 and "--slice-ms: expected 0 (the kernel's default)" in res.stderr


def test_short_scenario_end_to_end_agrees_with_batch(tmp_path: Path) -> None:
    cfg_path, cfg = up_config(tmp_path, SHORT)
    res, run = sitl_up_in_real_time(cfg_path, tmp_path / "run", "--no-plots")
    assert res.returncode == 0, res.stderr[-3000:]
    m = _metrics(run)
    _check_bounds(m)
    assert m["corridor_violations"] == 0
    assert m["success"]
    # The run folder: per-process logs, per-vehicle series, tlogs, router statistics, report.
    for name in ("logs/router.log", "logs/sitl.log", "router/router_stats.json", "report.md",
                 "timeseries.npz", "replans.json", "events.jsonl", "messages.json"):  # fmt: skip
        assert (run / name).exists(), name
    for i in range(cfg.n_followers + 1):
        assert (run / "logs" / f"companion-{i}.log").exists()
        assert (run / "vehicles" / f"vehicle-{i}.f64").stat().st_size > 0
        assert (run / "sitl" / f"vehicle{i}.tlog").stat().st_size > 0
        summary = json.loads((run / "vehicles" / f"vehicle-{i}.json").read_text())
        assert summary["exit_code"] == 0
        # `sitl up` keeps the companions at normal priority, below the world (`sitl.launch`).
        assert summary["scheduling"] == "normal"
        assert summary["time_slice"] == "default slice"
    assert m["messages"]["sent"] > 0 and m["messages"]["delivered"] > 0
    assert "goal reached" in res.stderr
    _compare_with_batch(cfg, run)


def test_paper_scenario_end_to_end(tmp_path: Path) -> None:
    cfg_path, cfg = up_config(tmp_path, PAPER)
    res, run = sitl_up_in_real_time(cfg_path, tmp_path / "run")
    m = _metrics(run)
    _check_bounds(m)
    batch = compute_metrics(simulate(cfg, np.random.default_rng(cfg.swarm.seed)), cfg)
    assert m["corridor_violations"] <= batch["corridor_violations"]
    assert m["corridor_worst_depth_m"] <= max(0.02, batch["corridor_worst_depth_m"] + 0.01)
    assert res.returncode == (0 if m["success"] else 1)
    assert m["formation_size_min_m"] < cfg.formation.d_nom_m - 0.1  # the formation shrank ...
    assert m["formation_size_max_m"] > cfg.formation.d_nom_m - 0.02  # ... and recovered
    for fig in ("fig2_trajectories.png", "fig3_reference_tracking.png", "fig4_formation_size.png",
                "fig5_estimator_errors.png", "fig6_topology.png", "fig7_snapshots.png",
                "flight.gif"):  # fmt: skip
        assert (run / fig).stat().st_size > 1000, fig
    _compare_with_batch(cfg, run)


def test_mavsdk_backend_for_one_vehicle(tmp_path: Path) -> None:
    """Also flies every companion in 0.2 ms time slices (`sitl up --slice-ms`)."""
    cfg_path, cfg = up_config(tmp_path, SHORT)
    run = tmp_path / "run"
    res = sitl_up(cfg_path, run, "--no-plots", "--mavsdk-vehicles", "2", "--slice-ms", "0.2")
    assert res.returncode == 0, res.stderr[-3000:]
    _check_bounds(_metrics(run))
    for i in range(cfg.n_followers + 1):
        slicing = json.loads((run / "vehicles" / f"vehicle-{i}.json").read_text())["time_slice"]
        assert slicing == "slice 0.2 ms" if SLICES else slicing.startswith("default slice ("), i
    log2 = (run / "logs" / "companion-2.log").read_text()
    assert "link_mavsdk" in log2 and "link_pymavlink" not in log2
    assert not (run / "vehicles" / "vehicle-2.tlog").exists()  # MAVSDK writes no tlog
    assert (run / "vehicles" / "vehicle-1.tlog").exists()


def _start_up(cfg_path: Path, run: Path) -> subprocess.Popen[bytes]:
    """`sitl up` in the background, its output in <run>.out (read it when a test fails)."""
    with run.with_suffix(".out").open("wb") as out:
        return subprocess.Popen(
            _argv(cfg_path, run, "--no-plots"), stdout=out, stderr=subprocess.STDOUT, cwd=ROOT
        )


def _wait_flying(run: Path, proc: subprocess.Popen[bytes], timeout: float = 120.0) -> float:
    """The swarm start time, once the leader flies."""
    deadline = time.monotonic() + timeout
    events = run / "vehicles" / "vehicle-0.events.jsonl"
    while time.monotonic() < deadline:
        assert proc.poll() is None, run.with_suffix(".out").read_text(errors="replace")
        if events.exists():
            ev = [json.loads(ln) for ln in events.read_text().splitlines() if ln.strip()]
            start = [e for e in ev if e["kind"] == "start_time"]
            if start and any(e["kind"] == "flying" for e in ev):
                return float(start[0]["detail"])
        time.sleep(0.1)
    raise AssertionError("the swarm never started flying")


def _kill(run: Path, name: str) -> float:
    pid = json.loads((run / "pids.json").read_text())[name]
    os.kill(pid, signal.SIGKILL)
    return time.time()


def _events(run: Path, vehicle: int) -> list[dict[str, Any]]:
    path = run / "vehicles" / f"vehicle-{vehicle}.events.jsonl"
    return [json.loads(ln) for ln in path.read_text().splitlines() if ln.strip()]


def test_killed_follower_vehicle_holds_then_lands_while_the_others_finish(tmp_path: Path) -> None:
    cfg_path, cfg = up_config(tmp_path, SHORT, sitl={"failsafe_hold_s": 2.0})
    run = tmp_path / "run"
    proc = _start_up(cfg_path, run)
    try:
        start = _wait_flying(run, proc)
        time.sleep(max(0.0, start + 3.0 - time.time()))
        _kill(run, "companion-2")
        proc.wait(timeout=240)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            proc.wait(timeout=120)
    codes = json.loads((run / "processes.json").read_text())
    assert codes["companion-2"] == -signal.SIGKILL
    for i in (0, 1, 3, 4):
        assert codes[f"companion-{i}"] == 0, codes
    m = _metrics(run)
    assert m["reached_goal"] and m["collisions"] == 0
    # The SITL's offboard-loss failsafe: hold (AUTO.LOITER), then land, then disarm on the ground.
    sitl_events = [
        json.loads(ln) for ln in (run / "sitl" / "events.jsonl").read_text().splitlines()
    ]
    mine = [e for e in sitl_events if e["vehicle"] == 2]
    kinds = [e["kind"] for e in mine]
    assert "failsafe_hold" in kinds and "failsafe_action" in kinds, kinds
    assert kinds.index("failsafe_hold") < kinds.index("failsafe_action")
    truth = read_truth(run / "sitl", 2)
    assert truth["z"][-1] > -0.1  # on the ground (NED z = 0)
    assert truth["armed"][-1] == 0


def test_killed_router_swarm_holds_then_lands(tmp_path: Path) -> None:
    cfg_path, cfg = up_config(tmp_path, SHORT)
    run = tmp_path / "run"
    proc = _start_up(cfg_path, run)
    try:
        start = _wait_flying(run, proc)
        time.sleep(max(0.0, start + 2.5 - time.time()))
        t_kill = _kill(run, "router")
        proc.wait(timeout=240)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            proc.wait(timeout=120)
    fs = cfg.followers
    for i in range(1, cfg.n_followers + 1):
        ev = _events(run, i)
        hold = next(e for e in ev if e["kind"] == "failsafe_hold")
        land = next(e for e in ev if e["kind"] == "landing")
        assert 0.0 < hold["t"] - t_kill <= fs.stale_s + 0.5, hold["t"] - t_kill
        assert abs((land["t"] - hold["t"]) - fs.hold_max_s) <= 0.2
        assert any(e["kind"] == "landed" for e in ev)
    # The leader hears no follower any more: it holds too (rather than fly into the followers
    # holding ahead of it), then lands.
    ev0 = _events(run, 0)
    hold0 = next(e for e in ev0 if e["kind"] == "failsafe_hold")
    assert 0.0 < hold0["t"] - t_kill <= fs.stale_s + 0.6
    assert any(e["kind"] == "landed" for e in ev0)
    codes = json.loads((run / "processes.json").read_text())
    assert codes["router"] == -signal.SIGKILL
    assert all(codes[f"companion-{i}"] == 1 for i in range(cfg.n_followers + 1)), codes
    assert _metrics(run)["collisions"] == 0
