"""The leader's online planner: guidance path (12), Safe Flight Corridor (13)-(14) and the
multi-segment Bezier QP (16) that also chooses the formation size d_k.

One replan:
1. guidance path from the current reference position to the global goal (roadmap + string
   pulling), waypoints optimised with eq. (12), cut to the local horizon as exactly M legs;
2. one corridor cell per leg (eq. 13);
3. the QP over all control points P and d_k (eq. 16 with the cell assignment fixed: leg m's cell
   holds segment m): min lambda_traj J_jerk(P) + lambda_form (d_k - d_nom)^2 subject to the start
   state (position, velocity, acceleration of the current reference: C2 across replans), the local
   goal at rest, C3 joints, every control point of segment m in cell m tightened (eq. 14), bounds on
   velocity, acceleration and jerk via hodograph control points, and d_min <= d_k <= d_nom.

Tightening. Eq. (14) shrinks every face by zeta d_k (unit normals: A P + zeta d_k <= c). While the
size is still moving from d_{k-1} toward d_k, the followers sit at the current d_r(t), so each
segment is also tightened by d_r at its two ends (d_r(t) is affine in d_k for a fixed transition
shape, and monotone, so the ends bound it). Plus a small margin that absorbs the solver tolerance;
after every solve the excursion of the control points is measured and the plan refused beyond 1 mm.

The QP keeps one sparsity pattern per problem shape (M, n, dim, faces per cell) and OSQP is set up
once for it; every replan only pushes new values, built with vectorised index arithmetic, and
starts ADMM from the last plan resampled onto the new segment times. Two constraint families are
met without rows of their own, each exactly: the control points the start state and the goal pin
bound d_k in closed form, and the acceleration and jerk limits are checked after a first solve
without them (solved again with them when broken).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import NDArray

from companion.bezier import (
    derivative_matrix,
    interpolation_matrix,
    jerk_cost_matrix,
    piecewise_positions,
    third_difference_cost_matrix,
)
from companion.config import ScenarioConfig
from companion.corridor import Corridor, build_corridor
from companion.errors import PlanningError
from companion.formation import (
    FilterSizeTransition,
    PolynomialSizeTransition,
    SizeTransition,
    continue_transition,
    transition_duration,
)
from companion.obstacles import Ground, ObstacleField, obstacles_from_config
from companion.params import Layout, PlanParams
from companion.path import (
    CostToGo,
    Roadmap,
    cut_horizon,
    guidance_path,
    optimize_waypoints,
    reuse_route,
    truncate,
)
from companion.qp import INFINITY, QpPattern, QpSolver

MAX_EXCURSION_M = 1e-3  # a plan whose control points leave a tightened cell by more is refused
MIN_SEGMENT_S = 0.3
CRUISE = 0.8  # time allocation cruises at this fraction of the top speed
PROFILE_ACCEL = 0.25  # and speeds up / slows down at this fraction of the acceleration limit
# Infeasible QPs are retried: (fraction of the first leg kept as its own segment, duration
# stretch). The start state fixes the first three control points, which a long first segment
# pushes far along the current velocity — across a narrow cell when the route turns; a short
# first segment fixes that. Longer durations lower speeds, accelerations and jerks.
RETRIES = ((None, 1.0), (0.3, 1.0), (0.3, 1.4), (0.12, 1.0), (None, 1.4), (0.3, 2.0))
FRESH_ROUTE_EVERY = 5  # replans between full roadmap searches
# Hodograph orders (2: acceleration, 3: jerk) whose limits the first solve of a replan leaves out:
# minimising jerk keeps them far from their limits (on the benchmark's replans no acceleration
# point came within 5 % of its limit, jerk points in 9 % of the paper replans and none in 3-D),
# and their rows were a fifth of the QP's. The answer is checked against them (LIMIT_TOL,
# relative) and solved again with every row if it breaks one.
SCREENED = (2, 3)
LIMIT_TOL = 1e-3


@dataclass(frozen=True, slots=True)
class PlanStats:
    path_ms: float
    corridor_ms: float
    qp_ms: float
    total_ms: float
    iterations: int
    max_excursion_m: float  # worst control-point excursion from its tightened cell
    retries: int


@dataclass(frozen=True, slots=True, eq=False)
class Plan:
    """One certified replan: s(t) and everything it was derived from."""

    params: PlanParams
    corridor: Corridor  # untightened cells, one per segment
    tightened: Corridor  # cells shrunk by zeta d_k (eq. 14)
    path: NDArray[np.float64]  # (L+1, dim) optimised waypoints of the whole guidance path
    d_k: float
    local_goal: NDArray[np.float64]  # (dim,)
    final: bool  # the local goal is the global goal
    stats: PlanStats


@dataclass(frozen=True, slots=True, eq=False)
class TightenedCells:
    """One attempt's corridor as the QP sees it: the cells padded to R faces, A (M, R, dim) and
    b (M, R) (zero rows with b = +inf are padding), and cell m shrunk by
    max_s alpha[m, s] + beta[m, s] d_k over the size samples s (eq. 14; no solver margin)."""

    A: NDArray[np.float64]
    b: NDArray[np.float64]
    alpha: NDArray[np.float64]  # (M, S)
    beta: NDArray[np.float64]  # (M, S), >= 0: a smaller d_k only widens a cell

    @classmethod
    def of(
        cls,
        corridor: Corridor,
        faces: int,
        alpha: NDArray[np.float64],
        beta: NDArray[np.float64],
    ) -> TightenedCells:
        M, dim = len(corridor.polytopes), corridor.polytopes[0].dim
        A = np.zeros((M, faces, dim))
        b = np.full((M, faces), INFINITY)
        for m, cell in enumerate(corridor.polytopes):
            k = cell.A.shape[0]
            A[m, :k], b[m, :k] = cell.A, cell.b
        return cls(A, b, alpha, beta)

    @property
    def real(self) -> NDArray[np.bool_]:
        """(M, R): the faces that are not padding."""
        return self.b < INFINITY / 2

    def shrink(self, d_k: float) -> NDArray[np.float64]:
        """(M,): how far each cell is shrunk for size d_k."""
        return (self.alpha + self.beta * d_k).max(axis=1)

    def excursion(self, P: NDArray[np.float64], d_k: float) -> float:
        """Worst amount by which a control point of P (M, n+1, dim) leaves its cell shrunk for
        d_k (<= 0: all inside)."""
        over = (
            np.einsum("mrd,mjd->mrj", self.A, P) - (self.b - self.shrink(d_k)[:, None])[..., None]
        )
        return float(np.max(np.where(self.real[:, :, None], over, -np.inf)))

    def size_limit(self, m: int, points: NDArray[np.float64]) -> float:
        """The largest d_k at which `points` (K, dim) lie in cell m shrunk for d_k; -inf if they
        do not at any size."""
        room = float((self.b[m][:, None] - self.A[m] @ points.T)[self.real[m]].min())
        limit = np.inf
        for a_s, b_s in zip(self.alpha[m], self.beta[m], strict=True):
            if b_s > 1e-12:
                limit = min(limit, (room - a_s) / b_s)
            elif a_s > room + 1e-12:
                return -np.inf
        return limit


# --- the QP's fixed structure ------------------------------------------------------------------


class TrajectoryQp:
    """Index arithmetic of the planner QP for one shape; values are filled per replan.

    Variables x = [P (M, n+1, dim) in C order, d_k, delta (M,)]: delta_m is how far cell m is
    shrunk, delta_m >= alpha_ms + beta_ms d_k for each size sample s — one auxiliary per segment
    instead of repeating every corridor row per sample (3x fewer rows, far fewer ADMM
    iterations). Constraint blocks, in row order: boundary (start p, v, a; goal p, v, a), C3
    joints, corridor (cell m, face r, free control point j), shrink samples (m, s), velocity /
    acceleration / jerk hodographs, d bounds.

    The equalities pin six control points (P_0..P_2 of the first segment by the start state, the
    last three at the goal at rest): they get no corridor rows. The planner bounds d_k by them
    instead, exactly (`Planner._pinned_size_limit`); that drops a third of the corridor rows on
    the paper scenario (3 segments) and an eighth in 3-D (8), and every row costs ADMM time.

    The solver sees delta_m / `delta_scale`, which gives its column (one entry per corridor row
    of the cell) unit norm: unscaled, that dense column slowed ADMM (median iterations on the
    benchmark's replans 425 -> 300 in 3-D, p90 787 -> 475 on the paper scenario).
    """

    SIZE_SAMPLES = 3  # zeta d_k, d_r at the segment start, d_r at the segment end

    def __init__(
        self,
        segments: int,
        degree: int,
        dim: int,
        faces: int,
        hodographs: tuple[int, ...] = (1, 2, 3),
    ) -> None:
        if not set(hodographs) <= {1, 2, 3}:
            raise ValueError(f"hodograph orders must be among 1, 2, 3, got {hodographs}")
        self.M, self.n, self.dim, self.R = segments, degree, dim, faces
        self.hodographs = tuple(sorted(hodographs))
        M, n, D, R, S = segments, degree, dim, faces, self.SIZE_SAMPLES
        self.n_p = M * (n + 1) * D
        self.d_index = self.n_p
        self.delta_index = self.n_p + 1 + np.arange(M)
        self.delta_scale = 1.0 / np.sqrt(R * (n + 1))
        pid = np.arange(self.n_p).reshape(M, n + 1, D)
        free = np.ones((M, n + 1), dtype=bool)  # control points not pinned by the equalities
        free[0, :3] = False
        free[-1, n - 2 :] = False
        mask = np.broadcast_to(free[:, None, :], (M, R, n + 1))  # (m, r, j) with a corridor row
        self._corr_cell = np.nonzero(mask)[:2]  # (m, r) of every corridor row
        rows: list[NDArray[np.int64]] = []
        cols: list[NDArray[np.int64]] = []
        row = 0

        def add(r: NDArray[np.int64], c: NDArray[np.int64]) -> None:
            rows.append(r.ravel())
            cols.append(c.ravel())

        # boundary: start order r uses P[0, 0..r], end order r uses P[M-1, n-r..n]
        for side in ("start", "end"):
            for order in range(3):
                for k in range(D):
                    js = np.arange(order + 1) if side == "start" else np.arange(n - order, n + 1)
                    seg = 0 if side == "start" else M - 1
                    add(np.full(len(js), row), pid[seg, js, k])
                    row += 1
        # joints: p_m^(r)(T_m) - p_{m+1}^(r)(0) = 0, r = 0..3
        self.joint_start = row
        for m in range(M - 1):
            for order in range(4):
                for k in range(D):
                    end_js, start_js = np.arange(n - order, n + 1), np.arange(order + 1)
                    add(
                        np.full(2 * (order + 1), row),
                        np.concatenate([pid[m, end_js, k], pid[m + 1, start_js, k]]),
                    )
                    row += 1
        self.n_joint = row - self.joint_start
        self.n_eq = row  # boundary and joint rows come first: the equality constraints
        # corridor rows (m, r, j) of the free points: dim entries of P[m, j] then delta_m
        n_corr = int(mask.sum())
        p_cols = np.broadcast_to(pid[:, None, :, :], (M, R, n + 1, D))[mask]
        s_cols = np.broadcast_to(self.delta_index[:, None, None], (M, R, n + 1))[mask]
        add(
            np.repeat(row + np.arange(n_corr)[:, None], D + 1, axis=-1),
            np.concatenate([p_cols, s_cols[:, None]], axis=-1),
        )
        row += n_corr
        # shrink samples (m, s): beta_ms d_k - delta_m <= -alpha_ms
        shrink_rows = row + np.arange(M * S).reshape(M, S)
        add(
            np.repeat(shrink_rows[..., None], 2, axis=-1),
            np.stack(
                [np.full((M, S), self.d_index), np.broadcast_to(self.delta_index[:, None], (M, S))],
                -1,
            ),
        )
        row += M * S
        # hodographs of order 1..3: control point i uses P[m, i..i+r]
        self.hodo_start = row
        self.hodo_blocks = []
        for order in self.hodographs:
            cnt = n + 1 - order
            r_idx = row + np.arange(M * cnt * D).reshape(M, cnt, D)
            js = np.arange(cnt)[:, None] + np.arange(order + 1)[None, :]  # (cnt, order+1)
            c_idx = pid[:, js, :]  # (M, cnt, order+1, D)
            add(
                np.broadcast_to(r_idx[:, :, None, :], (M, cnt, order + 1, D)).transpose(0, 1, 3, 2),
                c_idx.transpose(0, 1, 3, 2),
            )
            self.hodo_blocks.append((order, row, cnt))
            row += M * cnt * D
        self.d_row = row
        add(np.array([row]), np.array([self.d_index]))
        row += 1
        self.m_rows = row
        # cost: upper triangle of each (n+1)x(n+1) block per (segment, axis), and d
        iu, ju = np.triu_indices(n + 1)
        self._iu, self._ju = iu, ju
        p_r = pid[:, iu, :]  # (M, T, D)
        p_c = pid[:, ju, :]
        self.pattern = QpPattern(
            n=self.n_p + 1 + M,
            m=self.m_rows,
            p_rows=np.concatenate([p_r.transpose(0, 2, 1).ravel(), [self.d_index]]).astype(
                np.int64
            ),
            p_cols=np.concatenate([p_c.transpose(0, 2, 1).ravel(), [self.d_index]]).astype(
                np.int64
            ),
            a_rows=np.concatenate(rows).astype(np.int64),
            a_cols=np.concatenate(cols).astype(np.int64),
        )
        self._unit_d = {r: derivative_matrix(n, r, 1.0) for r in range(4)}
        # hodograph control point i of order r: its non-zero band of unit[r] (on P_i..P_{i+r})
        self._bands = [
            np.stack([self._unit_d[r][i, i : i + r + 1] for i in range(cnt)])
            for r, _row, cnt in self.hodo_blocks
        ]
        # Equality rows come in groups of D consecutive rows, one per axis (see above): the
        # axis-0 rows, their entries in pattern order and the control points they touch.
        a_rows, a_cols = self.pattern.a_rows, self.pattern.a_cols
        entries0 = np.flatnonzero((a_rows < self.n_eq) & (a_rows % D == 0))
        assert np.all(a_cols[entries0] % D == 0), "equality row groups are not axis-major"
        rows0 = np.arange(0, self.n_eq, D)
        # where each entry goes in the (rows per axis, points) matrix, and every axis's targets
        self._eq_axis0 = (
            rows0,
            entries0,
            (np.searchsorted(rows0, a_rows[entries0]), a_cols[entries0] // D),
            rows0[:, None] + np.arange(D)[None, :],  # axis k's rows follow axis 0's
        )
        # Value templates of the equality rows, in row order, with the power of the duration
        # each entry is divided by (derivative order r: 1 / T^r).
        unit = self._unit_d
        self._start_vals = np.concatenate([np.tile(unit[r][0, : r + 1], D) for r in range(3)])
        self._start_pow = np.concatenate([np.full(D * (r + 1), r) for r in range(3)])
        self._end_vals = np.concatenate([np.tile(unit[r][-1, n - r :], D) for r in range(3)])
        self._end_pow = self._start_pow
        joint = [np.concatenate([unit[r][-1, n - r :], -unit[r][0, : r + 1]]) for r in range(4)]
        self._joint_vals = np.concatenate([np.tile(v, D) for v in joint])
        self._joint_pow = np.concatenate([np.full(D * len(v), r) for r, v in enumerate(joint)])
        self._joint_next = np.concatenate(
            [np.tile(np.r_[np.zeros(r + 1, bool), np.ones(r + 1, bool)], D) for r in range(4)]
        )

    def exact_equalities(
        self, x: NDArray[np.float64], a_values: NDArray[np.float64], target: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """x moved (least-norm) onto the equality rows E x = target exactly.

        ADMM meets the equalities (start state, goal at rest, C3 joints) only to its tolerance;
        one small projection makes them hold to rounding, so the plan is C3 and starts exactly
        where the last one was. The move is sub-millimetre; the corridor check runs after it.
        Every equality row constrains one axis, with the same coefficients on every axis, so
        the projection is one small system (rows per axis) solved for all axes at once.
        """
        D, rows0, entries0, at, axis_rows = self.dim, *self._eq_axis0
        E = np.zeros((len(rows0), self.n_p // D))
        E[at] = a_values[entries0]
        P = x[: self.n_p].reshape(-1, D)  # (points, axes)
        T = target[axis_rows]
        fix = E.T @ np.linalg.solve(E @ E.T, E @ P - T)
        out = x.copy()
        out[: self.n_p] = (P - fix).ravel()
        return out

    def start_points(self, start: NDArray[np.float64], T0: float) -> NDArray[np.float64]:
        """P_0, P_1, P_2 of segment 0 implied by the start p, v, a (Bezier endpoint derivatives)."""
        n = self.n
        p0, v0, a0 = start
        p1 = p0 + v0 * T0 / n
        p2 = 2 * p1 - p0 + a0 * T0**2 / (n * (n - 1))
        return np.stack([p0, p1, p2])

    def hodograph_excess(
        self,
        P: NDArray[np.float64],
        durations: NDArray[np.float64],
        limits: tuple[float, float, float],
        orders: tuple[int, ...],
    ) -> float:
        """Worst relative excess max(|h| / limit) - 1 over the hodograph control points h of the
        given derivative orders of the control points P (M, n+1, dim): <= 0 when all are within
        their limits. Segment 0's first 3 - order points, which the start state fixes, are left
        out (the QP widens their bounds, see `values`)."""
        worst = -np.inf
        for order in orders:
            h = np.einsum("ij,mjd->mid", self._unit_d[order], P) / durations[:, None, None] ** order
            h = np.abs(h) / limits[order - 1]
            h[0, : max(0, 3 - order)] = 0.0
            worst = max(worst, float(h.max()) - 1.0)
        return worst

    def values(
        self,
        durations: NDArray[np.float64],
        start: NDArray[np.float64],
        goal: NDArray[np.float64],
        A: NDArray[np.float64],
        b: NDArray[np.float64],
        size_alpha: NDArray[np.float64],
        size_beta: NDArray[np.float64],
        limits: tuple[float, float, float],
        d_bounds: tuple[float, float],
        d_nom: float,
        jerk_weight: float,
        size_weight: float,
        exact_jerk: bool,
    ) -> tuple[NDArray[np.float64], ...]:
        """(P values, q, A values, l, u) in pattern order.

        A (M, R, dim) and b (M, R) are the padded cells (zero rows with b = +inf are padding);
        the tightening of sample s on segment m is size_alpha[m, s] + size_beta[m, s] d_k.
        """
        M, n, D, S = self.M, self.n, self.dim, self.SIZE_SAMPLES
        T = durations
        parts: list[NDArray[np.float64]] = [
            self._start_vals / T[0] ** self._start_pow,
            self._end_vals / T[-1] ** self._end_pow,
        ]
        if M > 1:  # joint m: end rows of segment m (T_m), minus start rows of m+1 (T_{m+1})
            Tj = np.where(self._joint_next, T[1:, None], T[:-1, None])
            parts.append((self._joint_vals / Tj**self._joint_pow).ravel())
        eq = np.concatenate([start[:3].ravel(), goal, np.zeros(2 * D), np.zeros(self.n_joint)])
        lo, hi = eq, eq
        corr_u = b[self._corr_cell]
        corr = np.empty((len(corr_u), D + 1))
        corr[:, :D] = A[self._corr_cell]
        corr[:, D] = np.where(corr_u < INFINITY / 2, self.delta_scale, 0.0)  # padding: 0 <= inf
        parts.append(corr.ravel())
        shrink = np.stack([size_beta, np.full((M, S), -self.delta_scale)], axis=-1)
        parts.append(shrink.ravel())
        lo_arr = [lo, np.full(corr_u.size + M * S, -INFINITY)]
        hi_arr = [hi, corr_u.ravel(), -size_alpha.ravel()]
        # The start state fixes P_0..P_2 of segment 0, hence its first hodograph points; where
        # those already exceed a limit (a conservative bound: the inherited state itself is
        # within limits), the bound is widened to them, or no plan could ever continue it.
        head = self.start_points(start, T[0])  # (3, dim)
        for (order, _row, cnt), band in zip(self.hodo_blocks, self._bands, strict=True):
            lim = limits[order - 1]
            vals = band[None, :, None, :] / (T[:, None, None, None] ** order)  # (M, cnt, 1, r+1)
            parts.append(np.broadcast_to(vals, (M, cnt, D, order + 1)).ravel())
            bound = np.full((M, cnt, D), lim)
            fixed = max(0, 3 - order)  # hodograph points of segment 0 that use only P_0..P_2
            if fixed:
                forced = (
                    np.abs(np.stack([band[i] @ head[i : i + order + 1] for i in range(fixed)]))
                    / T[0] ** order
                )
                bound[0, :fixed] = np.maximum(lim, forced * (1 + 1e-9) + 1e-9)
            lo_arr.append(-bound.ravel())
            hi_arr.append(bound.ravel())
        parts.append(np.array([1.0]))
        lo_arr.append(np.array([d_bounds[0]]))
        hi_arr.append(np.array([d_bounds[1]]))

        if exact_jerk:
            H = jerk_cost_matrix(n, 1.0)[None] / T[:, None, None] ** 5  # (M, n+1, n+1)
        else:
            H = np.broadcast_to(third_difference_cost_matrix(n), (M, n + 1, n + 1))
        h_up = 2.0 * jerk_weight * H[:, self._iu, self._ju]  # (M, tri)
        p_vals = np.concatenate(
            [np.repeat(h_up[:, None, :], D, axis=1).ravel(), [2.0 * size_weight]]
        )
        q = np.zeros(self.n_p + 1 + M)
        q[self.d_index] = -2.0 * size_weight * d_nom
        return p_vals, q, np.concatenate(parts), np.concatenate(lo_arr), np.concatenate(hi_arr)


# --- the planner ---------------------------------------------------------------------------------


def _world_bounds(
    cfg: ScenarioConfig, margin: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Box holding start, goal and every obstacle's (x, y[, z]) extent, plus a margin."""
    dim = cfg.swarm.dim
    pts = [np.asarray(cfg.swarm.start, float), np.asarray(cfg.swarm.goal, float)]
    for ob in cfg.obstacles:
        if ob.circle is not None or ob.cylinder is not None:
            c = ob.circle if ob.circle is not None else ob.cylinder
            assert c is not None
            r = c[2]
            lo_hi = [np.array([c[0] - r, c[1] - r]), np.array([c[0] + r, c[1] + r])]
        elif ob.sphere is not None:
            c3, r = np.asarray(ob.sphere[:3]), ob.sphere[3]
            lo_hi = [c3 - r, c3 + r]
        else:
            assert ob.box is not None
            half = len(ob.box) // 2
            lo_hi = [np.asarray(ob.box[:half]), np.asarray(ob.box[half:])]
        for p in lo_hi:
            q = np.asarray(cfg.swarm.start, float).copy()
            q[: min(dim, len(p))] = p[:dim]
            pts.append(q)
    arr = np.array(pts)
    return arr.min(axis=0) - margin, arr.max(axis=0) + margin


def allocate_durations(
    lengths: NDArray[np.float64], v0: float, v_cruise: float, accel: float, minimum: float
) -> NDArray[np.float64]:
    """Segment durations from a trapezoidal speed profile over the whole horizon: from the
    current speed v0 to v_cruise at `accel`, cruise, then down to rest at the local goal.

    Each segment then gets the time the profile spends on its leg, so segment m of the curve
    stays near leg m — the cell built around it. (Length / speed per leg would make the middle
    segments carry the peak speed past the ends of their cells.)
    """
    total = float(lengths.sum())
    v0 = min(max(v0, 0.0), v_cruise)
    # distance to accelerate and to stop; a triangle when the horizon is too short to cruise
    d_up = (v_cruise**2 - v0**2) / (2 * accel)
    d_down = v_cruise**2 / (2 * accel)
    v_peak = v_cruise
    if d_up + d_down > total:
        v_peak = float(np.sqrt(max(accel * total + 0.5 * v0**2, v0**2)))
        d_up = max(0.0, (v_peak**2 - v0**2) / (2 * accel))
        d_down = total - d_up

    def time_at(s: float) -> float:
        if s <= d_up:  # s = v0 t + a t^2 / 2
            return (-v0 + np.sqrt(v0**2 + 2 * accel * s)) / accel
        t_up = (v_peak - v0) / accel
        if s <= total - d_down:
            return t_up + (s - d_up) / v_peak
        t_cruise = (total - d_down - d_up) / v_peak
        rest = max(0.0, total - s)  # time to stop from here is sqrt(2 rest / a)
        return t_up + t_cruise + (v_peak - np.sqrt(2 * accel * rest)) / accel

    cum = np.concatenate([[0.0], np.cumsum(lengths)])
    times = np.array([time_at(float(x)) for x in cum])
    return np.maximum(np.diff(times), minimum)


def _split_first_leg(path: NDArray[np.float64], fraction: float | None) -> NDArray[np.float64]:
    """The path with an extra vertex `fraction` of the way along its first leg."""
    if fraction is None or len(path) < 2:
        return path
    return np.insert(path, 1, path[0] + fraction * (path[1] - path[0]), axis=0)


class Planner:
    """Replans the leader's trajectory and formation size; owns its roadmap and QP solvers."""

    def __init__(self, cfg: ScenarioConfig) -> None:
        self.cfg = cfg
        pc, f = cfg.planner, cfg.formation
        self.dim = cfg.swarm.dim
        self.layout = Layout(pc.segments, pc.degree, self.dim, f.size_model)
        self.field = ObstacleField.of(obstacles_from_config(cfg) + self._ground(cfg))
        self.goal = np.asarray(cfg.swarm.goal, dtype=np.float64)
        # Legs keep room for the smallest formation; wide passages (nominal size) are preferred.
        r = cfg.swarm.vehicle_radius_m
        self.path_clearance = pc.zeta * f.d_min_m + r
        self.preferred_clearance = pc.zeta * f.d_nom_m + r
        self.speed = cfg.plan_speed_mps
        # Section 5 inflates each cell's box by 1.0 m, yet zeta d_nom = 1.1 m: taken literally no
        # box could ever hold the nominal formation, even in open space. The box is artificial
        # (obstacles are cut by their own faces), so it is inflated by at least zeta d_nom.
        self.inflation = max(pc.box_inflation_m, pc.zeta * f.d_nom_m + 2 * pc.margin_m)
        self._solvers: dict[tuple[int, bool], tuple[TrajectoryQp, QpSolver]] = {}
        self._last_route: NDArray[np.float64] | None = None
        self._last_plan: tuple[PlanParams, float] | None = None  # its s(t) and d_k: a warm start
        if f.size_model == "polynomial":
            self._poly_duration = transition_duration(f.d_min_m, f.d_nom_m, f.size_rate_mps)

    @staticmethod
    def _ground(cfg: ScenarioConfig) -> tuple[Ground, ...]:
        """In 3-D the ground is an obstacle to the planner: flight stays above min_altitude."""
        return () if cfg.swarm.dim == 2 else (Ground(-cfg.swarm.min_altitude_m),)

    @cached_property
    def roadmap(self) -> Roadmap:
        lo, hi = _world_bounds(self.cfg, margin=2.0 * self.cfg.formation.d_nom_m + 1.0)
        if self.dim == 2:
            res = self.cfg.planner.grid_resolution_m
        else:  # a 3-D lattice at the 2-D resolution would be needlessly dense
            res = max(
                self.cfg.planner.grid_resolution_m, float(np.prod(hi - lo) / 12_000) ** (1 / 3)
            )
        return Roadmap.build(self.field, lo, hi, res, self.path_clearance, self.preferred_clearance)

    @cached_property
    def cost_to_go(self) -> CostToGo:
        return CostToGo.build(self.roadmap, self.goal)

    def _route(self, p: NDArray[np.float64], replan: int) -> NDArray[np.float64]:
        """W_ini: the global route from p. Consecutive replans continue the previous route (the
        leader flies along it), which spares the roadmap search; a fresh search runs every
        `FRESH_ROUTE_EVERY` replans, or when the previous route is out of sight."""
        if self._last_route is not None and replan % FRESH_ROUTE_EVERY != 0:
            route = reuse_route(self._last_route, p, self.field, self.path_clearance)
            if route is not None:
                self._last_route = route
                return route
        self._last_route = guidance_path(self.roadmap, self.cost_to_go, p)
        return self._last_route

    def _follower_lag(self, velocity: NDArray[np.float64]) -> NDArray[np.float64]:
        """Steady lag of a follower on the Section 5 P-law behind its slot: v / k_track."""
        fc = self.cfg.followers
        if fc.control != "velocity":
            return np.zeros_like(velocity)
        speed = float(np.linalg.norm(velocity))
        return velocity * (min(speed, fc.max_speed_mps) / max(speed, 1e-9) / fc.gain)

    def initial_size(self, t0: float) -> SizeTransition:
        """The size before the first plan: nominal, at rest."""
        d = self.cfg.formation.d_nom_m
        if self.cfg.formation.size_model == "filter":
            return FilterSizeTransition.hold(d, t0, self.cfg.formation.tau_d_s)
        return PolynomialSizeTransition.hold(d, t0, self._poly_duration)

    def _next_size(self, size: SizeTransition, t0: float, d_k: float) -> SizeTransition:
        if isinstance(size, FilterSizeTransition):
            return continue_transition(size, t0, d_k)
        return continue_transition(size, t0, d_k, duration=self._poly_duration)

    def _size_affine(
        self, size: SizeTransition, t0: float, times: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """d_r(t) = alpha(t) + beta(t) d_k for the transition the plan would start (any shape
        is affine in its target): evaluated at `times`."""
        f = self.cfg.formation
        at_min = self._next_size(size, t0, f.d_min_m)
        at_nom = self._next_size(size, t0, f.d_nom_m)
        v_min = np.asarray(at_min.eval(times), dtype=np.float64)
        v_nom = np.asarray(at_nom.eval(times), dtype=np.float64)
        if f.d_nom_m == f.d_min_m:
            return v_nom, np.zeros_like(v_nom)
        beta = (v_nom - v_min) / (f.d_nom_m - f.d_min_m)
        return v_min - beta * f.d_min_m, beta

    def _solver(self, faces: int, full: bool = False) -> tuple[TrajectoryQp, QpSolver]:
        """The QP and its OSQP set-up for cells of up to `faces` faces: one per face count, as
        padding rows cost ADMM time like real ones (rounding the count up to a multiple of 4 made
        28 % of the corridor rows padding, against 12 %; a set-up costs ~2.5 ms, done ahead by
        `warm_up`, and `_warm_start` does not depend on the solver's last solution). `full`: with
        the rows of the SCREENED limits too."""
        key = (faces, full)
        if key not in self._solvers:
            orders = (1, 2, 3) if full else tuple(sorted({1, 2, 3} - set(SCREENED)))
            qp = TrajectoryQp(self.layout.segments, self.layout.degree, self.dim, faces, orders)
            self._solvers[key] = (qp, QpSolver(qp.pattern))
        return self._solvers[key]

    def warm_up(self) -> None:
        """Build the roadmap and set OSQP up for the problem shapes replans will most likely
        have, so that no replan in flight pays for a first set-up (tens of ms in 3-D).

        A leader calls this before take-off; it changes no result."""
        _ = self.roadmap, self.cost_to_go
        base = 2 * self.dim + 1  # box faces plus at least one cut
        most = 2 * self.dim + min(len(self.field.obstacles), 12)
        for faces in range(base, max(base, most) + 1):
            for full in (False, True):
                self._solver(faces, full)[1].prepare()

    def plan(
        self,
        t0: float,
        start: NDArray[np.float64],
        size: SizeTransition | None = None,
        replan: int = 0,
    ) -> Plan:
        """Replan from the reference state `start` = [p, v, a] (3, dim) at time t0.

        Raises `PlanningError` when no certified plan exists (the caller keeps its last plan).
        """
        t_begin = time.perf_counter()
        pc, f = self.cfg.planner, self.cfg.formation
        start = np.asarray(start, dtype=np.float64)
        if start.shape != (3, self.dim) or not np.all(np.isfinite(start)):
            raise PlanningError(f"start state must be finite (3, {self.dim}), got {start.tolist()}")
        size = size if size is not None else self.initial_size(t0)

        # Eq. (12) between the start and the local goal region: waypoints past the horizon do
        # not shape this replan, so they are not optimised.
        path = truncate(self._route(start[0], replan), pc.horizon_m)
        path = optimize_waypoints(
            path,
            self.field,
            pc.smooth_weight,
            pc.clearance_weight,
            self.preferred_clearance,
            self.path_clearance,
        )
        t_path = time.perf_counter()
        corridor_ms = 0.0
        limits = (self.speed, pc.max_acc_mps2, pc.max_jerk_mps3)
        last_error: PlanningError | None = None
        qp_ms, iterations = 0.0, 0
        for attempt, (split, stretch) in enumerate(RETRIES[: pc.max_retries + 1]):
            legs, _ = cut_horizon(_split_first_leg(path, split), pc.horizon_m, pc.segments)
            t_c = time.perf_counter()
            # The formation flying now must fit the first cell (eq. 8 from t_k on): balls of
            # radius d_r(t0) around the leader's reference and around where followers on the
            # Section 5 P-law trail their slots (v / k_track behind).
            d_now = float(size.eval(t0))
            footprint = np.stack([start[0], start[0] - self._follower_lag(start[1])])
            corridor = build_corridor(
                legs, self.field, self.inflation, pc.zeta * f.d_nom_m, self.path_clearance,
                keep=(footprint, d_now + pc.margin_m),
            )  # fmt: skip
            corridor_ms += (time.perf_counter() - t_c) * 1e3
            if corridor.polytopes[0].excursion(footprint).max() + d_now + pc.margin_m > 1e-9:
                # an obstacle closer than the formation flying now: no QP can fix that
                last_error = PlanningError(
                    f"the formation (footprint {d_now:.3f} m) does not fit the first corridor cell"
                )
                continue
            qp, solver = self._solver(corridor.max_faces)
            lengths = np.linalg.norm(np.diff(legs, axis=0), axis=1)
            durations = stretch * allocate_durations(
                lengths, float(np.linalg.norm(start[1])), CRUISE * self.speed,
                PROFILE_ACCEL * pc.max_acc_mps2, MIN_SEGMENT_S,
            )  # fmt: skip
            ends = t0 + np.concatenate([[0.0], np.cumsum(durations)])
            alpha_e, beta_e = self._size_affine(size, t0, ends)
            alpha = np.stack([np.zeros(pc.segments), alpha_e[:-1], alpha_e[1:]], axis=1)
            beta = np.stack([np.full(pc.segments, pc.zeta), beta_e[:-1], beta_e[1:]], axis=1)
            cells = TightenedCells.of(corridor, qp.R, alpha, beta)
            d_top = min(f.d_nom_m, self._pinned_size_limit(qp, start, legs[-1], durations, cells))
            if d_top < f.d_min_m:  # no QP needed to know it is infeasible
                last_error = PlanningError(
                    "the start state or the local goal leaves its cell tightened for d_min"
                )
                continue
            # The QP works relative to the start point: small coordinates keep OSQP's relative
            # tolerances meaningful wherever the swarm is.
            origin = start[0]
            rel_start = start.copy()
            rel_start[0] = 0.0
            rel_b = np.where(cells.real, cells.b - cells.A @ origin, cells.b)
            problem = (
                durations, rel_start, legs[-1] - origin, cells.A, rel_b, alpha + pc.margin_m,
                beta, limits, (f.d_min_m, d_top), f.d_nom_m, pc.jerk_weight, pc.size_weight,
                pc.jerk_cost == "exact",
            )  # fmt: skip
            x0 = self._warm_start(qp, legs, ends, origin, cells, d_top)
            try:
                # First without the rows of the limits that are rarely reached (SCREENED); if the
                # answer breaks one, again with every row, from where the first solve ended.
                for full in (False, True):
                    qp, solver = self._solver(qp.R, full)
                    x0, P, d_k, excursion, ms, its = self._solve(
                        qp, solver, qp.values(*problem), x0, origin, cells, d_top
                    )
                    qp_ms += ms
                    iterations += its
                    if full or qp.hodograph_excess(P, durations, limits, SCREENED) <= LIMIT_TOL:
                        break
            except PlanningError as exc:
                last_error = exc
                continue
            if excursion > MAX_EXCURSION_M:
                last_error = PlanningError(
                    f"solution leaves its tightened cell by {excursion * 1e3:.2f} mm"
                )
                continue
            params = PlanParams(replan, t0, durations, P, self._next_size(size, t0, d_k))
            self._last_plan = (params, d_k)
            t_end = time.perf_counter()
            stats = PlanStats(
                path_ms=(t_path - t_begin) * 1e3,
                corridor_ms=corridor_ms,
                qp_ms=qp_ms,
                total_ms=(t_end - t_begin) * 1e3,
                iterations=iterations,
                max_excursion_m=excursion,
                retries=attempt,
            )
            return Plan(
                params,
                corridor,
                corridor.shrunk(pc.zeta * d_k),
                path,
                d_k,
                legs[-1],
                bool(np.abs(legs[-1] - self.goal).max() < 1e-9),
                stats,
            )
        raise PlanningError(
            f"replan {replan} at t={t0:.2f}s infeasible after {pc.max_retries} retries "
            f"(shorter first segment, longer durations): {last_error}"
        )

    def _warm_start(
        self,
        qp: TrajectoryQp,
        legs: NDArray[np.float64],
        ends: NDArray[np.float64],
        origin: NDArray[np.float64],
        cells: TightenedCells,
        d_top: float,
    ) -> NDArray[np.float64]:
        """Where ADMM starts: the last certified plan resampled onto this replan's segment times
        (the new plan takes over from it, and mostly follows it), with its d_k; before any plan,
        control points spread evenly along the legs at d_nom. (d at most d_top.)

        On a fixed corpus of the benchmark's 3-D QPs this took 17 % fewer ADMM iterations in all
        (median 200 -> 150) than starting from the solver's last solution, which lies at other
        times and relative to another origin."""
        n = qp.n
        tau = np.arange(n + 1) / n
        if self._last_plan is None:
            d = self.cfg.formation.d_nom_m
            P = legs[:-1, None, :] + tau[None, :, None] * np.diff(legs, axis=0)[:, None, :]
        else:
            last, d = self._last_plan
            times = ends[:-1, None] + tau[None, :] * np.diff(ends)[:, None]  # (M, n+1)
            samples = piecewise_positions(
                last.control_points, last.durations, last.t0, times.ravel()
            ).reshape(qp.M, n + 1, qp.dim)
            P = np.einsum("jk,mkd->mjd", interpolation_matrix(n), samples)
        x = np.empty(qp.pattern.n)
        x[: qp.n_p] = (P - origin).ravel()
        d = min(d, d_top)
        x[qp.d_index] = d
        x[qp.delta_index] = (cells.shrink(d) + self.cfg.planner.margin_m) / qp.delta_scale
        return x

    def _solve(
        self,
        qp: TrajectoryQp,
        solver: QpSolver,
        values: tuple[NDArray[np.float64], ...],
        x0: NDArray[np.float64],
        origin: NDArray[np.float64],
        cells: TightenedCells,
        d_top: float,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], float, float, float, int]:
        """One QP solve with the equalities made exact and the result measured (`_read`); when
        it leaves a tightened cell by more than MAX_EXCURSION_M, `refine` once. Returns the
        solver's x, P, d_k, the excursion, the solve time (ms) and ADMM iterations."""
        a_vals, eq_target = values[2], values[3][: qp.n_eq]
        res = solver.solve(*values, x0=x0)
        ms, its = res.solve_ms, res.iterations
        P, d_k, excursion = self._read(
            qp.exact_equalities(res.x, a_vals, eq_target), qp, origin, cells, d_top
        )
        if excursion > MAX_EXCURSION_M:
            res = solver.refine()
            ms, its = ms + res.solve_ms, its + res.iterations
            P, d_k, excursion = self._read(
                qp.exact_equalities(res.x, a_vals, eq_target), qp, origin, cells, d_top
            )
        return res.x, P, d_k, excursion, ms, its

    def _read(
        self,
        x: NDArray[np.float64],
        qp: TrajectoryQp,
        origin: NDArray[np.float64],
        cells: TightenedCells,
        d_top: float,
    ) -> tuple[NDArray[np.float64], float, float]:
        """Control points (absolute), d_k and the worst excursion of a QP solution.

        d_k is clipped to [d_min, d_top] (d_top: d_nom or the pinned points' limit), which the
        solver meets only to its tolerance; a smaller d_k only widens the tightened cells."""
        P = x[: qp.n_p].reshape(self.layout.control_points_shape) + origin
        d_k = min(max(float(x[qp.d_index]), self.cfg.formation.d_min_m), d_top)
        return P, d_k, cells.excursion(P, d_k)

    def _pinned_size_limit(
        self,
        qp: TrajectoryQp,
        start: NDArray[np.float64],
        goal: NDArray[np.float64],
        durations: NDArray[np.float64],
        cells: TightenedCells,
    ) -> float:
        """The largest d_k at which the control points the equalities pin (P_0..P_2 of the first
        segment by the start state, the last three at the local goal) lie in their tightened
        cells; -inf if no size fits them.

        These points are exact, not a solver's answer, so no margin applies. The QP has no
        corridor rows for them: d_k <= this limit replaces those rows exactly, since a smaller
        d_k only widens every tightened cell. A limit below d_min also tells an attempt that no
        QP can solve, before any solve (OSQP needed 1,000-4,000 iterations to give up on such
        problems).
        """
        return min(
            cells.size_limit(0, qp.start_points(start, float(durations[0]))),
            cells.size_limit(-1, goal[None]),
        )
