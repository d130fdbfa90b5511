"""Scenarios whose robots see obstacles only when sensed (issue 25) through the in-memory
reference: no collision and no obstacle contact, every robot within its own bound and its
speed cap (``protocol.sensing``) at every tick. The default suite runs a cut of
``moving_field_sensed`` (whose first steps the lock-step processes of
tests/integration/test_beyond_paper.py must reproduce); the full-length outcomes run with
``pytest -m slow``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from coordinator.reference.inmemory import RunRecord
from coordinator.reference.replay import summary_from_record
from protocol.scenario import load_scenario
from tests.support import reference_run

SCENARIOS = Path(__file__).resolve().parents[4] / "scenarios"
CUT_STEPS = 50  # the integration cut's steps (2.5 s)


def _check(record: RunRecord) -> dict[str, object]:
    sc = record.scenario
    summary = summary_from_record(record, compute_gaps=False)
    assert summary["exit"] == "completed" and summary["collisions"] == 0
    assert summary["obstacle_contacts"] == 0
    assert float(summary["min_barrier_gap_m"]) >= 0.0  # type: ignore[arg-type]
    fleet = sc.fleet()
    assert np.all(np.linalg.norm(record.u, axis=2) <= fleet.u_max_mps2 * (1 + 1e-6))
    caps = sc.speed_caps_mps()
    assert np.all(np.isfinite(caps))
    speeds = np.linalg.norm(record.v, axis=2)
    assert np.all(speeds <= caps[None, :] + 1e-3), float((speeds - caps).max())
    return summary


def test_a_cut_of_the_moving_field_is_safe_within_every_cap() -> None:
    record = reference_run(load_scenario(SCENARIOS / "moving_field_sensed.toml"),
                           steps=CUT_STEPS)
    _check(record)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["mixed_morph_sensed", "moving_field_sensed"])
def test_sensed_scenarios_reach_their_goals_safely(name: str) -> None:
    record = reference_run(load_scenario(SCENARIOS / f"{name}.toml"))
    summary = _check(record)
    assert float(summary["final_goal_error_m"]) <= 0.1  # type: ignore[arg-type]
