"""Anytime safety under arbitrary interleavings: hypothesis picks every event of a control step
(which message is delivered next, duplicated or lost, which robot's round times out, which
robot hits its deadline and commits), messages keep arriving after a commit and the replies
are routed on. Whatever the order, no collision row is violated while both of its ends report
``ok``, and the two committed shares of every pair are ordered (the first end promises at least
what the second relies on).

This is the test that finds the ack-after-commit hole (``agent.admm``'s docstring): with the
freeze removed it fails within a few dozen examples.

The second test gives every robot its own knowledge of the others: states of different ages
(some lost, some a step or three old), so the ends of a pair may build their rows from other
states, renegotiate mid-step to the older ones, decide the coupling differently, or take a
lost neighbour whole; each knows, from acks some of which are lost, which of its states the
others hold, so some pairs are agreed ahead from older states; a robot that missed its sample
plans with an older age bound than the others. Whatever each end knows and
whatever the order of events, every pair is kept while both ends report ``ok``: either the
collision rows one end built hold for the committed controls, or that end took the initial
split of rows agreed ahead and the other end's own rows (or its reach test, for a state it
holds) keep the pair.

Both tests draw fleets of robots that differ as often as fleets of one kind (each robot its
own radius and input bound, ``protocol.fleet``), and a commit slack (``Scenario.commit_slack_mps2``:
none, real time's, or a wide one): an ``ok`` commit may miss its rows by its slack, which each
row asks on top, so the row as built holds to within both ends' slack."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agent.admm import RobotAdmm, StepResult
from agent.peers import PeerStates
from protocol.arrays import FloatArray
from protocol.messages import ShareRound
from protocol.scenario import REALTIME_COMMIT_SLACK_MPS2
from tests.support import pair_allowance_mps2, play_message, random_case

EXAMPLES = 300
MAX_EVENTS = 250
_ACTIONS = ("deliver", "deliver", "deliver", "deliver", "duplicate", "drop", "timeout", "commit")


# Every step a test plays: hypothesis picks the robots, the round budget and every event.
_SETTINGS = settings(max_examples=EXAMPLES, deadline=None,
                     suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
# The commit slack: none (lock-step's), real time's, and one so wide that a commit that took
# more than its slack would break rows by far.
_CASES = given(data=st.data(), seed=st.integers(0, 2**31 - 1), n=st.integers(2, 5),
               dim=st.sampled_from([2, 3]), budget=st.integers(0, 12),
               speed=st.sampled_from([0.4, 1.5]), mixed=st.booleans(),
               slack=st.sampled_from([0.0, REALTIME_COMMIT_SLACK_MPS2, 0.5]))


def _played_steps(test: Callable[..., None]) -> Callable[..., None]:
    return _SETTINGS(_CASES(test))


def _play(data: st.DataObject, robots: list[RobotAdmm], pool: list[ShareRound]
          ) -> dict[int, StepResult]:
    """Every event of a step in an order hypothesis picks; messages go on after commits."""
    n = len(robots)
    results: dict[int, StepResult] = {}

    def settle(robot: RobotAdmm) -> None:
        """The shell commits as soon as a robot's rounds are over."""
        if robot.finished and robot.robot not in results:
            results[robot.robot] = robot.commit()

    def deliver(msg: ShareRound) -> list[ShareRound]:
        robot = robots[msg.dst]
        replies = robot.on_message(msg)  # also after its commit: replies go on
        settle(robot)
        return replies

    for r in robots:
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
            play_message(data, pool, action, deliver)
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
    return results


def _assert_agreeing_shares_ordered(robots: list[RobotAdmm],
                                    results: dict[int, StepResult]) -> None:
    for i, robot in enumerate(robots):
        for j, share in results[i].shares.items():
            pair, other_pair = robot.pairs[j], robots[j].pairs.get(i)
            if i > j or other_pair is None or j not in results or i not in results[j].shares:
                continue
            if not (pair.agreed and not pair.disagreed
                    and other_pair.agreed and not other_pair.disagreed):
                continue  # not traded: each end keeps its rows alone (checked by the caller)
            other = results[j].shares[i]
            n_coll = sum(1 for r in pair.rows if r.kind == "collision")
            assert np.all(share[:n_coll] >= other[:n_coll]), (i, j, share, other)


@_played_steps
def test_no_interleaving_breaks_a_row_while_both_ends_report_ok(
        data: st.DataObject, seed: int, n: int, dim: int, budget: int, speed: float,
        mixed: bool, slack: float) -> None:
    case = random_case(np.random.default_rng(seed), n, dim, speed_mps=speed, mixed=mixed,
                       commit_slack_mps2=slack)
    robots = [RobotAdmm(i, case.scenario, max_rounds=budget) for i in range(n)]
    pool: list[ShareRound] = []
    for r in robots:
        pool += r.begin_step(0, 0.0, case.p, case.v, u_des=case.u_des[r.robot])
    results = _play(data, robots, pool)

    u = np.stack([results[i].u for i in range(n)])
    for row in case.problem.rows:
        if row.kind != "collision" or results[row.i].status != "ok" \
                or results[row.j].status != "ok":
            continue  # a robot that could not meet its share says so (infeasible)
        kept = float(row.g @ (u[row.i] - u[row.j])) - row.b
        assert kept >= -pair_allowance_mps2(case.scenario), (
            f"row ({row.i}, {row.j}) violated by {-kept:.3e} m/s^2 (commit slack {slack}), "
            "both ends ok")
    _assert_agreeing_shares_ordered(robots, results)


