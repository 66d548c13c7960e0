"""Unit tests of sitl.world against closed forms: clearances, contacts, corridor depth."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from companion.obstacles import Box, Circle, Sphere
from sitl.world import (
    World,
    _distance_by_faces,
    as_halfspaces,
    cell_outline_xy,
    convex_hull_2d,
    corridor_depth,
    halfspace_excess,
    polytope_distance,
    polytope_vertices,
)

SQUARE = (
    np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]]),
    np.array([1.0, 0.0, 1.0, 0.0]),
)


def _box_cell(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d = len(lo)
    eye = np.eye(d)
    return np.vstack([eye, -eye]), np.concatenate([hi, -lo])


def _box_distance(x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Closed form: ||max(lo - x, 0, x - hi)||."""
    return np.linalg.norm(np.maximum(np.maximum(lo - x, x - hi), 0.0), axis=1)


# --- obstacles and vehicles ----------------------------------------------------------------------


def test_clearance_of_a_circle_is_centre_distance_minus_radius() -> None:
    world = World((Circle(np.array([5.0, 2.0]), 0.5),), 2, 0.1)
    pts = np.array([[5.0, 1.0, -2.0], [5.0, 2.0, -9.0], [8.0, 6.0, 0.0], [5.0, 1.45, -2.0]])
    np.testing.assert_allclose(world.clearance(pts), [0.5, -0.5, 4.5, 0.05])
    # Centre 0.05 m from the surface: closer than the 0.1 m vehicle radius -> contact.
    np.testing.assert_array_equal(world.obstacle_contacts(pts), [False, True, False, True])
    np.testing.assert_array_equal(world.nearest_obstacle(pts), [0, 0, 0, 0])


def test_clearance_takes_the_nearest_of_several_shapes() -> None:
    obs = (
        Sphere(np.array([0.0, 0.0, -2.0]), 1.0),
        Box(np.array([3.0, -1.0, -3.0]), np.array([4.0, 1.0, -1.0])),
    )
    world = World(obs, 3, 0.2)
    pts = np.array([[0.0, 0.0, 0.0], [2.5, 0.0, -2.0], [3.5, 0.0, -2.0]])
    np.testing.assert_allclose(
        world.obstacle_clearances(pts), [[1.0, np.sqrt(9 + 1)], [1.5, 0.5], [2.5, -0.5]]
    )
    np.testing.assert_allclose(world.clearance(pts), [1.0, 0.5, -0.5])
    np.testing.assert_array_equal(world.nearest_obstacle(pts), [0, 1, 1])


def test_no_obstacles_means_infinite_clearance() -> None:
    world = World((), 2, 0.1)
    assert np.all(np.isinf(world.clearance(np.zeros((3, 2)))))
    assert world.obstacle_clearances(np.zeros((3, 2))).shape == (3, 0)
    np.testing.assert_array_equal(world.nearest_obstacle(np.zeros((2, 2))), [-1, -1])
    assert not world.obstacle_contacts(np.zeros((2, 2))).any()


def test_vehicle_pairs_touch_below_two_radii() -> None:
    world = World((), 2, 0.1)
    p = np.array([[0.0, 0.0, 0.0], [0.15, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 0.0, -0.3]])
    d = world.pair_distances(p)
    assert d[0, 1] == pytest.approx(0.15) and d[2, 3] == pytest.approx(0.3) and np.isinf(d[0, 0])
    assert world.vehicle_contacts(p) == [(0, 1)]
    series = np.stack(
        [p, p + [[0, 0, 0], [1, 0, 0], [5, 0, 0], [9, 0, 0]], np.full((4, 3), np.nan)]
    )
    series[2, :2] = [[0, 0, 0], [0, 0.4, 0]]  # two vehicles with data, two without
    np.testing.assert_allclose(world.min_pair_distance(series, chunk=2), [0.15, 1.15, 0.4])
    assert np.isinf(World((), 2, 0.1).min_pair_distance(np.zeros((2, 1, 3)))).all()


