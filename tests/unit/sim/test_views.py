"""Views: each robot's tick holds what it needs, the coupling is the rule's, and a lock-step run
with views is the run every robot would make from every state."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np

from coordinator.reference.inmemory import run_inmemory
from protocol.messages import Tick, pack
from protocol.scenario import load_scenario
from sim.coupling import CouplingTracker, coupled_pairs
from sim.views import ViewBuilder
from tests.support import make_scenario

SCENARIOS = Path(__file__).resolve().parents[3] / "scenarios"


def _tick(n: int, dim: int, p: np.ndarray, v: np.ndarray, step: int = 0) -> Tick:
    return Tick(step=step, t_s=0.0, n_robots=n, dim=dim, p=pack(p), v=pack(v))


def test_a_view_holds_the_robot_its_formation_neighbours_and_couples_as_the_rule_does() -> None:
    sc = load_scenario(SCENARIOS / "goal_swap_20.toml")
    p, v = sc.initial_state()
    builder = ViewBuilder(sc)
    views = builder.views(_tick(sc.n_robots, sc.dim, p, v))
    expected = coupled_pairs(p, sc.coupling, sc.max_neighbours())
    for i, view in enumerate(views):
        assert view.view_of == i and i in view.robots
        assert list(view.robots) == sorted(set(view.robots))
        assert view.coupled == tuple(int(j) for j in np.flatnonzero(expected[i]))
        assert set(view.coupled) <= set(view.robots)
        held = list(view.robots)
        np.testing.assert_array_equal(view.positions()[held], p[held])
        others = [j for j in range(sc.n_robots) if j not in view.robots]
        assert np.isnan(view.positions()[others]).all()
    # At rest 1.57 m apart on a 5 m circle, a robot needs its near ring, not all 20.
    assert max(len(view.robots) for view in views) < sc.n_robots


def test_a_republished_tick_keeps_its_views_and_the_hysteresis_moves_once_a_step() -> None:
    sc = make_scenario(3, 2, np.array([[0.0, 0.0], [1.0, 0.0], [5.0, 0.0]]),
                       **{"coupling.radius_m": 1.5, "coupling.hysteresis_m": 1.0})
    builder = ViewBuilder(sc)
    v = np.zeros((3, 2))
    first = builder.views(_tick(3, 2, np.array([[0.0, 0.0], [1.0, 0.0], [5.0, 0.0]]), v))
    assert first[0].coupled == (1,)
    assert builder.views(_tick(3, 2, np.array([[0.0, 0.0], [1.0, 0.0], [5.0, 0.0]]), v)) is first
    # 2.0 m apart: beyond the radius, inside radius + hysteresis: still coupled.
    moved = builder.views(_tick(3, 2, np.array([[0.0, 0.0], [2.0, 0.0], [5.0, 0.0]]), v, 1))
    assert moved[0].coupled == (1,) and moved[1].coupled == (0,)


def test_far_fast_robots_are_in_each_others_views() -> None:
    """Two robots 12 m apart (the rest 100 m away) closing at 8 m/s could bind within the
    missed-tick horizon; at rest they are out of each other's views."""
    sc = load_scenario(SCENARIOS / "goal_swap_20.toml").model_copy(update={"mode": "realtime"})
    n = sc.n_robots
    p = np.array([[100.0 * k, 100.0] for k in range(n)])
    p[0], p[1] = (0.0, 0.0), (12.0, 0.0)
    v = np.zeros((n, 2))
    slow = ViewBuilder(sc).views(_tick(n, 2, p, v))
    v[0], v[1] = (4.0, 0.0), (-4.0, 0.0)
    fast = ViewBuilder(sc).views(_tick(n, 2, p, v))
    assert slow[0].robots == (0,) and fast[0].robots == (0, 1) and fast[1].robots == (0, 1)
    assert fast[2].robots == (2,)


# The goal swap's robots close in from step 47 (the coupling changes, rows bind from step 49,
# taken whole); 64 steps hold that and 15 steps of the jam (100 held one more change, at 99).
VIEW_STEPS = 64


def test_views_change_nothing_in_a_lock_step_run() -> None:
    """The 20-robot goal swap (dense jam, coupling changes, rows taken whole): with views every
    control is bit for bit the control of the run where every robot gets every state."""
    sc = load_scenario(SCENARIOS / "goal_swap_20.toml")
    with_views = run_inmemory(sc, steps=VIEW_STEPS)
    full = run_inmemory(sc, steps=VIEW_STEPS, full_ticks=True)
    assert np.count_nonzero(with_views.active_collision_rows) >= 10  # rows bind: not trivial
    tracker = CouplingTracker(sc.coupling, sc.max_neighbours())
    coupled = [tracker.update(p).copy() for p in with_views.p[:-1]]
    assert any(not np.array_equal(a, b) for a, b in itertools.pairwise(coupled)), \
        "the coupling never changed: the views' coupled lists were never tested"
    np.testing.assert_array_equal(with_views.u, full.u)
    np.testing.assert_array_equal(with_views.p, full.p)
