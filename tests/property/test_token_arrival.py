"""When a presence token arrives does not change what a robot does (``agent.step``,
"Unheard robots"). zenoh-python calls each subscriber on a thread of its own, so nothing
orders a liveliness token with the samples: a token its robot declared before its control
can reach another robot steps after the tick that control made (CI saw it two steps late).
A robot dates a token from its step and from its own samples, and brakes from the same step
whenever the token comes, up to the step it would brake on.

Robot 0 goes at rest or fast, step by step at random: its subscription radius grows with its
speed, so robot 1's token, two cells off, is in a cell it hears on its fast steps only (it
comes near with robot 0's own moves, and goes). Robot 1 moves into that cell at a random step
and no state of it ever comes. The token reaches robot 0 on time, or a random number of steps
late; the controls' statuses must be the same, step by step.

A token that goes away is gone when its going arrives, which nothing can date earlier: a late
going must make the robot brake longer, never less.
"""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from agent.hearing import Hearing
from agent.step import RobotStep
from protocol.channel import ChannelModel
from protocol.messages import Control, Tick, pack
from protocol.reach import SILENT_AFTER_S
from protocol.scenario import Scenario
from tests.support import make_scenario

DT_S = 0.05
SILENT_STEPS = round(SILENT_AFTER_S / DT_S)
STEPS = 3 * SILENT_STEPS
CELL = (2, 0)  # two cells off robot 0's, heard at the speed bound, not at rest


def _scenario() -> Scenario:
    """Two robots 200 m apart on a grid (a coupling radius), no formation, over a channel
    that never loses anything here but is lossy (the scenario's own short timeouts)."""
    return make_scenario(2, 2, np.array([[0.0, 0.0], [200.0, 0.0]]), mode="lockstep",
                         duration_s=STEPS * DT_S, dt_s=DT_S,
                         **{"coupling.radius_m": 2.5, "formation.edges": [],
                            "network.all_links.drop_probability": 1e-4})


SCENARIO = _scenario()
HEARING = Hearing.for_scenario(SCENARIO)
P0, V0 = SCENARIO.initial_state()


def _sample(step: int, fast: bool) -> Tick:
    """Robot 0's sample of ``step``, at rest or at the speed bound along x."""
    v = V0.copy()
    if fast:
        v[0] = [HEARING.speed_bound_mps, 0.0]
    return Tick(step=step, t_s=step * DT_S, n_robots=2, dim=2, p=pack(P0), v=pack(v),
                age_bound_s=0.0).sensor_sample(0)


def _statuses(fast: list[bool], since: int, arrives: int, goes: int | None = None) -> list[str]:
    """Robot 0's control status at every step, robot 1's token (``CELL`` from ``since``)
    handed to it just before its sample of step ``arrives``, and its going (``goes``: robot 1
    moved away, or its process ended) just before that of step ``goes``."""
    robot = RobotStep(0, SCENARIO, channel=ChannelModel(SCENARIO.network, SCENARIO.seed),
                      orphan_grace_s=1.0)
    robot.liveliness("robot", "1", True, 0.0)
    statuses: list[str] = []
    now = 0.0
    for k in range(STEPS):
        if k == arrives:
            robot.presence(1, CELL, since, True)
        if k == goes:
            robot.presence(1, CELL, since, False)
        robot.receive_tick(_sample(k, fast[k]), now)
        while not (controls := [o for o in robot.take_outputs() if isinstance(o, Control)]):
            due = robot.get_timer()
            assert due is not None
            now = max(now, due)
            robot.handle_timer(now)
        statuses.append(controls[0].status)
        now += DT_S
    return statuses


def test_the_cell_is_heard_fast_and_not_at_rest() -> None:
    assert HEARING.hears(P0[0], (HEARING.speed_bound_mps, 0.0), CELL)
    assert not HEARING.hears(P0[0], (0.0, 0.0), CELL)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(fast=st.lists(st.booleans(), min_size=STEPS, max_size=STEPS),
       since=st.integers(0, SILENT_STEPS), delay=st.integers(1, SILENT_STEPS + 1))
@example(fast=[True] * STEPS, since=2, delay=2)  # the case CI met: it brakes, on time
@example(fast=[False] * 3 + [True] * (STEPS - 3), since=1, delay=4)  # near by its own move
@example(fast=[False] * 3 + [True] * (STEPS - 3), since=2, delay=2)  # own move a step later
def test_a_late_token_changes_no_status(fast: list[bool], since: int, delay: int) -> None:
    on_time = _statuses(fast, since, since)
    late = _statuses(fast, since, since + delay)
    assert late == on_time, (late, on_time)
    if all(fast):
        assert on_time.index("brake") == since + SILENT_STEPS + 1, on_time


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(fast=st.lists(st.booleans(), min_size=STEPS, max_size=STEPS),
       gone=st.integers(SILENT_STEPS + 2, STEPS - 2), delay=st.integers(1, SILENT_STEPS))
@example(fast=[True] * STEPS, gone=SILENT_STEPS + 4, delay=3)  # braking when it goes
def test_a_token_that_goes_late_makes_the_robot_brake_longer_never_less(
        fast: list[bool], gone: int, delay: int) -> None:
    on_time = _statuses(fast, 0, 0, gone)
    late = _statuses(fast, 0, 0, min(gone + delay, STEPS))
    assert late[:gone] == on_time[:gone], (late, on_time)
    assert all(s == "brake" for s, t in zip(late, on_time, strict=True) if t == "brake"), \
        (late, on_time)
    if all(fast):
        assert on_time[gone - 1] == "brake" and on_time[gone] != "brake", on_time
        assert late[gone:gone + delay] == ["brake"] * delay, late