STEP = 3  # the step planned; states of steps 0..3 exist


@_played_steps
def test_states_of_different_ages_and_disagreeing_ends_break_no_row(
        data: st.DataObject, seed: int, n: int, dim: int, budget: int, speed: float,
        mixed: bool, slack: float) -> None:
    rng = np.random.default_rng(seed)
    case = random_case(rng, n, dim, speed_mps=speed, mixed=mixed, commit_slack_mps2=slack)
    lag = data.draw(st.integers(1, STEP))
    sc = case.scenario.model_copy(update={
        "admm": case.scenario.admm.model_copy(update={"agreement_lag_steps": lag})})
    dt = sc.dt_s
    # Every robot's measured states of steps 0..STEP: the last one is the case's; before it,
    # the robot came there under random accelerations within its own u_max.
    u_max = sc.fleet().u_max_mps2[:, None]
    history_p = {STEP: case.p.copy()}
    history_v = {STEP: case.v.copy()}
    for s in range(STEP - 1, -1, -1):
        a = rng.uniform(-u_max, u_max, size=(n, dim)) / np.sqrt(dim)
        v_prev = history_v[s + 1] - a * dt
        history_p[s] = history_p[s + 1] - v_prev * dt - 0.5 * a * dt * dt
        history_v[s] = v_prev
    robots = [RobotAdmm(i, sc, max_rounds=budget) for i in range(n)]
    peers = [PeerStates(n, dim, dt, sc.nominal.kd_per_s, sc.fleet().u_max_mps2, lag_steps=lag)
             for _ in range(n)]
    for i in range(n):
        for j in range(n):
            # Which of robot j's states reached robot i (its own: all of them); none at all
            # as often as some, the case where only an ack stands between an initial split and
            # an end with no row.
            heard = "all" if j == i else data.draw(st.sampled_from(["all", "none", "some"]))
            got = [s for s in range(STEP + 1)
                   if heard == "all" or (heard == "some" and data.draw(st.booleans()))]
            for s in got:
                peers[i].store(j, s, history_p[s][j], history_v[s][j])
    pool: list[ShareRound] = []
    held = []
    for r in robots:
        i = r.robot
        lost = [j for j in range(n) if j != i and data.draw(st.booleans())
                and data.draw(st.booleans())]  # a quarter: its token went away
        # ... each braked by the world from a step at most a couple after this one.
        braked_from = {j: data.draw(st.integers(STEP - 3, STEP + 2)) for j in lost}
        # What robot j said it holds of robot i's states: true, but acks get lost.
        held_by = {j: [s for s in peers[j].held_steps(i) if data.draw(st.booleans())]
                   for j in range(n) if j != i}
        states = peers[i].assemble(STEP, braked_from)
        held.append(set(states.held()))
        # The sample's age bound: one per step, but a robot that missed the step's sample
        # plans with the last one it got (and agrees nothing ahead).
        missed = data.draw(st.booleans()) and data.draw(st.booleans())
        pool += r.begin_step(STEP, STEP * dt, states.p, states.v, uncooperative=lost,
                             u_des=case.u_des[i], age_s=2 * dt if missed else dt,
                             visible=states.held(), stamps=states.stamps,
                             staleness_s=states.staleness_s, common=peers[i].common,
                             holds=peers[i].held_steps, held_by=None if missed else held_by)
    results = _play(data, robots, pool)

    def keeps(robot: RobotAdmm, j: int, du: FloatArray) -> bool:
        """Whether ``robot``'s own rows keep its pair with ``j`` (``du = u_lo - u_hi``)."""
        pair = robot.pairs.get(j)
        rows = [] if pair is None else [r for r in pair.rows if r.kind == "collision"]
        if rows:
            return all(float(r.g @ du) - r.b >= -pair_allowance_mps2(sc) for r in rows)
        # A row taken alone is enforced by its own commit; none at all, though it holds a
        # state of j: its reach test (with the state's age) found no row that could bind.
        return j in held[robot.robot]

    for i, robot in enumerate(robots):
        for j, pair in robot.pairs.items():
            if results[i].status != "ok" or results[j].status != "ok":
                continue
            du = results[i].u - results[j].u if pair.first else results[j].u - results[i].u
            if keeps(robot, j, du):
                continue
            # This end's row does not hold: it took the initial split of rows agreed ahead, and
            # the other end built other ones. Its own must keep the pair.
            assert pair.agreed and keeps(robots[j], i, du), (
                f"robot {i}'s row with {j} (stamps {pair.stamps}, agreed {pair.agreed}, "
                f"disagreed {pair.disagreed}) violated, and robot {j}'s rows do not keep the "
                "pair; both ok")
    _assert_agreeing_shares_ordered(robots, results)
