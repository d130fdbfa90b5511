"""``safeform run`` end to end: the coordinator, the sim and one agent per robot as separate
processes over Zenoh on loopback (issue 3).

The three paper scenarios run once each (module fixture) in lock-step with no faults: example
3, the default scenario, at full length (the suite's one full-length paper run end to end),
examples 1 and 2 cut to their first ``CUT_S`` seconds, example 1 with ``--record-admm``,
example 2 with its robots hosted two a process (``--robots-per-process 2``). The
tests read those runs: example 3 meets the paper's goals, its default record holds no ADMM
messages, example 1's holds every one, and every run's trajectory is the in-memory
reference's (of the same cut) to 1e-9 at every tick, so the processes compute what the
reference does (recording the ADMM traffic included); the reference itself reaches every
paper goal (tests/unit/coordinator/reference/test_paper_scenarios.py).
Example 3 with its morph moved to 0.25 s and cut 0.4 s later (the four steps where rows bind
and three more, as the cut of the file at 3.4 s had them) runs with 20% drops and 10 ms
latency on the ADMM links, and a run is interrupted with SIGINT.
"""

from __future__ import annotations

import json
import math
import signal
import time
from pathlib import Path

import numpy as np
import pytest
import pytest_asyncio

from coordinator.analysis.summary import formation_errors_m
from coordinator.record.reader import LoadedRun, load_run
from protocol.scenario import load_scenario
from protocol.scenario_toml import with_duration
from tests.integration.harness import (
    PAPER_SCENARIOS,
    SCENARIOS,
    CoordinatorProcess,
    Launcher,
    assert_reproduces_reference,
    ex3_morph_early,
    group_alive,
    pid_alive,
)

pytestmark = [pytest.mark.integration, pytest.mark.asyncio(loop_scope="module")]

GOAL_TOLERANCE_M = 0.05
FORMATION_TOLERANCE_M = 0.05
PAPER_RUN_TIMEOUT_S = 120.0
# The one paper scenario that runs at full length with real processes.
FULL_LENGTH = "paper_ex3_circle_to_triangle"
CUT_S = 4.0  # the other paper scenarios: their first 4 s (80 steps)
# The cut recorded with --record-admm (one run fewer than a separate recording run).
RECORDS_ADMM = "paper_ex1_rigid"
# The cut run with its robots hosted two a process (``--robots-per-process``), for the same
# reason: its equality with the in-memory reference is then tested like every other run's.
HOSTED = "paper_ex2_scale_rotate"
# With 20% drops a step takes ~0.6 s (round timeouts; up to the 1 s deadline where rows bind).
# Example 3's first collision rows bind from one step after its morph starts (at 3 s: steps
# 61-64), so the faulty run moves the morph to 0.25 s (the formation already under way, five
# steps from rest) and stops 0.4 s later, with the same binding steps (6-9 in the lock-step
# reference) and three more: 13 steps, not 68 (nor the 18 of a morph from 0.5 s, whose five
# more steps of plain travel each waited out their round timeouts too).
FAULTY_MORPH_START_S = 0.25
FAULTY_DURATION_S = 0.65


@pytest_asyncio.fixture(loop_scope="module", scope="module")
async def paper_runs(module_launcher: Launcher) -> dict[str, CoordinatorProcess]:
    """Each paper scenario, run once in lock-step with no faults: ``FULL_LENGTH`` from its
    real file, the others cut to ``CUT_S``, ``RECORDS_ADMM`` recording the ADMM messages."""
    runs: dict[str, CoordinatorProcess] = {}
    for name in PAPER_SCENARIOS:
        path = SCENARIOS / f"{name}.toml"
        extra: tuple[str, ...] = ()
        if name != FULL_LENGTH:  # the full run is the user's: with its report; cuts without
            path = with_duration(path, CUT_S, module_launcher.base_dir / f"{name}_cut.toml")
            extra = ("--no-report",)
        if name == RECORDS_ADMM:
            extra += ("--record-admm",)
        if name == HOSTED:
            extra += ("--robots-per-process", "2")
        code, coord = await module_launcher.run(
            name, str(path), *extra, timeout_s=PAPER_RUN_TIMEOUT_S)
        assert code == 0, f"{name}: exit {code}\n{coord.output}"
        runs[name] = coord
    return runs


def _loaded(coord: CoordinatorProcess) -> LoadedRun:
    run = load_run(coord.out_dir)
    assert run.complete, "the record has no footer: the recorder was not closed"
    assert bool(run.tick_received.all()), "ticks missing from the record"
    return run


async def test_paper_scenario_reaches_its_goal_without_collision(
        paper_runs: dict[str, CoordinatorProcess]) -> None:
    coord = paper_runs[FULL_LENGTH]
    summary = coord.summary()
    assert summary["exit"] == "completed"
    assert summary["collisions"] == 0
    run = _loaded(coord)
    sc = run.scenario
    assert run.n_steps == sc.steps
    d_min = sc.safety.d_min_m
    assert summary["min_pair_distance_m"] >= d_min
    centre = run.p[-1].mean(axis=0)
    assert sc.formation is not None  # the paper scenarios all have one
    goal = np.asarray(sc.formation.trajectory.goal_m)
    assert np.allclose(goal, [10.0, 10.0])
    assert float(np.linalg.norm(centre - goal)) <= GOAL_TOLERANCE_M
    form_err = formation_errors_m(sc, run.t, run.p)
    assert float(form_err[-1]) <= FORMATION_TOLERANCE_M
    assert summary["messages"]["dropped_injected"] == 0
    assert summary["messages"]["rejected"] == 0


