"""Seeded random scenarios: obstacle fields in 2-D and 3-D for tests, benchmarks and sweeps.

Pure: a `numpy.random.Generator` in, a validated `ScenarioConfig` out. Obstacles are rejected
when they would swallow the start or the goal, so every field is a valid scenario (it may still
contain passages too narrow for any formation — the planner must then say so, not crash).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from companion.config import ScenarioConfig, load, parse, to_table


def random_field(
    rng: np.random.Generator,
    *,
    dim: int = 2,
    length_m: float = 12.0,
    width_m: float = 6.0,
    height_m: float = 3.0,
    obstacles: int = 8,
    segments: int | None = None,
    base: ScenarioConfig | None = None,
) -> ScenarioConfig:
    """A random field of `obstacles` shapes between a start at the origin and a goal `length_m`
    north of it, inside a `width_m` wide (and, in 3-D, `height_m` tall) band.

    2-D: circles and boxes. 3-D: spheres, vertical cylinders and boxes around the flight level.
    The rest of the scenario (formation, planner, network ...) comes from `base`
    (default: configs/paper.toml's values).
    """
    table: dict[str, Any] = to_table(base) if base is not None else _paper_table()
    alt = table["swarm"].get("altitude_m", 2.0)
    start = [0.0, 0.0] if dim == 2 else [0.0, 0.0, -alt]
    goal = [length_m, 0.0] if dim == 2 else [length_m, 0.0, -alt]
    shapes: list[dict[str, list[float]]] = []
    clear_of = np.array([start, goal])
    tries = 0
    while len(shapes) < obstacles and tries < 50 * obstacles:
        tries += 1
        x = rng.uniform(1.5, length_m - 1.5)
        y = rng.uniform(-width_m / 2, width_m / 2)
        r = rng.uniform(0.3, 0.9)
        kind = rng.integers(0, 2 if dim == 2 else 3)
        if dim == 2:
            center = np.array([x, y])
            shape = {"circle": [x, y, r]} if kind == 0 else {"box": [x - r, y - r, x + r, y + r]}
        else:
            z = -alt + rng.uniform(-height_m / 3, height_m / 3)
            center = np.array([x, y, z])
            if kind == 0:
                shape = {"sphere": [x, y, z, r]}
            elif kind == 1:
                shape = {"cylinder": [x, y, r]}
            else:
                shape = {"box": [x - r, y - r, z - r, x + r, y + r, z + r]}
        # keep start and goal (and the formation around them) free
        if np.min(np.linalg.norm(clear_of[:, :2] - center[:2], axis=1)) < r * 1.5 + 1.5:
            continue
        shapes.append(shape)
    table["swarm"] = {**table["swarm"], "dim": dim, "start": start, "goal": goal}
    table["obstacles"] = shapes
    if dim == 3:
        n = len(table["formation"]["angles_deg"])
        table["formation"] = {
            **table["formation"],
            "angles_deg": [90.0] * n,  # polar angle: in the horizontal plane
            "azimuth_deg": [360.0 * k / n for k in range(n)],
        }
    if segments is not None:
        table["planner"] = {**table.get("planner", {}), "segments": segments}
    return parse(table)


def _paper_table() -> dict[str, Any]:
    from pathlib import Path  # noqa: PLC0415

    paper = Path(__file__).resolve().parent.parent / "configs" / "paper.toml"
    return to_table(load(paper))  # type: ignore[no-any-return]
