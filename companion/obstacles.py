"""Static obstacles of a scenario: signed distance and closest points (chi in eq. 12).

Shapes work on points with 2 or 3 columns (scenario frame, NED). A planar shape (circle, 2-D box)
only looks at (x, y), so in 3-D it is an infinite vertical prism, which is what a 2-D scenario flown
at one altitude means. Sphere, finite cylinder and 3-D box need three columns.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np
from numpy.typing import NDArray

from companion.arrays import clamp, frozen_array

if TYPE_CHECKING:
    from companion.config import ScenarioConfig


class Obstacle(Protocol):
    """A closed set; `signed_distance` is negative inside, zero on the boundary."""

    def signed_distance(self, points: NDArray[np.float64]) -> NDArray[np.float64]: ...

    def closest_point(self, points: NDArray[np.float64]) -> NDArray[np.float64]: ...


def _ball_distance(
    q: NDArray[np.float64], center: NDArray[np.float64], r: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Signed distance to a ball and the closest boundary point, for points q (K, d)."""
    diff = q - center
    dist = np.linalg.norm(diff, axis=1)
    # A point at the exact centre has no direction; any boundary point is closest.
    safe = np.where(dist > 1e-12, dist, 1.0)[:, None]
    unit = np.where(dist[:, None] > 1e-12, diff / safe, np.eye(q.shape[1])[0])
    return dist - r, center + unit * r


