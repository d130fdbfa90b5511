"""The solve-cost bench's pure parts: the dense active-set reference against closed forms and
against OSQP at tight tolerance, and the capture and replay of a short in-memory run (no
timing is asserted: timing belongs to ``safeform bench --solve-cost``)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import osqp
import pytest
import scipy.sparse as sp

import agent.local_qp as local_qp
from coordinator.bench.solve_cost import (
    ADEQUATE_ERROR_MPS2,
    REFERENCE_NAME,
    SettingRow,
    SolveCostReport,
    capture,
    exact_optima,
    measure,
    pick,
    render_markdown,
    replay,
    solve_active_set,
    summarise,
    write_outputs,
)

INF = math.inf


def test_projection_onto_a_half_plane() -> None:
    # min |x - (2, 2)|^2 / 2 subject to x1 + x2 <= 1: the foot of the perpendicular.
    res = solve_active_set(np.eye(2), np.array([-2.0, -2.0]), np.array([[1.0, 1.0]]),
                           np.array([-INF]), np.array([1.0]))
    assert res.status == "solved"
    np.testing.assert_allclose(res.x, [0.5, 0.5], atol=1e-14)
    assert len(res.active) == 1


def test_box_with_an_inactive_and_an_active_bound() -> None:
    # min |x - (3, 0.2)|^2 / 2 on the box [-1, 1]^2: x1 clipped to 1, x2 free at 0.2.
    res = solve_active_set(np.eye(2), np.array([-3.0, -0.2]), np.eye(2), -np.ones(2),
                           np.ones(2))
    assert res.status == "solved"
    np.testing.assert_allclose(res.x, [1.0, 0.2], atol=1e-14)


def test_equality_row() -> None:
    # min |x|^2 / 2 subject to x1 + 2 x2 = 5: x = 5 (1, 2) / 5.
    res = solve_active_set(np.eye(2), np.zeros(2), np.array([[1.0, 2.0]]), np.array([5.0]),
                           np.array([5.0]))
    assert res.status == "solved"
    np.testing.assert_allclose(res.x, [1.0, 2.0], atol=1e-13)


@pytest.mark.parametrize(("weight", "expected"), [(2.0, (1.0, 0.0)), (0.25, (0.25, 0.75))])
def test_a_slack_with_a_linear_cost(weight: float, expected: tuple[float, float]) -> None:
    # min x^2/2 + W s subject to x + s >= 1, s >= 0 (the formation rows' exact penalty): the
    # row holds while its price x stays below W, and yields beyond.
    p_mat = np.diag([1.0, 0.0])
    a = np.array([[1.0, 1.0], [0.0, 1.0]])
    res = solve_active_set(p_mat, np.array([0.0, weight]), a, np.array([1.0, 0.0]),
                           np.array([INF, INF]))
    assert res.status == "solved"
    np.testing.assert_allclose(res.x, expected, atol=1e-13)


def test_infeasible_and_unbounded() -> None:
    infeasible = solve_active_set(np.eye(1), np.zeros(1), np.array([[1.0], [1.0]]),
                                  np.array([1.0, -INF]), np.array([INF, 0.0]))
    assert infeasible.status == "infeasible"
    assert np.all(np.isnan(infeasible.x))
    # A free variable with a linear cost and no curvature runs off.
    unbounded = solve_active_set(np.diag([1.0, 0.0]), np.array([0.0, 1.0]),
                                 np.array([[1.0, 0.0]]), np.array([-1.0]), np.array([1.0]))
    assert unbounded.status == "unbounded"


def _random_qp(rng: np.random.Generator, n: int, m: int
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A feasible QP with the robots' shape: strictly convex in most variables, a few
    with a linear cost only (slacks), one-sided and two-sided rows around a feasible point."""
    n_flat = rng.integers(0, 3)
    m_half = rng.normal(size=(n, n))
    p_mat = m_half @ m_half.T / n + 0.1 * np.eye(n)
    p_mat[n - n_flat:, :] = 0.0
    p_mat[:, n - n_flat:] = 0.0
    q = rng.normal(size=n)
    q[n - n_flat:] = np.abs(q[n - n_flat:]) + 0.5  # a positive price on every slack
    a = rng.normal(size=(m, n))
    a = np.vstack([a, np.eye(n)[n - n_flat:]])  # slacks >= 0 keep it bounded
    x0 = rng.normal(size=n)
    x0[n - n_flat:] = np.abs(x0[n - n_flat:])
    ax0 = a @ x0
    lo = ax0 - np.abs(rng.normal(size=len(ax0)))
    up = ax0 + np.abs(rng.normal(size=len(ax0)))
    kind = rng.integers(0, 3, size=len(ax0))
    lo[kind == 1] = -INF
    up[kind == 2] = INF
    lo[m:], up[m:] = 0.0, INF
    return p_mat, q, a, lo, up


