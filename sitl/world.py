"""The simulated world's geometric queries: obstacle clearance, contacts and corridor membership.

One place answers "how close is this vehicle to an obstacle", "are two vehicles touching" and "is
this point inside the safe flight corridor chi_free = U_l {x : A_l x <= c_l} (paper eq. 13), and by
how much is it outside". The SITL uses it for collision detection, the metrics for the safety
numbers of a run (eq. 8), the plots for drawing corridor cells.

Conventions. Points are rows, scenario frame (NED), with `dim` or 3 columns. Planar obstacles and
2-D corridors look only at (x, y), so in 3-D they are vertical prisms (a 2-D scenario is flown at
one altitude). Vehicles are balls of radius `vehicle_radius`: a vehicle touches an obstacle when
the clearance of its centre is below the radius, and another vehicle when the centres are closer
than two radii. Vehicle-vehicle distances use every column given (3-D in a run log), because two
vehicles at different altitudes in a planar scenario (take-off, landing) do not touch.

Pure: no I/O, no clocks, no randomness.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.obstacles import Obstacle, obstacles_from_config

Halfspaces = tuple[NDArray[np.float64], NDArray[np.float64]]  # (A (m, d), b (m,)): A x <= b

# Feasibility slack when checking a candidate projection against the faces: the projection lies
# on some faces exactly, and round-off must not reject it.
_FEASIBILITY_TOL = 1e-9
# Face subsets whose normals are (nearly) dependent have no unique intersection; skip them.
_MIN_GRAM_DET = 1e-12


def as_halfspaces(polytope: Any) -> Halfspaces:
    """(A, b) with unit-norm rows from an `(A, b)` pair or any object with `.A` and `.b`.

    Rows are normalised so that a residual a^T x - b is a distance (eq. 14 assumes unit normals);
    an all-zero row is rejected because it is either always or never satisfied.
    """
    if hasattr(polytope, "A") and hasattr(polytope, "b"):
        A, b = polytope.A, polytope.b
    else:
        A, b = polytope
    A = np.asarray(A, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if A.ndim != 2 or A.shape[1] not in (2, 3) or b.shape != (A.shape[0],):
        raise ValueError(f"a polytope needs A (m, 2|3) and b (m,), got {A.shape} and {b.shape}")
    norms = np.linalg.norm(A, axis=1)
    if np.any(norms <= 0) or not (np.all(np.isfinite(A)) and np.all(np.isfinite(b))):
        raise ValueError("a polytope's rows must be finite with non-zero normals")
    return A / norms[:, None], b / norms


def _points(points: ArrayLike, columns: int) -> NDArray[np.float64]:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim == 1:
        p = p[None, :]
    if p.ndim != 2 or p.shape[1] < columns:
        raise ValueError(f"expected points of shape (K, >= {columns}), got {np.shape(points)}")
    return p


def halfspace_excess(points: ArrayLike, polytope: Any) -> NDArray[np.float64]:
    """max_r (a_r^T x - b_r) for each point, (K,): <= 0 inside the polytope.

    With unit normals this is a lower bound on the distance outside (exact when the nearest point
    of the polytope lies inside a face rather than on an edge or vertex).
    """
    A, b = as_halfspaces(polytope)
    p = _points(points, A.shape[1])[:, : A.shape[1]]
    return np.max(p @ A.T - b, axis=1)


def _distance_by_faces(
    x: NDArray[np.float64], A: NDArray[np.float64], b: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Exact distance of outside points x (K, d) to {A y <= b} by face-subset projection."""
    d = A.shape[1]
    tol = _FEASIBILITY_TOL * (1.0 + np.abs(b))
    dist = np.full(len(x), np.inf)
    for k in range(1, min(d, len(A)) + 1):
        for rows in itertools.combinations(range(len(A)), k):
            A_S, b_S = A[list(rows)], b[list(rows)]
            gram = A_S @ A_S.T
            if abs(np.linalg.det(gram)) < _MIN_GRAM_DET:
                continue
            lam = np.linalg.solve(gram, (x @ A_S.T - b_S).T)  # (k, K)
            y = x - lam.T @ A_S
            feasible = np.all(y @ A.T - b <= tol, axis=1)
            dist = np.minimum(dist, np.where(feasible, np.linalg.norm(x - y, axis=1), np.inf))
    return dist


