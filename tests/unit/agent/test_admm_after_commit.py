"""Regression: a robot that has committed must never ack a round outside the candidate set of
its commit. Two robots, sans IO, the calls a real-time robot's shell makes: rounds ``0..K-1``
both ways; robot 1's round-K message reaches robot 0; robot 1 aborts and commits; robot 0's
round-K message then reaches robot 1, whose reply reaches robot 0; robot 0 commits. Before the
fix both reported ``ok`` and the pair row was violated by 0.26 m/s^2 (K = 1), 0.11 (K = 2),
0.03 (K = 3): robot 1 computed round K after its commit and acked it, so robot 0 took ``A = K``
and the common value the commit rule relies on was gone."""

from __future__ import annotations

import numpy as np
import pytest

from agent.admm import RobotAdmm
from agent.local_qp import COMMIT_FEASIBILITY_TOL_MPS2
from protocol.messages import ShareRound
from tests.support import make_scenario


def _pair() -> tuple[RobotAdmm, RobotAdmm, np.ndarray, np.ndarray, np.ndarray]:
    p = np.array([[0.0, 0.0], [0.9, 0.0]])
    v = np.array([[0.6, 0.0], [-0.6, 0.0]])
    u_des = np.array([[1.8, 0.0], [0.3, 1.5]])
    sc = make_scenario(2, 2, p, **{"admm.max_rounds": 30, "admm.tolerance_mps2": 1e-9})
    return RobotAdmm(0, sc), RobotAdmm(1, sc), p, v, u_des


def _for(robot: int, msgs: list[ShareRound]) -> list[ShareRound]:
    return [m for m in msgs if m.dst == robot]


@pytest.mark.parametrize("k_late", [1, 2, 3])
def test_a_late_message_after_a_commit_cannot_break_the_pair_row(k_late: int) -> None:
    r0, r1, p, v, u_des = _pair()
    out0 = r0.begin_step(0, 0.0, p, v, u_des=u_des[0])
    out1 = r1.begin_step(0, 0.0, p, v, u_des=u_des[1])
    # Rounds 0..K-1 both ways; each round's messages are the answers to the previous one.
    for _ in range(k_late):
        next0 = [m for msg in _for(0, out1) for m in r0.on_message(msg)]
        next1 = [m for msg in _for(1, out0) for m in r1.on_message(msg)]
        out0, out1 = next0, next1
    assert r0.round == k_late and r1.round == k_late
    # Robot 1's round-K message reaches robot 0 (robot 0's round-K message is in flight).
    late_from_0 = out0
    for msg in _for(0, out1):
        r0.on_message(msg)
    # Robot 1's deadline: it aborts and commits.
    r1.abort()
    res1 = r1.commit()
    # Robot 0's round-K message reaches robot 1 after its commit; the reply goes back.
    replies = [m for msg in _for(1, late_from_0) for m in r1.on_message(msg)]
    for msg in _for(0, replies):
        r0.on_message(msg)
    r0.abort()
    res0 = r0.commit()
    assert res0.status == "ok" and res1.status == "ok"
    row = r0.pairs[1].rows[0]
    assert row.kind == "collision"
    slack = float(row.g @ (res0.u - res1.u)) - row.b
    assert slack >= -2 * COMMIT_FEASIBILITY_TOL_MPS2, (
        f"K={k_late}: pair row violated by {-slack:.3f} m/s^2 with both ends ok")
    assert float(res0.shares[1][0]) >= float(res1.shares[0][0])


def test_acks_after_a_commit_name_a_round_of_the_commit() -> None:
    r0, r1, p, v, u_des = _pair()
    out0 = r0.begin_step(0, 0.0, p, v, u_des=u_des[0])
    r1.begin_step(0, 0.0, p, v, u_des=u_des[1])
    r1.abort()
    r1.commit()
    computed_at_commit = set(r1.pairs[0].computed)
    replies = [m for msg in _for(1, out0) for m in r1.on_message(msg)]
    assert replies and all(m.done for m in replies)
    for m in replies:
        assert m.ack == -1 or m.ack in computed_at_commit