@pytest.mark.parametrize("name", PAPER_SCENARIOS)
async def test_distributed_run_reproduces_the_inmemory_reference(
        paper_runs: dict[str, CoordinatorProcess], name: str) -> None:
    run = _loaded(paper_runs[name])
    scenario = load_scenario(SCENARIOS / f"{name}.toml")
    assert run.seed == scenario.seed and run.mode == "lockstep"
    if name != FULL_LENGTH:
        assert run.n_steps == round(CUT_S / scenario.dt_s)
    assert_reproduces_reference(run)  # the scenario that ran: the file, or its cut


async def test_robots_hosted_two_a_process_are_the_robots_of_a_process_each(
        paper_runs: dict[str, CoordinatorProcess]) -> None:
    """``HOSTED``'s cut ran two robots a process (and one alone): the launcher started
    ``robots-0-1``, ``robots-2-3`` and ``robot-4``, and the run is the in-memory reference's
    like every other (``test_distributed_run_reproduces_the_inmemory_reference``)."""
    coord = paper_runs[HOSTED]
    assert coord.summary()["exit"] == "completed"
    logs = sorted(p.name for p in (coord.out_dir / "logs").glob("robot*.log"))
    assert logs == ["robot-4.log", "robots-0-1.log", "robots-2-3.log"]


async def test_default_record_holds_no_admm_messages_and_counts_from_telemetry(
        paper_runs: dict[str, CoordinatorProcess]) -> None:
    coord = paper_runs[FULL_LENGTH]
    run = _loaded(coord)
    summary = coord.summary()
    assert not run.admm_recorded and not run.params["record_admm"]
    assert summary["recorder"]["admm"] == 0 and summary["recorder"]["admm_ignored"] == 0
    # The per-step counts differenced from telemetry add up to the robots' last counters,
    # which the summary's totals hold together with the sim's.
    sim_stats = json.loads((coord.out_dir / "logs" / "sim-stats.json").read_text())
    sent = run.messages_sent[:-1]
    assert np.all(sent > 0), "a step without telemetry or without messages"
    assert int(sent.sum()) == summary["messages"]["sent"] - sim_stats["sent"]
    assert np.all(run.admm_max_round[:-1] == run.rounds[:-1] - 1)


async def test_record_admm_records_every_admm_message(
        paper_runs: dict[str, CoordinatorProcess]) -> None:
    coord = paper_runs[RECORDS_ADMM]
    run = _loaded(coord)
    assert run.admm_recorded and run.params["record_admm"]
    assert np.all(run.admm_messages[:-1] > 0) and np.all(run.admm_max_round[:-1] >= 0)
    assert coord.summary()["recorder"]["admm"] == int(run.admm_messages.sum()) \
        + coord.summary()["recorder"]["late_admm"]


async def test_run_with_drops_and_latency_completes_without_collision(
        launcher: Launcher, tmp_path: Path) -> None:
    short = ex3_morph_early(FAULTY_MORPH_START_S, FAULTY_DURATION_S,
                            tmp_path / "ex3_early_morph.toml")
    code, coord = await launcher.run("faulty", str(short), "--drop", "0.2",
                                     "--latency-ms", "10", timeout_s=150.0)
    summary = coord.summary()
    assert code == 0, coord.output
    assert summary["exit"] == "completed"
    assert summary["collisions"] == 0
    assert summary["min_pair_distance_m"] >= summary["d_min_m"]
    # The faults were really there: about 20% of the ADMM messages were dropped ...
    msgs = summary["messages"]
    assert msgs["dropped_injected"] > 0.1 * msgs["sent"]
    # ... on the robot-to-robot links only: lock-step keeps ticks and controls reliable.
    sim_stats = (coord.out_dir / "logs" / "sim-stats.json").read_text()
    assert '"dropped_injected": 0' in sim_stats and '"held": 0' in sim_stats
    run = _loaded(coord)
    assert run.n_steps == round(FAULTY_DURATION_S / run.scenario.dt_s)
    assert not np.any(run.status[:-1] == "missing"), "a control did not arrive"
    assert summary["active_collision_steps"] > 0, "no collision row bound: the test is vacuous"
    assert math.isfinite(summary["final_formation_error_m"])


async def test_sigint_stops_every_process_quickly(launcher: Launcher) -> None:
    coord = await launcher.start("interrupted", str(SCENARIOS / "paper_ex1_rigid.toml"),
                                 "--timeout-s", "120")
    await coord.read_until(r"started sim \(pid", timeout_s=60)
    pids = coord.pids()
    assert set(pids) == {"sim", *(f"robot-{i}" for i in range(5))}
    await coord.read_until(r"step \d+/\d+ \(10%\)", timeout_s=60)  # the run is under way
    t0 = time.monotonic()
    coord.process.send_signal(signal.SIGINT)
    code = await coord.finish(timeout_s=5.0)
    elapsed = time.monotonic() - t0
    assert code == 130, coord.output
    assert elapsed < 5.0
    left = [name for name, pid in pids.items() if pid_alive(pid)]
    assert not left, f"still running after SIGINT: {left}"
    assert not group_alive(coord.pgid)
    assert coord.summary()["exit"] == "interrupted"
