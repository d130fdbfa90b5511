"""Issue 5 with real processes: obstacles, proximity neighbourhoods, 3D, goal swaps and
disturbances, each a ``safeform run`` in lock-step over Zenoh on loopback."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from coordinator.analysis.summary import robot_goal_errors_m
from coordinator.record.reader import load_run
from tests.integration.harness import SCENARIOS, Launcher

pytestmark = [pytest.mark.integration, pytest.mark.asyncio(loop_scope="module")]

RUN_TIMEOUT_S = 150.0


async def _run(launcher: Launcher, name: str) -> dict[str, Any]:
    code, coord = await launcher.run(name, str(SCENARIOS / f"{name}.toml"),
                                     timeout_s=RUN_TIMEOUT_S)
    assert code == 0, f"{name}: exit {code}\n{coord.output}"
    summary = coord.summary()
    assert summary["exit"] == "completed"
    assert summary["collisions"] == 0
    assert float(summary["min_pair_distance_m"]) >= float(summary["d_min_m"])
    return summary


@pytest.mark.parametrize("name", ["corridor", "obstacle_field", "moving_obstacle"])
async def test_obstacle_scenarios_never_touch_an_obstacle(module_launcher: Launcher,
                                                          name: str) -> None:
    summary = await _run(module_launcher, name)
    assert summary["obstacle_contacts"] == 0
    assert float(summary["min_obstacle_clearance_m"]) >= 0.0
    assert float(summary["final_goal_error_m"]) <= 0.05
    # The formation recovers after squeezing past (the corridor deforms it most).
    assert float(summary["final_formation_error_m"]) <= 0.05
    if name == "corridor":
        assert float(summary["max_formation_error_m"]) >= 0.3


async def test_random_start_with_proximity_neighbourhoods(module_launcher: Launcher) -> None:
    summary = await _run(module_launcher, "random_start_proximity")
    assert float(summary["final_formation_error_m"]) <= 0.05


async def test_3d_formation_past_a_sphere(module_launcher: Launcher) -> None:
    summary = await _run(module_launcher, "formation_3d")
    assert summary["dim"] == 3
    assert summary["obstacle_contacts"] == 0
    assert float(summary["final_goal_error_m"]) <= 0.05


async def test_goal_swap_every_robot_reaches_its_goal(module_launcher: Launcher) -> None:
    summary = await _run(module_launcher, "goal_swap_8")
    assert summary["robots_not_at_goal"] == []
    run = load_run(module_launcher.base_dir / "goal_swap_8")
    errors = robot_goal_errors_m(run.scenario, run.p[-1])
    assert run.scenario.goals is not None
    assert np.all(errors <= run.scenario.goals.tolerance_m)


async def test_disturbed_run_stays_safe(module_launcher: Launcher) -> None:
    summary = await _run(module_launcher, "disturbed_morph")
    assert float(summary["final_goal_error_m"]) <= 0.1
