"""Config loading: the paper scenario parses exactly; every bad input is one readable error."""

from __future__ import annotations

import math
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from companion.config import ConfigError, load, parse, spawn_positions, to_table
from companion.errors import CompanionError

PAPER = Path(__file__).resolve().parents[2] / "configs" / "paper.toml"


def paper_table() -> dict:
    return tomllib.loads(PAPER.read_text())


def test_paper_scenario_is_section_5(paper_config) -> None:
    cfg = paper_config
    assert cfg.swarm.start == (0.0, 0.0) and cfg.swarm.goal == (13.0, 0.0)
    assert [ob.circle for ob in cfg.obstacles] == [
        (3.5, 0.0, 0.7), (6.0, 1.2, 0.8), (6.5, -1.4, 0.9),
        (9.0, 0.0, 0.7), (11.0, 1.4, 0.8), (11.0, -2.0, 0.65),
    ]  # fmt: skip
    assert cfg.formation.angles_deg == (0, 90, 180, 270)
    assert (cfg.formation.d_nom_m, cfg.formation.d_min_m, cfg.planner.zeta) == (1.0, 0.45, 1.1)
    assert cfg.planner.degree == 5 and cfg.planner.jerk_weight == 1.0
    assert cfg.planner.replan_period_s == 2.0 and cfg.planner.box_inflation_m == 1.0
    assert cfg.formation.tau_d_s == 0.6
    assert (cfg.leader.max_speed_mps, cfg.leader.gain) == (0.9, 1.5)
    assert (cfg.followers.max_speed_mps, cfg.followers.gain) == (1.1, 2.0)
    assert cfg.network.switch_period_s == 1.2 and cfg.network.delay_max_s == 0.1
    assert (cfg.swarm.dt_s, cfg.swarm.t_end_s) == (0.05, 70.0)
    assert (cfg.estimator.gain, cfg.estimator.epsilon) == (3.0, 0.18)
    # eq. (41)/(42): edge [i, j] = "j receives from i"
    assert [m.edges for m in cfg.network.modes] == [
        ((1, 2), (1, 3), (2, 3), (3, 4)),
        ((2, 1), (2, 3), (3, 4)),
        ((1, 2), (2, 3), (3, 4), (4, 1)),
    ]
    assert [m.leader_access for m in cfg.network.modes] == [(1,), (2,), (3,)]


def test_spawn_positions_are_formation_slots(paper_config) -> None:
    p = spawn_positions(paper_config)
    assert p.shape == (5, 3)
    np.testing.assert_allclose(p[:, 2], -paper_config.swarm.altitude_m)
    d = np.linalg.norm(p[1:, :2] - p[0, :2], axis=1)
    assert np.all(np.abs(d - 1.0) <= paper_config.formation.initial_spread_m + 1e-12)


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda t: t["planner"].update(colour="red"), "planner.colour: unknown key"),
        (lambda t: t["planner"].update(zeta="big"), "planner.zeta: expected a number, got 'big'"),
        (lambda t: t["planner"].update(zeta=0.9), "planner.zeta: expected > 1, got 0.9"),
        (lambda t: t["obstacles"][0].update(circle=[1.0, 1.0, -0.5]), "expected radius > 0"),
        (lambda t: t["swarm"].update(goal=[3.5, 0.0]), "swarm.goal: expected a point outside"),
        (lambda t: t["swarm"].update(goal=[1.0]), "swarm.goal: expected 2 values"),
        (lambda t: t["estimator"].update(mode="telepathy"), "estimator.mode: expected 'point' or"),
        (lambda t: t["network"]["modes"][0].update(edges=[[1, 9]]), "follower ids in 1..4"),
        (lambda t: t["formation"].update(d_min_m=2.0), "formation.d_min_m: expected <= d_nom_m"),
        (lambda t: t.update(flight={}), "flight: unknown key"),
        (lambda t: t["swarm"].update(seed=1.5), "swarm.seed: expected an integer, got 1.5"),
        (lambda t: t["swarm"].update(dt_s=math.inf), "swarm.dt_s: expected a finite number"),
        (lambda t: t["swarm"].pop("name"), "swarm.name: missing"),
    ],
)
def test_bad_config_names_key_value_and_expectation(mutate, message: str) -> None:
    table = paper_table()
    mutate(table)
    with pytest.raises(ConfigError) as err:
        parse(table)
    assert message in str(err.value)
    assert "\n" not in str(err.value)


def test_load_reports_file_and_toml_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        load(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[swarm\nname = 1")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load(bad)
    assert issubclass(ConfigError, CompanionError)


def test_3d_shapes_parse() -> None:
    table = paper_table()
    table["swarm"].update(dim=3, start=[0.0, 0.0, -2.0], goal=[13.0, 0.0, -2.0])
    table["formation"]["azimuth_deg"] = [0, 90, 180, 270]
    table["obstacles"] = [
        {"sphere": [5.0, 0.0, -2.0, 0.5]},
        {"cylinder": [8.0, 1.0, 0.4]},
        {"cylinder": [8.0, -1.0, 0.4, -5.0, 0.0]},
        {"box": [10.0, -3.0, -3.0, 10.5, -2.0, -1.0]},
    ]
    cfg = parse(table)
    assert len(cfg.obstacles) == 4
    table["obstacles"] = [{"sphere": [5.0, 0.0, -2.0, 0.5], "box": [0, 0, 0, 1, 1, 1]}]
    with pytest.raises(ConfigError, match=r"obstacles\[0\]: expected exactly one of"):
        parse(table)


def test_cli_bad_config_exits_2(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    text = PAPER.read_text().replace("zeta = 1.1", "zeta = -1.0")
    bad.write_text(text)
    for argv in (["sitl", "batch", str(bad)], ["sitl", "router", str(bad)]):
        code = "import sys; from sitl.cli import main; sys.exit(main(sys.argv[1:]))"
        out = subprocess.run(
            [sys.executable, "-c", code, *argv[1:]], capture_output=True, text=True, timeout=60
        )
        assert out.returncode == 2, out.stderr
        lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and "planner.zeta: expected > 1, got -1.0" in lines[0]


@pytest.mark.parametrize("name", ["paper.toml", "forest3d.toml", "short.toml"])
def test_resolved_config_loads_back_identically(name: str) -> None:
    """What a run folder stores (to_table) parses back to the very same config."""
    cfg = load(PAPER.parent / name)
    assert parse(to_table(cfg)) == cfg
