"""The grid's constants stand for what they say (``agent.hearing``), and the architecture's
account of them is the code's."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from agent import hearing
from agent.peers import PeerStates
from agent.step import OWN_STATE_MAX_AGE_S
from protocol.dynamics import AGE_CAP_S
from protocol.scenario import load_scenario
from protocol.scenario_catalog import shipped_path
from protocol.scenario_toml import revised

ARCHITECTURE = (Path(__file__).resolve().parents[3] / "docs" / "ARCHITECTURE.md").read_text()


def test_the_realtime_age_covers_the_sims_bound_and_a_missed_own_sample() -> None:
    assert hearing.REALTIME_AGE_S >= AGE_CAP_S + OWN_STATE_MAX_AGE_S


def test_the_architecture_states_the_speed_bound_and_the_age_of_the_code() -> None:
    factor = {2.0: "twice"}[hearing.SPEED_BOUND_FACTOR]
    assert f"speed bound `V` ({factor} the reference speed)" in ARCHITECTURE
    assert f"{hearing.REALTIME_AGE_S:g} s in real time, 0 in lock-step" in ARCHITECTURE


def test_radii_follow_the_scenario_and_the_mode() -> None:
    sc = load_scenario(shipped_path("goal_swap_20"))
    lock, real = hearing.Hearing.for_scenario(sc), hearing.Hearing.for_scenario(
        revised(sc, mode="realtime"))
    assert lock.speed_bound_mps == hearing.SPEED_BOUND_FACTOR * sc.reference_speed_mps()
    assert lock.age_s == 0.0 and real.age_s == hearing.REALTIME_AGE_S
    assert real.use_m(0.0) > lock.use_m(0.0) >= 2.0 * (sc.coupling.radius_limit_m
                                                       + sc.coupling.hysteresis_m)
    assert lock.cell_m == lock.subscribe_m(lock.speed_bound_mps)
    # A robot at rest wants its own cell's neighbours: the cell is as wide as what a robot at
    # the speed bound subscribes around it.
    assert len(lock.wanted((0.5, 0.5), (0.0, 0.0))) == 9
    assert math.isinf(hearing.Hearing.for_scenario(
        load_scenario(shipped_path("paper_ex1_rigid"))).cell_m)


def test_subscriptions_declare_new_cells_at_once_and_undeclare_old_ones_a_sample_later() -> None:
    subs = hearing.Subscriptions(frozenset({(0, 0), (0, 1)}))
    assert subs.update(frozenset({(0, 1), (1, 1)})) == (frozenset({(1, 1)}), frozenset())
    assert subs.current == frozenset({(0, 0), (0, 1), (1, 1)})
    assert subs.update(frozenset({(0, 1), (1, 1)})) == (frozenset(), frozenset({(0, 0)}))
    assert subs.current == frozenset({(0, 1), (1, 1)})


def test_a_robot_that_heard_nobody_last_step_waits_for_the_robots_near_it_it_holds() -> None:
    """Robot 0 holds everyone's state of step 0 and nobody's of step 1 (a slow step): at step
    2 it waits for every robot it holds near enough by its latest state, not for nobody (a
    robot that waited for nobody started its rounds from old states, and under load in real
    time the pairs built from them were taken whole step after step). A robot held far away
    is not waited for; once one robot's state of step 1 is in, whom it waits for is the ones
    heard then, as every step."""
    sc = revised(load_scenario(shipped_path("goal_swap_20")), mode="realtime")
    grid = hearing.Hearing.for_scenario(sc)
    peers = PeerStates(sc.n_robots, sc.dim, sc.dt_s, sc.nominal.kd_per_s,
                       sc.fleet().u_max_mps2, hearing=(grid, 0))
    p0, v0 = sc.initial_state()
    p0 = p0 - p0[0]  # robot 0 at the origin
    far = 10.0 * grid.subscribe_m(grid.speed_bound_mps)
    p0[5] = np.array([far, far])
    near = {j for j in range(1, sc.n_robots) if j != 5
            and float(np.linalg.norm(p0[j])) <= grid.expect_m(0.0)}
    assert near  # the case has robots near and far
    for j in range(sc.n_robots):
        peers.store(j, 0, p0[j], v0[j])
    for step in (1, 2):
        peers.store(0, step, p0[0], v0[0])
    waited = peers.expected(2)
    assert waited is not None and near <= waited and 5 not in waited
    first = min(near)
    peers.store(first, 1, p0[first], v0[first])
    assert peers.expected(2) == {first}
