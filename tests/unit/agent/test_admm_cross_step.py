"""Rounds of earlier steps (``agent.admm``): the holes ``tests/property/test_cross_step.py``
stands guard over, each played out on purpose.

Two robots, rows agreed ahead (each holds the other's state of the step before, and has heard
that the other holds its own), so a step's rounds need no message of that step; the values of
step 0 reach the other end during step 1."""

from __future__ import annotations

import numpy as np
import pytest

from agent.admm import RobotAdmm
from agent.peers import PeerStates
from protocol.messages import ShareRound
from tests.support import random_case


def _begin(robot: RobotAdmm, peers: PeerStates, step: int, p: np.ndarray, v: np.ndarray,
           u_des: np.ndarray, dt: float, held_by: dict[int, list[int]]) -> list[ShareRound]:
    states = peers.assemble(step)
    return robot.begin_step(step, step * dt, states.p, states.v, u_des=u_des, age_s=dt,
                            visible=states.held(), stamps=states.stamps,
                            staleness_s=states.staleness_s, common=peers.common,
                            holds=peers.held_steps, held_by=held_by)


def _two_steps(seed: int, since_of_1: int | None = None
               ) -> tuple[RobotAdmm, RobotAdmm, list[ShareRound], list[ShareRound],
                          list[ShareRound], list[ShareRound]]:
    """Both robots through step 0 (nothing delivered) into step 1 (agreed ahead from the
    states of step 0); returns them and their round-0 messages of steps 0 and 1."""
    case = random_case(np.random.default_rng(seed), 2, 2, speed_mps=1.5)
    sc = case.scenario.model_copy(update={
        "admm": case.scenario.admm.model_copy(update={"agreement_lag_steps": 1,
                                                      "max_rounds": 1})})
    dt = sc.dt_s
    p1, v1 = case.p + case.v * dt, case.v.copy()
    robots = [RobotAdmm(i, sc) for i in range(2)]
    peers = [PeerStates(2, 2, dt, sc.nominal.kd_per_s, sc.fleet().u_max_mps2, lag_steps=1)
             for _ in range(2)]
    for pr in peers:
        pr.store(0, 0, case.p[0], case.v[0])
        pr.store(1, 0, case.p[1], case.v[1])
    step0 = [_begin(r, peers[r.robot], 0, case.p, case.v, case.u_des[r.robot], dt, {})
             for r in robots]
    for r in robots:
        r.abort()
        r.commit()
    for i, pr in enumerate(peers):
        pr.store(i, 1, p1[i], v1[i])
    step1 = [_begin(r, peers[r.robot], 1, p1, v1, case.u_des[r.robot], dt, {1 - r.robot: [0]})
             for r in robots]
    for r in robots:
        assert r.pairs[1 - r.robot].agreed, "agreed ahead from the states of step 0"
    return robots[0], robots[1], step0[0], step0[1], step1[0], step1[1]


def _ordered(first: np.ndarray, second: np.ndarray) -> bool:
    return bool(np.all(first >= second - 1e-12))


@pytest.mark.parametrize("seed", range(12))
def test_a_round_of_an_earlier_step_that_comes_after_the_commit_waits_for_the_next_step(
        seed: int) -> None:
    """Robot 0 commits step 1 with nothing computed; then robot 1's value of step 0 comes. Had
    robot 0 computed that round at once, its answer to robot 1's next message would ack a
    round its commit never saw, and robot 1 would enforce it alone."""
    r0, r1, a0, b0, _, b1 = _two_steps(seed)
    for m in a0:
        r1.on_message(m)  # robot 1 computes round (0, 0) during step 1
    r0.abort()
    share0 = r0.commit().shares[1]
    for m in b0:
        assert r0.on_message(m) == []  # late, after the commit: kept for the next step
    replies = [out for m in b1 for out in r0.on_message(m)]
    for m in replies:
        assert (m.ack_step, m.ack) == (-1, -1), "an ack of a round the commit did not see"
        r1.on_message(m)
    r1.abort()
    share1 = r1.commit().shares[0]
    assert _ordered(share0, share1)


@pytest.mark.parametrize("seed", range(12))
def test_a_round_of_the_step_before_both_ends_computed_and_acked_replaces_the_split(
        seed: int) -> None:
    """Each end got the other's value of step 0 in step 1 and computed that round, and the
    acks came back: the ends commit from that round's consensus moved on to step 1's rows and
    from the round of step 1 the acking messages carried, not from the initial split; both
    ends hold the same candidates, bit for bit."""
    r0, r1, a0, b0, _, _ = _two_steps(seed)
    for m in b0:
        r0.on_message(m)
    for m in a0:
        r1.on_message(m)
    replies = []
    for m in r0.on_round_timeout(r0.round):  # its next message acks (0, 0)
        assert (m.ack_step, m.ack) == (0, 0)
        replies += r1.on_message(m)
    assert replies
    for m in replies:
        assert (m.ack_step, m.ack) == (1, 0)  # and it computed step 1's round 0 from it
        r0.on_message(m)
    candidates = []
    for r in (r0, r1):
        pair, past = r.pairs[1 - r.robot], r._ledgers[1 - r.robot].past[0]
        moved = past.computed[0] + (pair.b - past.b) / 2.0
        candidates.append(np.stack([moved, pair.computed[0]]))
    assert np.array_equal(candidates[0], candidates[1])
    for r in (r0, r1):
        r.abort()
    share0, share1 = r0.commit().shares[1], r1.commit().shares[0]
    # Robot 0 heard robot 1 ack step 1's round: that round alone. Robot 1 heard robot 0 ack
    # the round of step 0: that round and every later one it computed. Neither the split.
    assert np.array_equal(share0, candidates[0][1])
    assert np.array_equal(share1, candidates[0].min(axis=0))
    assert _ordered(share0, share1)


@pytest.mark.parametrize("seed", range(12))
def test_the_rounds_of_a_machine_that_was_replaced_are_not_used(seed: int) -> None:
    """Robot 1's acks and values come from a machine that began at step 0; once a message of
    its fresh machine (a later ``since``) is in, what the old one left is void."""
    r0, r1, a0, b0, _, b1 = _two_steps(seed)
    for m in b0:
        r0.on_message(m)
    for m in a0:
        r1.on_message(m)
    acks = [m for m in r1.on_round_timeout(r1.round)]
    fresh = [m.model_copy(update={"since": 1, "history": (), "done": True}) for m in b1]
    for m in fresh:
        r0.on_message(m)
    for m in acks:  # the old machine's ack of (0, 0), late
        r0.on_message(m)
    assert r0._ledgers[1].past == {} and r0._ledgers[1].acks == set()
