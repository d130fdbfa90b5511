"""Whom a robot hears (``agent.hearing``): a robot whose state another needs is never in a cell
that one does not hear, by construction.

Random robots within a scenario's bounds move for a few dozen steps (any acceleration within
the bound, speeds up to and past the grid's speed bound ``V``); the receiver's subscriptions
follow it as the node makes them (``Subscriptions``: the cells it wants on its sample of step
``k-1`` in effect from ``k``, a cell it stops wanting undeclared a sample later). At every
step, every sender the receiver uses or waits for publishes on a key it hears: ``any`` (a
sender faster than ``V``), its formation key, or a cell subscribed at ``k-1`` and not
undeclared at ``k``. And the radii bound what they stand for: no collision row can bind
(``protocol.reach.could_bind``) and no pair can couple (``agent.coupling``) beyond ``need_m``.
"""

from __future__ import annotations

import functools
import itertools

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.coupling import coupled_pairs
from agent.hearing import Cell, Hearing, Subscriptions
from agent.hocbf import HocbfGains
from protocol.reach import could_bind
from protocol.scenario import Coupling, Scenario, load_scenario
from protocol.scenario_catalog import shipped_path
from protocol.scenario_toml import revised

PROXIMITY = Coupling(radius_m=2.5, hysteresis_m=0.5, max_neighbours=4)


@functools.cache
def _scenario(name: str) -> Scenario:
    """Shipped scenarios with a coupling radius, and three made to have one: a 3D formation,
    a mixed fleet and a real-time run (its rows rest on older states)."""
    if name == "formation_3d+":
        return revised(load_scenario(shipped_path("formation_3d")), coupling=PROXIMITY)
    if name == "goal_swap_mixed+":
        return revised(load_scenario(shipped_path("goal_swap_mixed")), coupling=PROXIMITY)
    if name == "goal_swap_20+realtime":
        return revised(load_scenario(shipped_path("goal_swap_20")), mode="realtime")
    return load_scenario(shipped_path(name))


SCENARIOS = ["goal_swap_20", "scale_20_formation", "random_start_proximity",
             "example_all_fields", "formation_3d+", "goal_swap_mixed+", "goal_swap_20+realtime"]


def _heard_keys(grid: Hearing, cells: frozenset[Cell], receiver: int) -> set[object]:
    return {("cell", c) for c in cells} | {("any",)} | {
        ("robot", j) for j in grid.formation[receiver]}


def _publishes_on(grid: Hearing, j: int, p: np.ndarray, v: np.ndarray) -> set[object]:
    cell = grid.publish_cell(p, v)
    return {("robot", j), ("any",) if cell is None else ("cell", cell)}


@settings(max_examples=80, deadline=None)
@given(name=st.sampled_from(SCENARIOS), seed=st.integers(0, 2**31 - 1),
       spread=st.floats(0.3, 3.0), fast=st.floats(0.0, 1.6), turn=st.floats(0.0, 1.0),
       cell_factor=st.sampled_from([1.0, 0.5, 0.3]))
def test_every_state_a_robot_needs_is_on_a_key_it_hears(name: str, seed: int, spread: float,
                                                        fast: float, turn: float,
                                                        cell_factor: float) -> None:
    sc = _scenario(name)
    grid = Hearing.for_scenario(sc)
    grid = grid.with_cell(grid.cell_m * cell_factor)
    rng = np.random.default_rng(seed)
    n, dim, dt = sc.n_robots, sc.dim, sc.dt_s
    a_max = grid.accel_mps2
    box = spread * grid.use_m(grid.speed_bound_mps)
    p = rng.uniform(-box, box, (n, dim))
    v = rng.normal(size=(n, dim))
    v *= (rng.uniform(0.0, fast, (n, 1)) * grid.speed_bound_mps
          / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12))
    receiver = 0
    subs = Subscriptions(grid.wanted(p[receiver], v[receiver]))
    in_effect = subs.current
    prev_p, prev_v = p.copy(), v.copy()
    held = np.ones(n, dtype=bool)
    for step in range(30):
        if step > 0:
            # Any acceleration within the bound, held for the step (the exact double
            # integrator); ``turn`` how often it changes direction.
            u = rng.normal(size=(n, dim))
            u *= a_max * rng.uniform(0.0, 1.0, (n, 1)) / np.maximum(
                np.linalg.norm(u, axis=1, keepdims=True), 1e-12)
            if rng.uniform() > turn:
                u = np.where(rng.uniform(size=(n, 1)) < 0.5, u, -u)
            prev_p, prev_v = p.copy(), v.copy()
            p = p + v * dt + 0.5 * u * dt * dt
            v = v + u * dt
        # This step's sample: new cells now, in effect next step; the dropped ones may be
        # gone already.
        _, dropped = subs.update(grid.wanted(p[receiver], v[receiver]))
        hears = _heard_keys(grid, in_effect - dropped, receiver)
        used = grid.uses(receiver, p, v, held)
        waited = grid.expected(receiver, prev_p, prev_v, held) if step > 0 \
            else grid.expected(receiver, p, v, held)
        for j in np.flatnonzero(used | waited):
            if j == receiver:
                continue
            keys_of_j = _publishes_on(grid, int(j), p[j], v[j])
            assert keys_of_j & hears, (
                f"{name} step {step}: robot {j} at {p[j]} (speed "
                f"{np.linalg.norm(v[j]):.2f}) publishes on {keys_of_j}, robot 0 at "
                f"{p[receiver]} hears {sorted(map(str, hears))}")
        in_effect = subs.current


def _unit(rng: np.random.Generator, m: int, dim: int) -> np.ndarray:
    x = rng.normal(size=(m, dim))
    out: np.ndarray = x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)
    return out


