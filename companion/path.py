"""Guidance path and waypoint optimisation (paper Section 3.1, eq. 12).

The obstacles are static, so the expensive part is done once: a lattice roadmap of the free space
(nodes and edges with at least `clearance` to every obstacle) and, per goal, the cost-to-go of every
node (one Dijkstra). A query then only connects the current position to the roadmap, follows the
cost-to-go, pulls the string (line-of-sight shortcuts) and optimises the intermediate waypoints with
the smoothness + barrier objective of eq. (12).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from companion.arrays import clamp
from companion.errors import PlanningError
from companion.obstacles import ObstacleField, clearance_gradient


@dataclass(frozen=True, slots=True, eq=False)
class Roadmap:
    """Lattice roadmap of the free space with at least `clearance` to every obstacle."""

    nodes: NDArray[np.float64]  # (K, dim), m
    node_clearance: NDArray[np.float64]  # (K,), m
    graph: csr_matrix  # (K, K) edge costs
    clearance: float  # m, required along every edge
    preferred_clearance: float  # m, below this edges cost more (prefer wide passages)
    field: ObstacleField
    resolution: float
    tree: cKDTree  # over `nodes`: nearest-node queries without scanning the whole lattice

    @classmethod
    def build(
        cls,
        field: ObstacleField,
        lo: NDArray[np.float64],
        hi: NDArray[np.float64],
        resolution: float,
        clearance: float,
        preferred_clearance: float,
    ) -> Roadmap:
        """Nodes on a lattice over the box [lo, hi]; edges to lattice neighbours that keep
        `clearance`: up to two steps away in 2-D (16 headings, so paths are not stuck on 45-degree
        ones), one step in 3-D (26 headings; string pulling straightens the rest)."""
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        dim = lo.shape[0]
        axes = [np.arange(lo[k], hi[k] + 0.5 * resolution, resolution) for k in range(dim)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
        shape = grid.shape[:-1]
        pts = grid.reshape(-1, dim)
        clear = field.clearance(pts)
        free = clear >= clearance
        index = -np.ones(len(pts), dtype=np.int64)
        index[free] = np.arange(int(free.sum()))
        index = index.reshape(shape)
        nodes, node_clear = pts[free], clear[free]

        offsets = [
            o
            for o in itertools.product(range(-2, 3), repeat=dim)
            if any(o)
            and np.gcd.reduce(np.abs(o)) == 1
            and max(map(abs, o)) <= (2 if dim == 2 else 1)
        ]
        src_list, dst_list = [], []
        for off in offsets:
            if next(v for v in off if v != 0) < 0:
                continue  # each undirected edge once
            sl_a = tuple(slice(max(0, -v), n - max(0, v)) for v, n in zip(off, shape))
            sl_b = tuple(
                slice(max(0, v), n - max(0, -v) if v < 0 else n) for v, n in zip(off, shape)
            )
            ia, ib = index[sl_a].ravel(), index[sl_b].ravel()
            ok = (ia >= 0) & (ib >= 0)
            src_list.append(ia[ok])
            dst_list.append(ib[ok])
        src, dst = np.concatenate(src_list), np.concatenate(dst_list)
        seg_clear = field.segment_clearance(nodes[src], nodes[dst], cap=preferred_clearance)
        keep = seg_clear >= clearance
        src, dst, seg_clear = src[keep], dst[keep], seg_clear[keep]
        length = np.linalg.norm(nodes[dst] - nodes[src], axis=1)
        cost = length * _clearance_penalty(seg_clear, preferred_clearance)
        k = len(nodes)
        graph = csr_matrix(
            (
                np.concatenate([cost, cost]),
                (np.concatenate([src, dst]), np.concatenate([dst, src])),
            ),
            shape=(k, k),
        )
        return cls(
            nodes, node_clear, graph, clearance, preferred_clearance, field, resolution,
            cKDTree(nodes),
        )  # fmt: skip


def _clearance_penalty(clearance: NDArray[np.float64], preferred: float) -> NDArray[np.float64]:
    """Cost multiplier in [1, 2]: a passage narrower than preferred costs up to 2x, so a small
    detour through a wide passage wins, a long one does not."""
    shortfall = clamp((preferred - clearance) / preferred, 0.0, 1.0)
    return 1.0 + shortfall


@dataclass(frozen=True, slots=True, eq=False)
class CostToGo:
    """Cost-to-go of every roadmap node to one goal (one Dijkstra per goal)."""

    goal: NDArray[np.float64]
    cost: NDArray[np.float64]  # (K,), inf where the goal is unreachable
    successor: NDArray[np.int64]  # (K,), next node toward the goal; -1 = connects to the goal

    @classmethod
    def build(cls, roadmap: Roadmap, goal: NDArray[np.float64]) -> CostToGo:
        goal = np.asarray(goal, float)
        c_goal = float(roadmap.field.clearance(goal)[0])
        links, link_cost = _visible_links(
            roadmap, goal, relaxed=min(roadmap.clearance, 0.95 * c_goal)
        )
        if links.size == 0:
            raise PlanningError(
                f"goal {goal.tolist()} cannot be connected to the free-space roadmap"
            )
        k = len(roadmap.nodes)
        # A virtual goal node k: Dijkstra from it over the reversed (symmetric) graph.
        extra = csr_matrix((link_cost, (np.full(len(links), k), links)), shape=(k + 1, k + 1))
        g = roadmap.graph.copy()
        g.resize((k + 1, k + 1))
        dist, pred = dijkstra(
            g + extra + extra.T, directed=True, indices=k, return_predecessors=True
        )
        succ = np.where(pred[:k] == k, -1, pred[:k]).astype(np.int64)
        return cls(goal, dist[:k], succ)


def _visible_links(
    roadmap: Roadmap, p: NDArray[np.float64], relaxed: float, max_links: int = 48
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Roadmap nodes near p that a straight segment from p reaches with `relaxed` clearance."""
    d, near = roadmap.tree.query(p, k=min(max_links, len(roadmap.nodes)))
    d, near = np.atleast_1d(d), np.atleast_1d(near).astype(np.int64)  # nearest first
    if near.size == 0:
        return near, d
    within = d <= max(4.0 * roadmap.resolution, d[0] + 2.0 * roadmap.resolution)
    near, d = near[within], d[within]
    clear = roadmap.field.segment_clearance(
        np.repeat(p[None, :], len(near), axis=0), roadmap.nodes[near]
    )
    ok = clear >= relaxed
    cost = d * _clearance_penalty(clear, roadmap.preferred_clearance)
    return near[ok], cost[ok]


