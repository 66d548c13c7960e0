"""Unit tests of sitl.runlog: recording, run-folder round trips and clear errors.

`small_config` and `synthetic_log` build a tiny scenario and a run with known geometry; the metrics
and plot tests import them from here (`from test_runlog import ...`).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from companion.config import ScenarioConfig, parse, to_table
from sitl.runlog import (
    ARRAY_FIELDS,
    FILES,
    REPLAN_OK,
    Event,
    ReplanRecord,
    RunFolderError,
    RunLog,
    RunRecorder,
    new_run_dir,
    read_run,
    read_run_config,
    write_run,
)

ALTITUDE = 2.0
Offsets = Callable[[float], np.ndarray]  # t -> (N, 2) extra follower displacement, m


CIRCLE = [{"circle": [5.0, 2.0, 0.5]}]


def small_config(obstacles: list[dict[str, Any]] | None = None, **swarm: Any) -> ScenarioConfig:
    """Two followers at c = (0, +1) and (0, -1) (90 and 270 deg), one circle at (5, 2) r 0.5
    (unless `obstacles` says otherwise), start (0, 0) -> goal (10, 0), dt 0.1 s, two topology
    modes switching every second."""
    table = {
        "swarm": {
            "name": "unit",
            "start": [0.0, 0.0],
            "goal": [10.0, 0.0],
            "altitude_m": ALTITUDE,
            "dt_s": 0.1,
            "t_end_s": 12.0,
            "goal_tolerance_m": 0.05,
            "vehicle_radius_m": 0.1,
            **swarm,
        },
        "obstacles": CIRCLE if obstacles is None else obstacles,
        "formation": {"angles_deg": [90.0, 270.0], "d_nom_m": 1.0, "d_min_m": 0.45},
        "network": {
            "switch_period_s": 1.0,
            "modes": [
                {"edges": [[1, 2]], "leader_access": [1]},
                {"edges": [[2, 1]], "leader_access": [2]},
            ],
        },
    }
    return parse(table)


def box(x0: float, x1: float, y0: float, y1: float) -> tuple[np.ndarray, np.ndarray]:
    """The axis-aligned cell [x0, x1] x [y0, y1] as (A, b)."""
    A = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    return A, np.array([x1, -x0, y1, -y0])


def synthetic_log(
    cfg: ScenarioConfig,
    *,
    duration_s: float = 12.0,
    speed: float = 1.0,
    offsets: Offsets | None = None,
    estimator_error: Callable[[float], float] | None = None,
    replans: Sequence[ReplanRecord] | None = None,
    size: Callable[[float], float] | None = None,
) -> RunLog:
    """Leader flies y = 0 from the start at `speed` until x = 10 (p_0 = p_r exactly); followers
    sit at p_r + c_i d_r + offsets(t); every p_hat is off by estimator_error(t) along +x.
    Default corridor: one box [-1, 11] x [-1.5, 1.5] adopted at t = 0."""
    dt = cfg.swarm.dt_s
    n = cfg.n_followers
    c = np.array([[0.0, 1.0], [0.0, -1.0]])[:n]
    rec = RunRecorder(cfg.swarm.name, 2, n, directions=c, altitude_m=ALTITUDE, capacity=16)
    for k in range(int(round(duration_s / dt)) + 1):
        t = k * dt
        x = min(speed * t, 10.0)
        p_r = np.array([x, 0.0])
        d = size(t) if size is not None else cfg.formation.d_nom_m
        slots = p_r + c * d
        followers = slots + (offsets(t) if offsets is not None else 0.0)
        err = estimator_error(t) if estimator_error is not None else 0.0
        p_hat = p_r + np.array([err, 0.0])
        vel = np.zeros((n + 1, 2))
        vel[:, 0] = speed if x < 10.0 else 0.0
        mode = int(t // cfg.network.switch_period_s) % len(cfg.network.modes)
        rec.append(
            t,
            np.vstack([p_r, followers]),
            vel,
            p_r,
            d,
            np.tile(p_hat, (n, 1)),
            np.full(n, d),
            p_hat + c * d,
            mode,
        )
    if replans is None:
        replans = [
            ReplanRecord(0.0, 0, 1.0, (box(-1, 11, -1.5, 1.5),), np.array([[0, 0], [10, 0]]))
        ]
    for r in replans:
        rec.add_replan(r)
    rec.add_event(0.0, -1, "start", "synthetic")
    rec.set_messages({"sent": 10, "delivered": 8, "dropped": 2, "rejected": {"stale": 1}})
    rec.deadline_misses = 3
    rec.formation_start_s = 0.0
    return rec.build()


def assert_logs_equal(a: RunLog, b: RunLog) -> None:
    for key in ARRAY_FIELDS:
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key), err_msg=key)
    assert (a.name, a.dim, a.formation_start_s, a.deadline_misses) == (
        b.name,
        b.dim,
        b.formation_start_s,
        b.deadline_misses,
    )
    assert a.messages == b.messages
    assert a.events == b.events
    assert len(a.replans) == len(b.replans)
    for ra, rb in zip(a.replans, b.replans, strict=True):
        assert (ra.t, ra.replan, ra.status) == (rb.t, rb.replan, rb.status)
        np.testing.assert_array_equal(ra.path, rb.path)
        assert np.isnan(ra.d_k) and np.isnan(rb.d_k) or ra.d_k == rb.d_k
        for (A1, b1), (A2, b2) in zip(ra.polytopes, rb.polytopes, strict=True):
            np.testing.assert_array_equal(A1, A2)
            np.testing.assert_array_equal(b1, b2)


# --- recorder ----------------------------------------------------------------------------------


def test_recorder_lifts_planar_values_and_computes_ideal_references() -> None:
    cfg = small_config()
    log = synthetic_log(cfg, duration_s=1.0)
    assert log.n_samples == 11 and log.n_followers == 2
    np.testing.assert_allclose(log.positions[:, :, 2], -ALTITUDE)
    np.testing.assert_allclose(log.p_r[:, 2], -ALTITUDE)
    np.testing.assert_allclose(log.velocities[:, :, 2], 0.0)  # planar flight: no climb rate
    # p_r,i = p_r + c_i d_r with c = (0, +-1), d_r = 1 (eq. 40)
    np.testing.assert_allclose(log.ref_followers[:, 0, :2], log.p_r[:, :2] + [0.0, 1.0])
    np.testing.assert_allclose(log.ref_followers[:, 1, :2], log.p_r[:, :2] + [0.0, -1.0])
    np.testing.assert_array_equal(log.mode, [0] * 10 + [1])


def test_recorder_grows_past_its_capacity_and_keeps_every_sample() -> None:
    rec = RunRecorder("g", 3, 1, capacity=16)
    for k in range(100):
        p = np.full((2, 3), float(k))
        rec.append(0.1 * k, p, p, p[0], 1.0, p[:1], [1.0], p[:1], k % 3, ref_followers=p[:1])
    log = rec.build()
    assert len(rec) == 100 and log.n_samples == 100
    np.testing.assert_array_equal(log.positions[:, 0, 0], np.arange(100.0))
    np.testing.assert_array_equal(log.mode, np.arange(100) % 3)


def test_recorder_costs_microseconds_per_tick() -> None:
    # The batch simulator records 1400+ ticks per run and must stay >= 100x real time (0.7 s for
    # the paper run): recording is budgeted at well under 100 us a tick even on a busy machine.
    n = 4
    rec = RunRecorder("perf", 2, n, directions=np.ones((n, 2)), altitude_m=2.0, capacity=2000)
    pos, fol, d = np.zeros((n + 1, 2)), np.zeros((n, 2)), np.ones(n)
    t0 = time.perf_counter()
    for k in range(1400):
        rec.append(0.05 * k, pos, pos, pos[0], 1.0, fol, d, fol, 0)
    per_tick = (time.perf_counter() - t0) / 1400
    assert per_tick < 100e-6, f"{per_tick * 1e6:.1f} us per tick"


def test_recorder_rejects_bad_input() -> None:
    rec = RunRecorder("bad", 2, 1, directions=[[1.0, 0.0]])
    p = np.zeros((2, 3))
    rec.append(0.0, p, p, p[0], 1.0, p[:1], [1.0], p[:1], 0)
    with pytest.raises(ValueError, match="t must increase"):
        rec.append(0.0, p, p, p[0], 1.0, p[:1], [1.0], p[:1], 0)
    with pytest.raises(ValueError, match="altitude_m"):
        rec.append(1.0, p[:, :2], p, p[0], 1.0, p[:1], [1.0], p[:1], 0)
    with pytest.raises(ValueError):
        rec.append(2.0, np.zeros((3, 3)), p, p[0], 1.0, p[:1], [1.0], p[:1], 0)
    with pytest.raises(ValueError, match="ref_followers"):
        RunRecorder("x", 2, 1).append(0.0, p, p, p[0], 1.0, p[:1], [1.0], p[:1], 0)
    with pytest.raises(ValueError, match="no samples"):
        RunRecorder("x", 2, 1).build()
    with pytest.raises(ValueError, match="directions"):
        RunRecorder("x", 2, 2, directions=[[1.0, 0.0]])


def test_recorder_for_config_uses_the_scenario() -> None:
    cfg = small_config()
    rec = RunRecorder.for_config(cfg)
    p = np.zeros((3, 2))
    rec.append(0.0, p, p, [1.0, 2.0], 0.5, p[:2], [0.5, 0.5], p[:2], 0)
    log = rec.build()
    assert log.name == "unit" and log.dim == 2
    np.testing.assert_allclose(log.ref_followers[0], [[1.0, 2.5, -2.0], [1.0, 1.5, -2.0]])


def test_runlog_validates_shapes_and_time() -> None:
    log = synthetic_log(small_config(), duration_s=0.5)
    fields = {k: getattr(log, k) for k in ARRAY_FIELDS}
    RunLog("ok", 2, **fields)
    with pytest.raises(ValueError, match="p_hat"):
        RunLog("x", 2, **{**fields, "p_hat": fields["p_hat"][:, :1]})
    with pytest.raises(ValueError, match="increasing"):
        RunLog("x", 2, **{**fields, "t": fields["t"][::-1]})
    with pytest.raises(ValueError, match="dim"):
        RunLog("x", 4, **fields)


def test_active_replans_skip_failed_attempts() -> None:
    cell = (box(0, 1, 0, 1),)
    replans = [
        ReplanRecord(0.0, 0, 1.0, cell, np.zeros((2, 2))),
        ReplanRecord.failed(0.45, 1, "OSQP status primal infeasible"),
        ReplanRecord(0.75, 2, 0.8, cell, np.zeros((2, 2))),
    ]
    log = synthetic_log(small_config(), duration_s=1.0, replans=replans)
    assert not log.replans[1].adopted and log.replans[1].status.startswith("failed")
    np.testing.assert_array_equal(log.active_replans(), [0] * 8 + [2] * 3)


def test_replan_record_from_plan_and_validation() -> None:
    class _P:
        A = np.array([[1.0, 0.0]])
        b = np.array([2.0])

    class _Plan:
        params = type("S", (), {"replan": 4})()
        corridor = type("C", (), {"polytopes": (_P(),)})()
        path = np.array([[0.0, 0.0], [1.0, 0.0]])
        d_k = 0.7
        stats = type("T", (), {"total_ms": 12.5})()

    r = ReplanRecord.from_plan(3.0, _Plan())
    assert (r.t, r.replan, r.d_k, r.total_ms, r.status) == (3.0, 4, 0.7, 12.5, REPLAN_OK)
    np.testing.assert_array_equal(r.polytopes[0][1], [2.0])
    assert not r.path.flags.writeable
    with pytest.raises(ValueError, match="polytopes"):
        ReplanRecord(0.0, 0, 1.0, (), np.zeros((2, 2)))
    with pytest.raises(ValueError, match="status"):
        ReplanRecord(0.0, 0, 1.0, (box(0, 1, 0, 1),), np.zeros((2, 2)), status="")


# --- run folders -------------------------------------------------------------------------------


def test_write_and_read_run_round_trip(tmp_path: Path) -> None:
    cfg = small_config()
    replans = [
        ReplanRecord(
            0.0, 0, 1.0, (box(-1, 11, -1.5, 1.5), box(4, 6, -1, 1)), np.zeros((3, 2)), total_ms=4.5
        ),
        ReplanRecord.failed(2.0, 1, "no path"),
    ]
    log = synthetic_log(cfg, duration_s=3.0, replans=replans)
    src = tmp_path / "scenario.toml"
    src.write_text("# the source\n")
    metrics = write_run(tmp_path / "run", log, cfg, src)
    run = tmp_path / "run"
    for name in FILES.values():
        assert (run / name).is_file(), name
    assert (run / "config.toml").read_text() == "# the source\n"
    assert json.loads((run / "metrics.json").read_text()) == metrics
    assert json.loads((run / "messages.json").read_text())["rejected"] == {"stale": 1}
    assert json.loads((run / "events.jsonl").read_text().splitlines()[0])["kind"] == "start"
    back = read_run(run)
    assert_logs_equal(log, back)
    assert back.events == [Event(0.0, -1, "start", "synthetic")]
    assert to_table(read_run_config(run)) == to_table(cfg)


def test_new_run_dir_names_and_out(tmp_path: Path) -> None:
    cfg = small_config()
    a = new_run_dir(cfg, root=tmp_path / "runs")
    b = new_run_dir(cfg, root=tmp_path / "runs")
    assert a.is_dir() and b.is_dir() and a != b
    assert a.name.endswith("-unit") and len(a.name.split("-")[0]) == 8
    out = new_run_dir(cfg, tmp_path / "given" / "deep")
    assert out == tmp_path / "given" / "deep" and out.is_dir()
    (tmp_path / "file").write_text("x")
    with pytest.raises(RunFolderError, match="existing file"):
        new_run_dir(cfg, tmp_path / "file")


def test_read_run_errors_name_the_problem(tmp_path: Path) -> None:
    with pytest.raises(RunFolderError, match="not a folder"):
        read_run(tmp_path / "nope")
    with pytest.raises(RunFolderError, match="timeseries.npz: missing"):
        read_run(tmp_path)
    cfg = small_config()
    write_run(tmp_path / "run", synthetic_log(cfg, duration_s=0.5), cfg)
    (tmp_path / "run" / "replans.json").write_text("{not json")
    with pytest.raises(RunFolderError, match="replans.json: unreadable"):
        read_run(tmp_path / "run")
    (tmp_path / "run" / "timeseries.npz").write_bytes(b"garbage")
    with pytest.raises(RunFolderError, match="timeseries.npz: unreadable"):
        read_run(tmp_path / "run")
