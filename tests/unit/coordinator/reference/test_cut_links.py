"""Two robots that cannot hear each other, in the in-memory reference: a duel (two robots
16 m apart, each bound for the other's start, on a grid of proximity coupling) whose link
between them is cut, from the start or after they had heard each other. Neither ever holds a
fresh state of the other as they close, so no row of either end keeps the pair; what keeps it
is the presence tokens (``agent.hearing.PresenceToken``): each robot knows the other is in a
cell it listens to and that it cannot hear it, and brakes (``agent.step``); over a one-way
cut the robot that is not heard is told so in the other's states (``RobotState.unheard``)
and brakes too. Without the tokens the two robots drive through each other (checked here, so
the test can fail)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from agent.step import RobotStep
from coordinator.reference.inmemory import RunRecord, run_inmemory
from tests.support import cut_link_duel

CUT_FOR_GOOD = {"drop_probability": 1.0}
# A cut that starts at a seeded random step (about 2 s in) and never ends.
CUT_LATER = {"burst": {"p_enter": 0.025, "p_exit": 1e-9, "drop_probability": 1.0}}


def _links(fault: dict[str, Any], both_ways: bool) -> list[dict[str, Any]]:
    links = [{"src": "robot/1", "dst": "robot/0", **fault}]
    if both_ways:
        links.append({"src": "robot/0", "dst": "robot/1", **fault})
    return links


def _pair_distance(record: RunRecord) -> float:
    return float(record.min_pair_distance.min())


def test_the_duel_is_a_real_one_the_robots_come_close_when_they_hear_each_other() -> None:
    record = run_inmemory(cut_link_duel([]))
    sc = record.scenario
    assert sc.safety.d_min_m <= _pair_distance(record) < 3.0


@pytest.mark.parametrize("fault, both_ways", [(CUT_FOR_GOOD, True), (CUT_LATER, True),
                                              (CUT_LATER, False)],
                         ids=["both ways from the start", "both ways later", "one way later"])
def test_robots_that_cannot_hear_each_other_never_collide(fault: dict[str, Any],
                                                           both_ways: bool) -> None:
    record = run_inmemory(cut_link_duel(_links(fault, both_ways)))
    sc = record.scenario
    assert _pair_distance(record) >= sc.safety.d_min_m
    # Robot 0 never hears robot 1 as they close: it brakes (its status says so), and so
    # does robot 1, which either cannot hear robot 0 either or is named by it as unheard.
    assert (record.status[:, 0] == "brake").any()
    assert (record.status[:, 1] == "brake").any()


def test_without_presence_tokens_the_cut_duel_collides(monkeypatch: pytest.MonkeyPatch) -> None:
    """The planted bug: robots that ignore presence tokens."""
    monkeypatch.setattr(RobotStep, "presence", lambda *args, **kwargs: None)
    record = run_inmemory(cut_link_duel(_links(CUT_FOR_GOOD, both_ways=True)))
    assert _pair_distance(record) < record.scenario.safety.d_min_m
    assert np.all(record.status == "ok")
