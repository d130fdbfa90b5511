"""The in-memory reference in simulated real time: the robots' own step machines, the sim's latch
and age bound, 20 ms on every link of the network and 30 % of its messages (states, ADMM
rounds) lost, and as much on each robot's actuator link (``network.actuator``: controls lost
and late), on the three paper scenarios (each robot's own sensor is reliable). No collision,
every pair of committed shares satisfies its row, and no robot braked or fell back for a lost
message; the faults demonstrably happened (drops, held controls), so the run is not a quiet one
that passes by luck. Seeded: the same every time.

Each runs until what can go wrong is over, not to the end of its file, where the formation
holds still at its goal: examples 2 and 3 for 1.5 s more than their last step with a binding
collision row and their closest approach (measured on these seeded runs at full length: ex2
rows to step 175, closest at 220; ex3 rows to 344, closest at 174), example 1 (rigid: no row
ever binds, closest at step 117) for 8 s, its faults as on every other step."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from coordinator.reference.inmemory import run_inmemory
from protocol.channel import ChannelModel
from protocol.scenario import FixedLatency, LinkFaults, load_scenario

SCENARIOS = Path(__file__).resolve().parents[4] / "scenarios"


# Steps within which every robot has heard every other at least once (measured: 2).
FIRST_STATES_STEPS = 5
STEPS = {"paper_ex1_rigid": 160, "paper_ex2_scale_rotate": 250,
         "paper_ex3_circle_to_triangle": 375}


@pytest.mark.parametrize("name", list(STEPS))
def test_simulated_real_time_with_latency_and_loss_is_collision_free(name: str) -> None:
    sc = load_scenario(SCENARIOS / f"{name}.toml").model_copy(update={"mode": "realtime"})
    # The robots' own actuator links lossy and late too (network.actuator): controls lost on
    # the way to the body are held by the sim.
    actuator = LinkFaults(drop_probability=0.3, latency=FixedLatency(ms=20.0))
    sc = sc.model_copy(update={"network": sc.network.model_copy(update={"actuator": actuator})})
    channel = ChannelModel(sc.network, 7).with_overrides(drop_probability=0.3,
                                                         latency=FixedLatency(ms=20.0))
    record = run_inmemory(sc, channel=channel, seed=7, steps=STEPS[name])
    d_min = sc.safety.d_min_m
    assert float(record.min_pair_distance.min()) >= d_min, (
        f"{name}: pair distance {record.min_pair_distance.min():.3f} m < d_min {d_min} m")
    assert float(record.share_violation_mps2.max()) == 0.0
    # The faults were real (messages lost, controls held by the sim), and a lost message cost
    # margin, not motion: no robot braked or fell back for it. A robot brakes only while some
    # robot's first state has not come (at 20 ms, steps 0 and 1 in these seeded runs).
    assert record.messages["dropped_injected"] > 0.2 * record.messages["sent"]
    assert record.sim_counts["held"] > 0
    braked_steps = np.flatnonzero(np.isin(record.status, ["brake", "fallback"]).any(axis=1))
    assert set(braked_steps.tolist()) <= set(range(FIRST_STATES_STEPS)), braked_steps
    assert np.all(np.isfinite(record.p))
    if name != "paper_ex1_rigid":  # the rows still bind in the run
        assert np.count_nonzero(record.active_collision_rows) >= 20
