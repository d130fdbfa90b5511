"""Crashes and restarts with real processes (issue 4): a robot killed with SIGKILL is
reported within 100 ms, the others stay apart, and with ``--restart-crashed`` it rejoins; a
hung robot (SIGSTOP) is dropped by its lease, killed and restarted; a killed sim is restarted
from its checkpoint and the robots, which waited, brake to rest and finish the run.

Both runs are a shortened example 3 in lock-step (the formation is moving). The robots' run
is cut at 15 s: at 10 % of its steps robot 2 is killed, once it is back robot 3 is hung, and
both must be back (restarted, joined again) before it ends; each test reads its own robot's
evidence in that one run (``robot_faults``). The sim's run has the morph from 1.5 s, cut at
3.5 s, the kill at 20 % of the steps (0.7 s): the robots wait for the restarted sim, brake to
rest (about 10 steps), then go on through the morph with its binding rows, as they did in
the file's 8 s cut.

The robots' run goes through the pytest plugin (``safeform_module_runs``: the coordinator in
this process, the robots killed and stopped through the API); the sim's through the
harness's ``safeform run`` process, which the API has no kill for.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import pytest_asyncio

from coordinator.api import RunEvent, RunResult, SafeformRun
from coordinator.record.reader import LoadedRun, load_run
from coordinator.testing.asserts import assert_completed, assert_rejoined, assert_safe
from coordinator.testing.plugin import RunFactory
from protocol.dynamics import braking_mps2, segment_min_distance
from protocol.scenario_toml import with_duration
from tests.integration.harness import (
    SCENARIOS,
    CoordinatorProcess,
    Launcher,
    ex3_morph_early,
    group_alive,
    pid_alive,
)

pytestmark = [pytest.mark.integration, pytest.mark.asyncio(loop_scope="module")]

# A killed or hung robot is restarted, and the test waits for it to join again inside the
# run (``_back``): a new robot process takes seconds to start on a loaded machine while the
# others run fast lock-step steps, so the run is long enough that it cannot end first (at 6 s
# the hung robot's restart raced the run's end and lost about one run in three at load 10).
# The hang comes once the killed robot is back (about 40 steps after its kill at step 30):
# 15 s leave it the 216 steps to the end it had when it was hung at 10 % of a 12 s run.
RESTART_DURATION_S = 15.0
# How long after its SIGSTOP a hung robot may be dropped: its 1 s lease, plus what a busy
# machine adds to the coordinator noticing (a bound, not a latency target).
HUNG_DETECTED_WITHIN_S = 10.0
SIM_KILL_MORPH_START_S = 1.5
SIM_KILL_DURATION_S = 3.5
LOSS_REPORT_S = 0.100
RUN_TIMEOUT_S = 150.0


async def _kill_at_20_percent(launcher: Launcher, name: str, target: str,
                              scenario: Path) -> tuple[CoordinatorProcess, int, int]:
    coord = await launcher.start(name, str(scenario), "--restart-crashed", "--no-report",
                                 "--timeout-s", str(RUN_TIMEOUT_S))
    await coord.read_until(r"started sim \(pid", timeout_s=60)
    pid = coord.pids()[target]
    await coord.read_until(r"step \d+/\d+ \(20%\)", timeout_s=90)
    t_kill_ns = time.time_ns()
    os.kill(pid, signal.SIGKILL)
    code = await coord.finish(RUN_TIMEOUT_S + 30.0)
    assert not group_alive(coord.pgid), f"processes left behind:\n{coord.output}"
    return coord, code, t_kill_ns


def _pair_min_distances(run: LoadedRun) -> dict[tuple[int, int], float]:
    """Per pair, the smallest distance over every recorded segment (m)."""
    n, dt = run.scenario.n_robots, run.scenario.dt_s
    out: dict[tuple[int, int], float] = {}
    for i in range(n):
        for j in range(i + 1, n):
            best = np.inf
            for k in range(run.n_steps):
                idx = [i, j]
                best = min(best, segment_min_distance(run.p[k][idx], run.v[k][idx],
                                                      run.u[k][idx], dt))
            out[(i, j)] = float(best)
    return out


def _restart_scenario(tmp_path: Path) -> Path:
    """Example 3 cut at ``RESTART_DURATION_S``: long enough for a restarted robot's return."""
    return with_duration(SCENARIOS / "paper_ex3_circle_to_triangle.toml", RESTART_DURATION_S,
                         tmp_path / "ex3_restart.toml")


