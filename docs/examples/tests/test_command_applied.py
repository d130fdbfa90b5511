"""A runtime command is applied: a new goal, sent while the formation travels (as
``safeform cmd goal`` sends it), reaches every robot at the same step, 10 steps after the
tick it was sent at (the run is long enough for that on a busy machine)."""

import pytest

from coordinator.api import shortened
from coordinator.testing.asserts import assert_command_applied, assert_completed, assert_safe


@pytest.mark.asyncio
async def test_a_new_goal_is_applied(safeform_runs):
    async with safeform_runs.start(shortened("paper_ex1_rigid", 3.0)) as run:
        await run.wait_for_step(1)
        sent = await run.goal(4.0, 2.0)
        result = await run.finished()
    assert_completed(result)
    assert_safe(result)
    assert_command_applied(result, "goal", goal_m=[4.0, 2.0])
    assert sent.args["at_step"] < result.record.n_steps