def test_matches_osqp_at_tight_tolerance_on_random_small_qps() -> None:
    rng = np.random.default_rng(22)
    for _ in range(40):
        n, m = int(rng.integers(2, 8)), int(rng.integers(1, 12))
        p_mat, q, a, lo, up = _random_qp(rng, n, m)
        ref = solve_active_set(p_mat, q, a, lo, up)
        assert ref.status == "solved"
        solver = osqp.OSQP()
        solver.setup(sp.csc_matrix(np.triu(p_mat)), q, sp.csc_matrix(a), lo, up,
                     verbose=False, eps_abs=1e-11, eps_rel=1e-11, max_iter=200000,
                     polishing=False)
        res = solver.solve(raise_error=False)
        assert str(res.info.status) == "solved"
        # Feasible to round-off, and no worse than OSQP's own answer.
        ax = a @ ref.x
        assert np.all(ax >= lo - 1e-12) and np.all(ax <= up + 1e-12)
        obj = 0.5 * ref.x @ p_mat @ ref.x + q @ ref.x
        obj_osqp = 0.5 * res.x @ p_mat @ res.x + q @ res.x
        assert obj <= obj_osqp + 1e-9
        strict = np.diag(p_mat) > 0.0  # the unique part of the optimum
        np.testing.assert_allclose(ref.x[strict], res.x[strict], atol=1e-7)


def test_capture_and_replay_reproduce_a_short_run() -> None:
    traces = capture(steps=3)
    kinds = {t.kind for t in traces}
    assert kinds == {"local", "commit"}
    own = {"robots' setting": {}}
    stats = replay(traces, own, repeats=1)
    captured = [it for t in traces for it in t.iterations]
    assert stats["robots' setting"].iterations == captured
    exact = exact_optima(traces)
    assert len(exact) == len(captured)
    assert all(e.status == "solved" for e in exact)
    rows = summarise(stats, exact)
    overall = next(r for r in rows if r.kind == "all" and r.setting == "robots' setting")
    assert overall.solves == len(captured)
    assert overall.not_solved == 0
    assert overall.max_error <= ADEQUATE_ERROR_MPS2
    assert {r.setting for r in rows} == {"robots' setting", REFERENCE_NAME}


def test_the_capture_leaves_the_module_as_it_was() -> None:
    before = local_qp.osqp
    capture(steps=1)
    assert local_qp.osqp is before


def _row(setting: str, total_ms: float, inadequate: int = 0, not_solved: int = 0
         ) -> SettingRow:
    return SettingRow(setting=setting, kind="all", solves=10, median_us=1.0, p99_us=2.0,
                      total_ms=total_ms, iterations_mean=3.0, iterations_p99=4.0,
                      max_error=1e-9, max_violation=1e-10, not_solved=not_solved,
                      inadequate=inadequate)


def test_pick_takes_the_fastest_adequate_setting() -> None:
    rows = [_row("a", 5.0), _row("fast but off", 1.0, inadequate=3),
            _row("fast but failing", 1.5, not_solved=1), _row("b", 4.0),
            _row(REFERENCE_NAME, 0.5)]
    best = pick(rows)
    assert best is not None and best.setting == "b"
    assert pick([_row("off", 1.0, inadequate=1)]) is None


def test_markdown_has_one_table_row_per_setting() -> None:
    rows = [_row("a", 5.0), _row("b", 4.0)]
    report = SolveCostReport(
        command="safeform bench --solve-cost", date="2026-12-20", machine={"nproc": 2},
        load_before=(1.0, 1.0, 1.0), load_after=(2.0, 2.0, 2.0), scenario="ex3.toml",
        steps=3, solves={"local": 6, "commit": 4}, reference_status={"solved": 10},
        base_settings={}, candidates={"a": {}, "b": {}}, rows=rows, replay_matches_run=10,
        fastest_adequate="b")
    text = render_markdown(report)
    assert "| a | 1.0 | 2.0 | 5.0 |" in text
    assert "| b | 1.0 | 2.0 | 4.0 |" in text
    assert "fastest adequate setting (least total time, every solve solved and adequate): b" \
        in text


def test_measure_writes_the_json_and_the_table(tmp_path: Path) -> None:
    candidates: dict[str, dict[str, object]] = {"robots' setting": {},
                                                "eps 1e-6": {"eps_abs": 1e-6, "eps_rel": 1e-6}}
    report = measure(steps=2, candidates=candidates)
    assert report.replay_matches_run == sum(report.solves.values())
    assert report.reference_status == {"solved": sum(report.solves.values())}
    json_path, md_path = write_outputs(report, tmp_path)
    data = json.loads(json_path.read_text())
    assert {r["setting"] for r in data["rows"]} == {*candidates, REFERENCE_NAME}
    assert data["base_settings"] == json.loads(json.dumps(local_qp.OSQP_SETTINGS))
    text = md_path.read_text()
    assert "| robots' setting |" in text and "| eps 1e-6 |" in text