async def _back(run: SafeformRun, process: str, timeout_s: float = RUN_TIMEOUT_S) -> None:
    """Until ``process`` has joined the run a second time (restarted, and its token back):
    its return is awaited inside the run, not raced against the run's end."""
    async def second_join() -> bool:
        joins = 0
        async for event in run.events():
            if event.kind == "joined" and event.process == process:
                joins += 1
                if joins == 2:
                    return True
        return False

    back = await asyncio.wait_for(second_join(), timeout_s)
    assert back, f"the run ended before {process} joined it again"


def _event(run: LoadedRun, needle: str) -> tuple[int, str]:
    for t_ns, _, text in run.events:
        if needle in text:
            return t_ns, text
    raise AssertionError(f"no event with {needle!r}: {[e[2] for e in run.events]}")


@dataclass(frozen=True)
class RobotFaults:
    """The robots' run: robot 2 killed (SIGKILL) and robot 3 hung (SIGSTOP) at the same step,
    each restarted by the coordinator and back in the run before it ends."""

    result: RunResult
    pids: dict[str, int]
    t_kill_ns: int  # robot 2's SIGKILL
    t_stop_ns: int  # robot 3's SIGSTOP
    lost: RunEvent  # robot 2's loss, live
    restarted: RunEvent  # robot 2's restart, live


