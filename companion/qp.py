"""Sparse convex QP with a fixed sparsity pattern, solved by OSQP (the solver of eq. 16).

    minimise 1/2 x' P x + q' x   subject to   l <= A x <= u

A `QpPattern` fixes where the non-zeros of P (upper triangle) and A are, in the caller's own
order of entries; `QpSolver` sets OSQP up once for that pattern and afterwards only pushes new
values (`update` + warm start), which is what a replanning loop needs: same shape every time,
different numbers. Every solve is checked; an unsolved problem raises `PlanningError`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import osqp
from numpy.typing import NDArray
from scipy import sparse

from companion.errors import PlanningError

INFINITY = 1e30  # OSQP's infinity
# `refine` tightens the tolerances this many times: at 1e-4 a row is met to ~1 mm over a horizon
# of metres, well inside the planner's 1 cm margin (100x: 4 % more ADMM iterations in all on the
# 3-D benchmark).
REFINE_FACTOR = 10


@dataclass(frozen=True, slots=True, eq=False)
class QpPattern:
    """Coordinates of the non-zeros, one entry per value the caller will supply.

    P entries must lie in the upper triangle (row <= col); duplicates are not allowed.
    """

    n: int  # variables
    m: int  # constraint rows
    p_rows: NDArray[np.int64]
    p_cols: NDArray[np.int64]
    a_rows: NDArray[np.int64]
    a_cols: NDArray[np.int64]

    def __post_init__(self) -> None:
        if np.any(self.p_rows > self.p_cols):
            raise ValueError("P entries must be in the upper triangle")
        for name, r, c, shape in (
            ("P", self.p_rows, self.p_cols, (self.n, self.n)),
            ("A", self.a_rows, self.a_cols, (self.m, self.n)),
        ):
            key = r.astype(np.int64) * shape[1] + c
            if np.unique(key).size != key.size:
                raise ValueError(f"{name} pattern has duplicate entries")


def _csc_order(rows: NDArray[np.int64], cols: NDArray[np.int64]) -> NDArray[np.int64]:
    """Permutation taking caller-ordered values to CSC data order (column-major, rows sorted)."""
    return np.lexsort((rows, cols))


def _csc(
    rows: NDArray[np.int64],
    cols: NDArray[np.int64],
    order: NDArray[np.int64],
    shape: tuple[int, int],
) -> sparse.csc_matrix:
    """CSC matrix with the full pattern and placeholder ones (explicit zeros would be dropped)."""
    r, c = rows[order], cols[order]
    indptr = np.searchsorted(c, np.arange(shape[1] + 1)).astype(np.int64)
    return sparse.csc_matrix((np.ones(len(r)), r.astype(np.int64), indptr), shape=shape)


@dataclass(frozen=True, slots=True)
class QpResult:
    x: NDArray[np.float64]
    iterations: int
    solve_ms: float  # wall time of update + solve
    status: str


class QpSolver:
    """OSQP set up once for a pattern; `solve` pushes new values and warm-starts.

    The corridor constraints are safety constraints, and OSQP meets a row only to
    eps_abs + eps_rel * |A x| (metres here): millimetres at 1e-3 over a horizon of several metres,
    centimetres at its default. Tolerances here are 1e-3;
    the planner tightens every cell by an explicit margin (`planner.margin_m`, 1 cm) and measures
    every result, and when one still misses, `refine` continues from it with 10x tighter
    tolerances instead of starting over. (Against 2e-4 with a 2 mm margin this cut the
    benchmark's median ADMM iterations 250 -> 200 on the paper scenario and 262 -> 175 in 3-D.)
    """

    SETTINGS = dict(
        eps_abs=1e-3,
        eps_rel=1e-3,
        # OSQP's polish (an active-set solve after ADMM) failed on 239 of 250 benchmark replans
        # (degenerate active sets: pinned control points on cell faces) and cost 0.06-0.16 ms.
        polishing=False,
        # A replan that needs more is better retried than waited for: at eps 1e-3 OSQP may
        # not detect a nearly infeasible attempt at all. (The benchmark's solved QPs need at
        # most ~1,800.)
        max_iter=4000,
        verbose=False,
        warm_starting=True,
        adaptive_rho=True,
        # OSQP's default (0) times its set-up to choose how often rho adapts, so the same QP took
        # different iteration counts on a busy host (p99 1,375 where a quiet run had 600): a
        # fixed interval makes every solve, hence every plan, repeatable.
        adaptive_rho_interval=25,
    )

    def __init__(self, pattern: QpPattern) -> None:
        self.pattern = pattern
        self._p_order = _csc_order(pattern.p_rows, pattern.p_cols)
        self._a_order = _csc_order(pattern.a_rows, pattern.a_cols)
        self._P = _csc(pattern.p_rows, pattern.p_cols, self._p_order, (pattern.n, pattern.n))
        self._A = _csc(pattern.a_rows, pattern.a_cols, self._a_order, (pattern.m, pattern.n))
        self._solver: osqp.OSQP | None = None
        self._last_x: NDArray[np.float64] | None = None

    def solve(
        self,
        p_values: NDArray[np.float64],
        q: NDArray[np.float64],
        a_values: NDArray[np.float64],
        l: NDArray[np.float64],
        u: NDArray[np.float64],
        x0: NDArray[np.float64] | None = None,
    ) -> QpResult:
        """Solve with these values (caller's entry order), warm-started from the primal `x0`
        (default: the last solution); raise `PlanningError` unless OSQP reports the problem
        solved."""
        if x0 is not None and (np.shape(x0) != (self.pattern.n,) or not np.all(np.isfinite(x0))):
            raise ValueError(f"x0 must be {self.pattern.n} finite values, got shape {np.shape(x0)}")
        t0 = time.perf_counter()
        px = np.ascontiguousarray(p_values[self._p_order], dtype=np.float64)
        ax = np.ascontiguousarray(a_values[self._a_order], dtype=np.float64)
        l = np.maximum(l, -INFINITY)
        u = np.minimum(u, INFINITY)
        if self._solver is None:
            self._P.data[:] = px
            self._A.data[:] = ax
            self._solver = osqp.OSQP()
            self._solver.setup(self._P, q, self._A, l, u, **self.SETTINGS)
        else:
            self._solver.update(q=q, l=l, u=u, Px=px, Ax=ax)
        # Warm-start the primal only: the last problem's duals priced other cells' faces, and
        # starting from them left the iteration tail twice as long (3-D benchmark p99 1095 -> 633
        # iterations, the median 175 -> 200). After a failed solve, start from zero: the iterates
        # it leaves behind kept a feasible successor from converging.
        if x0 is None:
            x0 = self._last_x if self._last_x is not None else np.zeros(self.pattern.n)
        self._solver.warm_start(x=x0, y=np.zeros(self.pattern.m))
        try:
            result = self._run(t0)
        except PlanningError:
            self._last_x = None
            raise
        self._last_x = result.x
        return result

    def prepare(self) -> None:
        """Set OSQP up now (symbolic and numeric factorisation) with placeholder values, so that
        the first real `solve` is an update like every later one."""
        if self._solver is None:
            p = self.pattern
            diag = (p.p_rows == p.p_cols).astype(np.float64)  # identity P: well posed
            self._P.data[:] = diag[self._p_order]
            self._solver = osqp.OSQP()
            self._solver.setup(
                self._P, np.zeros(p.n), self._A, np.full(p.m, -INFINITY), np.full(p.m, INFINITY),
                **self.SETTINGS,
            )  # fmt: skip

    def refine(self) -> QpResult:
        """Re-solve the last problem, warm-started, with REFINE_FACTOR times tighter tolerances."""
        if self._solver is None:
            raise PlanningError("refine() before any solve()")
        t0 = time.perf_counter()
        eps = {k: self.SETTINGS[k] / REFINE_FACTOR for k in ("eps_abs", "eps_rel")}
        self._solver.update_settings(**eps)
        try:
            return self._run(t0)
        finally:
            self._solver.update_settings(**{k: self.SETTINGS[k] for k in eps})

    def _run(self, t0: float) -> QpResult:
        assert self._solver is not None
        res = self._solver.solve(raise_error=False)
        ms = (time.perf_counter() - t0) * 1e3
        if res.info.status_val != osqp.SolverStatus.OSQP_SOLVED:
            raise PlanningError(f"OSQP status {res.info.status} after {res.info.iter} iterations")
        return QpResult(np.array(res.x), int(res.info.iter), ms, str(res.info.status))
