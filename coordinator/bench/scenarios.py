"""The scenarios ``safeform bench`` runs: the paper's example 3 for 5 robots, a ring formation
derived from ``scenarios/scale_20_formation.toml`` for every other N (same neighbour spacing,
same proximity coupling with at most 6 coupled neighbours, so the work per robot compares
across N). Derived through the scenario models and written with ``protocol.scenario_toml``.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from agent.coupling import coupled_pairs, formation_neighbours
from protocol.arrays import FloatArray
from protocol.scenario import PolygonShape, Scenario, load_scenario
from protocol.scenario_catalog import shipped_path
from protocol.scenario_toml import revised, scenario_toml, write_scenario

PAPER_EX3 = "paper_ex3_circle_to_triangle"  # shipped scenarios (protocol.scenario_catalog)
FORMATION_TEMPLATE = "scale_20_formation"
PAPER_SCENARIOS = ("paper_ex1_rigid", "paper_ex2_scale_rotate", "paper_ex3_circle_to_triangle")
PAPER_ROBOTS = 5
RING_SPACING_M = 1.2  # neighbour spacing of the scale_* rings (20 robots on radius 3.82 m)
RING_SHAPE = "ring"  # the template's formation shape, also its start placement


def ring_radius_m(n_robots: int, spacing_m: float = RING_SPACING_M) -> float:
    """Radius of the regular N-gon whose neighbouring corners are ``spacing_m`` apart."""
    return spacing_m / (2.0 * math.sin(math.pi / n_robots))


def _ring(template: Scenario, n_robots: int, spacing_m: float = RING_SPACING_M) -> Scenario:
    """The template with ``n_robots`` robots on a ring of ``spacing_m`` between neighbours
    (the template's by default): its start placement and its ring shape are both that
    polygon, so both get the new radius."""
    radius = round(ring_radius_m(n_robots, spacing_m), 3)
    initial, formation = template.robots.initial, template.formation
    if initial is None or not isinstance(initial.shape, PolygonShape) or formation is None \
            or not isinstance(formation.shapes[RING_SHAPE].shape, PolygonShape):
        raise ValueError(f"{FORMATION_TEMPLATE} no longer starts on and holds a polygon "
                         f"{RING_SHAPE!r}")
    ring = formation.shapes[RING_SHAPE]
    shapes = {**formation.shapes, RING_SHAPE: ring.model_copy(
        update={"shape": ring.shape.model_copy(update={"radius_m": radius})})}
    robots = template.robots.model_copy(update={
        "count": n_robots,
        "initial": initial.model_copy(
            update={"shape": initial.shape.model_copy(update={"radius_m": radius})})})
    return revised(template, name=f"bench_{n_robots}_formation",
                   description=f"{n_robots}-robot ring, proximity coupling (bench)",
                   seed=n_robots, robots=robots,
                   formation=formation.model_copy(update={"shapes": shapes}))


def bench_workload(n_robots: int, *, ring: bool = False) -> str:
    """What ``bench_scenario`` runs for ``n_robots``: ``paper_ex3`` or ``ring``
    (``coordinator.bench.results.WORKLOADS``)."""
    return "paper_ex3" if n_robots == PAPER_ROBOTS and not ring else "ring"


def bench_scenario(n_robots: int, steps: int, *, ring: bool = False,
                   spacing_m: float = RING_SPACING_M) -> Scenario:
    """The scenario benchmarked with ``n_robots`` robots for ``steps`` steps: the paper's
    example 3 for 5 robots unless ``ring``, else the ring formation, ``spacing_m`` between
    neighbours (a wide one spreads the robots over more of the grid, ``agent.hearing``).
    Only the top-level duration changes with ``steps`` (a morph or a ramp keeps its own)."""
    if bench_workload(n_robots, ring=ring) == "paper_ex3":
        base = load_scenario(shipped_path(PAPER_EX3))
    else:
        base = _ring(load_scenario(shipped_path(FORMATION_TEMPLATE)), n_robots, spacing_m)
    scenario = revised(base, duration_s=steps * base.dt_s)
    if scenario.n_robots != n_robots or scenario.steps != steps:
        raise ValueError(f"bench scenario has {scenario.n_robots} robots and {scenario.steps} "
                         f"steps, expected {n_robots} and {steps}")
    return scenario


def bench_scenario_text(n_robots: int, steps: int, *, ring: bool = False) -> str:
    """TOML of ``bench_scenario``: what the processes of the run load."""
    return scenario_toml(bench_scenario(n_robots, steps, ring=ring))


def write_bench_scenario(n_robots: int, steps: int, directory: Path, *,
                         ring: bool = False, spacing_m: float = RING_SPACING_M) -> Path:
    path = directory / f"bench_{n_robots:03d}{'_ring' if ring else ''}.toml"
    return write_scenario(bench_scenario(n_robots, steps, ring=ring, spacing_m=spacing_m),
                          path)


def mean_partners(scenario: Scenario, p_m: FloatArray) -> float:
    """Mean over robots and ticks of the robots each shares rows with, replaying the
    proximity coupling (with its hysteresis) on the recorded positions as the robots did."""
    n = scenario.n_robots
    adj = formation_neighbours(scenario.formation_edges(), n)
    formation = np.zeros((n, n), dtype=bool)
    for i, nbrs in enumerate(adj):
        formation[i, list(nbrs)] = True
    previous = None
    counts: list[float] = []
    for k in range(len(p_m)):
        if not np.all(np.isfinite(p_m[k])):
            continue
        coupled = coupled_pairs(p_m[k], scenario.coupling, scenario.max_neighbours(), previous)
        previous = coupled
        counts.append(float(np.mean(np.sum(coupled | formation, axis=1))))
    return float(np.mean(counts)) if counts else math.nan
