"""Anytime safety across steps: rounds whose values arrive a step or more late.

Several control steps play at once. Hypothesis picks every event: which message is delivered
next (of any step: one a step or two old, one of a step its receiver has not begun), duplicated
or lost; which robot's round times out or hits its deadline; when the sim publishes the next
tick (a robot that has not committed then gets its braking control, and one that is behind
skips to the newest tick); when a committed robot begins the next step; which robots' states
reached which (late, lost, or at once), so pairs are built from states of different steps,
agreed ahead, renegotiated or taken whole. A pair's ends then commit from rounds of this step
and of earlier steps whose values came late (``agent.admm``: "Rounds of earlier steps"), each
with the acks it happened to get.

Whatever the order, every step's pairs are kept while both ends report ``ok``: the collision
rows one end built hold for the two committed controls, or that end took the rows agreed
ahead and the other end's own rows keep the pair; and the committed shares of a pair both ends
traded are ordered. ``tests/unit/agent/test_admm_cross_step.py`` plants the holes this test
must find."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agent.admm import RobotAdmm, StepResult, _Pair
from agent.local_qp import COMMIT_FEASIBILITY_TOL_MPS2
from agent.peers import PeerStates
from protocol.arrays import FloatArray
from protocol.dynamics import braking_mps2
from protocol.messages import ShareRound
from tests.support import play_message, random_case

EXAMPLES = 40
STEPS = 4
MAX_EVENTS = 160 * STEPS
_ACTIONS = ("deliver", "deliver", "deliver", "deliver", "duplicate", "drop", "timeout",
            "commit", "tick", "begin", "begin")
# How late a state reaches another robot, in steps (None: lost).
_STATE_DELAYS = (0, 0, 1, 1, 2, None)


@dataclass
class _Committed:
    """One robot's commit of one step, with what it was built from."""

    result: StepResult
    pairs: dict[int, _Pair]
    held: set[int]


def _keeps(c: _Committed, j: int, du: FloatArray) -> bool:
    """Whether this end's own rows keep its pair with ``j`` (``du = u_lo - u_hi``)."""
    pair = c.pairs.get(j)
    rows = [] if pair is None else [r for r in pair.rows if r.kind == "collision"]
    if rows:
        return all(float(r.g @ du) - r.b >= -2 * COMMIT_FEASIBILITY_TOL_MPS2 for r in rows)
    # Alone: its own commit enforces it; none at all, though it holds j's state: its reach
    # test found no row that could bind.
    return j in c.held


def _check_step(commits: dict[int, _Committed]) -> None:
    for i, ci in commits.items():
        for j, pair in ci.pairs.items():
            cj = commits.get(j)
            if cj is None or ci.result.status != "ok" or cj.result.status != "ok":
                continue
            du = ci.result.u - cj.result.u if pair.first else cj.result.u - ci.result.u
            if not _keeps(ci, j, du):
                assert pair.agreed and _keeps(cj, i, du), (
                    f"robot {i}'s row with {j} at step {ci.result.step} (stamps {pair.stamps}) "
                    "violated, and the other end's rows do not keep the pair; both ok")
            other = cj.pairs.get(i)
            if i < j and other is not None and pair.agreed and not pair.disagreed \
                    and other.agreed and not other.disagreed and i in cj.result.shares:
                n_coll = sum(1 for r in pair.rows if r.kind == "collision")
                mine, theirs = ci.result.shares[j], cj.result.shares[i]
                assert np.all(mine[:n_coll] >= theirs[:n_coll]), (i, j, mine, theirs)


