"""Issue 5 with real processes: obstacles, proximity neighbourhoods, 3D, goal swaps and
disturbances, a fleet of robots that differ and robots that sense their obstacles (issue 25),
each a ``safeform run`` in lock-step over Zenoh on loopback.

Each scenario runs cut to its first seconds (``CUTS``, else ``CUT_S``): enough for every
feature to be on the wire (obstacle rows built, proximity coupling changing as the robots
gather, 3D vectors, goals, the sim's disturbance, pairs of different robots binding, sensed
obstacles), and the run must reproduce the in-memory reference of the same cut to 1e-9 at
every tick. Four of them travel freely through their cuts (``FREE_TRAVEL_CUT_S``: their
obstacles come later), so no row binds there. The full-length outcomes (goals reached,
obstacles never touched, the formation recovered) are the reference's, tested in
tests/unit/coordinator/reference/test_beyond_paper_scenarios.py.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from agent.coupling import CouplingTracker
from coordinator.record.reader import load_run
from protocol.arrays import FloatArray
from protocol.scenario import Scenario
from protocol.scenario_toml import with_duration
from tests.integration.harness import SCENARIOS, Launcher, assert_reproduces_reference

pytestmark = [pytest.mark.integration, pytest.mark.asyncio(loop_scope="module")]

RUN_TIMEOUT_S = 150.0
# goal_swap_8 (the one scenario on CUT_S) travels freely, one round a step, until rows bind
# from step 50, then takes 30 rounds a step: 55 steps hold 5 binding ones (3 s held 10, twice
# the 30-round steps).
CUT_S = 2.75
# corridor, moving_obstacle, formation_3d and disturbed_morph travel freely through their first
# 60 steps (the in-memory reference: no committed control differs from its nominal one, one
# ADMM round a step, no collision row): what a 3 s cut of them puts on the wire (obstacle rows
# built and never binding, 3D vectors, the disturbance added at every step) a 1 s cut puts
# there too, in 20 steps instead of 60.
FREE_TRAVEL_CUT_S = 1.0
# random_start_proximity's eight robots gather from random places with rows binding at every
# step (30 ADMM rounds each): its 3 s cut cost twice the others. The coupling changes at steps
# 3, 25, 30, 34 and 44 (agent.coupling on the reference's states); 32 steps hold the three
# the test asks for (35 held four: three more 30-round steps for one more change).
PROXIMITY_CUT_S = 1.6
MIN_COUPLING_CHANGES = 3
CUTS = {"random_start_proximity": PROXIMITY_CUT_S,
        **dict.fromkeys(("corridor", "moving_obstacle", "formation_3d", "disturbed_morph"),
                        FREE_TRAVEL_CUT_S)}
# goal_swap_mixed's pairs of different robots bind from step 31 (the carriers close in first),
# its rounds run to their budget of 30 from step 18: 40 steps hold 9 binding ones (50 held 19,
# each of the ten more a 30-round step).
MIXED_CUT_S = 2.0
# moving_field_sensed: robots that sense their obstacles (two discs within range from step 0)
# and a sensor link that carries what each robot's sensor detects (its in-memory oracle's cut,
# tests/unit/coordinator/reference/test_sensed_scenarios.py, has these 50 steps).
SENSED_CUT_S = 2.5
# mixed_morph_sensed: a mixed formation that first senses its obstacle at step 60 (one scout)
# and whose committed controls leave their nominal from step 121 (one ADMM round a step
# before, up to 30 from there): 125 steps hold both, four steps off the nominal.
LATE_SIGHTING_CUT_S = 6.25
CUTS = {**CUTS, "goal_swap_mixed": MIXED_CUT_S, "moving_field_sensed": SENSED_CUT_S,
        "mixed_morph_sensed": LATE_SIGHTING_CUT_S}
# Polygon obstacles (corridor), a moving disc, proximity coupling from random starts, 3D with a
# sphere, individual goals, a disturbance, a fleet of robots that differ. obstacle_field
# (static discs) adds nothing on the wire that moving_obstacle does not; its outcome is tested
# in memory.
BEYOND_PAPER = (
    "corridor", "moving_obstacle", "random_start_proximity", "formation_3d", "goal_swap_8",
    "disturbed_morph", "goal_swap_mixed", "moving_field_sensed", "mixed_morph_sensed",
)


@pytest.mark.parametrize("name", BEYOND_PAPER)
async def test_a_short_cut_runs_safely_and_reproduces_the_inmemory_reference(
        module_launcher: Launcher, name: str) -> None:
    cut_s = CUTS.get(name, CUT_S)
    cut = with_duration(SCENARIOS / f"{name}.toml", cut_s,
                        module_launcher.base_dir / f"{name}_cut.toml")
    code, coord = await module_launcher.run(name, str(cut), "--no-report",
                                            timeout_s=RUN_TIMEOUT_S)
    assert code == 0, f"{name}: exit {code}\n{coord.output}"
    summary = coord.summary()
    assert summary["exit"] == "completed"
    assert summary["collisions"] == 0
    if "fleet" in summary:  # robots that differ: each pair against its own barrier distance
        assert float(summary["min_barrier_gap_m"]) >= 0.0
        assert float(summary["max_input_ratio"]) <= 1.0 + 1e-6
    else:
        assert float(summary["min_pair_distance_m"]) >= float(summary["d_min_m"])
    if "obstacle_contacts" in summary:
        assert summary["obstacle_contacts"] == 0
    run = load_run(coord.out_dir)
    assert run.complete and bool(run.tick_received.all())
    assert run.n_steps == round(cut_s / run.scenario.dt_s)
    if run.scenario.coupling.radius_m is not None:  # the cut holds coupling changes
        assert _coupling_changes(run.scenario, run.p[:-1]) >= MIN_COUPLING_CHANGES
    assert_reproduces_reference(run, rounds=False)


def _coupling_changes(scenario: Scenario, p: FloatArray) -> int:
    """How many steps after the first change the coupled pair set (the sim's rule)."""
    tracker = CouplingTracker(scenario.coupling, scenario.max_neighbours())
    matrices = [tracker.update(positions).copy() for positions in p]
    return sum(not np.array_equal(a, b) for a, b in itertools.pairwise(matrices))