def _box_distance(
    q: NDArray[np.float64], lo: NDArray[np.float64], hi: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Signed distance to an axis-aligned box and the closest boundary point."""
    clamped = clamp(q, lo, hi)
    outside = np.linalg.norm(q - clamped, axis=1)
    # Inside: distance to the nearest face, and the closest point is on that face.
    to_lo, to_hi = q - lo, hi - q
    face = np.minimum(to_lo, to_hi)
    axis = np.argmin(face, axis=1)
    inside_depth = face[np.arange(len(q)), axis]
    is_inside = outside <= 0.0
    closest = clamped.copy()
    rows = np.nonzero(is_inside)[0]
    if rows.size:
        ax = axis[rows]
        use_lo = to_lo[rows, ax] <= to_hi[rows, ax]
        closest[rows, ax] = np.where(use_lo, lo[ax], hi[ax])
    return np.where(is_inside, -inside_depth, outside), closest


@dataclass(frozen=True, slots=True, eq=False)
class Circle:
    """Disc in the horizontal plane; in 3-D an infinite vertical cylinder."""

    center: NDArray[np.float64]  # (2,), m
    radius: float  # m

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", frozen_array(self.center, (2,)))
        if not self.radius > 0:
            raise ValueError(f"radius must be > 0, got {self.radius}")

    def signed_distance(self, points: NDArray[np.float64]) -> NDArray[np.float64]:
        return _ball_distance(np.asarray(points)[:, :2], self.center, self.radius)[0]

    def closest_point(self, points: NDArray[np.float64]) -> NDArray[np.float64]:
        p = np.array(points, dtype=np.float64)
        p[:, :2] = _ball_distance(p[:, :2], self.center, self.radius)[1]
        return p


@dataclass(frozen=True, slots=True, eq=False)
class Sphere:
    center: NDArray[np.float64]  # (3,), m, NED
    radius: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", frozen_array(self.center, (3,)))
        if not self.radius > 0:
            raise ValueError(f"radius must be > 0, got {self.radius}")

    def signed_distance(self, points: NDArray[np.float64]) -> NDArray[np.float64]:
        return _ball_distance(np.asarray(points), self.center, self.radius)[0]

    def closest_point(self, points: NDArray[np.float64]) -> NDArray[np.float64]:
        return _ball_distance(np.asarray(points, dtype=np.float64), self.center, self.radius)[1]


@dataclass(frozen=True, slots=True, eq=False)
class Box:
    """Axis-aligned box; with 2-D bounds an infinite vertical prism."""

    lo: NDArray[np.float64]  # (2,) or (3,), m
    hi: NDArray[np.float64]

    def __post_init__(self) -> None:
        object.__setattr__(self, "lo", frozen_array(self.lo, (None,)))
        object.__setattr__(self, "hi", frozen_array(self.hi, self.lo.shape))
        if self.lo.shape[0] not in (2, 3) or not np.all(self.lo < self.hi):
            raise ValueError(f"box needs lo < hi in 2 or 3 axes, got {self.lo} .. {self.hi}")

    def signed_distance(self, points: NDArray[np.float64]) -> NDArray[np.float64]:
        k = self.lo.shape[0]
        return _box_distance(np.asarray(points)[:, :k], self.lo, self.hi)[0]

    def closest_point(self, points: NDArray[np.float64]) -> NDArray[np.float64]:
        k = self.lo.shape[0]
        p = np.array(points, dtype=np.float64)
        p[:, :k] = _box_distance(p[:, :k], self.lo, self.hi)[1]
        return p


@dataclass(frozen=True, slots=True, eq=False)
class Cylinder:
    """Vertical cylinder between z_top and z_bottom (NED: z_top < z_bottom)."""

    center: NDArray[np.float64]  # (2,), m
    radius: float
    z_top: float
    z_bottom: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", frozen_array(self.center, (2,)))
        if not (self.radius > 0 and self.z_top < self.z_bottom):
            raise ValueError(f"bad cylinder r={self.radius} z=[{self.z_top}, {self.z_bottom}]")

    def _parts(
        self, points: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        p = np.array(points, dtype=np.float64)
        d_r, c_xy = _ball_distance(p[:, :2], self.center, self.radius)
        half = 0.5 * (self.z_bottom - self.z_top)
        d_z = np.abs(p[:, 2] - 0.5 * (self.z_top + self.z_bottom)) - half
        # Exact signed distance of an extruded disc (the usual 2-D "box" of radial and axial parts).
        outside = np.hypot(np.maximum(d_r, 0.0), np.maximum(d_z, 0.0))
        dist = np.where((d_r <= 0) & (d_z <= 0), np.maximum(d_r, d_z), outside)
        xy_disc = np.where((d_r > 0)[:, None], c_xy, p[:, :2])  # clamp onto the disc
        z_clamped = clamp(p[:, 2], self.z_top, self.z_bottom)
        inside = (d_r <= 0) & (d_z <= 0)
        side_nearer = d_r > d_z  # inside: leave through the side or through a cap
        mid = 0.5 * (self.z_top + self.z_bottom)
        cap_z = np.where(p[:, 2] < mid, self.z_top, self.z_bottom)
        closest = np.empty_like(p)
        closest[:, :2] = np.where((inside & side_nearer)[:, None], c_xy, xy_disc)
        closest[:, 2] = np.where(inside & ~side_nearer, cap_z, z_clamped)
        return dist, closest

    def signed_distance(self, points: NDArray[np.float64]) -> NDArray[np.float64]:
        return self._parts(points)[0]

    def closest_point(self, points: NDArray[np.float64]) -> NDArray[np.float64]:
        return self._parts(points)[1]


@dataclass(frozen=True, slots=True, eq=False)
class Ground:
    """The half-space below z_top (NED: z >= z_top is underground or too low to fly)."""

    z_top: float  # m, NED (negative = above ground level)

    def signed_distance(self, points: NDArray[np.float64]) -> NDArray[np.float64]:
        return self.z_top - np.asarray(points)[:, 2]

    def closest_point(self, points: NDArray[np.float64]) -> NDArray[np.float64]:
        p = np.array(points, dtype=np.float64)
        p[:, 2] = np.maximum(p[:, 2], self.z_top)
        return p


def obstacles_from_config(cfg: ScenarioConfig) -> tuple[Obstacle, ...]:
    """Build the shapes of `cfg.obstacles` (validated by `companion.config`)."""
    shapes: list[Obstacle] = []
    for ob in cfg.obstacles:
        if ob.circle is not None:
            shapes.append(Circle(np.array(ob.circle[:2]), ob.circle[2]))
        elif ob.sphere is not None:
            shapes.append(Sphere(np.array(ob.sphere[:3]), ob.sphere[3]))
        elif ob.cylinder is not None:
            c = ob.cylinder
            if len(c) == 5:
                shapes.append(Cylinder(np.array(c[:2]), c[2], c[3], c[4]))
            else:
                shapes.append(Circle(np.array(c[:2]), c[2]))
        elif ob.box is not None:
            half = len(ob.box) // 2
            shapes.append(Box(np.array(ob.box[:half]), np.array(ob.box[half:])))
    return tuple(shapes)


def min_signed_distance(
    obstacles: tuple[Obstacle, ...], points: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Clearance of each point to the nearest obstacle, (K,); +inf with no obstacles."""
    pts = np.atleast_2d(np.asarray(points, dtype=np.float64))
    if not obstacles:
        return np.full(len(pts), np.inf)
    return np.min([ob.signed_distance(pts) for ob in obstacles], axis=0)


def min_along(ob: Obstacle, directions: NDArray[np.float64]) -> NDArray[np.float64]:
    """min over the obstacle of a . x for each row a of `directions` (R, dim) -> (R,); -inf
    where unbounded.

    An obstacle with min_along(a) >= b lies entirely in {x : a . x >= b}, i.e. is excluded by the
    half-space a . x <= b. Planar shapes (circle, 2-D box) are unbounded along z.
    """
    a = np.atleast_2d(np.asarray(directions, dtype=np.float64))
    planar = isinstance(ob, Circle) or isinstance(ob, Box) and ob.lo.shape[0] == 2
    unbounded = np.zeros(len(a), dtype=bool)
    if planar and a.shape[1] == 3:
        unbounded = np.abs(a[:, 2]) > 1e-12
        a = a[:, :2]
    if isinstance(ob, Circle | Sphere):
        out = a @ ob.center - ob.radius * np.linalg.norm(a, axis=1)
    elif isinstance(ob, Box):
        out = np.sum(np.minimum(a * ob.lo, a * ob.hi), axis=1)
    elif isinstance(ob, Ground):  # bounded below only along +z
        flat = np.linalg.norm(a[:, :2], axis=1) < 1e-12
        out = np.where(flat & (a[:, 2] >= 0), a[:, 2] * ob.z_top, -np.inf)
    elif isinstance(ob, Cylinder):
        axial = np.minimum(a[:, 2] * ob.z_top, a[:, 2] * ob.z_bottom)
        out = a[:, :2] @ ob.center - ob.radius * np.linalg.norm(a[:, :2], axis=1) + axial
    else:
        raise TypeError(f"unknown obstacle type {type(ob).__name__}")
    return np.where(unbounded, -np.inf, out)


@dataclass(frozen=True, slots=True, eq=False)
class _StackedBoxes:
    """Axis-aligned boxes over the first k axes, as arrays: batched signed distances."""

    center: NDArray[np.float64]  # (B, k)
    half: NDArray[np.float64]  # (B, k)

    @classmethod
    def of(cls, boxes: list[Box]) -> _StackedBoxes:
        k = boxes[0].lo.shape[0] if boxes else 2
        lo = np.array([b.lo for b in boxes]).reshape(-1, k)
        hi = np.array([b.hi for b in boxes]).reshape(-1, k)
        return cls(0.5 * (lo + hi), 0.5 * (hi - lo))

    def __len__(self) -> int:
        return len(self.center)

    def sdf(self, points: NDArray[np.float64]) -> NDArray[np.float64]:
        """(..., dim) -> (..., B): the exact box signed distance."""
        k = self.center.shape[1]
        d = np.abs(points[..., None, :k] - self.center) - self.half
        outside = np.sqrt((np.maximum(d, 0.0) ** 2).sum(-1))
        return outside + np.minimum(d.max(-1), 0.0)

    def segment_min(self, a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
        """Minimum over each segment of the distance to every box, (K,): golden section on the
        convex distance along the segment, all segments and boxes at once."""
        d = (b - a)[:, None, :]
        a3 = a[:, None, :]
        shape = (len(a), len(self))
        lo, hi = np.zeros(shape), np.ones(shape)
        x1, x2 = hi - _GOLDEN * (hi - lo), lo + _GOLDEN * (hi - lo)
        f1 = self._sdf_pairs(a3 + x1[..., None] * d)
        f2 = self._sdf_pairs(a3 + x2[..., None] * d)
        for _ in range(_GOLDEN_STEPS):
            left = f1 < f2
            lo, hi = np.where(left, lo, x1), np.where(left, x2, hi)
            x1, x2 = (
                np.where(left, hi - _GOLDEN * (hi - lo), x2),
                np.where(left, x1, lo + _GOLDEN * (hi - lo)),
            )
            f_new = self._sdf_pairs(a3 + np.where(left, x1, x2)[..., None] * d)
            f1, f2 = np.where(left, f_new, f2), np.where(left, f1, f_new)
        ends = np.minimum(self.sdf(a), self.sdf(b))
        return np.minimum(np.minimum(f1, f2), ends).min(axis=1)

    def _sdf_pairs(self, points: NDArray[np.float64]) -> NDArray[np.float64]:
        """points (K, B, dim), one per (segment, box) -> (K, B)."""
        k = self.center.shape[1]
        d = np.abs(points[..., :k] - self.center) - self.half
        outside = np.sqrt((np.maximum(d, 0.0) ** 2).sum(-1))
        return outside + np.minimum(d.max(-1), 0.0)


@dataclass(frozen=True, slots=True, eq=False)
class ObstacleField:
    """All obstacles of a scenario, with fast batched clearance queries.

    Circles and spheres are stacked into arrays and answered in closed form, for points and for
    whole segments; boxes are stacked too (exact segment minimum by golden section); other
    shapes (finite cylinders) use their own `signed_distance`, segments by golden section.
    """

    obstacles: tuple[Obstacle, ...]
    circle_c: NDArray[np.float64]  # (C, 2)
    circle_r: NDArray[np.float64]  # (C,)
    sphere_c: NDArray[np.float64]  # (S, 3)
    sphere_r: NDArray[np.float64]  # (S,)
    boxes: tuple[_StackedBoxes, ...]  # planar (2-axis) and 3-axis boxes
    ground: NDArray[np.float64]  # (G,) z_top of Ground half-spaces
    others: tuple[Obstacle, ...]
    # circles and spheres together, for one closed-form pass: centres zero-padded to D axes
    # (2, or 3 with any sphere) and the axes that count (a circle is a vertical prism: x, y)
    ball_c: NDArray[np.float64]  # (C + S, D)
    ball_r: NDArray[np.float64]  # (C + S,)
    ball_axes: NDArray[np.bool_]  # (C + S, D)
    ball_mask: NDArray[np.float64] | None  # ball_axes as 0/1, or None when every axis counts

    @classmethod
    def of(cls, obstacles: tuple[Obstacle, ...]) -> ObstacleField:
        circles = [o for o in obstacles if isinstance(o, Circle)]
        spheres = [o for o in obstacles if isinstance(o, Sphere)]
        boxes = [o for o in obstacles if isinstance(o, Box)]
        stacks = tuple(
            _StackedBoxes.of(group)
            for k in (2, 3)
            if (group := [b for b in boxes if b.lo.shape[0] == k])
        )
        others = tuple(o for o in obstacles if not isinstance(o, Circle | Sphere | Box | Ground))
        circle_c = np.array([o.center for o in circles]).reshape(-1, 2)
        sphere_c = np.array([o.center for o in spheres]).reshape(-1, 3)
        axes = 3 if spheres else 2
        ball_c = np.zeros((len(circles) + len(spheres), axes))
        ball_c[: len(circles), :2] = circle_c
        if spheres:
            ball_c[len(circles) :] = sphere_c
        ball_axes = (
            np.arange(axes)[None, :] < np.array([2] * len(circles) + [3] * len(spheres))[:, None]
        )
        return cls(
            obstacles,
            circle_c,
            np.array([o.radius for o in circles]),
            sphere_c,
            np.array([o.radius for o in spheres]),
            stacks,
            np.array([o.z_top for o in obstacles if isinstance(o, Ground)]),
            others,
            ball_c,
            np.array([o.radius for o in circles] + [o.radius for o in spheres]),
            ball_axes.reshape(-1, axes),
            None if ball_axes.all() else ball_axes.reshape(-1, axes).astype(np.float64),
        )

    def clearance(self, points: NDArray[np.float64]) -> NDArray[np.float64]:
        """Signed distance of each point to the nearest obstacle, (K,); +inf with none."""
        p = np.atleast_2d(np.asarray(points, dtype=np.float64))
        out = np.full(len(p), np.inf)
        if len(self.ball_r):
            diff = _ball_offsets(self, p)  # (K, B, k)
            out = (np.sqrt((diff * diff).sum(-1)) - self.ball_r).min(axis=1)
        for stack in self.boxes:
            out = np.minimum(out, stack.sdf(p).min(axis=1))
        if len(self.ground):
            out = np.minimum(out, self.ground.min() - p[:, 2])
        for ob in self.others:
            out = np.minimum(out, ob.signed_distance(p))
        return out

    def segment_clearance(
        self, a: NDArray[np.float64], b: NDArray[np.float64], cap: float = np.inf
    ) -> NDArray[np.float64]:
        """Minimum clearance along each segment a[k] -> b[k], (K,): exact below `cap`; values
        at or above `cap` are only guaranteed to be at least `cap` (saves work far from
        obstacles when the caller only compares against thresholds up to `cap`)."""
        a = np.atleast_2d(np.asarray(a, dtype=np.float64))
        b = np.atleast_2d(np.asarray(b, dtype=np.float64))
        out = np.full(len(a), np.inf)
        if len(self.ball_r):
            k = self.ball_c.shape[1]
            out = _segment_ball_clearance(
                a[:, :k], b[:, :k], self.ball_c, self.ball_r, self.ball_mask
            )
        # 1-Lipschitz: clearance >= sdf(mid) - half length; only segments where that bound
        # falls below `cap` need the exact minimum (callers compare against thresholds <= cap)
        if len(self.ground):  # linear along the segment: the lower end decides
            out = np.minimum(out, self.ground.min() - np.maximum(a[:, 2], b[:, 2]))
        if not (self.boxes or self.others):
            return out
        half = 0.5 * np.linalg.norm(b - a, axis=1)
        mid = 0.5 * (a + b)
        for stack in self.boxes:
            bound = stack.sdf(mid).min(axis=1) - half
            rows = np.nonzero(bound < cap)[0]
            if rows.size:
                bound[rows] = stack.segment_min(a[rows], b[rows])
            out = np.minimum(out, bound)
        for ob in self.others:
            bound = ob.signed_distance(mid) - half
            rows = np.nonzero(bound < cap)[0]
            if rows.size:
                bound[rows] = _segment_convex_min(ob, a[rows], b[rows])
            out = np.minimum(out, bound)
        return out


_GOLDEN = (np.sqrt(5.0) - 1.0) / 2.0
_GOLDEN_STEPS = 32  # bracket shrinks to 0.618^32 ~ 2e-7 of the segment


def _segment_convex_min(
    ob: Obstacle, a: NDArray[np.float64], b: NDArray[np.float64], iterations: int = _GOLDEN_STEPS
) -> NDArray[np.float64]:
    """Exact (to ~1e-8 of the segment) minimum of the signed distance along each segment.

    The signed distance of a convex set is convex, so along a line it is a convex function of
    the parameter s in [0, 1]: golden-section search, vectorised over all segments, converges to
    its minimum — no sampling, hence no thin gap or corner can slip between samples.
    """
    d = b - a
    lo, hi = np.zeros(len(a)), np.ones(len(a))
    x1 = hi - _GOLDEN * (hi - lo)
    x2 = lo + _GOLDEN * (hi - lo)
    f1 = ob.signed_distance(a + x1[:, None] * d)
    f2 = ob.signed_distance(a + x2[:, None] * d)
    for _ in range(iterations):
        left = f1 < f2  # the minimum lies in [lo, x2]: x1 becomes the new x2
        lo, hi = np.where(left, lo, x1), np.where(left, x2, hi)
        x1, x2 = (
            np.where(left, hi - _GOLDEN * (hi - lo), x2),
            np.where(left, x1, lo + _GOLDEN * (hi - lo)),
        )
        f_new = ob.signed_distance(a + np.where(left, x1, x2)[:, None] * d)
        f1, f2 = np.where(left, f_new, f2), np.where(left, f1, f_new)
    ends = np.minimum(ob.signed_distance(a), ob.signed_distance(b))
    return np.minimum(np.minimum(f1, f2), ends)


def _segment_ball_clearance(
    a: NDArray[np.float64],
    b: NDArray[np.float64],
    centers: NDArray[np.float64],
    radii: NDArray[np.float64],
    mask: NDArray[np.float64] | None,
) -> NDArray[np.float64]:
    """Exact min over each segment of the distance to the balls' surfaces, (K,), each ball
    measured over the axes its row of `mask` (B, k) keeps (None: all)."""
    ab = (b - a)[:, None, :]  # (K, 1, k): one direction per segment unless masked
    ac = centers[None, :, :] - a[:, None, :]  # (K, B, k)
    if mask is not None:
        ab, ac = ab * mask, ac * mask
    denom = np.maximum((ab * ab).sum(-1), 1e-18)
    s = clamp((ac * ab).sum(-1) / denom, 0.0, 1.0)  # (K, B)
    closest = s[..., None] * ab - ac
    return (np.sqrt((closest * closest).sum(-1)) - radii[None, :]).min(axis=1)


def _ball_offsets(field: ObstacleField, p: NDArray[np.float64]) -> NDArray[np.float64]:
    """p - centre for every point and ball over the axes the ball counts, (K, B, k)."""
    diff = p[:, None, : field.ball_c.shape[1]] - field.ball_c
    if field.ball_mask is not None:
        diff *= field.ball_mask
    return diff


def clearance_gradient(field: ObstacleField, points: NDArray[np.float64]) -> NDArray[np.float64]:
    """d clearance / d point for each point, (K, dim): the unit vector away from the nearest
    obstacle — closed form for circles, spheres and the ground, central differences when the
    field holds any other shape."""
    p = np.atleast_2d(np.asarray(points, dtype=np.float64))
    if field.others or field.boxes:
        h = 1e-6
        grad = np.empty_like(p)
        for k in range(p.shape[1]):
            e = np.zeros(p.shape[1])
            e[k] = h
            grad[:, k] = (field.clearance(p + e) - field.clearance(p - e)) / (2 * h)
        return grad
    rows = np.arange(len(p))
    best = np.full(len(p), np.inf)
    grad = np.zeros_like(p)
    if len(field.ball_r):
        k = field.ball_c.shape[1]
        diff = _ball_offsets(field, p)  # (K, B, k)
        dist = np.sqrt((diff * diff).sum(-1))
        near = np.argmin(dist - field.ball_r, axis=1)
        best = dist[rows, near] - field.ball_r[near]
        grad[:, :k] = diff[rows, near] / np.maximum(dist[rows, near], 1e-12)[:, None]
    if len(field.ground):  # clearance z_top - z: the gradient points up (NED: -z)
        closer = field.ground.min() - p[:, 2] < best
        grad[closer] = 0.0
        grad[closer, 2] = -1.0
    return grad