def test_world_validates_and_builds_from_config() -> None:
    with pytest.raises(ValueError, match="dim"):
        World((), 4, 0.1)
    with pytest.raises(ValueError, match="vehicle_radius"):
        World((), 2, -1.0)
    with pytest.raises(ValueError, match="points"):
        World((), 3, 0.1).clearance(np.zeros((2, 2)))
    from test_runlog import small_config

    world = World.from_config(small_config())
    assert (world.dim, world.vehicle_radius, len(world.obstacles)) == (2, 0.1, 1)


# --- corridor ------------------------------------------------------------------------------------


def test_distance_to_the_unit_square() -> None:
    pts = np.array([[0.5, 0.5], [2.0, 0.5], [2.0, 2.0], [-3.0, -4.0], [1.0, 0.2], [0.5, -0.25]])
    np.testing.assert_allclose(polytope_distance(pts, SQUARE), [0, 1, np.sqrt(2), 5, 0, 0.25])
    np.testing.assert_allclose(halfspace_excess(pts, SQUARE), [-0.5, 1.0, 1.0, 4.0, 0.0, 0.25])


def test_distance_to_a_cube_corner_edge_and_face() -> None:
    cube = _box_cell(np.zeros(3), np.ones(3))
    pts = np.array([[2.0, 2.0, 2.0], [2.0, 2.0, 0.5], [0.5, 0.5, 3.0], [0.5, 0.5, 0.5]])
    np.testing.assert_allclose(polytope_distance(pts, cube), [np.sqrt(3), np.sqrt(2), 2.0, 0.0])


def test_distance_accepts_unnormalised_rows_and_objects() -> None:
    class Cell:
        A = np.array([[2.0, 0.0], [0.0, 3.0]])
        b = np.array([2.0, 3.0])  # x <= 1, y <= 1

    A, b = as_halfspaces(Cell())
    np.testing.assert_allclose(np.linalg.norm(A, axis=1), 1.0)
    np.testing.assert_allclose(polytope_distance([[3.0, 0.0]], Cell()), [2.0])
    with pytest.raises(ValueError, match="non-zero"):
        as_halfspaces((np.array([[0.0, 0.0]]), np.array([1.0])))
    with pytest.raises(ValueError, match="polytope"):
        as_halfspaces((np.ones((2, 4)), np.ones(2)))


def test_empty_polytope_is_infinitely_far() -> None:
    empty = (np.array([[1.0, 0.0], [-1.0, 0.0]]), np.array([0.0, -1.0]))  # x <= 0 and x >= 1
    assert np.isinf(polytope_distance([[0.5, 0.0]], empty)[0])


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.floats(-3, 3), min_size=3, max_size=3),
    st.lists(st.floats(0.2, 2.0), min_size=3, max_size=3),
    st.lists(st.floats(-5, 5), min_size=3, max_size=3),
    st.integers(0, 2**31 - 1),
)
def test_distance_to_rotated_boxes_matches_the_closed_form(
    lo: list[float], size: list[float], x: list[float], seed: int
) -> None:
    lo_a, hi_a = np.array(lo), np.array(lo) + np.array(size)
    R = Rotation.random(random_state=seed).as_matrix()
    A, b = _box_cell(lo_a, hi_a)
    # The box rotated by R: {y : A R^T y <= b}; distance of R x to it = distance of x to the box.
    rotated = (A @ R.T, b)
    xs = np.array([x])
    expected = _box_distance(xs, lo_a, hi_a)
    np.testing.assert_allclose(polytope_distance(xs @ R.T, rotated), expected, atol=1e-9)
    # The residual test is a lower bound of the distance, and zero inside. (Within rounding of
    # the surface, where hypothesis likes to probe, either answer is right.)
    excess = halfspace_excess(xs @ R.T, rotated)
    assert excess[0] <= expected[0] + 1e-9
    if expected[0] <= 1e-12:
        assert excess[0] <= 1e-9
    elif expected[0] > 1e-9:
        assert excess[0] > 0.0