@settings(max_examples=60, deadline=None)
@given(name=st.sampled_from(SCENARIOS), seed=st.integers(0, 2**31 - 1),
       speed_factor=st.floats(0.0, 1.6), cell_factor=st.floats(0.02, 1.0))
def test_the_cells_wanted_on_a_sample_hold_the_next_step_at_its_worst(
        name: str, seed: int, speed_factor: float, cell_factor: float) -> None:
    """The module's three distances, each at its worst: the receiver moved its most in the
    step, and a sender sits at the very radius (or moved its most away from it). On cells of
    any size: the scenario's are so wide that whole cells hide a missing margin."""
    sc = _scenario(name)
    grid = Hearing.for_scenario(sc)
    grid = grid.with_cell(grid.cell_m * cell_factor)
    rng = np.random.default_rng(seed)
    m, dim = 300, sc.dim
    s = speed_factor * grid.speed_bound_mps
    s_next = grid.next_speed_mps(s)
    inside = 1.0 - 1e-9
    p_prev = rng.uniform(-3.0, 3.0, (m, dim)) * grid.cell_m
    v_prev = s * _unit(rng, m, dim)
    p_now = p_prev + grid.own_motion_m(s) * _unit(rng, m, dim)
    used = p_now + inside * grid.use_m(s_next) * _unit(rng, m, dim)
    waited = p_prev + inside * grid.expect_m(s) * _unit(rng, m, dim) \
        + grid.other_motion_m() * _unit(rng, m, dim)
    near = p_now + inside * grid.expect_m(s_next) * _unit(rng, m, dim)
    for i in range(m):
        for what, q in (("used", used), ("waited for", waited), ("within expect_m", near)):
            assert grid.hears(p_prev[i], v_prev[i], grid.cell_of(q[i])), (
                f"{name}: a sender {what} at {q[i]} is in cell {grid.cell_of(q[i])}, not "
                f"among the cells of a receiver at {p_prev[i]} moving at {s:.2f} m/s")


@settings(max_examples=40, deadline=None)
@given(name=st.sampled_from(SCENARIOS), seed=st.integers(0, 2**31 - 1),
       speed_factor=st.floats(0.0, 1.6), cell_factor=st.floats(0.3, 2.0))
def test_hears_is_membership_of_the_wanted_cells(name: str, seed: int, speed_factor: float,
                                                 cell_factor: float) -> None:
    sc = _scenario(name)
    grid = Hearing.for_scenario(sc)
    grid = grid.with_cell(grid.cell_m * cell_factor)
    rng = np.random.default_rng(seed)
    p = rng.uniform(-5.0, 5.0, sc.dim) * grid.cell_m
    v = speed_factor * grid.speed_bound_mps * _unit(rng, 1, sc.dim)[0]
    wanted = grid.wanted(p, v)
    own = grid.cell_of(p)
    reach = max(max(abs(a - b) for a, b in zip(c, own, strict=True)) for c in wanted) + 1
    around = itertools.product(*(range(c - reach, c + reach + 1) for c in own))
    assert {c for c in around if grid.hears(p, v, c)} == wanted


@settings(max_examples=200, deadline=None)
@given(name=st.sampled_from(SCENARIOS), seed=st.integers(0, 2**31 - 1),
       speed_factor=st.floats(0.0, 3.0), spread=st.floats(0.05, 1.5))
def test_no_row_binds_and_no_pair_couples_beyond_need_m(name: str, seed: int,
                                                        speed_factor: float,
                                                        spread: float) -> None:
    sc = _scenario(name)
    grid = Hearing.for_scenario(sc)
    rng = np.random.default_rng(seed)
    m, dim = 64, sc.dim
    speed = speed_factor * grid.speed_bound_mps
    age = grid.age_s
    d = rng.normal(size=(m, dim))
    d *= spread * grid.need_m(speed, age) * rng.uniform(0.0, 1.5, (m, 1)) / np.maximum(
        np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    w = rng.normal(size=(m, dim))
    w *= speed * rng.uniform(0.0, 1.0, (m, 1)) / np.maximum(
        np.linalg.norm(w, axis=1, keepdims=True), 1e-12)
    fleet = sc.fleet()
    gains = HocbfGains.from_safety(sc.safety)
    binds = could_bind(d, w, sc.safety, gains.a1, gains.a2, sc.disturbance.max_mps2, age,
                       sc.dt_s, barrier_m=np.full(m, fleet.barrier_matrix_m().max()),
                       closing_accel_mps2=np.full(m, 2.0 * fleet.u_max_mps2.max()))
    dist = np.linalg.norm(d, axis=1)
    assert np.all(dist[binds] <= grid.need_m(speed, age))
    # Coupling: a pair couples within radius + hysteresis, and whether it does depends on
    # the candidates of both ends (within twice that of either).
    pts = np.vstack([np.zeros(dim), d])
    coupled = coupled_pairs(pts, sc.coupling, sc.max_neighbours(),
                            previous=np.ones((m + 1, m + 1), dtype=bool))
    assert np.all(dist[coupled[0, 1:]] <= grid.need_m(0.0, 0.0) / 2.0)


def test_the_grid_is_one_cell_without_a_coupling_radius() -> None:
    """Every pair couples: every robot hears every one (one cell), as all-to-all did."""
    sc = load_scenario(shipped_path("paper_ex1_rigid"))
    grid = Hearing.for_scenario(sc)
    p0, v0 = sc.initial_state()
    assert grid.wanted(p0[0], v0[0]) == frozenset({grid.cell_of(p0[3])})
    assert grid.uses(0, p0, v0, np.ones(sc.n_robots, dtype=bool)).all()