def guidance_path(
    roadmap: Roadmap, to_go: CostToGo, start: NDArray[np.float64]
) -> NDArray[np.float64]:
    """W_ini: a collision-free polyline start -> goal with few vertices, (L+1, dim).

    The start may sit closer to an obstacle than the roadmap clearance (a shrunk formation flies
    there); its first leg only has to keep the clearance the start already has.
    """
    start = np.asarray(start, float)
    c0 = float(roadmap.field.clearance(start)[0])
    if c0 <= 0:
        raise PlanningError(f"start {start.tolist()} is inside an obstacle (clearance {c0:.3f} m)")
    relaxed = min(roadmap.clearance, 0.95 * c0)
    goal = to_go.goal
    if roadmap.field.segment_clearance(start, goal)[0] >= relaxed:
        return np.vstack([start, goal])
    links, cost = _visible_links(roadmap, start, relaxed)
    if links.size == 0:
        raise PlanningError(f"start {start.tolist()} cannot be connected to the free-space roadmap")
    total = cost + to_go.cost[links]
    best = int(np.argmin(total))
    if not np.isfinite(total[best]):
        raise PlanningError(f"no collision-free path from {start.tolist()} to {goal.tolist()}")
    chain = [int(links[best])]
    while to_go.successor[chain[-1]] >= 0:
        chain.append(int(to_go.successor[chain[-1]]))
    polyline = np.vstack([start, roadmap.nodes[chain], goal])
    return shortcut(
        polyline, roadmap.field, roadmap.clearance, relaxed, roadmap.preferred_clearance
    )


