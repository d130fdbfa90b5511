"""Obstacle rows, rows taken alone, and proximity coupling (pure parts of issue 5)."""

from __future__ import annotations

import numpy as np
import pytest

from agent.coupling import coupled_pairs
from agent.hocbf import (
    HocbfGains,
    collision_row,
    noncooperative_row,
    polygon_obstacle_row,
)
from protocol.reach import dynamic_margin_m
from protocol.scenario import Coupling
from protocol.sensing import polygon_signed_distance_m

GAINS = HocbfGains(a1=3.0, a2=2.25)
SQUARE = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]])


def test_polygon_distance_is_signed() -> None:
    assert polygon_signed_distance_m(np.array([3.0, 1.0]), SQUARE) == pytest.approx(1.0)
    assert polygon_signed_distance_m(np.array([3.0, 3.0]), SQUARE) == pytest.approx(np.sqrt(2))
    assert polygon_signed_distance_m(np.array([1.0, 0.5]), SQUARE) == pytest.approx(-0.5)


def test_polygon_row_keeps_the_supporting_half_plane() -> None:
    p, v = np.array([3.0, 1.0]), np.array([-1.0, 0.0])
    g, b, h = polygon_obstacle_row(p, v, SQUARE, 0.25, GAINS)
    np.testing.assert_allclose(g, [1.0, 0.0])
    assert h == pytest.approx(0.75)
    assert b == pytest.approx(-3.0 * -1.0 - 2.25 * 0.75)  # n.u >= -a1 n.v - a2 h


def test_a_row_taken_alone_holds_whatever_the_other_robot_does() -> None:
    rng = np.random.default_rng(3)
    u_max = 2.0
    for _ in range(200):
        p, v = rng.normal(size=(2, 2)) * 2, rng.normal(size=(2, 2))
        g_pair, b_pair, _ = collision_row(p[0] - p[1], v[0] - v[1], 0.5, GAINS)
        for me in (0, 1):
            g, b, _ = noncooperative_row(me, 1 - me, p, v, 0.5, GAINS, u_max)
            u_me = g * b  # |g| = 1: meets its own row exactly
            other = rng.normal(size=2)
            other *= u_max * rng.uniform() / np.linalg.norm(other)
            u = [u_me, other] if me == 0 else [other, u_me]
            assert g_pair @ (u[0] - u[1]) >= b_pair - 1e-9


def test_dynamic_margin_bounds_the_blind_displacement() -> None:
    assert dynamic_margin_m(1.0, 0.1, 4.0) == pytest.approx(0.1 + 0.02)
    assert dynamic_margin_m(0.0, 0.0, 4.0) == 0.0


def test_coupling_is_symmetric_bounded_and_hysteretic() -> None:
    rng = np.random.default_rng(5)
    p = rng.uniform(-5, 5, size=(30, 2))
    rule = Coupling(radius_m=3.0, hysteresis_m=0.5, max_neighbours=4)
    m = coupled_pairs(p, rule, 4)
    assert np.array_equal(m, m.T) and not np.any(np.diag(m))
    assert m.sum(axis=1).max() <= 4
    d = np.linalg.norm(p[:, None] - p[None], axis=2)
    assert np.all(d[m] < 3.0)
    # A pair at 3.2 m: not coupled fresh, kept if it was coupled (hysteresis 0.5 m).
    two = np.array([[0.0, 0.0], [3.2, 0.0]])
    assert not coupled_pairs(two, rule, 4)[0, 1]
    assert coupled_pairs(two, rule, 4, previous=np.array([[False, True], [True, False]]))[0, 1]


def test_a_dense_crowd_keeps_every_row_that_could_bind() -> None:
    """Eight robots closing on one another with one coupling slot each: the QPs start with
    2 kc slots for rows taken alone and grow to fit, so none of the rows that could bind is
    left out (a fixed 2 kc overflowed in a dense jam: 29 rows at 50 robots)."""
    from pathlib import Path

    from agent.admm import RobotAdmm
    from protocol.scenario import Scenario, load_scenario

    base = load_scenario(Path(__file__).resolve().parents[3] / "scenarios"
                         / "random_start_proximity.toml").model_dump()
    base["coupling"]["max_neighbours"] = 1
    sc = Scenario.model_validate(base)
    angles = np.linspace(0.0, 2 * np.pi, sc.n_robots, endpoint=False)
    p = 0.8 * np.stack([np.cos(angles), np.sin(angles)], axis=1)  # 0.61 m apart on a ring
    v = -0.5 * p  # all heading for the centre
    machine = RobotAdmm(0, sc)
    assert machine.n_noncoop == 2 * machine.kc
    machine.begin_step(0, 0.0, p, v, uncooperative=[], u_des=None, age_s=0.0)
    taken_alone = [r for r in machine.local_rows if r.kind == "noncooperative"]
    assert len(taken_alone) > 2 * machine.kc  # more than the slots it started with
    assert machine.n_noncoop >= len(taken_alone)
    assert machine.local.n_local == machine.commit_qp.n_local \
        == machine.n_obstacles + machine.n_noncoop
    # Every robot it shares no row with is in the filter, by a row of its own.
    uncoupled = set(range(1, sc.n_robots)) - set(machine.pairs)
    assert {r.source for r in taken_alone} >= uncoupled
