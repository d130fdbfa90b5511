"""Robot 2 crashing is survived: killed at step 10 (SIGKILL), it is lost; the others take
its rows whole and the sim brakes it, and the run completes with no pair closer than d_min.
(With ``restart_crashed=True`` the coordinator would start it again; ``assert_rejoined``
checks that it came back.)"""

import pytest

from coordinator.api import shortened
from coordinator.testing.asserts import assert_completed, assert_safe


@pytest.mark.asyncio
async def test_a_crashed_robot_is_survived(safeform_runs):
    async with safeform_runs.start(shortened("paper_ex1_rigid", 3.0)) as run:
        await run.wait_for_step(10)
        await run.kill_robot(2)
        crash = await run.wait_for_event("crash", process="robot-2")
        result = await run.finished()
    assert "at step" in crash.text
    assert_completed(result)
    assert_safe(result)
    assert result.summary["faults"]["down"] == ["robot-2"]
