"""SIGTERM to ``safeform run`` (issue 14: stopping is cheap): the coordinator alone gets the
signal, as from ``kill``, systemd or docker, and must end its whole process tree itself,
quickly, leaving a summary that says the run was interrupted."""

from __future__ import annotations

import signal
import time

import pytest

from protocol.scenario import load_scenario
from tests.integration.harness import SCENARIOS, Launcher, group_alive, pid_alive

pytestmark = [pytest.mark.integration, pytest.mark.asyncio(loop_scope="module")]

SCENARIO = SCENARIOS / "paper_ex1_rigid.toml"  # 5 robots, 440 steps: stopped after ~44
# Generous: the point is seconds, not minutes (a 20-robot summary once took 4.4 min), and a
# loaded machine must not fail it. A healthy stop takes 1-3 s.
EXIT_BOUND_S = 30.0


async def test_sigterm_ends_the_run_and_every_child_with_a_summary(launcher: Launcher) -> None:
    coord = await launcher.start("sigterm", str(SCENARIO), "--timeout-s", "300")
    await coord.read_until(r"started sim \(pid", timeout_s=60)
    pids = coord.pids()
    assert set(pids) == {"sim", *(f"robot-{i}" for i in range(5))}
    await coord.read_until(r"step \d+/\d+ \(10%\)", timeout_s=120)  # the run is under way
    t0 = time.monotonic()
    coord.process.send_signal(signal.SIGTERM)  # the coordinator only, not its group
    code = await coord.finish(timeout_s=EXIT_BOUND_S + 30.0)
    elapsed_s = time.monotonic() - t0
    assert code == 130, coord.output
    assert elapsed_s < EXIT_BOUND_S, f"took {elapsed_s:.1f} s to stop:\n{coord.output}"
    left = [name for name, pid in pids.items() if pid_alive(pid)]
    assert not left, f"still running after SIGTERM: {left}"
    assert not group_alive(coord.pgid), "a process of the run's group is left"
    summary = coord.summary()
    assert summary["exit"] == "interrupted"
    # What was recorded up to the stop, not the whole run.
    assert 0 < summary["steps"] < load_scenario(SCENARIO).steps
    # The interrupt skips the central comparison and says so; the report is left for later.
    assert summary["central_comparison"]["compared_steps"] == 0
    assert summary["central_comparison"]["selection"] == "none"
    assert "report skipped (interrupted)" in coord.output
    assert not (coord.out_dir / "report.md").exists()
