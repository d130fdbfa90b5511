"""``safeform cmd`` against a running formation (real processes): the formation morphs.

What only processes show: ``safeform cmd`` (its own process) finds the run through the run
registry and reaches every robot, which all apply the command at the same step, and the
record holds it. The run is ex3 cut to ``DURATION_S``; the command's process starts as soon as
the run's are up, so it lands early whatever the load (it takes effect a few steps after it
arrives, and the morph back lasts 3 s). The run must then equal the in-memory reference given
the same command at the same step, tick for tick.
"""

from __future__ import annotations

import asyncio
import os
import sys
from pathlib import Path

import numpy as np
import pytest

from coordinator.record.reader import load_run
from coordinator.reference.inmemory import run_inmemory
from protocol.scenario_toml import with_duration
from tests.integration.harness import SCENARIOS, Launcher

pytestmark = [pytest.mark.integration, pytest.mark.asyncio(loop_scope="module")]

DURATION_S = 16.0
REPRODUCTION_TOLERANCE_M = 1e-9


async def test_formation_command_morphs_a_running_formation(launcher: Launcher,
                                                            tmp_path: Path) -> None:
    run_id = "cmd-morph"
    # Both processes find each other through a private run registry, as on a user's machine.
    registry = {"SAFEFORM_RUNS_DIR": str(tmp_path / "registry")}
    scenario = with_duration(SCENARIOS / "paper_ex3_circle_to_triangle.toml", DURATION_S,
                             tmp_path / "ex3_cut.toml")
    coord = await launcher.start("cmd_morph", str(scenario),
                                 "--run-id", run_id, "--timeout-s", "150", "--no-report",
                                 env_extra=registry)
    # As soon as every process is up: the command's own process has to start (on a loaded
    # 2-core machine that took longer than 90% of the run), so it starts while the run does
    # and lands early in it, during the morph to the triangle (from 3 s) or before.
    await coord.read_until(r"all \d+ robots and the sim are up", timeout_s=120)
    cmd = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "coordinator", "cmd", "--run", run_id, "formation", "circle",
        "--over", "3", env={**os.environ, **registry}, stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.STDOUT)
    try:
        out, _ = await asyncio.wait_for(cmd.communicate(), 30)
    finally:
        if cmd.returncode is None:  # timed out: no process outlives the test
            cmd.kill()
            await cmd.wait()
    assert cmd.returncode == 0, out.decode() + "\n--- coordinator ---\n" + coord.output[-3000:]
    assert b"sent formation" in out
    code = await coord.finish(timeout_s=150)
    assert code == 0, coord.output
    summary = coord.summary()
    assert summary["collisions"] == 0
    run = load_run(coord.out_dir)
    assert [c.name for c in run.commands] == ["formation"]
    # The summary measures the formation against the commanded shape: back in the circle.
    assert summary["final_formation_error_m"] <= 0.05
    rel = run.p[-1] - run.p[-1].mean(axis=0)
    np.testing.assert_allclose(rel, run.scenario.shape_offsets("circle"), atol=0.05)
    # Every robot applied it at the recorded step, exactly as the reference does.
    ref = run_inmemory(run.scenario, commands=run.commands)
    worst = float(np.max(np.abs(run.p - ref.p)))
    assert worst <= REPRODUCTION_TOLERANCE_M, f"positions differ by up to {worst:.3g} m"
