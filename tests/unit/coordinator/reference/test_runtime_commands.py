"""Runtime formation and goal commands through the same schedules (in-memory)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from agent.schedules import FormationSchedule
from coordinator.reference.inmemory import run_inmemory
from protocol.messages import Command
from protocol.scenario import load_scenario

SCENARIOS = Path(__file__).resolve().parents[4] / "scenarios"


def test_formation_command_morphs_continuously_from_where_the_shape_is() -> None:
    sc = load_scenario(SCENARIOS / "paper_ex3_circle_to_triangle.toml")
    sched = FormationSchedule(sc)
    before = sched.at(5.0).offsets  # mid-morph circle -> triangle
    assert sched.apply_command("formation", {"shape": "circle", "over_s": 4.0, "at_step": 100},
                               sc.dt_s) is None
    np.testing.assert_allclose(sched.at(5.0).offsets, before)  # the past is unchanged
    t0 = 100 * sc.dt_s
    np.testing.assert_allclose(sched.at(t0).offsets, sched.at(t0 - 1e-9).offsets, atol=1e-6)
    np.testing.assert_allclose(sched.at(t0 + 4.0).offsets, sc.shape_offsets("circle"),
                               atol=1e-12)


def test_bad_commands_are_refused_with_a_reason() -> None:
    sc = load_scenario(SCENARIOS / "paper_ex3_circle_to_triangle.toml")
    sched = FormationSchedule(sc)
    assert "unknown shape" in (sched.apply_command("formation", {"shape": "hexagon"}, 0.05)
                               or "")
    assert "finite" in (sched.apply_command("goal", {"goal_m": [1.0]}, 0.05) or "")
    assert "over_s" in (sched.apply_command("formation", {"shape": "circle", "over_s": -1},
                                            0.05) or "")


def test_a_running_formation_morphs_and_retargets_on_command() -> None:
    sc = load_scenario(SCENARIOS / "paper_ex1_rigid.toml")
    data = sc.model_dump()
    data["formation"]["shapes"]["triangle"] = {"shape": {"kind": "triangle", "radius_m": 2.0}}
    # The triangle is in place from step 287, the commanded goal reached at step 328 (measured);
    # 400 steps leave 72 more for both to hold.
    data["duration_s"] = 20.0
    from protocol.scenario import parse_scenario

    sc = parse_scenario(data)
    cmds = [Command(name="formation", args={"shape": "triangle", "over_s": 4.0, "at_step": 120}),
            Command(name="goal", args={"goal_m": [12.0, 6.0], "at_step": 200})]
    rec = run_inmemory(sc, commands=cmds)
    assert rec.min_pair_distance.min() >= sc.safety.d_min_m
    assert rec.final_goal_error_m() <= 0.05  # measured against the commanded goal
    np.testing.assert_allclose(rec.p[-1].mean(axis=0), [12.0, 6.0], atol=0.05)
    assert rec.formation_errors_m()[-1] <= 0.05  # in the commanded triangle
    tri = sc.shape_offsets("triangle")
    np.testing.assert_allclose(rec.p[-1] - rec.p[-1].mean(axis=0), tri, atol=0.05)
