"""The API's run of processes ends completely however its block is left: an exception in the
block, or the task running it cancelled, stops the run as Ctrl-C stops ``safeform run``
(every process reaped, the record and the summary written, ``exit: interrupted``), and
nothing of it is left running. Two robots in lock-step, the block left at step 5 of 12,000.
On the way, a partition is refused: only a ``--hosts`` run has links to cut."""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest

from coordinator.api import RunActionError, SafeformRun
from coordinator.record.reader import load_run
from coordinator.testing.plugin import RunFactory
from tests.integration.harness import pid_alive
from tests.support import make_scenario

pytestmark = [pytest.mark.integration, pytest.mark.asyncio(loop_scope="module")]

# Long enough that the run is still going when the block is left at step 5, however loaded
# the machine (two robots in lock-step run hundreds of steps a second; 600 were once done
# before the block saw step 5).
DURATION_S = 600.0


class Boom(Exception):
    pass


def _ended(run: SafeformRun, pids: dict[str, int], out_dir: Path) -> None:
    assert not run.going
    assert set(pids) == {"sim", *(f"robot-{i}" for i in range(run.scenario.n_robots))}
    assert not [name for name, pid in pids.items() if pid_alive(pid)], "processes left behind"
    record = load_run(out_dir)
    assert record.complete and record.summary is not None
    assert record.summary["exit"] == "interrupted"
    assert 5 <= int(record.tick_received.sum()) < record.scenario.steps


async def test_an_exception_in_the_block_ends_the_run(safeform_runs: RunFactory) -> None:
    scenario = make_scenario(2, 2, **{"duration_s": DURATION_S})
    start = safeform_runs.start(scenario, name="boom")
    with pytest.raises(Boom):
        async with start as run:
            await run.wait_for_step(5, timeout_s=60)
            pids = run.pids
            with pytest.raises(RunActionError, match="this run has its processes "
                               "on this machine's loopback"):
                await run.partition(1, 1.0)
            raise Boom
    _ended(start, pids, start.out_dir)


async def test_a_cancelled_task_ends_the_run(safeform_runs: RunFactory) -> None:
    scenario = make_scenario(2, 2, **{"duration_s": DURATION_S})
    start = safeform_runs.start(scenario, name="cancel")
    at_step_5 = asyncio.Event()
    seen: dict[str, int] = {}

    async def body() -> None:
        async with start as run:
            await run.wait_for_step(5, timeout_s=60)
            seen.update(run.pids)
            at_step_5.set()
            await run.finished()

    task = asyncio.create_task(body())
    await asyncio.wait_for(at_step_5.wait(), 90)
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    _ended(start, seen, start.out_dir)
