"""A fleet of robots that differ (``scenarios/goal_swap_mixed.toml``: two large slow carriers
among six small fast scouts) through the in-memory reference, checked by the run's oracle
with each robot's own numbers: no pair ever inside its own barrier distance (the radii plus
the clearance, at every tick and over every held step), no robot's control above its own
bound. Real processes run a short cut of the same file and must reproduce this run's first
steps (tests/integration/test_beyond_paper.py).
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

SCENARIO = Path(__file__).resolve().parents[4] / "scenarios" / "goal_swap_mixed.toml"
# The pairs bind from step 31 and the centre jams from about step 120 (the deadlock push has
# it moving again by step 280): the first 150 steps hold over a hundred binding steps, the
# jam's start among them, at a third of the full run's cost (the slow test runs all of it).
CUT_STEPS = 150
# Every robot is within its goal tolerance from step 433 of 600 (measured) and stays there.
FULL_STEPS = 460


@cache
def _run(steps: int) -> tuple[RunRecord, dict[str, Any]]:
    record = reference_run(load_scenario(SCENARIO), steps=steps)
    return record, summary_from_record(record, compute_gaps=False)


def _check_oracle(record: RunRecord, summary: dict[str, Any]) -> None:
    sc = record.scenario
    fleet = sc.fleet()
    assert not fleet.homogeneous and "fleet" in summary
    assert summary["exit"] == "completed" and summary["collisions"] == 0
    assert float(summary["min_barrier_gap_m"]) >= 0.0
    # The same, read off the states directly: every pair at every tick, against its own.
    iu, ju = np.triu_indices(sc.n_robots, k=1)
    barrier = fleet.barrier_matrix_m()[iu, ju]
    dist = np.linalg.norm(record.p[:, iu] - record.p[:, ju], axis=2)
    assert float((dist - barrier).min()) >= 0.0
    # Two scouts pass closer than d_min_m (0.5 m, the default robots' barrier): the pair
    # keeps its own 0.45 m, not the scenario's default.
    assert float(dist.min()) < sc.safety.d_min_m
    norms = np.linalg.norm(record.u, axis=2)
    assert np.all(norms <= fleet.u_max_mps2[None, :] * (1 + 1e-6))
    assert float(summary["max_input_ratio"]) <= 1.0 + 1e-6
    carriers = [i for i in range(sc.n_robots) if sc.robot_class(i) == "carrier"]
    # The carriers' own bound (0.8 m/s^2) is used and never exceeded.
    assert float(norms[:, carriers].max()) > 0.5


def test_a_mixed_fleet_keeps_every_pair_outside_its_own_barrier() -> None:
    record, summary = _run(CUT_STEPS)
    _check_oracle(record, summary)
    assert summary["active_collision_steps"] > 100  # the rows did bind


@pytest.mark.slow
def test_a_mixed_fleet_swaps_sides() -> None:
    record, summary = _run(FULL_STEPS)
    _check_oracle(record, summary)
    assert summary["robots_not_at_goal"] == []
    assert record.scenario.goals is not None
    assert np.all(robot_goal_errors_m(record.scenario, record.p[-1])
                  <= record.scenario.goals.tolerance_m)
