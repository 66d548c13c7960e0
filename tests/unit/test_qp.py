"""The OSQP wrapper: known solutions, value updates on a fixed pattern, failures raise."""

from __future__ import annotations

import numpy as np
import pytest

from companion.errors import PlanningError
from companion.qp import QpPattern, QpSolver


def box_qp() -> QpPattern:
    # min 1/2 |x|^2 - c.x  s.t.  x0 + x1 <= u0, x in [-10, 10]^2
    return QpPattern(
        n=2, m=3,
        p_rows=np.array([0, 1]), p_cols=np.array([0, 1]),
        a_rows=np.array([0, 0, 1, 2]), a_cols=np.array([0, 1, 0, 1]),
    )  # fmt: skip


TOL = 2 * QpSolver.SETTINGS["eps_abs"]  # what ADMM promises (no polishing)


def test_solution_and_warm_updates() -> None:
    solver = QpSolver(box_qp())
    lo, hi = np.array([-np.inf, -10, -10]), np.array([1.0, 10, 10])
    res = solver.solve(np.ones(2), -np.array([2.0, 2.0]), np.ones(4), lo, hi)
    np.testing.assert_allclose(res.x, [0.5, 0.5], atol=TOL)  # projection onto x0 + x1 <= 1
    res = solver.solve(np.ones(2), -np.array([0.2, -0.3]), np.ones(4), lo, hi)
    np.testing.assert_allclose(res.x, [0.2, -0.3], atol=TOL)  # inactive
    res = solver.solve(
        np.array([2.0, 2.0]), -np.array([2.0, 0.0]), np.array([1.0, 0, 1, 1]), lo, hi
    )
    np.testing.assert_allclose(res.x, [1.0, 0.0], atol=TOL)  # value update incl. a zero entry


def test_infeasible_raises_planning_error() -> None:
    solver = QpSolver(box_qp())
    with pytest.raises(PlanningError, match="OSQP status"):
        solver.solve(
            np.ones(2),
            np.zeros(2),
            np.ones(4),
            np.array([30.0, -10, -10]),
            np.array([40.0, 10, 10]),
        )


def test_pattern_rejects_lower_triangle_and_duplicates() -> None:
    with pytest.raises(ValueError, match="upper triangle"):
        QpPattern(2, 1, np.array([1]), np.array([0]), np.array([0]), np.array([0]))
    with pytest.raises(ValueError, match="duplicate"):
        QpPattern(2, 1, np.array([0]), np.array([0]), np.array([0, 0]), np.array([1, 1]))


def test_prepare_then_solve_equals_a_cold_solve() -> None:
    lo, hi = np.array([-np.inf, -10, -10]), np.array([1.0, 10, 10])
    cold = QpSolver(box_qp()).solve(np.ones(2), -np.array([2.0, 2.0]), np.ones(4), lo, hi)
    warm = QpSolver(box_qp())
    warm.prepare()
    res = warm.solve(np.ones(2), -np.array([2.0, 2.0]), np.ones(4), lo, hi)
    np.testing.assert_allclose(res.x, cold.x, atol=TOL)


def test_a_given_start_point_is_used_and_checked() -> None:
    solver = QpSolver(box_qp())
    lo, hi = np.array([-np.inf, -10, -10]), np.array([1.0, 10, 10])
    args = (np.ones(2), -np.array([2.0, 2.0]), np.ones(4), lo, hi)
    cold = solver.solve(*args, x0=np.array([-9.0, 9.0]))
    warm = solver.solve(*args, x0=cold.x)
    np.testing.assert_allclose(warm.x, [0.5, 0.5], atol=TOL)
    assert warm.iterations <= cold.iterations
    with pytest.raises(ValueError, match="x0 must be 2 finite values"):
        solver.solve(*args, x0=np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="x0 must be 2 finite values"):
        solver.solve(*args, x0=np.zeros(3))
