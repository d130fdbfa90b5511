"""The robot's OSQP problems: fixed sparsity, vector-only updates between rounds."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from agent.local_qp import CommitQP, LocalQP, SlotRow
from protocol.polytope import input_polytope


class _Spy:
    """Wraps an OSQP object and records which data each update touches."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.updates: list[set[str]] = []

    def update(self, **kwargs: Any) -> None:
        self.updates.append(set(kwargs))
        self.inner.update(**kwargs)

    def solve(self, **kwargs: Any) -> Any:
        return self.inner.solve(**kwargs)


def _row(g: list[float], sign: float, lower: float) -> SlotRow:
    return SlotRow(np.asarray(g, dtype=np.float64), sign, lower)


def test_rounds_update_only_q_and_steps_keep_the_pattern() -> None:
    qp = LocalQP(2, 3, 1, input_polytope(2, 8, 2.0), rho=1.0, slack_weight=10.0)
    pattern = (qp.a_matrix.indptr.copy(), qp.a_matrix.indices.copy())
    spy = _Spy(qp._solver)
    qp._solver = spy
    for step in range(3):
        hard = [_row([1.0, 0.0], 1.0, 0.0), None, _row([0.0, 1.0], -1.0, -0.3 * step)]
        soft = [_row([0.6, 0.8], 1.0, 0.0) if step else None]
        qp.load_step(np.array([0.5, -0.2]), hard, soft)
        assert spy.updates[-1] == {"Ax", "l", "u"}
        for _ in range(4):
            qp.solve_round(np.zeros(4), np.zeros(4))
            assert spy.updates[-1] == {"q"}  # no refactorisation inside a step
        # Ax keeps the length of the original pattern: the sparsity never changes.
        assert len(qp.ax) == len(pattern[1])
    np.testing.assert_array_equal(qp.a_matrix.indptr, pattern[0])
    np.testing.assert_array_equal(qp.a_matrix.indices, pattern[1])


def test_unused_slots_stay_one_sided_and_inert() -> None:
    qp = LocalQP(2, 2, 0, input_polytope(2, 8, 2.0), rho=1.0, slack_weight=10.0)
    qp.load_step(np.array([0.3, 0.1]), [None, None], [])
    u, t, status = qp.solve_round(np.zeros(2), np.zeros(2))
    np.testing.assert_allclose(t, 0.0, atol=1e-7)  # no pull from z - w = 0
    assert status == "solved"
    np.testing.assert_allclose(u, [0.3, 0.1], atol=1e-7)
    assert np.all(np.isfinite(qp.lower[:2])) and np.all(np.isinf(qp.upper[:2]))


def test_local_step_minimises_the_augmented_lagrangian() -> None:
    """First end of one row g.u >= t with u_des violating it: the solution balances the
    tracking cost and the penalty rho/2 (t - z + w)^2 exactly (closed form)."""
    rho = 2.0
    qp = LocalQP(2, 1, 0, input_polytope(2, 16, 10.0), rho=rho, slack_weight=10.0)
    qp.load_step(np.array([0.0, 0.0]), [_row([1.0, 0.0], 1.0, 0.0)], [])
    u, t, _ = qp.solve_round(np.array([1.0]), np.array([0.0]))
    # min u^2/2 + rho/2 (t - 1)^2 s.t. u >= t  ->  u = t = rho / (1 + rho).
    assert u[0] == pytest.approx(rho / (1 + rho), abs=1e-6)
    assert t[0] == pytest.approx(rho / (1 + rho), abs=1e-6)


def test_commit_meets_fixed_shares_and_reports_conflicts() -> None:
    qp = CommitQP(2, 1, 0, input_polytope(2, 16, 2.0), slack_weight=10.0)
    qp.load_step(np.zeros(2), [_row([1.0, 0.0], 1.0, 0.0)], [])
    ok = qp.solve(np.array([0.7]), np.zeros(2))
    assert ok.status == "ok"
    assert ok.u[0] >= 0.7 and ok.u[0] == pytest.approx(0.7 + 1e-7, abs=1e-6)
    # A share beyond u_max cannot be met: the robot says so, stays in its input bound and
    # gets as close to the share as it can.
    bad = qp.solve(np.array([5.0]), np.zeros(2))
    assert bad.status == "infeasible"
    assert np.linalg.norm(bad.u) <= 2.0 + 1e-9
    reach = 2.0 * np.cos(np.pi / 16)  # the polygon's facet along +x
    assert bad.u[0] == pytest.approx(reach, abs=1e-3)
    assert bad.violation_mps2 == pytest.approx(5.0 - reach, abs=1e-3)


class _RawSpy:
    """Wraps OSQP's compiled solver and records which vectors each data update carries."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.vector_updates: list[set[str]] = []

    def update_data_vec(self, **kwargs: Any) -> None:
        self.vector_updates.append({k for k, v in kwargs.items() if v is not None})
        self.inner.update_data_vec(**kwargs)

    def solve(self) -> Any:
        return self.inner.solve()

    def __getattr__(self, name: str) -> Any:  # update_data_mat etc. (load_step's wrapper)
        return getattr(self.inner, name)

    @property
    def info(self) -> Any:
        return self.inner.info

    @property
    def solution(self) -> Any:
        return self.inner.solution


def test_direct_solver_path_updates_only_q_and_matches_the_wrapper_bit_for_bit() -> None:
    fast = LocalQP(2, 3, 1, input_polytope(2, 8, 2.0), rho=1.0, slack_weight=10.0)
    slow = LocalQP(2, 3, 1, input_polytope(2, 8, 2.0), rho=1.0, slack_weight=10.0)
    spy = _RawSpy(fast._solver._solver)
    fast._solver._solver = spy  # the direct path goes through the spy
    slow._solver = _Spy(slow._solver)  # no compiled solver to find: the public wrapper
    rng = np.random.default_rng(4)
    for step in range(3):
        hard = [_row([1.0, 0.0], 1.0, 0.0), None, _row([0.0, 1.0], -1.0, -0.3 * step)]
        soft = [_row([0.6, 0.8], 1.0, 0.0) if step else None]
        for qp in (fast, slow):
            qp.load_step(np.array([0.5, -0.2]), hard, soft)
        for _ in range(4):
            z, w = rng.normal(size=4), rng.normal(size=4)
            got, want = fast.solve_round(z, w), slow.solve_round(z, w)
            assert spy.vector_updates[-1] == {"q"}
            assert got[2] == want[2]
            assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
    assert fast.stats.solves == slow.stats.solves == 12
    assert fast.stats.iterations == slow.stats.iterations
