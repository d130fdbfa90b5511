"""``protocol.profiles``: the schedule profiles the scenario itself is validated and aimed with."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from agent.schedules import FormationSchedule
from protocol.profiles import SETTLED_S, formation_goal_positions_m
from protocol.scenario import load_scenario

SCENARIOS = sorted((Path(__file__).resolve().parents[3] / "scenarios").glob("*.toml"))
FORMATION_SCENARIOS = [p for p in SCENARIOS if load_scenario(p).formation is not None]


@pytest.mark.parametrize("path", FORMATION_SCENARIOS, ids=lambda p: p.stem)
def test_final_slots_are_the_reference_once_everything_has_ended(path: Path) -> None:
    # Two spellings of one fact (the scenario's goals, the robots' reference): they must agree
    # to the bit, or a robot's goal and the summary's goal error would disagree.
    sc = load_scenario(path)
    expected = FormationSchedule(sc).at(SETTLED_S).positions
    np.testing.assert_array_equal(formation_goal_positions_m(sc), expected)
    np.testing.assert_array_equal(sc.goal_positions(), expected)


def test_goals_scenario_has_no_formation_slots() -> None:
    sc = next(load_scenario(p) for p in SCENARIOS if load_scenario(p).goals is not None)
    with pytest.raises(ValueError, match="no formation slots"):
        formation_goal_positions_m(sc)
