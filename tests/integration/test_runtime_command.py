"""``safeform cmd`` against a running formation (real processes): the formation morphs."""

from __future__ import annotations

import asyncio
import os
import sys
from pathlib import Path

import numpy as np
import pytest

from coordinator.record import load_run
from tests.integration.harness import SCENARIOS, Launcher

pytestmark = [pytest.mark.integration, pytest.mark.asyncio(loop_scope="module")]


async def test_formation_command_morphs_a_running_formation(launcher: Launcher,
                                                            tmp_path: Path) -> None:
    run_id = "cmd-morph"
    env = {**os.environ, "SAFEFORM_RUNS_DIR": str(tmp_path / "registry")}
    os.environ["SAFEFORM_RUNS_DIR"] = env["SAFEFORM_RUNS_DIR"]  # the launcher's children too
    coord = await launcher.start("cmd_morph", str(SCENARIOS / "paper_ex3_circle_to_triangle.toml"),
                                 "--run-id", run_id, "--timeout-s", "150", "--no-report")
    try:
        # Ex3 has settled into the triangle by 60% (t = 14 s): send it back to the circle.
        await coord.read_until(r"step \d+/\d+ \(60%\)", timeout_s=120)
        cmd = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "coordinator", "cmd", "--run", run_id, "formation", "circle",
            "--over", "3", env=env, stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.STDOUT)
        out, _ = await asyncio.wait_for(cmd.communicate(), 30)
        assert cmd.returncode == 0, out.decode()
        assert b"sent formation" in out
        code = await coord.finish(timeout_s=150)
    finally:
        del os.environ["SAFEFORM_RUNS_DIR"]
    assert code == 0, coord.output
    summary = coord.summary()
    assert summary["collisions"] == 0
    run = load_run(coord.out_dir)
    assert [c.name for c in run.commands] == ["formation"]
    # The summary measures the formation against the commanded shape: back in the circle.
    assert summary["final_formation_error_m"] <= 0.05
    rel = run.p[-1] - run.p[-1].mean(axis=0)
    np.testing.assert_allclose(rel, run.scenario.shape_offsets("circle"), atol=0.05)
