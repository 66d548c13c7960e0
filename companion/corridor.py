"""Safe Flight Corridor: convex polytopes around the guidance path (paper eq. 13) and their
tightening by the formation size (eq. 14).

Convention, fixed once: `Polytope(A, b)` is {x : A @ x <= b}; A has shape (m, dim), rows are
outward unit normals (normalised on construction), so shrinking every face by a distance delta is
simply b - delta.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from companion.arrays import clamp, frozen_array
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

    @classmethod
    def _of_unit(cls, A: NDArray[np.float64], b: NDArray[np.float64]) -> Polytope:
        """A polytope from rows that are unit normals already (box faces, tangent planes, a
        shrunk cell's): without __post_init__'s checks and normalisation (16 -> 1.4 us a cell;
        a replan builds 6-16)."""
        out = object.__new__(cls)
        object.__setattr__(out, "A", A if not A.flags.writeable else frozen_array(A))
        object.__setattr__(out, "b", frozen_array(b))
        return out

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
        return Polytope._of_unit(self.A, self.b - float(delta))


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
        s = 0.0 if dk < 1e-18 else float(clamp((ob.center - a[:k]) @ abk / dk, 0.0, 1.0))
        p = a + s * ab
        return p, ob.closest_point(p[None, :])[0]
    if isinstance(ob, Ground):  # the segment's lowest end touches first
        p = a if a[2] >= b[2] else b
        return p, ob.closest_point(p[None, :])[0]
    p = 0.5 * (a + b)
    q = ob.closest_point(p[None, :])[0]
    for _ in range(60):
        s = 0.0 if denom < 1e-18 else float(clamp((q - a) @ ab / denom, 0.0, 1.0))
        p_new = a + s * ab
        q = ob.closest_point(p_new[None, :])[0]
        if np.linalg.norm(p_new - p) < 1e-9:
            break
        p = p_new
    return p, q


def _bounding_faces(
    a: NDArray[np.float64], b: NDArray[np.float64], inflation: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Each segment's axis-aligned bounding box inflated by `inflation`, as 2*dim half-spaces:
    the normals (2 dim, dim), shared, and the right-hand sides (L, 2 dim) of segments (L, dim)."""
    eye = np.eye(a.shape[1])
    rhs = np.concatenate([np.maximum(a, b) + inflation, -(np.minimum(a, b) - inflation)], axis=1)
    return np.vstack([eye, -eye]), rhs


@dataclass(frozen=True, slots=True)
class _Balls:
    """Every circle and sphere of a field as arrays, for batched closest pairs and exclusion.

    A circle is a vertical prism in 3-D: only (x, y) count, and a face with a z component never
    excludes it. Centres are zero-padded to the world's dim.
    """

    centers: NDArray[np.float64]  # (B, dim)
    radii: NDArray[np.float64]  # (B,)
    axes: NDArray[np.bool_]  # (B, dim) the axes that count: (x, y) for circles, all for spheres

    @classmethod
    def of(cls, field: ObstacleField, dim: int) -> _Balls:
        """The field's merged balls (`ObstacleField.ball_c`), padded to the world's dim."""
        k = field.ball_c.shape[1]
        centers = np.zeros((len(field.ball_r), dim))
        centers[:, :k] = field.ball_c
        axes = np.zeros((len(field.ball_r), dim), dtype=bool)
        axes[:, :k] = field.ball_axes
        return cls(centers, field.ball_r, axes)

    def closest_pairs(
        self, a: NDArray[np.float64], b: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """For segments (L, dim) and every ball: distance (L, B), closest point on the segment
        and closest point on the ball (L, B, dim)."""
        ab = (b - a)[:, None, :]
        abk = ab * self.axes  # (L, B, dim)
        dk = (abk * abk).sum(-1)
        s = clamp(((self.centers - a[:, None, :]) * abk).sum(-1) / np.maximum(dk, 1e-18), 0, 1)
        s = np.where(dk < 1e-18, 0.0, s)
        p = a[:, None, :] + s[..., None] * ab
        diff = (p - self.centers) * self.axes
        dist = np.sqrt((diff * diff).sum(-1))
        on_ball = self.centers + diff / np.maximum(dist, 1e-12)[..., None] * self.radii[:, None]
        return dist - self.radii, p, np.where(self.axes, on_ball, p)

    def support(self, normals: NDArray[np.float64]) -> NDArray[np.float64]:
        """max over each ball of n . x for each face normal (F, dim) -> (F, B); -inf for a prism
        and a face that is not vertical (the prism reaches past it)."""
        flat = np.sqrt(normals[:, 0] ** 2 + normals[:, 1] ** 2)[:, None]  # |n_xy|
        full = np.sqrt((normals * normals).sum(1))[:, None]
        prism = ~self.axes.all(axis=1)  # (B,)
        out = normals @ self.centers.T - self.radii * np.where(prism, flat, full)
        if normals.shape[1] > 2:
            out = np.where(prism & (np.abs(normals[:, 2:3]) > 1e-12), -np.inf, out)
        return out


def _ball_pair(
    c: NDArray[np.float64], r: float, k: int, a: NDArray[np.float64], b: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Closest points between [a, b] and one ball over the first k axes."""
    ab = b - a
    dk = float(ab[:k] @ ab[:k])
    s = 0.0 if dk < 1e-18 else float(clamp((c[:k] - a[:k]) @ ab[:k] / dk, 0.0, 1.0))
    p = a + s * ab
    diff = p[:k] - c[:k]
    q = p.copy()
    q[:k] = c[:k] + diff / max(float(np.linalg.norm(diff)), 1e-12) * r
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
    return _cells(np.atleast_2d(a), np.atleast_2d(b), field, inflation, keep)[0]


def _cells(
    a: NDArray[np.float64],
    b: NDArray[np.float64],
    field: ObstacleField,
    inflation: float,
    keep: tuple[NDArray[np.float64], float] | None,
) -> list[Polytope]:
    """`segment_polytope` for segments (L, dim), `keep` applying to the first: the geometry
    that does not depend on earlier cuts (closest pairs, the box's exclusions) in one batch."""
    L, dim = a.shape
    A0, rhs0 = _bounding_faces(a, b, inflation)
    if keep is not None:  # the box is artificial: widen it wherever a ball would not fit
        rhs0[0] = np.maximum(rhs0[0], (np.atleast_2d(keep[0]) @ A0.T).max(axis=0) + keep[1])
    balls = _Balls.of(field, dim)
    others = [ob for ob in field.obstacles if not isinstance(ob, Circle | Sphere)]
    ball_dist, ball_p, ball_q = balls.closest_pairs(a, b)
    box_gone = np.any(balls.support(A0)[None] >= rhs0[:, :, None], axis=1)  # (L, B)
    cells = []
    for i in range(L):
        other_pairs = [_closest_pair(ob, a[i], b[i]) for ob in others]
        dists = np.concatenate([ball_dist[i], [np.linalg.norm(q - p) for p, q in other_pairs]])
        cells.append(
            _cut(
                a[i], b[i], A0, rhs0[i], balls, box_gone[i], ball_p[i], ball_q[i], others,
                other_pairs, np.argsort(dists, kind="stable"), keep if i == 0 else None,
            )
        )  # fmt: skip
    return cells


def _cut(
    a: NDArray[np.float64],
    b: NDArray[np.float64],
    A0: NDArray[np.float64],
    rhs0: NDArray[np.float64],
    balls: _Balls,
    ball_gone: NDArray[np.bool_],
    ball_p: NDArray[np.float64],
    ball_q: NDArray[np.float64],
    others: list[Obstacle],
    other_pairs: list[Pair],
    order: NDArray[np.int64],
    keep: tuple[NDArray[np.float64], float] | None,
) -> Polytope:
    """The greedy cutting of one cell, obstacles in `order` (nearest first; balls are indexed
    first, then `others`)."""
    dim = len(a)
    rows = np.zeros((len(A0) + len(order), dim))
    rhss = np.zeros(len(rows))
    rows[: len(A0)], rhss[: len(A0)] = A0, rhs0
    count = len(A0)
    ball_gone = ball_gone.copy()
    n_balls = len(balls.radii)
    for idx in order:
        j = int(idx)
        if j < n_balls:
            if ball_gone[j]:
                continue
            p, q = ball_p[j], ball_q[j]
            c, r, k = balls.centers[j], float(balls.radii[j]), int(balls.axes[j].sum())

            def pair_for(x: NDArray[np.float64], y: NDArray[np.float64], c=c, r=r, k=k) -> Pair:
                return _ball_pair(c, r, k, x, y)
        else:
            ob = others[j - n_balls]
            if np.any(min_along(ob, rows[:count]) >= rhss[:count]):
                continue
            p, q = other_pairs[j - n_balls]

            def pair_for(x: NDArray[np.float64], y: NDArray[np.float64], ob=ob) -> Pair:
                return _closest_pair(ob, x, y)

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
        if n_balls:
            ball_gone |= balls.support(normal[None])[0] >= rhs
    return Polytope._of_unit(rows[:count], rhss[:count])  # box faces and tangents: unit rows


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
    a, b = w[:-1], w[1:]
    if extension > 0:
        a, b = _stretched(a, b, field, extension, clearance)
    return Corridor(tuple(_cells(a, b, field, inflation, keep)))


def _stretched(
    a: NDArray[np.float64],
    b: NDArray[np.float64],
    field: ObstacleField,
    ext: float,
    clearance: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Segments [a, b] (L, dim) lengthened by up to `ext` at each end while the added pieces keep
    `clearance`: every candidate (each segment and end, ext halved down to ~2 cm) in one batched
    clearance query."""
    length = np.linalg.norm(b - a, axis=1)
    u = (b - a) / np.maximum(length, 1e-9)[:, None]
    steps = ext * 0.5 ** np.arange(int(np.log2(max(ext, 0.02) / 0.02)) + 1)  # longest first
    starts = np.stack([a, b], axis=1)  # (L, 2 ends, dim)
    signs = np.array([-1.0, 1.0])[None, :, None, None]  # a moves back, b moves on
    ends = starts[:, :, None, :] + signs * steps[None, None, :, None] * u[:, None, None, :]
    flat = np.broadcast_to(starts[:, :, None, :], ends.shape).reshape(-1, a.shape[1])
    ok = (field.segment_clearance(flat, ends.reshape(-1, a.shape[1])) >= clearance).reshape(
        ends.shape[:3]
    )
    ok &= (length >= 1e-9)[:, None, None]
    first = np.argmax(ok, axis=2)  # the longest extension that keeps clearance, per end
    pick = np.take_along_axis(ends, first[:, :, None, None], axis=2)[:, :, 0, :]
    out = np.where(ok.any(axis=2)[:, :, None], pick, starts)
    return out[:, 0], out[:, 1]


def polytopes_intersect(p: Polytope, q: Polytope) -> bool:
    """Whether two polytopes share a point (a small LP)."""
    from scipy.optimize import linprog  # noqa: PLC0415 - only tests and diagnostics need it

    A = np.vstack([p.A, q.A])
    b = np.concatenate([p.b, q.b])
    res = linprog(np.zeros(p.dim), A_ub=A, b_ub=b, bounds=[(None, None)] * p.dim, method="highs")
    return bool(res.status == 0)
