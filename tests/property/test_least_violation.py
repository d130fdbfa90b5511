"""A commit's least-violation control (``agent.local_qp.least_violation``, DAQP) against the
same QP solved by OSQP at its tightest settings: on random hard rows (conflicting ones
included) within the input polytopes robots have, DAQP's control stays inside the polytope
and its objective is never worse than OSQP's once OSQP's answer is brought back inside the
polytope as the commit does."""

from __future__ import annotations

import numpy as np
import osqp
import scipy.sparse as sp
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agent.hocbf import input_polytope
from agent.local_qp import (
    _VIOLATION_WEIGHT,
    COMMIT_TIGHTENING_MPS2,
    OSQP_SETTINGS,
    least_violation,
)
from protocol.arrays import FloatArray

Rows = list[tuple[FloatArray, float]]


def _objective(u: FloatArray, hard: Rows, target: FloatArray) -> float:
    slack = [max(0.0, lo + COMMIT_TIGHTENING_MPS2 - float(a @ u)) for a, lo in hard]
    return 0.5 * float((u - target) @ (u - target)) + 0.5 * _VIOLATION_WEIGHT * sum(
        s * s for s in slack)


def _osqp_reference(hard: Rows, target: FloatArray, c_in: FloatArray,
                    h_in: FloatArray) -> FloatArray:
    dim, kc = len(target), len(hard)
    n = dim + kc
    rows, lo = [], []
    for k, (a_u, need) in enumerate(hard):
        a = np.zeros(n)
        a[:dim], a[dim + k] = a_u, 1.0
        rows.append(a)
        lo.append(need + COMMIT_TIGHTENING_MPS2)
    for k in range(kc):
        a = np.zeros(n)
        a[dim + k] = 1.0
        rows.append(a)
        lo.append(0.0)
    n_slack_rows = len(lo)
    for facet in c_in:
        a = np.zeros(n)
        a[:dim] = facet
        rows.append(a)
        lo.append(-np.inf)
    up = np.full(len(lo), np.inf)
    up[n_slack_rows:] = h_in
    solver = osqp.OSQP()
    solver.setup(sp.diags(np.concatenate([np.ones(dim), np.full(kc, _VIOLATION_WEIGHT)]),
                          format="csc"),
                 np.concatenate([-target, np.zeros(kc)]), sp.csc_matrix(np.asarray(rows)),
                 np.asarray(lo), up, **OSQP_SETTINGS)
    u = np.asarray(solver.solve(raise_error=False).x[:dim], dtype=np.float64)
    load = c_in @ u
    over = load > h_in
    if np.any(over):
        u = u * float(np.min(h_in[over] / load[over]))
    return u


_coord = st.floats(-1.0, 1.0)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(dim=st.sampled_from([2, 3]), u_max=st.floats(0.5, 4.0),
       facets=st.sampled_from([8, 16]),
       rows=st.lists(st.tuples(_coord, _coord, _coord, st.floats(-6.0, 6.0)), min_size=0,
                     max_size=8),
       target=st.tuples(_coord, _coord, _coord))
def test_the_least_violation_is_exact_and_inside_the_input_bound(
        dim: int, u_max: float, facets: int, rows: list[tuple[float, float, float, float]],
        target: tuple[float, float, float]) -> None:
    c_in, h_in = input_polytope(dim, facets, u_max)
    hard: Rows = []
    for *a, need in rows:
        g = np.asarray(a[:dim], dtype=np.float64)
        norm = float(np.linalg.norm(g))
        if norm > 1e-3:  # rows are normalised to acceleration units
            hard.append((g / norm, need))
    aim = np.asarray(target[:dim], dtype=np.float64) * 2.0 * u_max
    u = least_violation(hard, aim, c_in, h_in)
    assert float(np.max(c_in @ u - h_in)) <= 1e-9
    reference = _osqp_reference(hard, aim, c_in, h_in)
    ours, theirs = _objective(u, hard, aim), _objective(reference, hard, aim)
    assert ours <= theirs * (1.0 + 1e-6) + 1e-9, (ours, theirs)
