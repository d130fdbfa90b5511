"""The grid's constants stand for what they say (``agent.hearing``), and the architecture's
account of them is the code's."""

from __future__ import annotations

import math
from pathlib import Path

from agent import hearing
from agent.step import OWN_STATE_MAX_AGE_S
from protocol.scenario import load_scenario
from protocol.scenario_catalog import shipped_path
from protocol.scenario_toml import revised
from sim.age import AGE_CAP_S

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
