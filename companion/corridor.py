"""Safe Flight Corridor: convex polytopes around the guidance path (paper eq. 13) and their
tightening by the formation size (eq. 14).

Convention, fixed once: `Polytope(A, b)` is {x : A @ x <= b}; A has shape (m, dim), rows are
outward unit normals (normalised on construction), so shrinking every face by a distance delta is
simply b - delta.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from companion.arrays import frozen_array
from companion.obstacles import Circle, Ground, Obstacle, ObstacleField, Sphere, min_along


@dataclass(frozen=True, slots=True, eq=False)
class Polytope:
    """{x : A @ x <= b}, rows of A outward unit normals."""

    A: NDArray[np.float64]  # (m, dim)
    b: NDArray[np.float64]  # (m,)

    def __post_init__(self) -> None:
        A = np.asarray(self.A, dtype=np.float64)
        if A.ndim != 2 or A.shape[0] == 0:
            raise ValueError(f"A must be (m, dim) with m >= 1, got shape {A.shape}")
        norms = np.linalg.norm(A, axis=1)
        if not np.all(norms > 1e-12):
            raise ValueError("every half-space needs a non-zero normal")
        object.__setattr__(self, "A", frozen_array(A / norms[:, None], A.shape))
        object.__setattr__(
            self, "b", frozen_array(np.asarray(self.b, float) / norms, (A.shape[0],))
        )

    @property
    def dim(self) -> int:
        return int(self.A.shape[1])

    def excursion(self, points: NDArray[np.float64]) -> NDArray[np.float64]:
        """Signed distance-like excursion max_r (a_r . x - b_r): <= 0 inside, (K,)."""
        return np.max(np.atleast_2d(points) @ self.A.T - self.b, axis=1)

    def contains(self, points: NDArray[np.float64], tol: float = 0.0) -> NDArray[np.bool_]:
        return self.excursion(points) <= tol

    def shrunk(self, delta: float) -> Polytope:
        """Every face moved inward by `delta` metres (eq. 14 with unit normals)."""
        return Polytope(self.A, self.b - delta)


@dataclass(frozen=True, slots=True, eq=False)
class Corridor:
    """chi_free = union of polytopes; polytope m belongs to trajectory segment m."""

    polytopes: tuple[Polytope, ...]

    def excursion(self, points: NDArray[np.float64]) -> NDArray[np.float64]:
        """How far each point lies outside the union (<= 0 inside some polytope), (K,)."""
        return np.min([p.excursion(points) for p in self.polytopes], axis=0)

    def contains(self, points: NDArray[np.float64], tol: float = 0.0) -> NDArray[np.bool_]:
        return self.excursion(points) <= tol

    def shrunk(self, delta: float) -> Corridor:
        return Corridor(tuple(p.shrunk(delta) for p in self.polytopes))

    @property
    def max_faces(self) -> int:
        return max(p.A.shape[0] for p in self.polytopes)


def _closest_pair(
    ob: Obstacle, a: NDArray[np.float64], b: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Closest points (on segment [a, b], on the obstacle); closed form for round shapes, else
    alternating projections (convex sets, so they converge to the closest pair)."""
    ab = b - a
    denom = float(ab @ ab)
    if isinstance(ob, Circle | Sphere):
        k = ob.center.shape[0]  # a circle is a vertical prism: only (x, y) count
        abk = ab[:k]
        dk = float(abk @ abk)
        s = 0.0 if dk < 1e-18 else float(np.clip((ob.center - a[:k]) @ abk / dk, 0.0, 1.0))
        p = a + s * ab
        return p, ob.closest_point(p[None, :])[0]
    if isinstance(ob, Ground):  # the segment's lowest end touches first
        p = a if a[2] >= b[2] else b
        return p, ob.closest_point(p[None, :])[0]
    p = 0.5 * (a + b)
    q = ob.closest_point(p[None, :])[0]
    for _ in range(60):
        s = 0.0 if denom < 1e-18 else float(np.clip((q - a) @ ab / denom, 0.0, 1.0))
        p_new = a + s * ab
        q = ob.closest_point(p_new[None, :])[0]
        if np.linalg.norm(p_new - p) < 1e-9:
            break
        p = p_new
    return p, q