@settings(max_examples=EXAMPLES, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(data=st.data(), seed=st.integers(0, 2**31 - 1), n=st.integers(2, 4),
       dim=st.sampled_from([2, 3]), budget=st.integers(1, 6),
       speed=st.sampled_from([0.4, 1.5]), mixed=st.booleans(), lag=st.integers(1, 3))
def test_rounds_that_arrive_steps_late_break_no_row(
        data: st.DataObject, seed: int, n: int, dim: int, budget: int, speed: float,
        mixed: bool, lag: int) -> None:
    case = random_case(np.random.default_rng(seed), n, dim, speed_mps=speed, mixed=mixed)
    sc = case.scenario.model_copy(update={
        "admm": case.scenario.admm.model_copy(update={"agreement_lag_steps": lag})})
    dt, kd = sc.dt_s, sc.nominal.kd_per_s
    u_max = sc.fleet().u_max_mps2
    world_p, world_v = {0: case.p.copy()}, {0: case.v.copy()}
    robots = [RobotAdmm(i, sc, max_rounds=budget) for i in range(n)]
    peers = [PeerStates(n, dim, dt, kd, u_max, lag_steps=lag) for _ in range(n)]
    at = [-1] * n  # the step each robot is on
    commits: dict[int, dict[int, _Committed]] = {}  # step -> robot -> its commit
    held_now: dict[int, set[int]] = {}
    pool: list[ShareRound] = []
    published = 0

    def committed(i: int) -> bool:
        return at[i] < 0 or i in commits.get(at[i], {})

    def settle(i: int) -> None:
        robot = robots[i]
        if at[i] >= 0 and robot.finished and not committed(i):
            commits.setdefault(at[i], {})[i] = _Committed(robot.commit(), robot.pairs,
                                                          held_now[i])

    def begin(i: int) -> None:
        k = published
        at[i] = k
        peers[i].store(i, k, world_p[k][i], world_v[k][i])
        for j in range(n):
            delay = data.draw(st.sampled_from(_STATE_DELAYS)) if j != i else None
            if delay is not None and k - delay >= 0:
                peers[i].store(j, k - delay, world_p[k - delay][j], world_v[k - delay][j])
        # What each other robot said it holds of this robot's states: true (nothing is
        # forgotten here), but some of those messages were lost.
        held_by = {j: [s for s in peers[j].held_steps(i) if data.draw(st.booleans())]
                   for j in range(n) if j != i}
        states = peers[i].assemble(k)
        held_now[i] = set(states.held())
        pool.extend(robots[i].begin_step(
            k, k * dt, states.p, states.v, u_des=case.u_des[i], age_s=dt,
            visible=states.held(), stamps=states.stamps, staleness_s=states.staleness_s,
            common=peers[i].common, holds=peers[i].held_steps, held_by=held_by))
        settle(i)

    def tick() -> None:
        """The sim integrates the newest step with the controls committed for it (braking for
        a robot that has none yet) and publishes the next."""
        nonlocal published
        k = published
        u = np.stack([commits[k][i].result.u if i in commits.get(k, {})
                      else braking_mps2(world_v[k][i], kd, float(u_max[i])) for i in range(n)])
        world_p[k + 1] = world_p[k] + world_v[k] * dt + 0.5 * u * dt * dt
        world_v[k + 1] = world_v[k] + u * dt
        published = k + 1

    def deliver(msg: ShareRound) -> list[ShareRound]:
        replies = robots[msg.dst].on_message(msg)  # after a commit too
        settle(msg.dst)
        return replies

    for i in range(n):
        begin(i)
    for _ in range(MAX_EVENTS):
        live = [i for i in range(n) if not committed(i)]
        ready = [i for i in range(n) if committed(i) and at[i] < published]
        if not live and not ready and published == STEPS - 1:
            break
        action = data.draw(st.sampled_from(_ACTIONS))
        if action == "tick" and published < STEPS - 1:
            tick()
        elif action == "begin" and ready:
            begin(ready[data.draw(st.integers(0, len(ready) - 1))])
        elif action in ("timeout", "commit") and live:
            i = live[data.draw(st.integers(0, len(live) - 1))]
            if action == "timeout":
                pool.extend(robots[i].on_round_timeout(robots[i].round))
            else:
                robots[i].abort()
            settle(i)
        elif pool:
            play_message(data, pool, action, deliver)
    # The deadlines of whatever is left, to the last step.
    while True:
        for i in range(n):
            if not committed(i):
                robots[i].abort()
                settle(i)
        if published == STEPS - 1 and all(at[i] == published for i in range(n)):
            break
        if all(at[i] == published for i in range(n)):
            tick()
        for i in range(n):
            if at[i] < published:
                begin(i)
    for step_commits in commits.values():
        _check_step(step_commits)
