"""A runtime command against a running formation (real processes): the formation morphs.

What only processes show: the command, sent the way ``safeform cmd`` sends it
(``coordinator.run.command.send_command`` over Zenoh, through the API's ``run.formation``),
reaches every robot, they all apply it at the same step, and the record holds it. It is sent
as soon as every process of the run is up. The command line itself is parsed by
tests/unit/test_readme.py. The run is ex3 cut to ``DURATION_S`` and must equal the in-memory
reference given the same command at the same step, tick for tick; what the API showed live
is what the record holds.
"""

from __future__ import annotations

import numpy as np
import pytest

from coordinator.api import Step, load
from coordinator.testing.asserts import (
    assert_command_applied,
    assert_completed,
    assert_reproduces,
    assert_safe,
)
from coordinator.testing.plugin import ReferenceRuns, RunFactory
from protocol.scenario_toml import revised
from tests.integration.harness import EX3

pytestmark = [pytest.mark.integration, pytest.mark.asyncio(loop_scope="module")]

# The command lands some steps after every process is up (at step 11 measured on an idle
# machine); the 3 s morph back to the circle must be over and settled before the end, and the
# end late enough that, uncommanded, the formation would be most of the way to the triangle
# (its morph runs from 3 to 11 s). 10 s takes a command as late as step ~120.
DURATION_S = 10.0
LEAD_STEPS = 10  # safeform cmd's default
RUN_TIMEOUT_S = 150.0


async def test_formation_command_morphs_a_running_formation(
        safeform_runs: RunFactory, safeform_reference: ReferenceRuns) -> None:
    scenario = revised(load(EX3), duration_s=DURATION_S)
    async with safeform_runs.start(scenario, name="cmd-morph",
                                   timeout_s=RUN_TIMEOUT_S) as run:
        await run.wait_for_step(0, timeout_s=120)  # every process is up: the sim ticks
        # Back to the circle, during the morph to the triangle (from 3 s) or before it.
        sent = await run.formation("circle", over_s=3.0, lead_steps=LEAD_STEPS)
        at_step = sent.args["at_step"]
        assert sent.name == "formation" and isinstance(at_step, int) and at_step >= LEAD_STEPS
        live = [s async for s in run.steps()]
        result = await run.finished()
    assert result.exit_code == 0, result.summary
    assert_completed(result)
    assert_safe(result)
    assert_command_applied(result, "formation", shape="circle")
    record = result.record
    assert [c.name for c in record.commands] == ["formation"]
    # The summary measures the formation against the commanded shape: back in the circle.
    assert result.summary["final_formation_error_m"] <= 0.05
    rel = record.p[-1] - record.p[-1].mean(axis=0)
    np.testing.assert_allclose(rel, record.scenario.shape_offsets("circle"), atol=0.05)
    # Every robot applied it at the recorded step, exactly as the reference does.
    reference = safeform_reference.run(record.scenario, record.commands)
    assert_reproduces(result, reference, rounds=False)
    # The live steps are the record's ticks.
    _same_as_record(live, record.p, record.scenario.steps)


def _same_as_record(live: list[Step], p_m: np.ndarray, steps: int) -> None:
    assert [s.step for s in live] == list(range(steps + 1))
    np.testing.assert_array_equal(np.stack([s.p_m for s in live]), p_m)
    assert live[-1].final
