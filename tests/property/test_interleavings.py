"""Anytime safety under arbitrary interleavings: hypothesis picks every event of a control step
(which message is delivered next, duplicated or lost, which robot's round times out, which
robot hits its deadline and commits), messages keep arriving after a commit and the replies
are routed on. Whatever the order, no collision row is violated while both of its ends report
``ok``, and the two committed shares of every pair are ordered (the first end promises at least
what the second relies on).

This is the test that finds the ack-after-commit hole (``agent.admm``'s docstring): with the
freeze removed it fails within a few dozen examples."""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agent.admm import RobotAdmm, StepResult
from agent.local_qp import COMMIT_FEASIBILITY_TOL_MPS2
from protocol.messages import ShareRound
from tests.support import random_case

EXAMPLES = 300
MAX_EVENTS = 250
_ACTIONS = ("deliver", "deliver", "deliver", "deliver", "duplicate", "drop", "timeout", "commit")


@settings(max_examples=EXAMPLES, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(data=st.data(), seed=st.integers(0, 2**31 - 1), n=st.integers(2, 5),
       dim=st.sampled_from([2, 3]), budget=st.integers(0, 12),
       speed=st.sampled_from([0.4, 1.5]))
def test_no_interleaving_breaks_a_row_while_both_ends_report_ok(
        data: st.DataObject, seed: int, n: int, dim: int, budget: int, speed: float) -> None:
    case = random_case(np.random.default_rng(seed), n, dim, speed_mps=speed)
    robots = [RobotAdmm(i, case.scenario, max_rounds=budget) for i in range(n)]
    pool: list[ShareRound] = []
    results: dict[int, StepResult] = {}

    def settle(robot: RobotAdmm) -> None:
        """The shell commits as soon as a robot's rounds are over."""
        if robot.finished and robot.robot not in results:
            results[robot.robot] = robot.commit()

    for r in robots:
        pool += r.begin_step(0, 0.0, case.p, case.v, u_des=case.u_des[r.robot])
        settle(r)
    for _ in range(MAX_EVENTS):
        if not pool and len(results) == n:
            break
        action = data.draw(st.sampled_from(_ACTIONS))
        live = [r for r in robots if r.robot not in results]
        if action in ("timeout", "commit") and live:
            robot = live[data.draw(st.integers(0, len(live) - 1))]
            if action == "timeout":
                pool += robot.on_round_timeout(robot.round)
            else:
                robot.abort()  # the step deadline, at any moment
            settle(robot)
        elif pool:
            msg = pool[data.draw(st.integers(0, len(pool) - 1))]
            if action != "duplicate":
                pool.remove(msg)
            if action != "drop":
                robot = robots[msg.dst]
                pool += robot.on_message(msg)  # also after its commit: replies go on
                settle(robot)
        elif live:  # nothing in flight: the round timers are what is left
            pool += live[0].on_round_timeout(live[0].round)
            settle(live[0])
    for r in robots:  # the deadline of the step
        if r.robot not in results:
            r.abort()
            results[r.robot] = r.commit()
    # Late deliveries after every commit, replies routed on (bounded: answers to answers).
    for _ in range(4 * n * n):
        if not pool:
            break
        msg = pool.pop(data.draw(st.integers(0, len(pool) - 1)))
        pool += robots[msg.dst].on_message(msg)

    u = np.stack([results[i].u for i in range(n)])
    for row in case.problem.rows:
        if row.kind != "collision" or results[row.i].status != "ok" \
                or results[row.j].status != "ok":
            continue  # a robot that could not meet its share says so (infeasible)
        slack = float(row.g @ (u[row.i] - u[row.j])) - row.b
        assert slack >= -2 * COMMIT_FEASIBILITY_TOL_MPS2, (
            f"row ({row.i}, {row.j}) violated by {-slack:.3e} m/s^2, both ends ok")
    for i in range(n):
        for j, share in results[i].shares.items():
            if i < j and i in results[j].shares:
                other = results[j].shares[i]
                n_coll = sum(1 for r in robots[i].pairs[j].rows if r.kind == "collision")
                assert np.all(share[:n_coll] >= other[:n_coll]), (i, j, share, other)
