"""Obstacle geometry against closed forms; batched field queries against per-shape ones."""

from __future__ import annotations

import numpy as np
import pytest

from companion.obstacles import (
    Box,
    Circle,
    Cylinder,
    Ground,
    ObstacleField,
    Sphere,
    clearance_gradient,
    min_along,
    min_signed_distance,
)

RNG = np.random.default_rng(0)


def test_circle_and_sphere_closed_forms() -> None:
    c = Circle(np.array([1.0, 2.0]), 0.5)
    pts = np.array([[1.0, 3.0], [1.0, 2.0], [4.0, 6.0]])
    np.testing.assert_allclose(c.signed_distance(pts), [0.5, -0.5, 4.5])
    # a circle is a vertical prism in 3-D: z does not matter
    np.testing.assert_allclose(c.signed_distance(np.array([[1.0, 3.0, -7.0]])), [0.5])
    s = Sphere(np.array([0.0, 0.0, -2.0]), 1.0)
    np.testing.assert_allclose(s.signed_distance(np.array([[0.0, 0.0, 0.0]])), [1.0])


def test_box_inside_and_outside() -> None:
    b = Box(np.array([0.0, 0.0]), np.array([2.0, 1.0]))
    pts = np.array([[1.0, 0.5], [3.0, 0.5], [3.0, 2.0], [1.9, 0.5]])
    np.testing.assert_allclose(b.signed_distance(pts), [-0.5, 1.0, np.sqrt(2.0), -0.1])
    closest = b.closest_point(pts)
    np.testing.assert_allclose(closest[3], [2.0, 0.5])
    np.testing.assert_allclose(b.signed_distance(closest), 0.0, atol=1e-12)


def test_cylinder_distance_parts() -> None:
    cyl = Cylinder(np.array([0.0, 0.0]), 1.0, -3.0, -1.0)
    pts = np.array(
        [[2.0, 0.0, -2.0], [0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 0.0, -2.0], [0.9, 0, -2]]
    )
    np.testing.assert_allclose(
        cyl.signed_distance(pts), [1.0, 1.0, np.sqrt(2.0), -1.0, -0.1], atol=1e-12
    )
    q = cyl.closest_point(pts)
    np.testing.assert_allclose(cyl.signed_distance(q), 0.0, atol=1e-12)


@pytest.mark.parametrize("dim", [2, 3])
def test_closest_points_lie_on_boundaries(dim: int) -> None:
    shapes = [Circle(np.array([1.0, -1.0]), 0.7), Box(np.zeros(dim), np.ones(dim) * 1.5)]
    if dim == 3:
        shapes += [
            Sphere(np.array([0.0, 2.0, -1.0]), 0.6),
            Cylinder(np.array([3.0, 0.0]), 0.5, -2, 0),
        ]
    pts = RNG.uniform(-3, 4, size=(200, dim))
    for ob in shapes:
        q = ob.closest_point(pts)
        np.testing.assert_allclose(ob.signed_distance(q), 0.0, atol=1e-9)
        # no boundary point is closer than the closest one (sampled check)
        d = np.linalg.norm(pts - q, axis=1)
        np.testing.assert_allclose(d, np.abs(ob.signed_distance(pts)), atol=1e-9)


def test_min_along_is_the_support_function() -> None:
    shapes = [Sphere(np.array([0.0, 2.0, -1.0]), 0.6), Box(-np.ones(3), np.ones(3)),
              Cylinder(np.array([3.0, 0.0]), 0.5, -2.0, 0.0)]  # fmt: skip
    dirs = RNG.normal(size=(50, 3))
    for ob in shapes:
        samples = ob.closest_point(RNG.uniform(-5, 5, size=(4000, 3)))  # boundary points
        brute = (dirs @ samples.T).min(axis=1)
        assert np.all(min_along(ob, dirs) <= brute + 1e-9)
        assert np.all(min_along(ob, dirs) >= brute - 0.15)  # sampling resolution
    circle = Circle(np.array([0.0, 0.0]), 1.0)
    assert min_along(circle, np.array([[0.0, 0.0, 1.0]]))[0] == -np.inf


def test_field_matches_per_shape_queries() -> None:
    obs = (Circle(np.array([1.0, 0.0]), 0.5), Circle(np.array([4.0, 1.0]), 0.8),
           Box(np.array([2.0, -3.0]), np.array([3.0, -2.0])))  # fmt: skip
    field = ObstacleField.of(obs)
    pts = RNG.uniform(-2, 6, size=(300, 2))
    np.testing.assert_allclose(field.clearance(pts), min_signed_distance(obs, pts), atol=1e-12)
    a, b = RNG.uniform(-2, 6, size=(100, 2)), RNG.uniform(-2, 6, size=(100, 2))
    s = np.linspace(0, 1, 2001)
    dense = np.array(
        [min_signed_distance(obs, a[k] + s[:, None] * (b[k] - a[k])).min() for k in range(100)]
    )
    seg = field.segment_clearance(a, b)
    assert np.all(seg <= dense + 1e-9)  # never overstates clearance
    assert np.all(seg >= dense - 0.03)  # and is tight (box part sampled)


def test_clearance_gradient_matches_finite_differences() -> None:
    field = ObstacleField.of((Circle(np.array([1.0, 0.0]), 0.5), Circle(np.array([4.0, 1.0]), 0.8)))
    pts = RNG.uniform(-2, 6, size=(50, 2))
    h = 1e-6
    fd = np.stack([(field.clearance(pts + h * e) - field.clearance(pts - h * e)) / (2 * h)
                   for e in np.eye(2)], axis=1)  # fmt: skip
    np.testing.assert_allclose(clearance_gradient(field, pts), fd, atol=1e-5)


def test_clearance_gradient_in_3d_mixes_prisms_spheres_and_ground() -> None:
    field = ObstacleField.of(
        (Circle(np.array([1.0, 0.0]), 0.5), Sphere(np.array([3.0, 1.0, -2.0]), 0.6), Ground(-0.4))
    )
    pts = RNG.uniform([-1, -2, -4], [5, 3, -0.5], size=(400, 3))
    h = 1e-6
    fd = np.stack([(field.clearance(pts + h * e) - field.clearance(pts - h * e)) / (2 * h)
                   for e in np.eye(3)], axis=1)  # fmt: skip
    # away from the surfaces where two obstacles are equally near (the gradient jumps there)
    d = np.stack([
        np.linalg.norm(pts[:, :2] - [1.0, 0.0], axis=1) - 0.5,
        np.linalg.norm(pts - [3.0, 1.0, -2.0], axis=1) - 0.6,
        -0.4 - pts[:, 2],
    ])  # fmt: skip
    d.sort(axis=0)
    clear = d[1] - d[0] > 1e-3
    assert clear.sum() > 300
    np.testing.assert_allclose(clearance_gradient(field, pts)[clear], fd[clear], atol=1e-5)
