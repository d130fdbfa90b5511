"""``RunRequest.compute_cost`` (``safeform run --compute-cost``): an in-memory run's option,
checked before anything starts."""

from __future__ import annotations

from pathlib import Path

import pytest

from coordinator.run.request import RunRequest, RunRequestError, prepare_run


def test_compute_cost_is_an_in_memory_option_checked_up_front(tmp_path: Path) -> None:
    out = tmp_path / "run"
    prepared = prepare_run(RunRequest(out=out, in_memory=True, compute_cost="2.5"))
    assert prepared.request.compute_cost == "2.5"
    with pytest.raises(RunRequestError, match="--compute-cost charges the robots' computing"):
        prepare_run(RunRequest(out=out, compute_cost="measured"))
    with pytest.raises(RunRequestError, match="--compute-cost: compute cost 'fast'"):
        prepare_run(RunRequest(out=out, in_memory=True, compute_cost="fast"))
    assert not out.exists()  # nothing written for a shipped scenario's name