def _distance_to_polygon(x: NDArray[np.float64], ring: NDArray[np.float64]) -> NDArray[np.float64]:
    """Distance of outside points x (K, 2) to a convex polygon with vertices `ring` (V, 2): the
    nearest of its edges (point-to-segment distances)."""
    a, e = ring, np.roll(ring, -1, axis=0) - ring  # edge starts and directions, (V, 2)
    rel = x[:, None, :] - a[None, :, :]  # (K, V, 2)
    s = np.clip(np.sum(rel * e, axis=2) / np.sum(e * e, axis=1), 0.0, 1.0)
    return np.min(np.linalg.norm(rel - s[:, :, None] * e, axis=2), axis=1)


def polytope_distance(points: ArrayLike, polytope: Any) -> NDArray[np.float64]:
    """Euclidean distance from each point to the polytope {x : A x <= b}, (K,); 0 inside.

    Exact. The projection of an outside point lies in the relative interior of some face, whose
    affine hull is the intersection of at most d independent supporting hyperplanes; so in general
    we project onto every such intersection and keep the nearest candidate that satisfies all
    faces (sum_{k<=d} C(m, k) small solves, vectorised over points). A bounded 2-D cell takes the
    faster route of the distance to its polygon's edges. An empty polytope is at distance +inf.
    """
    A, b = as_halfspaces(polytope)
    d = A.shape[1]
    p = _points(points, d)[:, :d]
    best = np.where(np.max(p @ A.T - b, axis=1) <= 0.0, 0.0, np.inf)
    outside = np.nonzero(best > 0)[0]
    if outside.size == 0:
        return best
    ring = convex_hull_2d(polytope_vertices((A, b))) if d == 2 else None
    # A polygon with >= 3 vertices in 2-D is bounded (an unbounded cell has <= 2 vertices).
    bounded = ring is not None and len(ring) >= 3 and _is_bounded_2d(A)
    if bounded:
        best[outside] = _distance_to_polygon(p[outside], ring)
    else:
        best[outside] = _distance_by_faces(p[outside], A, b)
    return best


def _is_bounded_2d(A: NDArray[np.float64]) -> bool:
    """Whether unit normals A (m, 2) positively span the plane (then the cell is bounded): the
    largest angular gap between consecutive normals is below pi."""
    ang = np.sort(np.arctan2(A[:, 1], A[:, 0]))
    gaps = np.diff(np.concatenate([ang, ang[:1] + 2 * np.pi]))
    return bool(gaps.max() < np.pi - 1e-12)


def corridor_depth(points: ArrayLike, polytopes: Sequence[Any]) -> NDArray[np.float64]:
    """Distance of each point outside the union of polytopes (eq. 13), (K,); 0 inside any cell.

    Points inside some cell (cheap residual test) skip the exact distance computation.
    """
    cells = [as_halfspaces(P) for P in polytopes]
    if not cells:
        raise ValueError("a corridor needs at least one polytope")
    dims = {A.shape[1] for A, _ in cells}
    if len(dims) != 1:
        raise ValueError(f"corridor cells disagree on the dimension: {sorted(dims)}")
    p = _points(points, dims.pop())
    inside = np.zeros(len(p), dtype=bool)
    for cell in cells:
        inside |= halfspace_excess(p, cell) <= 0.0
    depth = np.zeros(len(p))
    rest = np.nonzero(~inside)[0]
    if rest.size:
        depth[rest] = np.min([polytope_distance(p[rest], cell) for cell in cells], axis=0)
    return depth


