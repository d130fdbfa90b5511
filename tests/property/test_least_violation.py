"""A commit's least-violation control (``agent.local_qp.least_violation``, DAQP) against the
same QP solved by OSQP at the robots' settings (the bench's reference,
``coordinator.bench.least_violation_cost``): on random hard rows, conflicting ones included,
within the input polytopes robots have, DAQP's control stays inside the polytope and its
objective is never worse than OSQP's once OSQP's answer is brought back inside the polytope
as the commit does."""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agent.local_qp import least_violation
from coordinator.bench.least_violation_cost import Rows, objective, solve_osqp
from protocol.polytope import input_polytope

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
    reference, _ = solve_osqp(hard, aim, c_in, h_in)
    ours, theirs = objective(u, hard, aim), objective(reference, hard, aim)
    assert ours <= theirs * (1.0 + 1e-6) + 1e-9, (ours, theirs)