def _bounding_faces(
    a: NDArray[np.float64], b: NDArray[np.float64], inflation: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The segment's axis-aligned bounding box inflated by `inflation`, as 2*dim half-spaces."""
    dim = a.shape[0]
    eye = np.eye(dim)
    A = np.vstack([eye, -eye])
    b_ = np.concatenate([np.maximum(a, b) + inflation, -(np.minimum(a, b) - inflation)])
    return A, b_


def _round_pairs(
    field: ObstacleField, a: NDArray[np.float64], b: NDArray[np.float64]
) -> list[tuple[float, NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], float, int]]:
    """Closest pairs between [a, b] and every circle / sphere at once:
    (distance, point on segment, point on obstacle, centre, radius, axes used)."""
    out = []
    ab = b - a
    for centers, radii, k in (
        (field.circle_c, field.circle_r, 2),
        (field.sphere_c, field.sphere_r, 3),
    ):
        if not len(radii):
            continue
        abk = ab[:k]
        dk = float(abk @ abk)
        s = np.zeros(len(radii)) if dk < 1e-18 else np.clip((centers - a[:k]) @ abk / dk, 0.0, 1.0)
        p = a[None, :] + s[:, None] * ab[None, :]
        diff = p[:, :k] - centers
        dist = np.linalg.norm(diff, axis=1)
        q = p.copy()
        q[:, :k] = centers + diff / np.maximum(dist, 1e-12)[:, None] * radii[:, None]
        for i in range(len(radii)):
            out.append((float(dist[i] - radii[i]), p[i], q[i], centers[i], float(radii[i]), k))
    return out


