"""A cut link in the in-memory reference (``protocol.reach.SILENT_AFTER_S``): robot 4's
messages stop reaching the other robots while its process runs on and hears them. The robots
that hold its old state plan with it braking after the silence and brake themselves while it
is near (``agent.step``); with the straight line's margin, which grows as ``u_max tau^2 / 2``,
they fled it at full acceleration for as long as the silence lasted (12-14 m/s by step 160
here, 44 m/s by the end of the run). Example 3, lock-step, seeded: the cut falls at the same step
every run."""

from __future__ import annotations

import numpy as np
import pytest

from coordinator.reference.inmemory import RunRecord, run_inmemory
from protocol.scenario import Scenario, load_scenario
from protocol.scenario_catalog import find_scenario

STEPS = 160
CUT = {"burst": {"p_enter": 0.01, "p_exit": 1e-9, "drop_probability": 1.0}}


def _cut(links: list[dict[str, object]]) -> Scenario:
    sc = load_scenario(find_scenario("paper_ex3_circle_to_triangle"))
    network = sc.network.model_copy(update={"links": []}).model_dump()
    network["links"] = links
    return Scenario.model_validate({**sc.model_dump(), "network": network, "mode": "lockstep"})


def _check_bounded(record: RunRecord) -> None:
    sc = record.scenario
    speed = np.linalg.norm(np.asarray(record.v), axis=2)
    # The run's own speeds: example 3 cruises below 1.5 m/s and the robots stay within a few
    # metres of its path; the flight this guards against passed 12 m/s and 30 m by step 160.
    assert float(speed.max()) < 2.5
    assert float(np.linalg.norm(np.asarray(record.p), axis=2).max()) < 10.0
    assert float(record.min_pair_distance.min()) >= sc.safety.d_min_m
    assert float(record.share_violation_mps2.max()) == 0.0


@pytest.mark.parametrize("both_ways", [False, True], ids=["one way", "both ways"])
def test_a_cut_link_costs_motion_not_a_flight(both_ways: bool) -> None:
    links: list[dict[str, object]] = [{"src": "robot/4", "dst": "robot/*", **CUT}]
    if both_ways:
        links.append({"src": "robot/*", "dst": "robot/4", **CUT})
    record = run_inmemory(_cut(links), steps=STEPS)
    _check_bounded(record)
    status = np.asarray(record.status)
    # The robots that no longer hear robot 4 brake while it is near.
    assert all(bool((status[:, i] == "brake").any()) for i in range(4))