@pytest_asyncio.fixture(loop_scope="module", scope="module")
async def robot_faults(safeform_module_runs: RunFactory,
                       tmp_path_factory: pytest.TempPathFactory) -> RobotFaults:
    """One run for both robot faults, one after the other: robot 2 killed at 10 % of the
    steps, robot 3 hung once robot 2 is back. Not at once: a lock-step sim waits for the
    hung robot's controls until its lease runs out, and a robot killed meanwhile could be
    restarted within that very step and never miss a control, which its test asserts it
    does. Each test reads its own robot's evidence: its events, its missing controls, its
    return."""
    scenario = _restart_scenario(tmp_path_factory.mktemp("robot-faults"))
    async with safeform_module_runs.start(scenario, name="robot-faults", restart_crashed=True,
                                          timeout_s=RUN_TIMEOUT_S) as run:
        await run.wait_for_step(run.scenario.steps // 10, timeout_s=90)
        t_kill_ns = time.time_ns()
        await run.kill_robot(2)
        lost = await run.wait_for_event("lost", process="robot-2", timeout_s=30)
        restarted = await run.wait_for_event("restart", process="robot-2", timeout_s=30)
        await _back(run, "robot-2")
        t_stop_ns = time.time_ns()
        await run.hang_robot(3)
        await _back(run, "robot-3")
        result = await run.finished()
        pids = run.pids
    return RobotFaults(result, pids, t_kill_ns, t_stop_ns, lost, restarted)


def _assert_completed_with_both_back(robot_faults: RobotFaults) -> None:
    """What both robot tests hold of their run: it completed, every tick recorded, nothing
    left running, no collision, both robots crashed (the hung one killed) and restarted."""
    result = robot_faults.result
    assert not [name for name, pid in robot_faults.pids.items() if pid_alive(pid)], \
        "processes left behind"
    assert result.exit_code == 0, result.summary
    assert_completed(result)
    record = result.record
    assert bool(record.tick_received.all()) and \
        record.n_steps == round(RESTART_DURATION_S / 0.05)
    assert result.summary["collisions"] == 0
    faults = result.summary["faults"]
    assert sorted(c["process"] for c in faults["crashed"]) == ["robot-2", "robot-3"]
    assert sorted(faults["restarted"]) == ["robot-2", "robot-3"] and faults["down"] == []


async def test_a_killed_robot_is_reported_at_once_avoided_and_restarted(
        robot_faults: RobotFaults) -> None:
    _assert_completed_with_both_back(robot_faults)
    result = robot_faults.result
    summary = result.summary
    run_record = result.record
    # Reported within 100 ms of the kill, on the record and live.
    t_lost_ns, text = _event(run_record, "robot 2 left at step")
    lost = robot_faults.lost
    assert "lost" in text and (lost.t_ns, lost.text) == (t_lost_ns, text)
    t_kill_ns = robot_faults.t_kill_ns
    assert 0 <= t_lost_ns - t_kill_ns <= LOSS_REPORT_S * 1e9, \
        f"loss reported {(t_lost_ns - t_kill_ns) / 1e6:.1f} ms after the kill"
    # Every pair stays apart; the ones without robot 2 are what the issue requires, and
    # robot 2's (braked by the sim, taken whole by the others) hold as well.
    d_min = run_record.scenario.safety.d_min_m
    distances = _pair_min_distances(run_record)
    others = {pair: d for pair, d in distances.items() if 2 not in pair}
    assert min(others.values()) >= d_min, others
    assert_safe(result)
    assert summary["collisions"] == 0
    # The restarted robot rejoined: it commits controls again before the end, and the dead
    # one's could not have arrived meanwhile.
    step_killed = int(text.split("at step ")[1].split()[0])
    away = [k for k in range(step_killed + 1, run_record.n_steps)
            if run_record.status[k, 2] == "missing"]
    assert away
    # The sim braked robot 2 at every step its control was missing (robot 3 was away too,
    # so the sim's braked count alone would not say whose).
    sc = run_record.scenario
    u_max = float(sc.fleet().u_max_mps2[2])
    for k in away:
        np.testing.assert_allclose(
            run_record.u[k, 2], braking_mps2(run_record.v[k, 2], sc.nominal.kd_per_s, u_max),
            rtol=0, atol=1e-12, err_msg=f"step {k}: robot 2 not braked")
    assert_rejoined(result, 2)
    assert robot_faults.restarted.t_ns >= t_lost_ns - 50_000_000
    faults = summary["faults"]
    assert "robot-2" in faults["restarted"] and "robot-2" not in faults["hung"]
    assert [c["process"] for c in faults["crashed"]].count("robot-2") == 1
    stats = json.loads((result.out_dir / "logs" / "sim-stats.json").read_text())
    assert stats["braked"] >= len(away)


async def test_a_killed_sim_resumes_from_its_checkpoint_and_the_robots_brake_to_rest(
        launcher: Launcher, tmp_path: Path) -> None:
    scenario = ex3_morph_early(SIM_KILL_MORPH_START_S, SIM_KILL_DURATION_S,
                               tmp_path / "ex3_early_morph.toml")
    coord, code, _ = await _kill_at_20_percent(launcher, "kill-sim", "sim", scenario)
    summary = coord.summary()
    assert code == 0, coord.output
    assert summary["exit"] == "completed" and summary["collisions"] == 0
    run = load_run(coord.out_dir)
    assert bool(run.tick_received.all()), "a tick is missing: the resumed sim skipped a step"
    for i in range(run.scenario.n_robots):
        _event(run, f"robot {i} is waiting for the sim")
    sim_log = (coord.out_dir / "logs" / "sim.log").read_text()
    assert "resuming at step" in sim_log
    resumed = int(sim_log.split("resuming at step ")[1].split()[0])
    # The state goes on exactly: the world froze with the sim, and the checkpoint kept it.
    from protocol.dynamics import zoh_step

    for k in range(run.n_steps):
        p, v = zoh_step(run.p[k], run.v[k], run.u[k], run.scenario.dt_s)
        np.testing.assert_allclose(run.p[k + 1], p, rtol=0, atol=1e-12)
        np.testing.assert_allclose(run.v[k + 1], v, rtol=0, atol=1e-12)
    # On resume every robot brakes (status ``brake``) until it is at rest, then follows on.
    # (Step ``resumed`` itself may hold the controls committed before the crash: the record
    # keeps the first control per step, and the resumed sim re-ran that step.)
    after = resumed + 1
    moving = np.linalg.norm(run.v[after], axis=1) > 0.05
    assert moving.any(), "the robots were at rest: the test proves nothing"
    assert np.all(run.status[after][moving] == "brake"), run.status[after]
    speed = np.linalg.norm(run.v[:, :, :], axis=2)
    for i in range(run.scenario.n_robots):
        braking = [k for k in range(resumed, run.n_steps) if run.status[k, i] == "brake"]
        if braking:
            assert speed[braking[-1] + 1, i] <= speed[resumed, i] + 1e-9
            assert run.status[braking[-1] + 1, i] in ("ok", "missing") or \
                braking[-1] + 1 == run.n_steps
    faults = summary["faults"]
    assert [c["process"] for c in faults["crashed"]] == ["sim"]
    assert faults["restarted"] == ["sim"]
    assert (coord.out_dir / "checkpoint.json").exists()


async def test_a_hung_robot_is_dropped_by_the_lease_killed_and_restarted(
        robot_faults: RobotFaults) -> None:
    """SIGSTOP: the process lives on but sends nothing, keep-alives included. The 1 s lease
    drops its token; the coordinator kills and restarts it."""
    _assert_completed_with_both_back(robot_faults)
    result = robot_faults.result
    summary = result.summary
    record = result.record
    t_lost_ns, _ = _event(record, "robot 3 left at step")
    lost_after_s = (t_lost_ns - robot_faults.t_stop_ns) / 1e9
    assert 0.5 <= lost_after_s <= HUNG_DETECTED_WITHIN_S, \
        f"hung robot detected after {lost_after_s:.2f} s"
    _event(record, "robot-3 is hung")
    _event(record, "restarted robot-3")
    assert_rejoined(result, 3)
    assert summary["faults"]["hung"] == ["robot-3"]
    assert "robot-3" in summary["faults"]["restarted"] and summary["faults"]["down"] == []
