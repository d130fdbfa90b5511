"""A robot's rows in a fleet of robots that differ (``protocol.fleet``): every pair keeps its
own barrier distance with margins of its own two bounds, a row taken whole or alone assumes
the other robot's own bound, a shared row starts split by authority, obstacle rows keep each
robot's own radius, each robot's control stays within its own bound, and the start check
names the pair's barrier distance."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from agent.admm import RobotAdmm
from agent.hocbf import HocbfGains, noncooperative_row, obstacle_rows, pair_rows
from agent.start_check import describe, start_violations
from protocol.reach import blind_interval_s, dynamic_margin_m, pair_distance_m
from protocol.scenario import Scenario
from tests.support import make_scenario

RADIUS = [0.5, 0.15, 0.2]
U_MAX = [0.6, 3.0, 1.5]


def _mixed(positions: list[list[float]], **over: Any) -> Scenario:
    return make_scenario(3, 2, np.asarray(positions), **{
        "robots.radius_m": RADIUS, "robots.u_max_mps2": U_MAX, "safety.clearance_m": 0.05,
        "formation.edges": [], **over})


def test_a_pair_row_keeps_its_own_barrier_distance_with_its_own_margins() -> None:
    sc = _mixed([[0.0, 0.0], [1.5, 0.0], [0.0, 3.0]])
    p, v = np.array([[0.0, 0.0], [1.5, 0.0], [0.0, 3.0]]), np.array([[0.4, 0.0], [-0.3, 0.0],
                                                                       [0.0, 0.0]])
    gains = HocbfGains.from_safety(sc.safety)
    row = pair_rows(0, 1, p, v, sc.safety, gains, None, dt_s=sc.dt_s,
                    pair=sc.fleet().pair(0, 1))[0]
    tau = blind_interval_s(0.0, sc.dt_s)
    kept = 0.5 + 0.15 + 0.05 + sc.safety.sampling_margin_m + dynamic_margin_m(0.7, tau, 3.6)
    assert row.h == pytest.approx(1.5**2 - kept**2, rel=1e-12)


def test_rows_taken_whole_assume_the_other_robots_own_bound() -> None:
    sc = _mixed([[0.0, 0.0], [1.2, 0.0], [0.0, 3.0]])
    p = np.array([[0.0, 0.0], [1.2, 0.0], [0.0, 3.0]])
    v = np.array([[0.5, 0.0], [-0.5, 0.0], [0.0, 0.0]])
    robots = [RobotAdmm(i, sc, max_rounds=0) for i in range(2)]
    for r in robots:
        r.begin_step(0, 0.0, p, v, u_des=np.zeros(2))
    first, second = robots[0].pairs[1], robots[1].pairs[0]
    assert first.disagreed is False and not first.agreed  # no message: taken whole
    b = first.b[0]
    np.testing.assert_allclose(robots[0].committed_share(first), [b + U_MAX[1]])
    np.testing.assert_allclose(robots[1].committed_share(second), [-U_MAX[0]])
    # The split both ends start from: by authority, the strong robot 1 takes the most.
    np.testing.assert_allclose(first.split, [b * U_MAX[0] / (U_MAX[0] + U_MAX[1])])
    np.testing.assert_allclose(second.split, first.split)


def test_a_robot_alone_with_another_assumes_the_others_own_bound() -> None:
    # No coupling: robot 1 takes its row with robot 0 alone, against robot 0's 0.6 m/s^2.
    sc = _mixed([[0.0, 0.0], [1.2, 0.0], [0.0, 3.0]], **{"coupling.radius_m": 0.1})
    p = np.array([[0.0, 0.0], [1.2, 0.0], [0.0, 3.0]])
    v = np.array([[0.5, 0.0], [-0.5, 0.0], [0.0, 0.0]])
    robot = RobotAdmm(1, sc, max_rounds=0)
    robot.begin_step(0, 0.0, p, v, u_des=np.zeros(2))
    (row,) = [r for r in robot.local_rows if r.kind == "noncooperative" and r.source == 0]
    gains = HocbfGains.from_safety(sc.safety)
    pair = sc.fleet().pair(1, 0)
    distance = pair_distance_m(sc.safety, v[1] - v[0], 0.0, sc.dt_s, pair)
    assert distance == pytest.approx(0.5 + 0.15 + 0.05 + 0.02 + 1.0 * sc.dt_s
                                     + 0.5 * 3.6 * sc.dt_s**2)
    g, b, _ = noncooperative_row(1, 0, p, v, distance, gains, U_MAX[0])
    np.testing.assert_allclose(row.g, g)
    assert row.b == pytest.approx(b, rel=1e-12)


def test_obstacle_rows_keep_each_robots_own_radius_and_bound() -> None:
    obstacle = [{"kind": "disc", "centre_m": [5.0, 0.0], "radius_m": 1.0}]
    sc = _mixed([[0.0, 0.0], [0.0, 2.0], [0.0, 4.0]], obstacles=obstacle)
    gains = HocbfGains.from_safety(sc.safety)
    p, v = np.array([2.0, 0.0]), np.array([1.0, 0.0])
    for i in range(3):
        (row,) = obstacle_rows(i, 0.0, p, v, sc, gains, sc.fleet())
        clearance = 1.0 + RADIUS[i] + sc.safety.sampling_margin_m + dynamic_margin_m(
            1.0, sc.dt_s, U_MAX[i])
        assert row.h == pytest.approx(3.0**2 - clearance**2, rel=1e-12)


def test_each_robots_control_stays_within_its_own_bound() -> None:
    sc = _mixed([[0.0, 0.0], [3.0, 0.0], [0.0, 3.0]])
    p = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 3.0]])
    for i in range(3):
        robot = RobotAdmm(i, sc, max_rounds=0)
        robot.begin_step(0, 0.0, p, np.zeros((3, 2)), u_des=np.array([10.0, 10.0]))
        u = robot.commit().u
        assert float(np.linalg.norm(u)) <= U_MAX[i] + 1e-6
        assert float(np.linalg.norm(u)) > 0.9 * U_MAX[i]  # it uses what it has


def test_the_start_check_names_the_pairs_own_barrier_distance() -> None:
    sc = _mixed([[0.0, 0.0], [0.6, 0.0], [0.0, 3.0]])
    text = describe(start_violations(sc))
    # 0.5 + 0.15 + 0.05 = 0.7 m for the pair, more than the 0.6 m they start apart.
    assert "robots 0 and 1 start 0.600 m apart" in text
    assert "barrier distance 0.7 m: radii 0.5 + 0.15 + clearance 0.05" in text
    assert start_violations(_mixed([[0.0, 0.0], [0.8, 0.0], [0.0, 3.0]])) == []