@settings(max_examples=60, deadline=None)
@given(st.integers(3, 9), st.integers(0, 2**31 - 1))
def test_polygon_fast_path_agrees_with_the_face_projection(m: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    # m tangent half-planes of circles around the origin: a bounded convex cell when the normals
    # spread over the circle (otherwise the general path runs anyway; both must agree).
    ang = np.sort(rng.uniform(0, 2 * np.pi, m))
    A = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    b = rng.uniform(0.3, 2.0, m)
    x = rng.uniform(-4, 4, (40, 2))
    fast = polytope_distance(x, (A, b))
    outside = np.max(x @ A.T - b, axis=1) > 0
    np.testing.assert_allclose(fast[outside], _distance_by_faces(x[outside], A, b), atol=1e-9)
    assert np.all(fast[~outside] == 0.0)


def test_unbounded_planar_cells_use_the_general_path() -> None:
    half_plane = (np.array([[1.0, 0.0]]), np.array([1.0]))
    wedge = (np.array([[-1.0, 0.0], [0.0, -1.0], [-1.0, -1.0]]), np.array([0.0, 0.0, -1.0]))
    np.testing.assert_allclose(polytope_distance([[3.0, 7.0]], half_plane), [2.0])
    # x >= 0, y >= 0, x + y >= 1: unbounded with two vertices (1, 0) and (0, 1).
    np.testing.assert_allclose(
        polytope_distance([[0.2, 0.2], [-1.0, 5.0]], wedge), [np.sqrt(2) * 0.3, 1.0]
    )


def test_corridor_depth_is_the_distance_to_the_nearest_cell() -> None:
    cells = [
        _box_cell(np.array([0.0, 0.0]), np.array([2.0, 1.0])),
        _box_cell(np.array([1.5, 0.0]), np.array([2.5, 3.0])),
    ]
    pts = np.array(
        [[1.0, 0.5, -2.0], [2.2, 2.5, -2.0], [0.5, 1.3, -2.0], [3.0, 4.0, -2.0], [2.25, 0.5, 7.0]]
    )
    np.testing.assert_allclose(corridor_depth(pts, cells), [0.0, 0.0, 0.3, np.hypot(0.5, 1.0), 0.0])
    world = World((), 2, 0.1)
    np.testing.assert_array_equal(world.inside_corridor(pts, cells, 0.3 + 1e-9), [1, 1, 1, 0, 1])
    with pytest.raises(ValueError, match="at least one"):
        corridor_depth(pts, [])
    with pytest.raises(ValueError, match="dimension"):
        corridor_depth(pts, [cells[0], _box_cell(np.zeros(3), np.ones(3))])
    with pytest.raises(ValueError, match="tolerance"):
        world.inside_corridor(pts, cells, -1.0)


# --- outlines for the plots ----------------------------------------------------------------------


def test_vertices_and_outlines() -> None:
    V = polytope_vertices(SQUARE)
    assert sorted(map(tuple, V.round(12))) == [(0, 0), (0, 1), (1, 0), (1, 1)]
    half_plane = (np.array([[1.0, 0.0]]), np.array([1.0]))  # x <= 1: unbounded
    assert polytope_vertices(half_plane).shape == (0, 2)
    clipped = polytope_vertices(half_plane, bounds=([-2.0, -2.0], [2.0, 2.0]))
    assert sorted(map(tuple, clipped.round(12))) == [(-2, -2), (-2, 2), (1, -2), (1, 2)]
    cube = _box_cell(np.zeros(3), np.array([1.0, 2.0, 3.0]))
    outline = cell_outline_xy(cube)
    np.testing.assert_allclose(outline, [[0, 0], [1, 0], [1, 2], [0, 2]])
    # Counter-clockwise: positive signed area (shoelace).
    x, y = outline.T
    assert 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) == pytest.approx(2.0)


def test_convex_hull_drops_interior_and_collinear_points() -> None:
    pts = np.array([[0, 0], [2, 0], [1, 0], [2, 2], [0, 2], [1, 1], [0, 1]], dtype=float)
    np.testing.assert_allclose(convex_hull_2d(pts), [[0, 0], [2, 0], [2, 2], [0, 2]])
