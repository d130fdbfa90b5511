"""The assertions on a finished run pass on a safe one and fail with one sentence that says
what, where and when on a record made unsafe (``coordinator.testing.asserts``)."""

from __future__ import annotations

import asyncio
import dataclasses
from pathlib import Path

import numpy as np
import pytest

from coordinator.api import RunResult, start_run
from coordinator.record.reader import LoadedRun
from coordinator.testing.asserts import (
    assert_command_applied,
    assert_completed,
    assert_formation_kept,
    assert_rejoined,
    assert_reproduces,
    assert_safe,
)
from tests.support import make_scenario


@pytest.fixture(scope="module")
def result(tmp_path_factory: pytest.TempPathFactory) -> RunResult:
    scenario = make_scenario(3, 2, **{"duration_s": 0.5})

    async def go() -> RunResult:
        async with start_run(scenario, out=tmp_path_factory.mktemp("asserts") / "run",
                             in_memory=True, central_steps=0) as run:
            return await run.finished(timeout_s=60)

    return asyncio.run(go())


def test_a_safe_run_passes(result: RunResult) -> None:
    assert_completed(result)
    assert_safe(result)
    assert_safe(result.record)
    assert_formation_kept(result, tolerance_m=0.05)
    assert result.reference is not None
    assert_reproduces(result, result.reference)


def _moved(record: LoadedRun, step: int, robot: int, p_m: np.ndarray) -> LoadedRun:
    p = record.p.copy()
    p[step, robot] = p_m
    v = record.v.copy()
    v[step] = 0.0
    return dataclasses.replace(record, p=p, v=v)


def test_a_pair_too_close_is_named_with_its_distance_and_step(result: RunResult) -> None:
    record = result.record
    close = record.p[6, 2] + np.array([0.48, 0.0])
    with pytest.raises(AssertionError) as caught:
        assert_safe(_moved(record, 6, 1, close))
    assert str(caught.value).startswith("pair (1, 2) came within 0.48 m of d_min 0.50 m at "
                                        "step 6 (t 0.30 s)")


def test_a_formation_off_its_shape_is_named(result: RunResult) -> None:
    moved = _moved(result.record, 4, 0, result.record.p[4, 0] + np.array([0.3, 0.0]))
    with pytest.raises(AssertionError, match=r"^formation error 0\.\d+ m over the tolerance "
                       r"0\.10 m at step 4 \(t 0\.20 s\)"):
        assert_formation_kept(moved, tolerance_m=0.1)


def test_a_robot_that_never_returned_is_named_with_its_fault(result: RunResult) -> None:
    record = result.record
    with pytest.raises(AssertionError, match="robot 1 was never lost"):
        assert_rejoined(record, 1)
    status = record.status.copy()
    status[5:, 1] = "missing"
    events = [*record.events, (0, "info", "partition: robot-1's link is down at step 5 for "
                               "1 s")]
    gone = dataclasses.replace(record, status=status, events=events)
    with pytest.raises(AssertionError) as caught:
        assert_rejoined(gone, 1)
    assert str(caught.value) == ("robot 1 never returned after its partition at step 5: no "
                                 "control of it after step 5")


def test_a_command_not_recorded_is_named(result: RunResult) -> None:
    with pytest.raises(AssertionError, match=r"^command formation was never recorded "
                       r"\(commands: none\)"):
        assert_command_applied(result, "formation")


def test_a_run_off_its_reference_says_where(result: RunResult) -> None:
    assert result.reference is not None
    moved = _moved(result.record, 3, 2, result.record.p[3, 2] + 1e-3)
    with pytest.raises(AssertionError, match=r"by up to 0\.001 m \(robot 2 at step 3\)"):
        assert_reproduces(moved, result.reference)


def test_an_unfinished_run_says_how_it_ended(result: RunResult, tmp_path: Path) -> None:
    record = dataclasses.replace(result.record, summary={"exit": "timeout"})
    with pytest.raises(AssertionError, match=r"did not complete: timeout \(last tick "
                       r"received: step 10 of 10\)"):
        assert_completed(record)
