"""One recorded run for the analysis tests: example 3's first ``STEPS`` steps, run once in the
in-memory reference and recorded through the real recorder into each test module's own
directory (a module writes its report or export next to it)."""

from __future__ import annotations

from pathlib import Path

import pytest

from coordinator.reference.inmemory import RunRecord, run_inmemory
from coordinator.reference.replay import record_inmemory
from protocol.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[4]
EX3 = ROOT / "scenarios" / "paper_ex3_circle_to_triangle.toml"
STEPS = 60


@pytest.fixture(scope="package")
def ex3_record() -> RunRecord:
    return run_inmemory(load_scenario(EX3), steps=STEPS)


@pytest.fixture(scope="module")
def run_dir(ex3_record: RunRecord, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return record_inmemory(ex3_record, tmp_path_factory.mktemp("recorded"),
                           scenario_path=str(EX3))
