"""The central QP of the rows the robots held (``agent.rows``, ``central.solve_held``): the
same optimum as the full-information one where the robots' problem is the same, the robots'
own problem where it is not (proximity coupling), and every row a robot held in it, a pair
taken whole as the rows of that one robot."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from agent.admm import RobotAdmm
from coordinator.reference.central import held_problem, rows_cost, solve_central, solve_held
from coordinator.reference.inmemory import run_inmemory
from protocol.scenario import load_scenario
from tests.support import admm_step_at, random_case

SCENARIOS = Path(__file__).resolve().parents[4] / "scenarios"


def test_without_faults_and_every_pair_coupled_both_yardsticks_agree() -> None:
    scenario = load_scenario(SCENARIOS / "paper_ex3_circle_to_triangle.toml")
    record = run_inmemory(scenario, steps=120, compare_central=True)
    assert np.all(np.isfinite(record.held_gap)) and np.all(np.isfinite(record.optimality_gap))
    np.testing.assert_allclose(record.held_gap, record.optimality_gap, rtol=0, atol=1e-6)


def test_with_proximity_coupling_the_held_rows_are_the_problem_the_robots_solved() -> None:
    # Robots couple only with close robots and take the others alone at their worst case:
    # the full-information QP couples every pair and is another problem (gaps of 10-500 %
    # on every step), while the ADMM reaches the optimum of what the robots held on most. The
    # first 40 steps are the run's hardest (robots start tangled): a round budget of 300, not
    # the default 30, lets the rounds get there, so the gap measured is the yardstick's.
    scenario = load_scenario(SCENARIOS / "random_start_proximity.toml")
    record = run_inmemory(scenario, steps=40, compare_central=True, max_rounds=300)
    held, full = record.held_gap, record.optimality_gap
    assert np.all(np.isfinite(held))
    # Measured: held within 1e-3 on half the steps and 1e-2 on two thirds (the rest are rounds
    # that settled before the optimum), full-information gaps of 5 % or more on every step.
    assert float(np.median(held)) <= 1e-2 and float(np.median(full)) >= 0.5
    assert np.mean(held <= 1e-3) >= 0.4 and np.mean(held <= 1e-2) >= 0.6
    assert np.mean(full <= 0.05) <= 0.1


def test_a_pair_taken_whole_is_held_as_that_robots_own_rows() -> None:
    rng = np.random.default_rng(3)
    case = random_case(rng, 3, 2)
    sc = case.scenario
    u_max = sc.fleet().u_max_mps2
    # No rounds: no pair agrees, every collision row is taken whole at both ends.
    robots = [RobotAdmm(i, sc, max_rounds=0) for i in range(sc.n_robots)]
    results = admm_step_at(sc, case.p, case.v, case.u_des, max_rounds=0, robots=robots)
    held = [r.held_rows() for r in robots]
    for rows, robot in zip(held, robots, strict=True):
        assert rows.shared == ()
        whole = [o for o in rows.own if o.kind == "collision"]
        pairs = [pr for pr in robot.pairs.values() if any(r.kind == "collision" for r in pr.rows)]
        assert len(whole) == len(pairs)
        for pr, o in zip(pairs, whole, strict=True):
            row = next(r for r in pr.rows if r.kind == "collision")
            if pr.first:  # g . u_i >= b + u_max_j
                np.testing.assert_array_equal(o.a, row.g)
                assert o.lower == row.b + u_max[pr.neighbour]
            else:  # g . u_j <= -u_max_i - b
                np.testing.assert_array_equal(o.a, -row.g)
                assert o.lower == row.b + u_max[pr.neighbour]
    problem = held_problem(held)
    assert problem.coupling == []
    # The robots' controls keep every hard row they held (a soft one may yield), so the held
    # QP is feasible and its optimum is no dearer than their joint control.
    u = np.stack([r.u for r in results])
    assert all(r.status == "ok" for r in results)
    central = solve_held(sc, held)
    assert central.feasible
    for robot, o in problem.own:
        if not o.soft:
            assert float(o.a @ u[robot]) >= o.lower - 1e-6
    assert central.cost <= rows_cost(u, problem, sc.safety.formation_slack_weight) + 1e-9


def test_rows_both_ends_traded_count_once() -> None:
    rng = np.random.default_rng(5)
    case = random_case(rng, 3, 2)
    sc = case.scenario
    robots = [RobotAdmm(i, sc) for i in range(sc.n_robots)]
    admm_step_at(sc, case.p, case.v, case.u_des, max_rounds=sc.admm.max_rounds, robots=robots)
    held = [r.held_rows() for r in robots]
    keys = [(r.i, r.j, r.kind) for rows in held for r in rows.shared]
    problem = held_problem(held)
    assert sorted((r.i, r.j, r.kind) for r in problem.coupling) == sorted(set(keys))
    assert len(keys) == 2 * len(problem.coupling)  # every pair agreed at both ends
    # With every pair traded and nothing taken whole it is the full-information QP.
    assert abs(solve_held(sc, held).cost - solve_central(sc, case.problem).cost) <= 1e-6