def polytope_vertices(
    polytope: Any, bounds: tuple[ArrayLike, ArrayLike] | None = None
) -> NDArray[np.float64]:
    """Vertices of {x : A x <= b} (optionally intersected with the box `bounds` = (lo, hi)), (V, d).

    Every d-subset of faces is intersected and the feasible points kept; an unbounded cell needs
    `bounds` to have vertices at all. Duplicates (degenerate vertices) are merged. Empty -> (0, d).
    """
    A, b = as_halfspaces(polytope)
    d = A.shape[1]
    if bounds is not None:
        lo = np.broadcast_to(np.asarray(bounds[0], dtype=np.float64), (d,))
        hi = np.broadcast_to(np.asarray(bounds[1], dtype=np.float64), (d,))
        eye = np.eye(d)
        A = np.vstack([A, eye, -eye])
        b = np.concatenate([b, hi, -lo])
    tol = _FEASIBILITY_TOL * (1.0 + np.abs(b))
    verts: list[NDArray[np.float64]] = []
    for rows in itertools.combinations(range(len(A)), d):
        A_S = A[list(rows)]
        if abs(np.linalg.det(A_S)) < _MIN_GRAM_DET:
            continue
        v = np.linalg.solve(A_S, b[list(rows)])
        if np.all(A @ v - b <= tol):
            verts.append(v)
    if not verts:
        return np.zeros((0, d))
    V = np.array(verts)
    # Merge vertices where more than d faces meet (they come out once per face subset).
    _, keep = np.unique(np.round(V, 9), axis=0, return_index=True)
    return V[np.sort(keep)]


def convex_hull_2d(points: ArrayLike) -> NDArray[np.float64]:
    """Counter-clockwise convex hull of planar points (Andrew's monotone chain), (H, 2)."""
    p = np.unique(np.round(np.asarray(points, dtype=np.float64).reshape(-1, 2), 12), axis=0)
    if len(p) <= 2:
        return p

    def cross(o: NDArray[np.float64], a: NDArray[np.float64], c: NDArray[np.float64]) -> float:
        return float((a[0] - o[0]) * (c[1] - o[1]) - (a[1] - o[1]) * (c[0] - o[0]))

    def half(seq: Iterable[NDArray[np.float64]]) -> list[NDArray[np.float64]]:
        chain: list[NDArray[np.float64]] = []
        for q in seq:
            while len(chain) >= 2 and cross(chain[-2], chain[-1], q) <= 0:
                chain.pop()
            chain.append(q)
        return chain

    lower, upper = half(p), half(p[::-1])
    return np.array(lower[:-1] + upper[:-1])


def cell_outline_xy(
    polytope: Any, bounds: tuple[ArrayLike, ArrayLike] | None = None
) -> NDArray[np.float64]:
    """The cell's outline in the (x, y) plane, counter-clockwise, (H, 2).

    2-D cells give their polygon; 3-D cells their top view (the xy hull of the vertices).
    """
    return convex_hull_2d(polytope_vertices(polytope, bounds)[:, :2])