def reuse_route(
    route: NDArray[np.float64],
    start: NDArray[np.float64],
    field: ObstacleField,
    clearance: float,
    lookahead: int = 4,
) -> NDArray[np.float64] | None:
    """The previous replan's route continued from a new start: [start, route[k:]] with k the
    farthest of the next `lookahead` vertices the start sees with the clearance it has (capped at
    `clearance`), or None when it sees none of them (then a fresh search is needed)."""
    c0 = float(field.clearance(start)[0])
    if c0 <= 0 or len(route) < 2:
        return None
    cand = np.arange(1, min(len(route), 1 + lookahead))
    clear = field.segment_clearance(np.repeat(start[None, :], len(cand), axis=0), route[cand])
    visible = cand[clear >= min(clearance, 0.95 * c0)]
    if visible.size == 0:
        return None
    return np.vstack([start, route[int(visible.max()) :]])


def shortcut(
    polyline: NDArray[np.float64],
    field: ObstacleField,
    clearance: float,
    first_clearance: float,
    preferred: float,
) -> NDArray[np.float64]:
    """String pulling that keeps the clearance the roadmap chose: from each kept vertex jump to the
    farthest later vertex whose straight leg is at least as clear as the chain it replaces
    (capped at `preferred`), never below `clearance` (the first leg: `first_clearance`).
    Plain string pulling would hug every obstacle at the minimum clearance and so squeeze the
    formation everywhere, not only in the narrow passages."""
    legs = field.segment_clearance(polyline[:-1], polyline[1:])
    keep = [0]
    i, n = 0, len(polyline)
    while i < n - 1:
        cand = np.arange(i + 1, n)
        floor = first_clearance if i == 0 else clearance
        need = np.maximum(floor, np.minimum(preferred, np.minimum.accumulate(legs[i:])))
        if i == 0:
            need = np.minimum(need, max(first_clearance, legs[0]))
        clear = field.segment_clearance(
            np.repeat(polyline[i][None, :], len(cand), axis=0), polyline[cand]
        )
        visible = cand[clear >= need - 1e-9]
        i = int(visible.max()) if visible.size else i + 1
        keep.append(i)
    return polyline[keep]


