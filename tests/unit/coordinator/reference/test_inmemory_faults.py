"""The in-memory reference with process faults (``InMemoryFaults``): a robot lost and
restarted, controls the sim refuses, a sim crash resumed from its checkpoint. The world's rules
are the sim process's own (``sim.world``), so these are what a run of processes does with the
same faults, reproducibly. Example 3's first 2 s (its formation moving), seeded."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from coordinator.reference.inmemory import (
    InMemoryFaults,
    InMemoryRunFailed,
    RefusedControls,
    RobotLoss,
    RunRecord,
    SimCrash,
    run_inmemory,
)
from protocol.dynamics import braking_mps2
from protocol.scenario import Scenario, load_scenario
from protocol.scenario_catalog import find_scenario
from sim.world import MISSED_STEPS_LIMIT, REFUSED_STEPS_LIMIT
from tests.integration.harness import ex3_morph_early
from tests.support import reference_run

STEPS = 40


def _ex3(mode: str = "lockstep") -> Scenario:
    sc = load_scenario(find_scenario("paper_ex3_circle_to_triangle"))
    return sc.model_copy(update={"mode": mode})


def _safe(record: RunRecord) -> None:
    d_min = record.scenario.safety.d_min_m
    assert float(record.min_pair_distance.min()) >= d_min
    assert float(record.share_violation_mps2.max()) == 0.0


def _braked(record: RunRecord, k: int, robot: int) -> bool:
    sc = record.scenario
    expected = braking_mps2(record.v[k, robot], sc.nominal.kd_per_s, sc.safety.u_max_mps2)
    return bool(np.allclose(record.u_applied[k, robot], expected, atol=1e-12))


def test_a_lost_robot_is_braked_avoided_and_rejoins_when_restarted() -> None:
    faults = InMemoryFaults(robots=(RobotLoss(robot=2, at_step=10, back_step=25),))
    record = run_inmemory(_ex3(), steps=STEPS, faults=faults)
    _safe(record)
    assert list(np.flatnonzero(record.status[:, 2] == "missing")) == list(range(10, 25))
    assert all(_braked(record, k, 2) for k in range(10, 25))
    assert record.sim_counts["braked"] == 15
    # The others took it whole while it was gone, and it commits again once restarted.
    assert set(record.status[26:, 2]) <= {"ok", "brake", "fallback", "infeasible"}
    before = reference_run(_ex3(), steps=STEPS)
    np.testing.assert_array_equal(record.p[:11], before.p[:11])  # the same run until then
    assert not np.array_equal(record.p[11:], before.p[11:])


def test_a_lost_robot_in_real_time_is_braked_by_the_latch() -> None:
    faults = InMemoryFaults(robots=(RobotLoss(robot=1, at_step=15),))
    record = run_inmemory(_ex3("realtime"), steps=STEPS, faults=faults)
    _safe(record)
    assert all(_braked(record, k, 1) for k in range(16, STEPS))
    assert record.sim_counts["braked"] >= STEPS - 16


@pytest.mark.parametrize("signed", [True, False])
def test_refused_controls_are_braked(signed: bool) -> None:
    """Signed, the sim brakes a refused control at once and the others never notice; unsigned
    it proves nothing, so the sim waits out its deadline (a minute over a perfect channel), the
    robots take that silence for a lost sim and brake to rest when ticks come back."""
    last = 10 + (4 if signed else MISSED_STEPS_LIMIT - 2)
    faults = InMemoryFaults(refused=(RefusedControls(robot=1, from_step=10, to_step=last,
                                                     signed=signed),))
    record = run_inmemory(_ex3(), steps=STEPS, faults=faults)
    _safe(record)
    refused = range(10, last + 1)
    assert all(_braked(record, k, 1) for k in refused)
    if signed:
        assert not _braked(record, last + 2, 1)
        assert set(record.status[last + 1]) <= {"ok"}
    else:
        assert set(record.status[last + 1]) == {"brake"}
    assert record.sim_counts["refused"] == (len(refused) if signed else 0)
    assert record.sim_counts["rejected"] == len(refused)
    assert record.sim_counts["braked"] == len(refused)


def test_controls_refused_on_and_on_end_the_run_as_the_sim_ends_it() -> None:
    signed = RefusedControls(robot=3, from_step=5, to_step=STEPS)
    with pytest.raises(InMemoryRunFailed, match="robot 3's controls failed their checks "
                       f"{REFUSED_STEPS_LIMIT} steps running"):
        run_inmemory(_ex3(), steps=STEPS, faults=InMemoryFaults(refused=(signed,)))
    unsigned = RefusedControls(robot=3, from_step=5, to_step=STEPS, signed=False)
    with pytest.raises(InMemoryRunFailed, match="robot 3 sent no valid control"):
        run_inmemory(_ex3(), steps=STEPS, faults=InMemoryFaults(refused=(unsigned,)))


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_a_crashed_sim_resumes_from_its_checkpoint_and_the_robots_brake_to_rest(
        mode: str) -> None:
    crash_step = 12
    faults = InMemoryFaults(sim_crashes=(SimCrash(at_step=crash_step, down_s=1.5),))
    record = run_inmemory(_ex3(mode), steps=STEPS, faults=faults)
    _safe(record)
    assert record.sim_counts["resumed"] == 1
    before = reference_run(_ex3(mode), steps=STEPS) if mode == "lockstep" else \
        run_inmemory(_ex3(mode), steps=STEPS)
    # The same run up to the checkpoint's tick: the resumed sim goes on from its state.
    np.testing.assert_array_equal(record.p[:crash_step + 1], before.p[:crash_step + 1])
    # Every robot waited for the sim, then brakes to rest before it follows on.
    speed = np.linalg.norm(record.v, axis=2)
    for i in range(record.scenario.n_robots):
        braking = [k for k in range(crash_step, STEPS) if record.status[k, i] == "brake"]
        assert braking, f"robot {i} did not brake after the sim came back"
        assert speed[braking[-1] + 1, i] <= speed[crash_step, i] + 1e-9


@pytest.mark.parametrize("crash_step", [14, 15, 16, 17])
def test_after_a_resumed_sim_every_robot_follows_the_formation_again(
        crash_step: int, tmp_path: Path) -> None:
    """Example 3 with its morph at 1.5 s, as ``tests/integration/test_faults.py`` kills its
    sim: wherever the crash lands, every robot brakes to rest and is back to its formation
    before the run ends (a crash at step 17 once left two robots braking to the end, dragged
    by their formation rows just above the rest speed)."""
    sc = load_scenario(ex3_morph_early(1.5, 3.5, tmp_path / "s.toml"))
    faults = InMemoryFaults(sim_crashes=(SimCrash(at_step=crash_step, down_s=2.0),))
    record = run_inmemory(sc, faults=faults)
    _safe(record)
    braked = (np.asarray(record.status) == "brake").sum(axis=0)
    assert np.all(braked > 0) and np.all(braked == braked[0]), braked
    assert np.all(np.asarray(record.status)[-10:] == "ok")
