"""``safeform cmd`` against a running formation (real processes): the formation morphs."""

from __future__ import annotations

import asyncio
import os
import sys
from pathlib import Path

import numpy as np
import pytest

from coordinator.record.reader import load_run
from tests.integration.harness import SCENARIOS, Launcher

pytestmark = [pytest.mark.integration, pytest.mark.asyncio(loop_scope="module")]


async def test_formation_command_morphs_a_running_formation(launcher: Launcher,
                                                            tmp_path: Path) -> None:
    run_id = "cmd-morph"
    # Both processes find each other through a private run registry, as on a user's machine.
    registry = {"SAFEFORM_RUNS_DIR": str(tmp_path / "registry")}
    coord = await launcher.start("cmd_morph", str(SCENARIOS / "paper_ex3_circle_to_triangle.toml"),
                                 "--run-id", run_id, "--timeout-s", "150", "--no-report",
                                 env_extra=registry)
    # At 30% (t = 7 s) ex3 is mid-way to the triangle: send it back to the circle. Early
    # enough that the command (a new process: a few seconds) lands well before the end.
    await coord.read_until(r"step \d+/\d+ \(30%\)", timeout_s=120)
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