def optimize_waypoints(
    waypoints: NDArray[np.float64],
    field: ObstacleField,
    smooth_weight: float,
    clearance_weight: float,
    safe_distance: float,
    clearance: float,
    iterations: int = 8,
) -> NDArray[np.float64]:
    """W_opt of eq. (12): argmin over W_1..W_{L-1} of
    lambda_s sum ||2 W_w - W_{w-1} - W_{w+1}||^2 + lambda_c sum Psi(d(W_w, chi)),
    with Psi(d) = (max(0, d_safe - d) / d_safe)^2, a smooth penalty below the safe distance.

    Both terms are squares of residuals, so a damped Gauss-Newton (Levenberg-Marquardt) solves it
    in a few steps of a tiny linear system — far cheaper than a general-purpose minimiser on the
    replanning hot path. Endpoints stay fixed. The smoothing only shapes the waypoints, while the
    obstacles may lie between them, so the step toward the optimum is halved until every leg keeps
    `clearance` (the first leg: what the start has); at worst the initial waypoints, which do.
    """
    w = np.asarray(waypoints, dtype=np.float64)
    n_inner = len(w) - 2
    if n_inner <= 0:
        return w
    dim = w.shape[1]
    scale = float(np.linalg.norm(w[-1] - w[0])) or 1.0
    ws, wc = np.sqrt(smooth_weight) / scale, np.sqrt(clearance_weight) / safe_distance
    # Second differences as a linear map of the inner waypoints plus a constant from the ends.
    L2 = np.zeros((n_inner, n_inner))
    for i in range(n_inner):
        L2[i, i] = 2.0
        if i > 0:
            L2[i, i - 1] = -1.0
        if i < n_inner - 1:
            L2[i, i + 1] = -1.0
    const = np.zeros((n_inner, dim))
    const[0] -= w[0]
    const[-1] -= w[-1]

    def residuals(x: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        return ws * (L2 @ x + const), wc * np.maximum(0.0, safe_distance - field.clearance(x))

    def cost(r_s: NDArray[np.float64], r_c: NDArray[np.float64]) -> float:
        return float(np.vdot(r_s, r_s) + r_c @ r_c)

    x = w[1:-1].copy()
    r_s, r_c = residuals(x)
    f_x, mu = cost(r_s, r_c), 1e-3
    smooth_normal = np.kron(ws**2 * (L2.T @ L2), np.eye(dim))
    diag = np.arange(n_inner * dim)
    eye = np.eye(n_inner * dim)
    blocks = (diag // dim * dim)[:, None] + np.arange(dim)[None, :]  # block-diagonal columns
    linearised = False
    for _ in range(iterations):
        if not linearised:  # only after a move: a rejected step changes mu, not the model
            # d r_c / d x = -wc grad(clearance) where the barrier is active: one row per waypoint
            Jc = -wc * clearance_gradient(field, x) * (r_c > 0)[:, None]
            JtJ = smooth_normal.copy()
            JtJ[diag[:, None], blocks] += np.einsum("ik,il->ikl", Jc, Jc).reshape(-1, dim)
            Jtr = ws * (L2.T @ r_s).ravel() + (Jc * r_c[:, None]).ravel()
            linearised = True
        damped = JtJ + mu * eye
        step = np.linalg.solve(damped, -Jtr).reshape(n_inner, dim)
        r_s_new, r_c_new = residuals(x + step)
        f_new = cost(r_s_new, r_c_new)
        if f_new < f_x:  # Levenberg-Marquardt: accept and trust the model more
            x, f_x, mu = x + step, f_new, mu / 3.0
            r_s, r_c, linearised = r_s_new, r_c_new, False
            if np.max(np.abs(step)) < 1e-4:  # 0.1 mm: waypoints need no more
                break
        else:
            mu *= 4.0
    c0 = float(field.clearance(w[0])[0])
    need = np.full(len(w) - 1, clearance)
    need[0] = min(clearance, 0.95 * c0)
    for alpha in (1.0, 0.5, 0.25, 0.125):
        candidate = w.copy()
        candidate[1:-1] = w[1:-1] + alpha * (x - w[1:-1])
        if np.all(field.segment_clearance(candidate[:-1], candidate[1:]) >= need):
            return candidate
    return w


def truncate(path: NDArray[np.float64], length: float) -> NDArray[np.float64]:
    """The vertices of `path` up to and including the first one farther than `length` along it."""
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    k = int(np.searchsorted(cum, length, side="right"))
    return path[: min(len(path), k + 1)]


def cut_horizon(
    path: NDArray[np.float64], horizon: float, segments: int
) -> tuple[NDArray[np.float64], bool]:
    """The first `horizon` metres of `path` as exactly `segments` legs: (segments+1, dim) and
    whether the end is the path's end (the global goal).

    Long legs are split in halves (longest first) until there are enough; with more legs than
    wanted within the horizon, the horizon ends at the last vertex that fits. Where the horizon
    would end less than half an average leg past a vertex, it reaches on to that length: such a
    stub became a last segment of a fraction of the others' duration with 10^4 times their jerk
    weight (1/T^5), and OSQP needed 1,500-2,600 ADMM iterations on those QPs (median 125).
    """
    legs = np.linalg.norm(np.diff(path, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(legs)])
    final = cum[-1] <= horizon + 1e-9
    if final:
        pts = path
    else:
        k = int(np.searchsorted(cum, horizon, side="right"))  # path[k-1] within, path[k] beyond
        # a stub past path[k-1] is lengthened to half an average leg (or the whole next leg)
        stub = max(horizon - cum[k - 1], min(0.5 * horizon / segments, legs[k - 1]))
        end = path[k - 1] + (stub / legs[k - 1]) * (path[k] - path[k - 1])
        pts = np.vstack([path[:k], end[None, :]])
        final = stub >= legs[k - 1] and k == len(path) - 1
    if len(pts) - 1 > segments:
        pts = pts[: segments + 1]
        final = False
    pts = list(pts)
    lengths = [float(x) for x in np.linalg.norm(np.diff(np.asarray(pts), axis=0), axis=1)]
    while len(pts) - 1 < segments:
        i = lengths.index(max(lengths))  # the first longest, as argmax
        pts.insert(i + 1, 0.5 * (pts[i] + pts[i + 1]))
        lengths[i : i + 1] = [0.5 * lengths[i]] * 2
    return np.asarray(pts), final
