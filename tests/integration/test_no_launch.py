"""A run recorded with ``--no-launch`` and its processes started by hand, as under compose or
on real machines: a robot killed for good mid-run is in the summary's ``faults`` (crashed,
down) and the exit status is 1, read off its liveliness and missing controls (issue 20: it was
in neither, and the run exited 0).

A shortened example 1 in lock-step, a router of its own on a free port (the coordinator is
its client, as the robots and the sim are), robot 2 killed with SIGKILL at 20 % of the steps.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import sys
from pathlib import Path

import pytest

from protocol.scenario_toml import with_duration
from protocol.transport import free_tcp_port
from tests.integration.harness import SCENARIOS, Launcher

pytestmark = [pytest.mark.integration, pytest.mark.asyncio(loop_scope="module")]

DURATION_S = 4.0  # 80 steps: robot 2 is killed at step 16 and missing for the other 64
KILLED = 2
RUN_ID = "nolaunch"
RUN_TIMEOUT_S = 150.0


async def _spawn(*args: str, log: Path) -> asyncio.subprocess.Process:
    with log.open("wb") as out:
        return await asyncio.create_subprocess_exec(
            sys.executable, "-m", *args, stdin=asyncio.subprocess.DEVNULL, stdout=out,
            stderr=asyncio.subprocess.STDOUT, start_new_session=True,
            env={k: v for k, v in os.environ.items() if k != "SAFEFORM_KEY"})


async def test_a_robot_lost_for_good_is_down_and_fails_the_run(launcher: Launcher,
                                                               tmp_path: Path) -> None:
    scenario = with_duration(SCENARIOS / "paper_ex1_rigid.toml", DURATION_S,
                             tmp_path / "ex1_4s.toml")
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    common = ["--scenario", str(scenario), "--run", RUN_ID, "--connect", endpoint]
    started: list[asyncio.subprocess.Process] = []
    try:
        started.append(await _spawn("coordinator", "router", "--listen", endpoint,
                                    log=tmp_path / "router.log"))
        coord = await launcher.start("run", str(scenario), "--router", endpoint, "--no-launch",
                                     "--run-id", RUN_ID, "--no-report", "--central-steps",
                                     "0", "--timeout-s", str(RUN_TIMEOUT_S))
        await coord.read_until(r"recording run", timeout_s=60)
        robots = [await _spawn("agent", "--id", str(i), *common,
                               log=tmp_path / f"robot-{i}.log") for i in range(5)]
        started += robots
        started.append(await _spawn("sim", *common, log=tmp_path / "sim.log"))
        await coord.read_until(r"step \d+/\d+ \(20%\)", timeout_s=120)
        robots[KILLED].kill()
        code = await coord.finish(RUN_TIMEOUT_S + 30.0)
    finally:
        for process in started:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(process.pid, signal.SIGKILL)
            await process.wait()
    summary = coord.summary()
    assert summary["exit"] == "completed" and summary["collisions"] == 0, coord.output
    faults = summary["faults"]
    name = f"robot-{KILLED}"
    assert [c["process"] for c in faults["crashed"]] == [name], faults
    assert faults["crashed"][0]["code"] is None and faults["crashed"][0]["step"] > 0
    assert faults["down"] == [name] and faults["restarted"] == [], faults
    assert code == 1, coord.output
    assert f"{name} is down at the end: its token went at step" in coord.output
    assert f"down at the end {name}" in coord.output  # the console's faults line