def _ball_pair(
    c: NDArray[np.float64], r: float, k: int, a: NDArray[np.float64], b: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Closest points between [a, b] and one ball over the first k axes."""
    ab = b - a
    dk = float(ab[:k] @ ab[:k])
    s = 0.0 if dk < 1e-18 else float(np.clip((c - a[:k]) @ ab[:k] / dk, 0.0, 1.0))
    p = a + s * ab
    diff = p[:k] - c
    q = p.copy()
    q[:k] = c + diff / max(float(np.linalg.norm(diff)), 1e-12) * r
    return p, q


Pair = tuple[NDArray[np.float64], NDArray[np.float64]]


def segment_polytope(
    a: NDArray[np.float64],
    b: NDArray[np.float64],
    field: ObstacleField,
    inflation: float,
    keep: tuple[NDArray[np.float64], float] | None = None,
) -> Polytope:
    """One corridor cell: the inflated box of [a, b] cut by a separating half-space per obstacle
    that still reaches into it, nearest obstacle first (eq. 13).

    Each cut is the tangent plane at the obstacle's point closest to the segment, so the cell
    keeps the whole segment and the obstacle lies entirely on the other side. An obstacle that
    an earlier face already excludes adds no face.

    `keep` = (points (K, dim), radius): balls the cell must hold — the formation flying now, at
    the start of a replan (points[0] is where the leg starts). A cut that would pass closer to
    them is replaced by the tangent plane for a shorter piece of the segment from points[0] (down
    to that point itself): the cell gives up some of the leg rather than the vehicles on it.
    """
    A0, rhs0 = _bounding_faces(a, b, inflation)
    if keep is not None:  # the box is artificial: widen it wherever a ball would not fit
        rhs0 = np.maximum(rhs0, (np.atleast_2d(keep[0]) @ A0.T).max(axis=0) + keep[1])
    dim = len(a)
    rows = np.zeros((len(A0) + len(field.obstacles), dim))
    rhss = np.zeros(len(rows))
    rows[: len(A0)], rhss[: len(A0)] = A0, rhs0
    count = len(A0)
    # (distance, closest pair, exclusion test, pair for another segment) for every obstacle
    candidates: list[
        tuple[
            float,
            Pair,
            Callable[[int], bool],
            Callable[[NDArray[np.float64], NDArray[np.float64]], Pair],
        ]
    ] = []
    for dist, p, q, c, r, k in _round_pairs(field, a, b):

        def excluded(n: int, c: NDArray[np.float64] = c, r: float = r, k: int = k) -> bool:
            R = rows[:n]
            support = R[:, :k] @ c - r * np.linalg.norm(R[:, :k], axis=1)
            if k < dim:  # a circle is a vertical prism: faces with a z component never exclude it
                support = np.where(np.abs(R[:, 2]) > 1e-12, -np.inf, support)
            return bool(np.any(support >= rhss[:n]))

        def ball(x: NDArray[np.float64], y: NDArray[np.float64], c=c, r=r, k=k) -> Pair:
            return _ball_pair(c, r, k, x, y)

        candidates.append((dist, (p, q), excluded, ball))
    for ob in field.obstacles:
        if isinstance(ob, Circle | Sphere):
            continue  # done above, in closed form
        p, q = _closest_pair(ob, a, b)

        def excluded_other(n: int, ob: Obstacle = ob) -> bool:
            return bool(np.any(min_along(ob, rows[:n]) >= rhss[:n]))

        def other(x: NDArray[np.float64], y: NDArray[np.float64], ob: Obstacle = ob) -> Pair:
            return _closest_pair(ob, x, y)

        candidates.append((float(np.linalg.norm(q - p)), (p, q), excluded_other, other))
    candidates.sort(key=lambda c: c[0])
    for _, (p, q), excluded, pair_for in candidates:
        if excluded(count):
            continue
        normal, rhs = _tangent(p, q, a, b)
        if keep is not None:
            pts = np.atleast_2d(keep[0])
            if np.min(rhs - pts @ normal) < keep[1]:
                for frac in (0.5, 0.25, 0.12, 0.06, 0.0):
                    p2, q2 = pair_for(pts[0], pts[0] + frac * (b - pts[0]))
                    n2, r2 = _tangent(p2, q2, a, b)
                    if np.min(r2 - pts @ n2) >= keep[1] or frac == 0.0:
                        normal, rhs = n2, r2
                        break
        rows[count], rhss[count] = normal, rhs
        count += 1
    return Polytope(rows[:count], rhss[:count])


def _tangent(
    p: NDArray[np.float64], q: NDArray[np.float64], a: NDArray[np.float64], b: NDArray[np.float64]
) -> tuple[NDArray[np.float64], float]:
    """The half-space through q facing away from p: {x : n . x <= n . q}, n = (q - p)/|q - p|."""
    normal = q - p
    length = float(np.linalg.norm(normal))
    if length < 1e-9:
        raise ValueError(f"segment {a.tolist()} -> {b.tolist()} touches an obstacle")
    normal = normal / length
    return normal, float(normal @ q)


def build_corridor(
    waypoints: NDArray[np.float64],
    field: ObstacleField,
    inflation: float,
    extension: float = 0.0,
    clearance: float = 0.0,
    keep: tuple[NDArray[np.float64], float] | None = None,
) -> Corridor:
    """One polytope per leg of the waypoint polyline (L legs -> L cells). Consecutive cells share
    the waypoint between them, so they overlap.

    Each leg is first stretched by up to `extension` at both ends along its own direction, as far
    as the stretched part keeps `clearance` (halving until it does). Without it the box faces
    across the track sit only `inflation` beyond the leg's ends; tightened by zeta d they cut
    the along-track room a segment needs and bound d_k for no obstacle's sake — and the first
    cell would end right at the leader, leaving no room for followers trailing behind it.
    `keep` is passed to the first cell (see `segment_polytope`).
    """
    w = np.asarray(waypoints, float)
    cells = []
    for i in range(len(w) - 1):
        a, b = w[i], w[i + 1]
        if extension > 0:
            a, b = _stretched(a, b, field, extension, clearance)
        cells.append(segment_polytope(a, b, field, inflation, keep if i == 0 else None))
    return Corridor(tuple(cells))


def _stretched(
    a: NDArray[np.float64],
    b: NDArray[np.float64],
    field: ObstacleField,
    ext: float,
    clearance: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """[a, b] lengthened by up to `ext` at each end while the added pieces keep `clearance`."""
    length = float(np.linalg.norm(b - a))
    if length < 1e-9:
        return a, b
    u = (b - a) / length
    # every candidate (each end, ext halved down to ~2 cm) in one batched clearance query
    steps = ext * 0.5 ** np.arange(int(np.log2(max(ext, 0.02) / 0.02)) + 1)
    starts = np.vstack([np.repeat(a[None], len(steps), 0), np.repeat(b[None], len(steps), 0)])
    signs = np.r_[-np.ones(len(steps)), np.ones(len(steps))]
    ends = starts + (signs * np.tile(steps, 2))[:, None] * u
    ok = (field.segment_clearance(starts, ends) >= clearance).reshape(2, len(steps))
    out = []
    for side, p in enumerate((a, b)):
        hit = np.flatnonzero(ok[side])  # the longest extension that keeps clearance
        out.append(ends[side * len(steps) + hit[0]] if hit.size else p)
    return out[0], out[1]


def polytopes_intersect(p: Polytope, q: Polytope) -> bool:
    """Whether two polytopes share a point (a small LP)."""
    from scipy.optimize import linprog  # noqa: PLC0415 - only tests and diagnostics need it

    A = np.vstack([p.A, q.A])
    b = np.concatenate([p.b, q.b])
    res = linprog(np.zeros(p.dim), A_ub=A, b_ub=b, bounds=[(None, None)] * p.dim, method="highs")
    return bool(res.status == 0)
