"""Anytime safety of the commit rule (docs/ARCHITECTURE.md, "One step"): whatever the round
budget (0 and 1 included) and whatever messages are lost, every committed joint control
satisfies every collision row, unless a robot reports its commit infeasible (never silently),
and no robot's control exceeds its own input bound. Half the cases are fleets of robots that
differ (each its own radius and bound, ``protocol.fleet``): every pair's rows keep its own
barrier distance, a row taken whole assumes the other's own bound, and shared rows start
split by authority. A pair an end did not trade with is held by that end against any control
of the other within the other's own bound (a whole row sized with the robot's own bound
instead fails here). A commit slack is drawn too (``Scenario.commit_slack_mps2``): an ``ok``
commit may then miss its rows by its slack, which every row asks on top, so each row as built
holds to within both ends' slack (a commit that takes 2.5 times its slack fails here)."""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from agent.admm import RobotAdmm
from agent.local_qp import COMMIT_FEASIBILITY_TOL_MPS2
from protocol.channel import ChannelModel
from protocol.scenario import (
    REALTIME_COMMIT_SLACK_MPS2,
    FixedLatency,
    LinkFaults,
    Network,
    UniformLatency,
)
from tests.support import admm_step_at, pair_allowance_mps2, random_case


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(2, 8),
    dim=st.sampled_from([2, 3]),
    budget=st.one_of(st.sampled_from([0, 1, 2]), st.integers(0, 40)),
    drop=st.one_of(st.just(0.0), st.floats(0.0, 0.5)),
    jitter=st.booleans(),
    speed=st.sampled_from([0.4, 1.5]),
    mixed=st.booleans(),
    slack=st.sampled_from([0.0, REALTIME_COMMIT_SLACK_MPS2, 0.5]),
)
def test_committed_controls_satisfy_every_collision_row(seed: int, n: int, dim: int,
                                                       budget: int, drop: float,
                                                       jitter: bool, speed: float,
                                                       mixed: bool, slack: float) -> None:
    rng = np.random.default_rng(seed)
    case = random_case(rng, n, dim, speed_mps=speed, mixed=mixed, commit_slack_mps2=slack)
    latency = UniformLatency(low_ms=0.0, high_ms=8.0) if jitter else FixedLatency(ms=0.0)
    channel = ChannelModel(Network(all_links=LinkFaults(latency=latency,
                                                        drop_probability=drop)), seed)
    robots = [RobotAdmm(i, case.scenario, max_rounds=budget) for i in range(n)]
    results = admm_step_at(case.scenario, case.p, case.v, case.u_des, max_rounds=budget,
                           channel=channel, round_timeout_s=0.005, robots=robots)
    u = np.stack([r.u for r in results])
    infeasible = {i for i, r in enumerate(results) if r.status != "ok"}
    event(f"infeasible commits: {'some' if infeasible else 'none'}")
    event(f"fleet: {'mixed' if mixed else 'alike'}")
    fleet = case.scenario.fleet()
    for i, r in enumerate(results):  # each robot within its own bound, whatever its status
        assert float(np.linalg.norm(r.u)) <= fleet.u_max_mps2[i] * (1 + 1e-6) + 1e-9, (
            i, r.u, fleet.u_max_mps2[i])
    for row in case.problem.rows:
        if row.kind != "collision":
            continue
        kept = float(row.g @ (u[row.i] - u[row.j])) - row.b
        if row.i in infeasible or row.j in infeasible:
            continue  # reported: the robot said it could not meet its share
        assert kept >= -pair_allowance_mps2(case.scenario), (
            f"row ({row.i}, {row.j}) violated by {-kept:.2e} m/s^2 with budget {budget}, "
            f"drop {drop:.2f}, commit slack {slack}")
    # A pair an end did not trade with is kept by that end alone: its control keeps every
    # collision row against any control of the other within the other's own bound.
    for i, robot in enumerate(robots):
        if i in infeasible:
            continue
        for j, pair in robot.pairs.items():
            if pair.agreed and not pair.disagreed:
                continue
            event("a pair taken whole")
            worst_other = float(fleet.u_max_mps2[j])
            for row in pair.rows:
                if row.kind != "collision":
                    continue
                reach = worst_other * float(np.linalg.norm(row.g))
                # first end: g.u_i - max g.u_j; second end: min g.u_i - g.u_j
                own = float(row.g @ results[i].u)
                kept = own - reach if pair.first else -reach - own
                # This end alone may miss by its slack; the other's worst is its bound.
                assert kept - row.b >= -2 * COMMIT_FEASIBILITY_TOL_MPS2 - slack, (
                    f"robot {i} took its row with {j} whole but keeps it only against "
                    f"controls up to {worst_other + kept - row.b:.3f} of {worst_other:.3f} m/s^2")
    # The shares themselves are ordered: the first end promises at least what the second relies
    # on, which is what makes the row hold. Two ends that traded nothing take the row whole
    # (b + u_max_j and -u_max_i), which are out of order only for a row no control can break.
    b_of = {(row.i, row.j): row.b for row in case.problem.rows if row.kind == "collision"}
    for i, r in enumerate(results):
        for j, share in r.shares.items():
            if i < j and (i, j) in b_of:
                other = results[j].shares[i]
                closing = fleet.pair(i, j).closing_accel_mps2
                assert share[0] >= other[0] or b_of[(i, j)] <= -closing, (
                    i, j, share, other)
