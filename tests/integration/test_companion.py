"""Companion processes over loopback: the CLI's errors, a silent vehicle, and the whole swarm of
`companion.node.Companion`s flying the built-in SITL (real MAVLink over UDP, `sitl serve` in a
subprocess) while s(t) and the estimates travel over the in-memory `LoopbackTransport` with the
topology of eq. (41)-(42) and delays <= d_bar — the leader and follower loops, the lifecycle, the
failsafes (network cut -> hold -> land, stop request -> land) without Zenoh in the way.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from companion import node as node_module
from companion.clock import WallClock
from companion.config import ScenarioConfig, load, with_overrides
from companion.errors import LinkError
from companion.lifecycle import Phase
from companion.link_pymavlink import PymavlinkLink
from companion.node import Companion, TransportNet, series_path
from companion.params import Layout
from companion.reference import signal_size
from companion.sched import realtime_permitted
from companion.topology import Schedule
from companion.transport import LoopbackNetwork
from companion.wire import Rules
from sitl.launch import read_series, write_scenario
from sitl.ports import free_port, loopback_overrides

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
SHORT = ROOT / "configs" / "short.toml"
COLUMNS = node_module.SERIES_COLUMNS
PHASE = {p.code: p for p in Phase}


def loopback_config(src: Path, **sections: dict[str, object]) -> ScenarioConfig:
    """`src` with ports nobody else uses (parallel test runs do not collide)."""
    cfg = load(src)
    n = cfg.n_followers + 1
    over = loopback_overrides(n)
    for name, values in sections.items():
        over[name] = {**over.get(name, {}), **values}
    return with_overrides(cfg, **over)


def run_cli(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "companion.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
    )


# --- command line ------------------------------------------------------------------------------


def test_bad_config_url_vehicle_or_endpoint_is_one_line_and_exit_2(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(SHORT.read_text().replace("[leader]", "[leader]\nwarp = 9"))
    cases = [
        (["run", str(tmp_path / "missing.toml"), "--vehicle", "1"], "cannot read"),
        (["run", str(bad), "--vehicle", "1"], "leader.warp: unknown key"),
        (["run", str(SHORT), "--vehicle", "7"], "--vehicle"),
        (["run", str(SHORT), "--vehicle", "1", "--mavlink", "udp:/nowhere"], "bad MAVLink URL"),
        (["run", str(SHORT), "--vehicle", "1", "--zenoh", "localhost:7447"], "--zenoh"),
    ]
    for args, needle in cases:
        res = run_cli(*args)
        assert res.returncode == 2, (args, res.stderr)
        lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith("error:"), res.stderr
        assert needle in lines[0]


def test_help_explains_itself() -> None:
    res = run_cli("run", "--help")
    assert res.returncode == 0
    for flag in ("--vehicle", "--mavlink", "--zenoh", "--backend", "--out"):
        assert flag in res.stdout


# --- in-process companions ---------------------------------------------------------------------


def _net_for(cfg: ScenarioConfig, network: LoopbackNetwork, vehicle: int) -> TransportNet:
    layout = Layout(
        cfg.planner.segments, cfg.planner.degree, cfg.swarm.dim, cfg.formation.size_model
    )
    rules = Rules.for_data(
        cfg.network, cfg.n_followers + 1, signal_size(cfg.estimator.mode, layout)
    )
    return TransportNet(network.attach(vehicle, rules), network.statuses)


def test_silent_vehicle_fails_with_the_url(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(node_module, "CONNECT_TIMEOUT_S", 0.4)
    monkeypatch.setattr(node_module, "CONNECT_RETRIES", 1)
    cfg = loopback_config(SHORT)
    url = f"udpin://127.0.0.1:{free_port(socket.SOCK_DGRAM)}"

    async def main() -> None:
        network = LoopbackNetwork(cfg.n_followers + 1)
        link = PymavlinkLink(url, system_id=2)
        node = Companion(cfg, 1, link, _net_for(cfg, network, 1), out_dir=tmp_path)
        with pytest.raises(LinkError, match="127.0.0.1"):
            await asyncio.wait_for(node.run(), 20.0)
        assert node.sup.phase is Phase.FAILED

    asyncio.run(main())
    summary = json.loads(series_path(tmp_path, 1, "json").read_text())
    assert summary["phase"] == "failed" and summary["exit_code"] == 1
    assert "heartbeat" in summary["reason"]


class Delivery:
    """The emulated network in memory: topology gating at delivery (eq. 18), uniform delays in
    [0, d_bar] (eq. 7), everything lost after `cut_at`."""

    def __init__(self, cfg: ScenarioConfig, epoch: float, seed: int = 0) -> None:
        self.schedule = Schedule.from_config(
            cfg.network, cfg.n_followers, np.random.default_rng(seed)
        )
        self.epoch = epoch
        self.d_bar = cfg.network.delay_max_s
        self.rng = np.random.default_rng(seed)
        self.cut_at = math.inf

    def __call__(self, sender: int, receiver: int, t: float) -> tuple[float, ...]:
        if receiver == 0 or t >= self.cut_at:
            return ()
        arrival = t + float(self.rng.uniform(0.0, self.d_bar))
        if not self.schedule.can_receive(arrival - self.epoch, receiver, sender):
            return ()
        return (arrival,)


@pytest.fixture
def sitl_server(tmp_path: Path) -> Iterator[tuple[ScenarioConfig, Path]]:
    """`sitl serve` of the short scenario on free ports (a subprocess, real MAVLink over UDP)."""
    cfg = loopback_config(SHORT, sitl={"failsafe_hold_s": 2.0})
    path = write_scenario(cfg, tmp_path / "scenario.toml")
    log = (tmp_path / "sitl.log").open("wb")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "sitl.cli",
            "serve",
            str(path),
            "--no-gcs",
            "--out",
            str(tmp_path / "sitl"),
        ],
        stdout=log,
        stderr=subprocess.STDOUT,
        cwd=ROOT,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    deadline = time.monotonic() + 30.0
    while "sitl serve:" not in (tmp_path / "sitl.log").read_text(errors="replace"):
        assert proc.poll() is None, (tmp_path / "sitl.log").read_text()
        assert time.monotonic() < deadline, "sitl serve did not start"
        time.sleep(0.1)
    try:
        yield cfg, tmp_path
    finally:
        proc.terminate()
        proc.wait(timeout=15)
        log.close()


async def _fly(
    cfg: ScenarioConfig,
    out: Path,
    *,
    cut_after_s: float | None = None,
    stop_after_s: float | None = None,
    rt_priority_1: int | None = None,
) -> list[Companion]:
    """Every vehicle's Companion in one event loop; optionally cut the network or stop follower 1
    that long after the swarm start time, or fly follower 1 with a real-time control loop."""
    clock = WallClock()
    network = LoopbackNetwork(cfg.n_followers + 1, deliver=Delivery(cfg, clock.now()))
    delivery: Delivery = network._deliver  # type: ignore[assignment]
    nodes = []
    for i in range(cfg.n_followers + 1):
        url = f"udpin://127.0.0.1:{cfg.sitl.mavlink_base_port + i}"
        link = PymavlinkLink(url, system_id=i + 1, clock=clock)
        rt = rt_priority_1 if i == 1 else None
        net = _net_for(cfg, network, i)
        nodes.append(Companion(cfg, i, link, net, clock=clock, out_dir=out, rt_priority=rt))

    async def disturb() -> None:
        while nodes[0].start_time is None:
            await asyncio.sleep(0.05)
        start = nodes[0].start_time
        if cut_after_s is not None:
            await clock.sleep_until(start + cut_after_s)
            delivery.cut_at = clock.now()
        if stop_after_s is not None:
            await clock.sleep_until(start + stop_after_s)
            nodes[1].request_stop()

    async with asyncio.TaskGroup() as tg:
        runs = [tg.create_task(asyncio.wait_for(n.run(), 150.0)) for n in nodes]
        tg.create_task(disturb())
    assert all(r.done() for r in runs)
    return nodes


def _series(out: Path, vehicle: int) -> dict[str, np.ndarray]:
    s = read_series(series_path(out, vehicle, "f64"))
    return {name: s[:, k] for k, name in enumerate(COLUMNS)}


def _events(out: Path, vehicle: int) -> list[dict[str, object]]:
    return [
        json.loads(ln) for ln in series_path(out, vehicle, "events.jsonl").read_text().splitlines()
    ]


@pytest.mark.slow
def test_swarm_flies_the_short_scenario_over_loopback_transport(
    sitl_server: tuple[ScenarioConfig, Path],
) -> None:
    cfg, tmp = sitl_server
    out = tmp / "vehicles"
    rt = 10 if realtime_permitted(10) else None  # follower 1's loop real-time, where we may
    nodes = asyncio.run(_fly(cfg, out, rt_priority_1=rt))
    assert [n.exit_code for n in nodes] == [0] * (cfg.n_followers + 1)
    if rt:
        assert os.sched_getscheduler(0) == os.SCHED_OTHER  # restored after follower 1's flight
    assert all(n.sup.phase is Phase.LANDED for n in nodes)
    lead = _series(out, 0)
    flying = lead["phase"] == Phase.FLYING.code
    goal = np.asarray(cfg.swarm.goal)
    reached = np.hypot(lead["px"] - goal[0], lead["py"] - goal[1]) <= cfg.swarm.goal_tolerance_m
    assert reached.any(), "the leader never reached the goal"
    # Everyone started formation flight at the leader's start time, within a tick or two.
    start = nodes[0].start_time
    assert start is not None
    for i in range(1, cfg.n_followers + 1):
        s = _series(out, i)
        first = s["t"][np.argmax(s["phase"] == Phase.FLYING.code)]
        assert start <= first <= start + 3 * cfg.swarm.dt_s
        # The estimator converged: p_hat_r close to the leader's p_r at the end of the flight.
        t_end = lead["t"][flying][-1]
        k0 = np.argmin(np.abs(lead["t"] - t_end))
        k = np.argmin(np.abs(s["t"] - t_end))
        err = np.hypot(s["rx"][k] - lead["rx"][k0], s["ry"][k] - lead["ry"][k0])
        assert err < 0.05, f"follower {i} estimator error {err:.3f} m at the end"
        summary = json.loads(series_path(out, i, "json").read_text())
        assert summary["loop"]["ticks"] > 100
        assert summary["messages"]["delivered"] > 50
        assert summary["scheduling"] == ("SCHED_FIFO 10" if i == 1 and rt else "normal")


@pytest.mark.slow
def test_network_cut_holds_then_lands_and_stop_request_lands(
    sitl_server: tuple[ScenarioConfig, Path],
) -> None:
    cfg, tmp = sitl_server
    out = tmp / "vehicles"
    cut, stop = 3.0, 1.5
    nodes = asyncio.run(_fly(cfg, out, cut_after_s=cut, stop_after_s=stop))
    start = nodes[0].start_time
    assert start is not None
    assert nodes[0].exit_code == 0  # the leader flies its plan to the goal regardless
    assert nodes[1].exit_code == 130  # stopped: landed, logs flushed
    kinds1 = [e["kind"] for e in _events(out, 1)]
    assert kinds1.index("stop_requested") < kinds1.index("landing") < kinds1.index("landed")
    fs = nodes[2].failsafe
    for i in range(2, cfg.n_followers + 1):
        assert nodes[i].exit_code == 1, f"follower {i} should end on its failsafe"
        ev = _events(out, i)
        hold = next(e for e in ev if e["kind"] == "hold")
        land = next(e for e in ev if e["kind"] == "landing")
        t_hold = float(hold["t"]) - (start + cut)  # type: ignore[arg-type]
        # Hold once the newest input is older than T_stale (it was up to d_bar + skew old).
        assert fs.stale_s - 0.2 <= t_hold <= fs.stale_s + 0.3, t_hold
        held = float(land["t"]) - float(hold["t"])  # type: ignore[arg-type]
        assert fs.hold_max_s - 0.1 <= held <= fs.hold_max_s + 0.2, held
        # While holding, the vehicle went to its last reference (eq. 21) and stayed there.
        s = _series(out, i)
        in_hold = np.flatnonzero(s["phase"] == Phase.HOLD.code)
        last = in_hold[0] - 1
        target = np.array([s["ix"][last], s["iy"][last]])
        settled = in_hold[len(in_hold) // 2 :]
        p = np.stack([s["px"][settled], s["py"][settled]], 1)
        assert np.max(np.linalg.norm(p - target, axis=1)) < 0.1
    assert [PHASE[int(c)] for c in _series(out, 3)["phase"][-1:]] == [Phase.LANDED]
