"""The scenarios beyond the paper (obstacles, proximity neighbourhoods, 3D, goal swaps,
disturbances) at full length in the in-memory reference: safe, on goal, in shape.

Real processes run short cuts of the same scenarios and must reproduce this reference tick
for tick (tests/integration/test_beyond_paper.py, which runs after this module and compares
with the first steps of these very runs), so these outcomes are theirs too.
"""

from __future__ import annotations

from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from coordinator.analysis.summary import robot_goal_errors_m
from coordinator.reference.inmemory import RunRecord
from coordinator.reference.replay import summary_from_record
from protocol.scenario import load_scenario
from tests.support import reference_run

SCENARIOS = Path(__file__).resolve().parents[4] / "scenarios"


# Steps run where the scenario's own length only holds still at the end (measured on the full
# runs, every robot at rest to 1e-3 m/s from the step given): the goal swap's robots are all at
# their goals from step 291 of 600; the 3D formation at rest from step 395 of 520 (on goal and
# in shape to 0.05 m from 331, its last collision row at 235); the random start's from 486 of
# 600 (in shape to 0.05 m from about 200, its last collision row at 104).
STEPS = {"goal_swap_8": 400, "formation_3d": 420, "random_start_proximity": 500}


@cache
def _run(name: str) -> tuple[RunRecord, dict[str, Any]]:
    # Shared: the distributed short cuts of these files compare with its first steps.
    record = reference_run(load_scenario(SCENARIOS / f"{name}.toml"), steps=STEPS.get(name))
    # No optimality gaps: nothing here reads them, and they re-solve every step's central QP.
    summary = summary_from_record(record, compute_gaps=False)
    assert summary["exit"] == "completed"
    assert summary["collisions"] == 0
    assert float(summary["min_pair_distance_m"]) >= float(summary["d_min_m"])
    return record, summary


@pytest.mark.parametrize("name", ["corridor", "obstacle_field", "moving_obstacle"])
def test_obstacle_scenarios_never_touch_an_obstacle(name: str) -> None:
    _, summary = _run(name)
    assert summary["obstacle_contacts"] == 0
    assert float(summary["min_obstacle_clearance_m"]) >= 0.0
    assert float(summary["final_goal_error_m"]) <= 0.05
    # The formation recovers after squeezing past (the corridor deforms it most).
    assert float(summary["final_formation_error_m"]) <= 0.05
    if name == "corridor":
        assert float(summary["max_formation_error_m"]) >= 0.3


def test_random_start_with_proximity_neighbourhoods() -> None:
    _, summary = _run("random_start_proximity")
    assert float(summary["final_formation_error_m"]) <= 0.05


def test_3d_formation_past_a_sphere() -> None:
    _, summary = _run("formation_3d")
    assert summary["dim"] == 3
    assert summary["obstacle_contacts"] == 0
    assert float(summary["final_goal_error_m"]) <= 0.05


def test_goal_swap_every_robot_reaches_its_goal() -> None:
    record, summary = _run("goal_swap_8")
    assert summary["robots_not_at_goal"] == []
    errors = robot_goal_errors_m(record.scenario, record.p[-1])
    assert record.scenario.goals is not None
    assert np.all(errors <= record.scenario.goals.tolerance_m)


def test_disturbed_run_stays_safe() -> None:
    _, summary = _run("disturbed_morph")
    assert float(summary["final_goal_error_m"]) <= 0.1