@dataclass(frozen=True, slots=True, eq=False)
class World:
    """Static obstacles plus the vehicle contact radius of one scenario."""

    obstacles: tuple[Obstacle, ...]
    dim: int  # 2 (planar scenario) or 3
    vehicle_radius: float  # m, contact radius of every vehicle

    def __post_init__(self) -> None:
        object.__setattr__(self, "obstacles", tuple(self.obstacles))
        if self.dim not in (2, 3):
            raise ValueError(f"dim must be 2 or 3, got {self.dim}")
        if not (np.isfinite(self.vehicle_radius) and self.vehicle_radius >= 0):
            raise ValueError(f"vehicle_radius must be >= 0, got {self.vehicle_radius}")

    @classmethod
    def from_config(cls, cfg: Any) -> World:
        """The world of a `ScenarioConfig`: its obstacles, dimension and vehicle radius."""
        return cls(obstacles_from_config(cfg), cfg.swarm.dim, cfg.swarm.vehicle_radius_m)

    # --- obstacles ---------------------------------------------------------------------------

    def obstacle_clearances(self, points: ArrayLike) -> NDArray[np.float64]:
        """Signed distance of each point to each obstacle, (K, n_obstacles), m (< 0 inside)."""
        p = _points(points, self.dim)
        if not self.obstacles:
            return np.zeros((len(p), 0))
        return np.stack([ob.signed_distance(p) for ob in self.obstacles], axis=1)

    def clearance(self, points: ArrayLike) -> NDArray[np.float64]:
        """Signed distance of each point to the nearest obstacle, (K,); +inf with no obstacles."""
        per = self.obstacle_clearances(points)
        return np.min(per, axis=1) if per.shape[1] else np.full(len(per), np.inf)

    def nearest_obstacle(self, points: ArrayLike) -> NDArray[np.int64]:
        """Index of the nearest obstacle of each point, (K,); -1 with no obstacles."""
        per = self.obstacle_clearances(points)
        if not per.shape[1]:
            return np.full(len(per), -1, dtype=np.int64)
        return np.argmin(per, axis=1).astype(np.int64)

    def obstacle_contacts(self, points: ArrayLike) -> NDArray[np.bool_]:
        """Whether each vehicle centre is closer than the vehicle radius to an obstacle, (K,)."""
        return self.clearance(points) < self.vehicle_radius

    # --- vehicles ----------------------------------------------------------------------------

    def pair_distances(self, positions: ArrayLike) -> NDArray[np.float64]:
        """Centre distances of every vehicle pair, (V, V), +inf on the diagonal."""
        p = _points(positions, self.dim)
        dist = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=2)
        np.fill_diagonal(dist, np.inf)
        return dist

    def vehicle_contacts(self, positions: ArrayLike) -> list[tuple[int, int]]:
        """Pairs (i, j), i < j, whose centres are closer than two vehicle radii."""
        dist = self.pair_distances(positions)
        i, j = np.nonzero(np.triu(dist < 2.0 * self.vehicle_radius, k=1))
        return [(int(a), int(c)) for a, c in zip(i, j, strict=True)]

    def min_pair_distance(self, positions: ArrayLike, chunk: int = 256) -> NDArray[np.float64]:
        """Smallest centre distance between two vehicles at each time, positions (T, V, d) -> (T,).

        Chunked over time so that a large swarm does not build a (T, V, V) array at once. NaN
        samples (a vehicle without data) are ignored; +inf when fewer than two vehicles remain.
        """
        p = np.asarray(positions, dtype=np.float64)
        if p.ndim != 3 or p.shape[2] < self.dim:
            raise ValueError(f"expected positions (T, V, >= {self.dim}), got {p.shape}")
        out = np.full(p.shape[0], np.inf)
        iu = np.triu_indices(p.shape[1], k=1)
        for s in range(0, p.shape[0], chunk):
            q = p[s : s + chunk]
            dist = np.linalg.norm(q[:, :, None, :] - q[:, None, :, :], axis=3)[:, iu[0], iu[1]]
            dist = np.where(np.isnan(dist), np.inf, dist)
            if dist.shape[1]:
                out[s : s + chunk] = np.min(dist, axis=1)
        return out

    # --- corridor ----------------------------------------------------------------------------

    def corridor_depth(self, points: ArrayLike, polytopes: Sequence[Any]) -> NDArray[np.float64]:
        """Distance of each point outside the corridor (union of `polytopes`), (K,); 0 inside."""
        return corridor_depth(points, polytopes)

    def inside_corridor(
        self, points: ArrayLike, polytopes: Sequence[Any], tolerance_m: float = 0.0
    ) -> NDArray[np.bool_]:
        """Whether each point is inside the corridor, or outside by at most `tolerance_m`, (K,)."""
        if not tolerance_m >= 0:
            raise ValueError(f"tolerance_m must be >= 0, got {tolerance_m}")
        return corridor_depth(points, polytopes) <= tolerance_m


__all__ = [
    "Halfspaces",
    "World",
    "as_halfspaces",
    "cell_outline_xy",
    "convex_hull_2d",
    "corridor_depth",
    "halfspace_excess",
    "polytope_distance",
    "polytope_vertices",
]
