"""A runtime command against a running formation (real processes): the formation morphs.

What only processes show: the command, sent the way ``safeform cmd`` sends it (the run found
in the run registry, ``coordinator.run.command.send_command`` over Zenoh), reaches every
robot, they all apply it at the same step, and the record holds it. It is sent from the test
process as soon as every process of the run is up: a separate ``safeform cmd`` process first
has to start, and on a loaded 2-core machine that took most of the run (the command then
landed too late for the morph to finish). The command line itself is parsed by
tests/unit/test_readme.py. The run is ex3 cut to ``DURATION_S`` and must equal the in-memory
reference given the same command at the same step, tick for tick.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from coordinator.record.reader import load_run
from coordinator.run.command import send_command
from coordinator.run.registry import lookup_run
from protocol.scenario_toml import with_duration
from tests.integration.harness import SCENARIOS, Launcher, assert_reproduces_reference

pytestmark = [pytest.mark.integration, pytest.mark.asyncio(loop_scope="module")]

# The command lands some steps after every process is up (at step 11 measured on an idle
# machine); the 3 s morph back to the circle must be over and settled before the end, and the
# end late enough that, uncommanded, the formation would be most of the way to the triangle
# (its morph runs from 3 to 11 s). 10 s takes a command as late as step ~120.
DURATION_S = 10.0
LEAD_STEPS = 10  # safeform cmd's default


async def test_formation_command_morphs_a_running_formation(
        launcher: Launcher, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    run_id = "cmd-morph"
    # The run and the sender find each other through a private run registry.
    registry = str(tmp_path / "registry")
    monkeypatch.setenv("SAFEFORM_RUNS_DIR", registry)
    scenario = with_duration(SCENARIOS / "paper_ex3_circle_to_triangle.toml", DURATION_S,
                             tmp_path / "ex3_cut.toml")
    coord = await launcher.start("cmd_morph", str(scenario),
                                 "--run-id", run_id, "--timeout-s", "150", "--no-report",
                                 env_extra={"SAFEFORM_RUNS_DIR": registry})
    await coord.read_until(r"all \d+ robots and the sim are up", timeout_s=120)
    entry = lookup_run(run_id)
    assert entry is not None, "the run did not advertise itself in the registry"
    # Back to the circle, during the morph to the triangle (from 3 s) or before it.
    sent = await send_command(run_id, str(entry["connect"]), "formation",
                              {"shape": "circle", "over_s": 3.0}, lead_steps=LEAD_STEPS)
    at_step = sent.args["at_step"]
    assert sent.name == "formation" and isinstance(at_step, int) and at_step >= LEAD_STEPS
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
    assert_reproduces_reference(run, rounds=False)
