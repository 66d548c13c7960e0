"""Reproduction of Section 5 with the batch simulator, determinism, the network emulation, the
failsafe, the plant seam and the 100-follower scale run."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray

from companion import config
from companion.obstacles import min_signed_distance, obstacles_from_config
from companion.planner import Planner
from companion.topology import check_assumption1
from sitl.batch import (
    EmulatedNetwork,
    KinematicState,
    _schedule,
    run_batch_cli,
    scaled_config,
    simulate,
)
from sitl.metrics import compute_metrics
from sitl.runlog import RunLog

pytestmark = pytest.mark.integration

PAPER = Path(__file__).resolve().parents[2] / "configs" / "paper.toml"


@dataclass
class Run:
    cfg: config.ScenarioConfig
    log: RunLog
    metrics: dict[str, Any]


@pytest.fixture(scope="module")
def paper() -> config.ScenarioConfig:
    return config.load(PAPER)


@pytest.fixture(scope="module", params=["point", "params"])
def run(request: pytest.FixtureRequest, paper: config.ScenarioConfig) -> Run:
    cfg = config.with_overrides(paper, estimator={"mode": request.param})
    log = simulate(cfg, np.random.default_rng(cfg.swarm.seed))
    return Run(cfg, log, compute_metrics(log, cfg))


def test_reaches_the_goal_within_70_s(run: Run) -> None:
    assert run.log.t[-1] == pytest.approx(70.0)
    assert run.metrics["reached_goal"]
    assert run.metrics["time_to_goal_s"] <= 70.0
    assert np.linalg.norm(run.log.positions[-1, 0, :2] - [13.0, 0.0]) <= 0.1


def test_positive_obstacle_clearance_at_every_step(run: Run) -> None:
    obstacles = obstacles_from_config(run.cfg)
    pts = run.log.positions[:, :, :2].reshape(-1, 2)
    clearance = min_signed_distance(obstacles, pts).reshape(run.log.positions.shape[:2])
    assert clearance.min() > 0.0
    assert run.metrics["collisions"] == 0


def test_formation_size_shrinks_in_passages_and_recovers(run: Run) -> None:
    d_r, f = run.log.d_r, run.cfg.formation
    assert d_r.min() >= f.d_min_m - 1e-9
    assert d_r.min() < 0.8 * f.d_nom_m  # it dips ...
    k_min = int(np.argmin(d_r))
    # ... where the leader is close to obstacles, and grows again in the open near the goal.
    obstacles = obstacles_from_config(run.cfg)
    lead_clear = min_signed_distance(obstacles, run.log.positions[:, 0, :2])
    assert lead_clear[k_min] < lead_clear[-1]
    assert d_r[-1] >= d_r.min() + 0.25


def test_final_estimator_errors_are_small(run: Run) -> None:
    assert run.metrics["estimator_error_final_m"] <= 0.05
    e = np.linalg.norm(run.log.p_hat - run.log.p_r[:, None, :], axis=2)
    assert e[0].max() == pytest.approx(run.cfg.estimator.initial_error_m)  # it started perturbed
    assert np.abs(run.log.d_hat[-1] - run.log.d_r[-1]).max() <= 0.05


def test_every_vehicle_stays_inside_the_corridor(run: Run) -> None:
    assert run.metrics["corridor_violations"] == 0


def test_ideal_references_stay_inside_the_corridor(run: Run) -> None:
    # What the planner certifies: p_r,i = p_r + c_i d_r inside the active untightened corridor.
    from sitl.world import corridor_depth

    active = run.log.active_replans()
    worst = 0.0
    for r in np.unique(active[active >= 0]):
        rows = np.flatnonzero(active == r)
        pts = run.log.ref_followers[rows][:, :, :2].reshape(-1, 2)
        worst = max(worst, float(corridor_depth(pts, run.log.replans[r].polytopes).max()))
    assert worst <= 0.01


def test_same_seed_same_numbers(paper: config.ScenarioConfig) -> None:
    cfg = config.with_overrides(paper, swarm={"t_end_s": 12.0})
    planner = Planner(cfg)
    a = simulate(cfg, np.random.default_rng(3), planner=planner)
    b = simulate(cfg, np.random.default_rng(3), planner=Planner(cfg))
    c = simulate(cfg, np.random.default_rng(4), planner=planner)
    for key in ("positions", "velocities", "p_r", "d_r", "p_hat", "d_hat", "ref_hat", "mode"):
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key))
    assert a.messages == b.messages
    assert not np.array_equal(a.p_hat, c.p_hat)  # the seed does drive delays and perturbations


def test_network_delays_are_bounded_and_gated() -> None:
    rng = np.random.default_rng(0)
    net = EmulatedNetwork(2, depth=3)
    allowed = np.array([[True, False, True], [False, True, False]])
    seen = []
    for k in range(200):
        ages = net.tick(k, allowed, rng)
        assert (ages[~allowed] == -1).all()  # gated links never deliver
        if k >= 2:
            assert ((ages[allowed] >= 0) & (ages[allowed] <= 2)).all()  # fresh, age <= D
        seen.append(ages[allowed])
    assert set(np.concatenate(seen).tolist()) >= {0, 1, 2}
    c = net.counters
    assert c["sent"] == c["delivered"] == 3 * 200 and c["dropped"] == 0
    assert c["rejected"].get("reordered", 0) > 0  # random delays do reorder messages


def test_network_loss_and_fixed_delay() -> None:
    rng = np.random.default_rng(1)
    lossy = EmulatedNetwork(1, depth=3, loss=1.0)
    for k in range(20):
        assert (lossy.tick(k, np.array([[True, False]]), rng) == -1).all()
    assert lossy.counters["dropped"] == 20 and lossy.counters["delivered"] == 0
    fixed = EmulatedNetwork(1, depth=3, fixed_delay=True)
    ages = [fixed.tick(k, np.array([[True, False]]), rng)[0, 0] for k in range(10)]
    assert ages[:2] == [-1, -1] and set(ages[2:]) == {2}


def test_cut_off_follower_holds_then_lands(paper: config.ScenarioConfig) -> None:
    # Nobody ever sends to follower 4: after stale_s it holds, after hold_max_s it lands.
    modes = [{"edges": [[1, 2], [2, 3]], "leader_access": [1]}]
    cfg = config.with_overrides(
        paper, swarm={"t_end_s": 9.0}, network={"modes": modes}, followers={"hold_max_s": 3.0}
    )
    log = simulate(cfg, np.random.default_rng(0))
    kinds = {(e.vehicle, e.kind): e.t for e in log.events if e.vehicle == 4}
    assert kinds[(4, "failsafe_hold")] == pytest.approx(1.0, abs=0.051)
    assert kinds[(4, "land")] == pytest.approx(4.0, abs=0.051)
    landed = log.t >= kinds[(4, "land")] + 0.05
    np.testing.assert_array_equal(log.velocities[landed, 4], 0.0)
    assert not any(e.vehicle in (1, 2, 3) and e.kind == "failsafe_hold" for e in log.events)


class FirstOrderLag:
    """A plant with actuator lag: v' = (v_set - v) / tau (stands in for the quadrotor SITL)."""

    tau = 0.3

    def initial(self, positions: NDArray[np.float64]) -> KinematicState:
        return KinematicState(np.array(positions), np.zeros_like(positions))

    def positions(self, state: KinematicState) -> NDArray[np.float64]:
        return state.positions

    def velocities(self, state: KinematicState) -> NDArray[np.float64]:
        return state.velocities

    def step(
        self, state: KinematicState, velocity_setpoints: NDArray[np.float64], dt: float
    ) -> KinematicState:
        alpha = 1.0 - np.exp(-dt / self.tau)
        v = state.velocities + alpha * (velocity_setpoints - state.velocities)
        return KinematicState(state.positions + v * dt, v)


