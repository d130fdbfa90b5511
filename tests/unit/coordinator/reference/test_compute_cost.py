"""Charged computing in the in-memory reference (``ComputeCost``): a robot is busy while it
computes and what it sends leaves when it is done, so in real time fewer rounds fit in a step
and controls come later, as with real processes; a cost per round keeps the run
reproducible. Example 3's first 2 s at 20 ms one way."""

from __future__ import annotations

import numpy as np
import pytest

from coordinator.reference.compute import ComputeCost
from coordinator.reference.inmemory import RunRecord, run_inmemory
from protocol.channel import ChannelModel
from protocol.scenario import FixedLatency, LinkFaults, load_scenario
from protocol.scenario_catalog import find_scenario

STEPS = 40


def _run(compute: ComputeCost) -> RunRecord:
    sc = load_scenario(find_scenario("paper_ex3_circle_to_triangle")).model_copy(
        update={"mode": "realtime"})
    # The robots' own actuator links delayed as well (network.actuator), so that a late
    # commit misses its boundary.
    sc = sc.model_copy(update={"network": sc.network.model_copy(
        update={"actuator": LinkFaults(latency=FixedLatency(ms=20.0))})})
    channel = ChannelModel(sc.network, 3).with_overrides(latency=FixedLatency(ms=20.0))
    return run_inmemory(sc, channel=channel, seed=3, steps=STEPS, compute=compute)


def test_parse() -> None:
    assert ComputeCost.parse("none") == ComputeCost() and not ComputeCost()
    assert ComputeCost.parse("measured") == ComputeCost(measured=True)
    assert ComputeCost.parse("2.5") == ComputeCost(per_round_s=0.0025)
    assert ComputeCost.parse("2.5@2") == ComputeCost(per_round_s=0.0025, cores=2)
    assert ComputeCost.parse("measured@1") == ComputeCost(measured=True, cores=1)
    for bad in ("-1", "nan", "fast", "2.5@0", "2.5@two", "none@2"):
        with pytest.raises(ValueError, match="compute cost"):
            ComputeCost.parse(bad)


def test_a_cost_per_round_makes_controls_late_and_is_reproducible() -> None:
    free = _run(ComputeCost())
    charged = _run(ComputeCost(per_round_s=0.03))
    again = _run(ComputeCost(per_round_s=0.03))
    np.testing.assert_array_equal(charged.p, again.p)
    np.testing.assert_array_equal(charged.rounds, again.rounds)
    # 30 ms a round on top of the 20 ms hops, at dt 50 ms: a robot still computing when the
    # next tick comes skips it (status held), and the sim holds its last control meanwhile.
    # Free, every robot commits every step.
    assert "held" not in set(free.status[5:].ravel())
    assert "held" in set(charged.status[5:].ravel())
    assert charged.sim_counts["held"] > 2 * free.sim_counts["held"]
    assert float(charged.min_pair_distance.min()) >= charged.scenario.safety.d_min_m
    assert float(charged.share_violation_mps2.max()) == 0.0


def test_robots_sharing_fewer_cores_than_they_are_wait_for_them() -> None:
    """Five robots at 5 ms a round: on cores of their own every robot's round leaves 5 ms
    after what woke it; on one core shared by all five, a round that comes while the others
    compute waits for them, so fewer rounds fit in a step and more controls are held. Both
    reproducible, both safe."""
    own = _run(ComputeCost(per_round_s=0.005))
    shared = _run(ComputeCost(per_round_s=0.005, cores=1))
    again = _run(ComputeCost(per_round_s=0.005, cores=1))
    np.testing.assert_array_equal(shared.p, again.p)
    assert shared.sim_counts["held"] > own.sim_counts["held"]
    assert shared.rounds[5:].mean() < own.rounds[5:].mean()
    assert float(shared.min_pair_distance.min()) >= shared.scenario.safety.d_min_m
    assert float(shared.share_violation_mps2.max()) == 0.0
