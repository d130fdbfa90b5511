"""``RunRequest.robots_per_process`` (``safeform run --robots-per-process``): checked before
anything starts, and passed to the launcher."""

from __future__ import annotations

from pathlib import Path

import pytest

from coordinator.run.request import RunRequest, RunRequestError, prepare_run


def test_robots_per_process_reaches_the_launch_options(tmp_path: Path) -> None:
    prepared = prepare_run(RunRequest(out=tmp_path / "run", robots_per_process=3))
    assert prepared.launch_options().robots_per_process == 3
    assert prepare_run(RunRequest(out=tmp_path / "run")).launch_options().robots_per_process == 1


@pytest.mark.parametrize("other", [{"hosts": True}, {"in_memory": True}, {"no_launch": True},
                                   {"restart_crashed": True}])
def test_hosting_several_robots_a_process_refuses_what_needs_one(
        tmp_path: Path, other: dict[str, bool]) -> None:
    with pytest.raises(RunRequestError, match="--robots-per-process hosts several robots"):
        prepare_run(RunRequest(out=tmp_path / "run", robots_per_process=2, **other))  # type: ignore[arg-type]


def test_robots_per_process_is_at_least_one(tmp_path: Path) -> None:
    with pytest.raises(RunRequestError, match="at least 1, not 0"):
        prepare_run(RunRequest(out=tmp_path / "run", robots_per_process=0))
