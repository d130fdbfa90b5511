"""``coordinator.api`` without processes: what ``safeform run`` refuses is refused with the
same line and nothing started or written, and an in-memory run is followed step by step
and ends with its summary and record (the runs of processes: tests/integration/test_api.py)."""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from coordinator.api import (
    RunActionError,
    RunRequestError,
    Step,
    load,
    shortened,
    start_run,
)
from coordinator.cli import app
from tests.support import make_scenario

runner = CliRunner()


def _cli_error(args: list[str]) -> str:
    result = runner.invoke(app, ["run", *args])
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.output
    return lines[0].removeprefix("error: ")


@pytest.mark.parametrize(("args", "options"), [
    (["no_such_scenario"], {"scenario": "no_such_scenario"}),
    (["paper_ex2_scale_rotate", "--latency-ms", "fast"],
     {"scenario": "paper_ex2_scale_rotate", "latency_ms": "fast"}),
    (["paper_ex2_scale_rotate", "--in-memory", "--hosts"],
     {"scenario": "paper_ex2_scale_rotate", "in_memory": True, "hosts": True}),
    (["paper_ex2_scale_rotate", "--partition", "1@2:1"],
     {"scenario": "paper_ex2_scale_rotate", "partition": ["1@2:1"]}),
    (["paper_ex2_scale_rotate", "--run-id", "a/b"],
     {"scenario": "paper_ex2_scale_rotate", "run_id": "a/b"}),
    (["paper_ex2_scale_rotate", "--in-memory", "--restart-crashed"],
     {"scenario": "paper_ex2_scale_rotate", "in_memory": True, "restart_crashed": True}),
])
def test_what_the_cli_refuses_raises_its_line_before_anything_starts(
        args: list[str], options: dict[str, object], tmp_path: Path) -> None:
    out = tmp_path / "out"
    line = _cli_error([*args, "--out", str(out)])
    with pytest.raises(RunRequestError) as caught:
        start_run(out=out, **options)
    assert str(caught.value) == line
    assert not out.exists()


def test_an_unknown_option_names_itself() -> None:
    with pytest.raises(RunRequestError, match="no such option: dropp"):
        start_run("paper_ex2_scale_rotate", dropp=0.2)
    with pytest.raises(RunRequestError, match="no shipped scenario"):
        load("no_such_scenario")


def test_an_in_memory_run_of_a_model_is_followed_and_recorded(tmp_path: Path) -> None:
    scenario = make_scenario(3, 2, **{"duration_s": 0.5})

    async def go() -> tuple[list[Step], object]:
        async with start_run(scenario, out=tmp_path / "mem", in_memory=True, drop=0.3,
                             central_steps=0) as run:
            steps = [s async for s in run.steps()]
            with pytest.raises(RunActionError, match="in-memory"):
                await run.goal(1.0, 1.0)
            with pytest.raises(RunActionError, match=r"only a --hosts run \(hosts=True\) has "
                               "links to cut; this run is in memory"):
                await run.partition(0, 1.0)
            return steps, await run.finished(timeout_s=60)

    steps, result = asyncio.run(go())
    assert [s.step for s in steps] == list(range(scenario.steps + 1))
    assert steps[-1].final and set(steps[1].controls) == {0, 1, 2}
    assert result.completed and result.exit_code == 0  # type: ignore[attr-defined]
    record = result.record  # type: ignore[attr-defined]
    np.testing.assert_array_equal(record.p[-1], steps[-1].p_m)
    assert (tmp_path / "mem" / "scenario.toml").is_file()  # what the record names


def test_shortened_cuts_a_shipped_scenario() -> None:
    assert shortened("paper_ex2_scale_rotate", 1.0).steps == 20
