"""The planner on 200 seeded random obstacle fields, 2-D and 3-D: every plan it hands out is
certified (control points in the tightened cells to 1 mm, start state and goal met, C3 joints,
every follower inside the untightened corridor and outside every obstacle); a field it cannot
plan through is a `PlanningError`, never a crash or an uncertified plan."""

from __future__ import annotations

import numpy as np
import pytest

from companion.errors import PlanningError
from companion.planner import Planner
from sitl.scenarios import random_field
from tests.plan_checks import fly

SEEDS = range(200)


@pytest.mark.parametrize("seed", SEEDS)
def test_random_field(seed: int, paper_config) -> None:
    rng = np.random.default_rng(seed)
    dim = 2 if seed % 2 == 0 else 3
    cfg = random_field(
        rng, dim=dim, obstacles=int(rng.integers(3, 9)), length_m=10.0,
        segments=3 if dim == 2 else 4, base=paper_config,
    )  # fmt: skip
    planner = Planner(cfg)
    try:
        fly(planner, 3, cfg.swarm.start)  # checks every plan it hands out
    except PlanningError as exc:
        # refusing is allowed (a field may be impassable); it must say why, in one line
        assert str(exc) and "\n" not in str(exc)
