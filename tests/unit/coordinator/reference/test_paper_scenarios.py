"""The paper's three examples in the in-memory runner (no Zenoh): safe, on goal, in shape."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from coordinator.reference.inmemory import RunRecord
from protocol.scenario import load_scenario
from tests.support import reference_run

SCENARIOS = Path(__file__).resolve().parents[4] / "scenarios"
PAPER = ("paper_ex1_rigid", "paper_ex2_scale_rotate", "paper_ex3_circle_to_triangle")


def _run(name: str) -> RunRecord:
    # Shared with the distributed run of the same file (its reference).
    return reference_run(load_scenario(SCENARIOS / f"{name}.toml"))


@pytest.mark.parametrize("name", PAPER)
def test_paper_scenario_is_safe_and_reaches_the_goal_in_shape(name: str) -> None:
    rec = _run(name)
    d_min = rec.scenario.safety.d_min_m
    assert rec.min_pair_distance.min() >= d_min, "a pair came closer than d_min"
    assert rec.final_goal_error_m() <= 0.05
    assert rec.formation_errors_m()[-1] <= 0.05
    assert np.all(rec.status == "ok")


@pytest.mark.parametrize("name", PAPER[1:])
def test_collision_rows_bind_and_the_formation_yields(name: str) -> None:
    """Examples 2 and 3 are built so the filter has work to do: rows bind, the formation gives
    way (its error grows well past the final tolerance) and recovers."""
    rec = _run(name)
    assert int(np.sum(rec.active_collision_rows > 0)) >= 20
    errors = rec.formation_errors_m()
    assert errors.max() >= 0.05
    assert rec.min_pair_distance.min() < rec.scenario.safety.d_min_m + 0.3


def test_rigid_example_never_needs_the_filter() -> None:
    rec = _run("paper_ex1_rigid")
    assert int(np.sum(rec.active_collision_rows)) == 0
    np.testing.assert_allclose(rec.u, rec.u_des, atol=1e-5)
