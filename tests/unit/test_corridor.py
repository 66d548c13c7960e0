"""Safe Flight Corridor (13)-(14): containment, obstacle exclusion, overlap, tightening."""

from __future__ import annotations

import numpy as np
import pytest

from companion.corridor import Polytope, build_corridor, polytopes_intersect
from companion.obstacles import Box, Circle, ObstacleField, Sphere

RNG = np.random.default_rng(0)


def boundary_samples(ob, dim: int, n: int = 400) -> np.ndarray:
    """Points on the obstacle's boundary (projection of a cloud around it)."""
    center = ob.center if hasattr(ob, "center") else 0.5 * (ob.lo + ob.hi)
    c = np.zeros(dim)
    c[: len(center)] = center
    return ob.closest_point(c + RNG.normal(size=(n, dim)) * 2.0)


def test_polytope_normalises_and_shrinks() -> None:
    p = Polytope(np.array([[2.0, 0.0], [0.0, -3.0]]), np.array([4.0, 3.0]))
    np.testing.assert_allclose(np.linalg.norm(p.A, axis=1), 1.0)
    np.testing.assert_allclose(p.b, [2.0, 1.0])
    q = p.shrunk(0.5)
    assert q.contains(np.array([[1.5, -0.5]]))[0] and not q.contains(np.array([[1.6, 0.0]]))[0]
    with pytest.raises(ValueError):
        Polytope(np.zeros((1, 2)), np.zeros(1))


@pytest.mark.parametrize("seed", range(20))
def test_cells_contain_legs_exclude_obstacles_and_overlap(seed: int) -> None:
    rng = np.random.default_rng(seed)
    dim = 2 if seed % 2 == 0 else 3
    # a random polyline first, then obstacles placed off it (at least 5 cm of clearance)
    pts = [np.array([0.0, 0.0, -2.0][:dim])]
    for _ in range(4):
        pts.append(pts[-1] + rng.uniform([1.5, -1.5, -0.5][:dim], [3.0, 1.5, 0.5][:dim]))
    w = np.array(pts)
    obs: list = []
    while len(obs) < 8:
        c = rng.uniform([1, -3, -3][:dim], [11, 3, -1][:dim])
        r = rng.uniform(0.3, 0.8)
        kind = rng.integers(0, 3)
        if kind == 0:
            ob = Circle(c[:2], r)
        elif kind == 1 and dim == 3:
            ob = Sphere(c, r)
        else:
            ob = Box(c - r, c + r)
        if ObstacleField.of((ob,)).segment_clearance(w[:-1], w[1:]).min() > 0.05:
            obs.append(ob)
    field = ObstacleField.of(tuple(obs))
    cor = build_corridor(w, field, 1.0)
    assert len(cor.polytopes) == len(w) - 1
    s = np.linspace(0, 1, 50)[:, None]
    for m, cell in enumerate(cor.polytopes):
        leg = w[m] + s * (w[m + 1] - w[m])
        assert np.all(cell.contains(leg, tol=1e-9))
        np.testing.assert_allclose(np.linalg.norm(cell.A, axis=1), 1.0)
        for ob in obs:
            assert not np.any(cell.contains(boundary_samples(ob, dim), tol=-1e-9))
    for p, q in zip(cor.polytopes[:-1], cor.polytopes[1:]):
        assert polytopes_intersect(p, q)


def test_tightening_moves_every_face_by_the_distance() -> None:
    field = ObstacleField.of((Circle(np.array([3.0, 1.0]), 0.5),))
    cor = build_corridor(np.array([[0.0, 0.0], [6.0, 0.0]]), field, 1.0)
    cell, tight = cor.polytopes[0], cor.shrunk(0.3).polytopes[0]
    pts = RNG.uniform(-2, 8, size=(5000, 2))
    inside = tight.contains(pts)
    # every tightened point has a 0.3 ball inside the original cell
    ring = 0.3 * np.stack(
        [np.cos(np.linspace(0, 2 * np.pi, 32)), np.sin(np.linspace(0, 2 * np.pi, 32))], 1
    )
    for p in pts[inside][:200]:
        assert np.all(cell.contains(p + ring, tol=1e-9))
