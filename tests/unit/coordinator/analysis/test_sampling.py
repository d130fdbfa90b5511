"""coordinator.analysis.sampling: which steps the central comparison re-solves, and the
summary, report and export that follow it."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from coordinator.analysis.export import step_series
from coordinator.analysis.report import write_report
from coordinator.analysis.sampling import (
    ALL_STEPS,
    DEFAULT_CENTRAL_STEPS,
    central_sample_steps,
    compared_count,
    parse_central_steps,
    requested_in,
)
from coordinator.record.reader import load_run
from coordinator.reference.inmemory import RunRecord
from coordinator.reference.replay import summary_from_record


def test_at_most_limit_steps_evenly_spaced_with_both_ends() -> None:
    comparable = np.ones(800, dtype=bool)
    steps = central_sample_steps(comparable, 50)
    assert steps.size == 50 and steps[0] == 0 and steps[-1] == 799
    assert np.all(np.diff(steps) > 0)  # distinct and ascending
    gaps = np.diff(steps)
    assert gaps.min() >= 16 and gaps.max() <= 17  # 799 / 49 = 16.3: as even as integers go
    # Deterministic: the same inputs pick the same steps, so a report later finds them.
    np.testing.assert_array_equal(steps, central_sample_steps(comparable.copy(), 50))


def test_all_gives_every_comparable_step_and_a_short_run_is_not_sampled() -> None:
    comparable = np.ones(120, dtype=bool)
    comparable[[3, 50, 119]] = False  # unknown state or control: nothing to compare
    expected = np.flatnonzero(comparable)
    np.testing.assert_array_equal(central_sample_steps(comparable, ALL_STEPS), expected)
    np.testing.assert_array_equal(central_sample_steps(comparable, 500), expected)
    np.testing.assert_array_equal(central_sample_steps(comparable, expected.size), expected)


def test_sample_picks_only_comparable_steps() -> None:
    comparable = np.zeros(300, dtype=bool)
    comparable[100:200] = True  # e.g. the record lost the first and the last ticks
    steps = central_sample_steps(comparable, 10)
    assert steps.size == 10 and steps[0] == 100 and steps[-1] == 199
    assert np.all(comparable[steps])


def test_zero_and_one_and_nothing_comparable() -> None:
    comparable = np.ones(40, dtype=bool)
    assert central_sample_steps(comparable, 0).size == 0
    assert central_sample_steps(comparable, 1).tolist() == [0]
    assert central_sample_steps(np.zeros(40, dtype=bool), ALL_STEPS).size == 0
    assert central_sample_steps(np.zeros(0, dtype=bool), 50).size == 0


def test_parse_central_steps() -> None:
    assert parse_central_steps("all") == ALL_STEPS == parse_central_steps(" ALL ")
    assert parse_central_steps("50") == 50 and parse_central_steps(0) == 0
    for bad in ("-1", "some", "2.5", -3):
        with pytest.raises(ValueError, match="'all' or a count"):
            parse_central_steps(bad)


def test_requested_in_a_summary() -> None:
    assert requested_in(None) == DEFAULT_CENTRAL_STEPS
    assert requested_in({"central_comparison": {"requested": "all"}}) == ALL_STEPS
    assert requested_in({"central_comparison": {"requested": 7}}) == 7
    # A summary from before sampling compared every step it had a gap for.
    assert requested_in({"gap_steps": 400}) == ALL_STEPS
    assert requested_in({"gap_steps": 0}) == DEFAULT_CENTRAL_STEPS
    assert compared_count({"central_comparison": {"compared_steps": 12}}) == 12
    assert compared_count({"gap_steps": 400}) == 400 and compared_count(None) == 0


def test_summary_says_how_many_steps_it_compared(ex3_record: RunRecord) -> None:
    n_steps = len(ex3_record.u)
    sampled = summary_from_record(ex3_record, central_steps=10)
    comparison = sampled["central_comparison"]
    assert isinstance(comparison, dict)
    assert comparison["requested"] == 10 and comparison["compared_steps"] == 10
    assert comparison["comparable_steps"] == n_steps
    assert comparison["selection"] == f"10 evenly spaced of {n_steps}"
    assert comparison["steps"] == central_sample_steps(np.ones(n_steps, dtype=bool),
                                                       10).tolist()
    assert sampled["gap_steps"] == 10

    every = summary_from_record(ex3_record, central_steps=ALL_STEPS)
    comparison = every["central_comparison"]
    assert isinstance(comparison, dict)
    assert comparison["selection"] == "all" and comparison["compared_steps"] == n_steps
    assert "steps" not in comparison and every["gap_steps"] == n_steps
    # The sample's gaps are some of all the steps' gaps: its max cannot exceed theirs.
    sampled_gap, all_gap = sampled["optimality_gap"], every["optimality_gap"]
    assert isinstance(sampled_gap, dict) and isinstance(all_gap, dict)
    assert sampled_gap["max"] <= all_gap["max"]
    # Everything else is the same run's: the sample only changes the comparison.
    for key in ("active_collision_steps", "min_pair_distance_m", "collisions"):
        assert sampled[key] == every[key]

    skipped = summary_from_record(ex3_record, compute_gaps=False)
    comparison = skipped["central_comparison"]
    assert isinstance(comparison, dict)
    assert comparison["compared_steps"] == 0 and comparison["selection"] == "none"
    assert skipped["optimality_gap"] == {"median": None, "p99": None, "max": None}


def test_report_over_all_steps_updates_the_summary_and_never_shrinks_it(
        run_dir: Path, tmp_path: Path) -> None:
    # The recorded run has 60 steps: its summary compared the default 50.
    for name in ("run.mcap", "summary.json"):
        shutil.copy(run_dir / name, tmp_path / name)
    before = json.loads((tmp_path / "summary.json").read_text())
    assert before["central_comparison"]["compared_steps"] == DEFAULT_CENTRAL_STEPS
    # By default the export holds exactly the summary's sample.
    series = step_series(load_run(tmp_path))
    assert np.flatnonzero(np.isfinite(series.optimality_gap)).tolist() == \
        before["central_comparison"]["steps"]

    report = write_report(tmp_path, dpi=40, central_steps=ALL_STEPS)
    after = json.loads((tmp_path / "summary.json").read_text())
    assert after["central_comparison"]["compared_steps"] == 60 == after["gap_steps"]
    assert after["central_comparison"]["requested"] == ALL_STEPS
    assert after["optimality_gap"]["max"] >= before["optimality_gap"]["max"]
    assert "| steps compared with the central QP | all 60 |" in report.report_md.read_text()
    # Everything else in the summary is what the run wrote.
    for key in ("collisions", "min_pair_distance_m", "exit", "wall_time_s"):
        assert after[key] == before[key]

    write_report(tmp_path, dpi=40, central_steps=5)  # fewer steps: the summary keeps all 60
    assert json.loads((tmp_path / "summary.json").read_text()) == after
    # Now the summary asks for every step, and so does an export of it.
    series = step_series(load_run(tmp_path))
    assert int(np.sum(np.isfinite(series.optimality_gap))) == 60