def test_plant_seam(paper: config.ScenarioConfig) -> None:
    cfg = config.with_overrides(paper, swarm={"t_end_s": 20.0})
    ideal = simulate(cfg, np.random.default_rng(0))
    lagged = simulate(cfg, np.random.default_rng(0), plant=FirstOrderLag())
    assert not np.allclose(ideal.positions, lagged.positions)
    e = np.linalg.norm(lagged.positions[:, 1:] - lagged.ref_followers, axis=2)
    assert e[-40:].max() < 0.6  # still in formation, just a little further behind


def test_swarm100_random_schedule(paper: config.ScenarioConfig) -> None:
    cfg = config.with_overrides(scaled_config(paper, 100), swarm={"t_end_s": 8.0})
    assert cfg.n_followers == 100 and cfg.network.schedule == "random"
    report = check_assumption1(_schedule(cfg))
    assert report.satisfied and report.min_dwell_s >= cfg.network.min_dwell_s
    log = simulate(cfg, np.random.default_rng(0))
    e = np.linalg.norm(log.p_hat - log.p_r[:, None, :], axis=2)
    assert e[0].max() == pytest.approx(0.3)
    assert np.isfinite(e).all() and e[-1].max() < e[0].max()


@pytest.mark.slow
def test_cli_writes_the_run_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = config.load(PAPER)
    code = run_batch_cli(cfg, config_path=PAPER, out_dir=tmp_path / "run", plots=True)
    out = capsys.readouterr().out.strip()
    assert out == str(tmp_path / "run")
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert code == (0 if metrics["success"] else 1)
    for key in (
        "reached_goal",
        "time_to_goal_s",
        "collisions",
        "min_obstacle_clearance_m",
        "corridor_violations",
        "formation_size_min_m",
        "estimator_error_final_m",
        "messages",
    ):
        assert key in metrics
    names = {p.name for p in (tmp_path / "run").iterdir()}
    for fig in (2, 3, 4, 5, 6, 7):
        assert any(n.startswith(f"fig{fig}_") and n.endswith(".png") for n in names)
    assert "flight.gif" in names and "timeseries.npz" in names and "config.toml" in names


def test_point_predictor_removes_the_chain_lag(paper: config.ScenarioConfig) -> None:
    # The literal (17)-(18) lags a moving p_r hop by hop (worst around mode 3's cycle); the
    # point-mode predictor leaves only the acceleration-change part.
    cfg = config.with_overrides(paper, swarm={"t_end_s": 20.0})
    literal = config.with_overrides(cfg, estimator={"predict": False})
    errs = []
    for c in (cfg, literal):
        log = simulate(c, np.random.default_rng(0))
        settled = log.t >= 5.0
        errs.append(np.linalg.norm(log.p_hat - log.p_r[:, None, :], axis=2)[settled].max())
    assert errs[1] > 0.3 and errs[0] < 0.5 * errs[1], errs
