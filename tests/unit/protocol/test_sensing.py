"""Sensing ranges (``protocol.sensing``, ``Robots.sensing_range_m``): what a robot's sensor
detects, what its sample carries, the load-time refusal of a range too short (with the
shortest that would do), and a robot that builds rows only for what it sensed, remembering a
moving obstacle with its last known motion."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from agent.admm import RobotAdmm
from protocol.fleet import range_for_speed_m
from protocol.messages import Tick, pack
from protocol.polytope import inner_accel_mps2
from protocol.scenario import ScenarioError, parse_scenario
from protocol.sensing import Sensors, sightings, surface_distance_m
from tests.support import scenario_dict

DISC = {"kind": "disc", "centre_m": [4.0, 0.0], "radius_m": 0.5, "velocity_mps": [-0.2, 0.0]}
SQUARE = {"kind": "polygon", "vertices_m": [[0.0, 6.0], [1.0, 6.0], [1.0, 7.0], [0.0, 7.0]]}


def _data(range_m: float, **over: Any) -> dict[str, Any]:
    return scenario_dict(1, 2, np.zeros((1, 2)), **{
        "robots.sensing_range_m": [range_m], "formation.trajectory.max_speed_mps": 0.3,
        "obstacles": [DISC, SQUARE], **over})


def test_a_robot_detects_what_is_within_its_range_of_its_centre() -> None:
    sc = parse_scenario(_data(5.0))
    p = np.zeros(2)
    assert surface_distance_m(p, sc.obstacles[0], 0.0) == pytest.approx(3.5)
    assert surface_distance_m(p, sc.obstacles[0], 5.0) == pytest.approx(2.5)  # it moves
    assert surface_distance_m(p, sc.obstacles[1], 0.0) == pytest.approx(6.0)
    seen, centres, velocities = sightings(p, 5.0, sc.obstacles, 3.0)
    assert seen == (0,)
    np.testing.assert_allclose(centres, [[3.0, 0.0]])
    np.testing.assert_allclose(velocities, [[-0.2, 0.0]])
    assert sightings(p, 0.0, sc.obstacles, 3.0)[0] == ()


def test_the_sample_carries_the_detections_and_a_robot_without_a_range_gets_none() -> None:
    sc = parse_scenario(_data(4.0))
    tick = Tick(step=3, t_s=0.15, n_robots=1, dim=2, p=pack(np.zeros(2)), v=pack(np.zeros(2)))
    sample = Sensors(sc.obstacles, sc.fleet().sensing_range_m).sample(tick, 0)
    assert sample.seen == (0,) and set(sample.sightings()) == {0}
    plain = Sensors(sc.obstacles, np.array([np.inf])).sample(tick, 0)
    assert plain == tick.sensor_sample(0) and plain.seen == ()


def test_a_robot_builds_rows_only_for_what_it_sensed_and_remembers_it_moving() -> None:
    sc = parse_scenario(_data(3.2))
    robot = RobotAdmm(0, sc, max_rounds=0)
    p, v = np.zeros((1, 2)), np.zeros((1, 2))

    def rows_at(step: int) -> list[int]:
        t = step * sc.dt_s
        # The sample as the sim would give it: the disc is seen from t = 4 s on.
        tick = Tick(step=step, t_s=t, n_robots=1, dim=2, p=pack(p), v=pack(v))
        robot.sense(Sensors(sc.obstacles, sc.fleet().sensing_range_m).sample(tick, 0))
        robot.begin_step(step, t, p, v, u_des=np.zeros(2))
        robot.commit()
        return [r.source for r in robot.local_rows if r.kind == "obstacle"]

    assert rows_at(0) == []  # nothing sensed yet: no row, not even the static square
    assert rows_at(80) == [0]  # 4 s: the disc's surface is 3.2 m away
    robot.sense(Tick(step=81, t_s=81 * sc.dt_s, n_robots=1, dim=2, p=pack(p[0]),
                     v=pack(v[0]), view_of=0, robots=(0,)))  # a sample that saw nothing
    robot.begin_step(100, 5.0, p, v, u_des=np.zeros(2))
    (row,) = [r for r in robot.local_rows if r.kind == "obstacle"]
    # Remembered, moved on from where it was seen at 4 s with its velocity then: at 5 s its
    # centre is at 3.0 m; the barrier keeps radii + allowance + what 0.2 m/s of closing and
    # the robot's 2 m/s^2 do over one held step.
    kept = 0.5 + 0.25 + 0.02 + 0.2 * sc.dt_s + 0.5 * 2.0 * sc.dt_s**2
    assert row.h == pytest.approx(3.0**2 - kept**2, rel=1e-9)


def test_a_range_too_short_is_refused_with_the_shortest_that_would_do() -> None:
    # Reference 0.3 m/s, obstacles up to 0.2 m/s: the robot must go 0.3 m/s.
    need = range_for_speed_m(0.3, 0.25, 2.0, 0.05, 1.5, 0.02, 0.2)
    parse_scenario(_data(need + 1e-6))
    with pytest.raises(ScenarioError) as err:
        parse_scenario(_data(need - 1e-3), "sensing.toml")
    text = str(err.value)
    assert "robots.sensing_range_m: robot 0 senses" in text
    assert f"use sensing_range_m >= {need:.3f}" in text
    with pytest.raises(ScenarioError) as err:
        parse_scenario(_data(need, **{"robots.sensing_range_m": None, "robots.classes": [
            {"name": "scout", "count": 1, "sensing_range_m": need - 1e-3}]}))
    assert "robots.classes ('scout').sensing_range_m" in str(err.value)


def test_no_range_can_make_up_for_too_little_authority() -> None:
    # (1.5 + 1.5) c <= 0.3 cos(pi/16): at most 0.098 m/s of closing, less than 0.3 m/s.
    with pytest.raises(ScenarioError) as err:
        parse_scenario(_data(50.0, **{"robots.u_max_mps2": [0.3]}))
    assert "at any range" in str(err.value) and "raise its u_max" in str(err.value)


def test_sensing_ranges_are_for_lock_step_runs() -> None:
    with pytest.raises(ScenarioError, match="for lock-step runs"):
        parse_scenario(_data(10.0, mode="realtime"))


def test_a_3d_fleet_senses_spheres_with_the_cap_of_its_polytope() -> None:
    """In 3D the cap's authority term is the 3D input polytope's inscribed radius
    (``protocol.polytope``), not the 2D polygon's ``u_max cos(pi / F)``."""
    sc = parse_scenario(scenario_dict(1, 3, np.zeros((1, 3)), **{
        "robots.sensing_range_m": [10.0], "formation.trajectory.max_speed_mps": 0.3,
        "obstacles": [{"kind": "disc", "centre_m": [4.0, 0.0, 0.0], "radius_m": 0.5}]}))
    facets, u_max = sc.safety.input_facets, float(sc.fleet().u_max_mps2[0])
    assert sc.inner_accel_mps2(0) == inner_accel_mps2(3, facets, u_max)
    assert sc.inner_accel_mps2(0) < u_max * math.cos(math.pi / facets)  # a polytope's is less
    assert 0.0 < float(sc.speed_caps_mps()[0]) < math.inf
