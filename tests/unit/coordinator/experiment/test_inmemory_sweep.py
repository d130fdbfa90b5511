"""``safeform experiment --in-memory`` and ``--jobs``: the options and their errors, the same
table from the same command, the same table whatever the number of jobs, and rows that say how
they were run. The grid is tiny (example 3 with its morph moved to 0.5 s, cut at 1 s: 20 steps
in which collision rows bind, one latency, one drop rate, two seeds)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from coordinator.cli import app
from coordinator.experiment.grid import ExperimentOptions
from coordinator.experiment.sweep import earlier_rows, run_experiment
from coordinator.experiment.table import (
    CSV_NAME,
    MEASURED_FIELDS,
    ExperimentFileError,
    aggregate,
    markdown_table,
    merge_rows,
    read_csv,
    write_csv,
)
from protocol.scenario import load_scenario
from protocol.scenario_toml import with_duration
from tests.integration.harness import ex3_morph_early

runner = CliRunner()
SCENARIOS = Path(__file__).resolve().parents[4] / "scenarios"
LATENCIES_MS = ("20",)
DROPS = (0.3,)
SEEDS = 2


@pytest.fixture(scope="module")
def short_ex3(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return ex3_morph_early(0.5, 1.0, tmp_path_factory.mktemp("scenario") / "ex3_short.toml")


def _options(scenario: Path, out: Path, jobs: int = 1) -> ExperimentOptions:
    return ExperimentOptions(scenario_path=scenario, out_dir=out, latencies_ms=LATENCIES_MS,
                             drops=DROPS, seeds=SEEDS, report=False, in_memory=True,
                             jobs=jobs)


def _results(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The rows without what measures the machine (wall time, load) or names the directory."""
    return [{k: v for k, v in row.items() if k not in MEASURED_FIELDS} for row in rows]


@pytest.fixture(scope="module")
def sweeps(short_ex3: Path, tmp_path_factory: pytest.TempPathFactory
           ) -> dict[str, list[dict[str, Any]]]:
    """The same in-memory grid three times: twice with one job, once with two."""
    scenario = load_scenario(short_ex3)
    out = {}
    for name, jobs in (("first", 1), ("again", 1), ("two_jobs", 2)):
        result = run_experiment(_options(short_ex3, tmp_path_factory.mktemp(name), jobs),
                                scenario, say=lambda _text: None)
        assert not result.interrupted
        out[name] = read_csv(result.outputs["csv"])
    return out


def test_the_same_in_memory_grid_gives_the_same_table(
        sweeps: dict[str, list[dict[str, Any]]]) -> None:
    first, again = sweeps["first"], sweeps["again"]
    assert len(first) == len(DROPS) * SEEDS
    assert _results(first) == _results(again)
    assert markdown_table(aggregate(first)) == markdown_table(aggregate(again))
    # Not trivially equal: the runs dropped messages, each seed its own way.
    assert all(r["messages_dropped_injected"] > 0 for r in first)
    assert [r["seed"] for r in first] == [0, 1]
    assert first[0]["messages_dropped_injected"] != first[1]["messages_dropped_injected"]
    # Like for like too: every in-memory run's gap to the rows its robots held.
    assert all(isinstance(r["held_gap_median"], float) for r in first)


def test_two_jobs_give_the_table_of_one(sweeps: dict[str, list[dict[str, Any]]]) -> None:
    # Worker processes finish in any order; the table is in the sweep's order, with the
    # same numbers.
    assert _results(sweeps["two_jobs"]) == _results(sweeps["first"])
    assert markdown_table(aggregate(sweeps["two_jobs"])) == markdown_table(
        aggregate(sweeps["first"]))


def test_in_memory_rows_are_summarised_as_real_runs(
        sweeps: dict[str, list[dict[str, Any]]]) -> None:
    for row in sweeps["first"]:
        assert row["runner"] == "inmemory" and row["mode"] == "realtime"
        assert row["exit"] == "completed" and row["collisions"] == 0
        assert row["share_violation_max_mps2"] == 0.0
        assert row["optimality_gap_median"] is not None  # every step compared, as a real sweep
        assert row["age_bound_max_s"] is None and row["load_avg_1m"] is None  # not measured
        summary = json.loads((Path(row["run_dir"]) / "summary.json").read_text())
        robot_steps = summary["steps"] * summary["n_robots"]
        # The summary's fraction: the braking statuses plus the sim's braked controls.
        assert summary["fallback_fraction"] * robot_steps == pytest.approx(
            summary["braked_robot_steps"] + row["braked"])
        assert row["fallback_fraction"] == summary["fallback_fraction"]


def test_the_cli_runs_a_grid_in_memory_and_the_table_has_the_fallback_column(
        short_ex3: Path, tmp_path: Path) -> None:
    out = tmp_path / "exp"
    result = runner.invoke(app, ["experiment", str(short_ex3), "--latency-ms", "20",
                                 "--drop", "0.3", "--seeds", "1", "--in-memory", "--jobs", "1",
                                 "--no-report", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "in memory" in result.output
    md = (out / "experiment.md").read_text()
    assert "--in-memory`" in md and "realtime mode, in memory" in md
    header = next(line for line in md.splitlines() if line.startswith("| latency"))
    column = ("braked or fallback robot-steps (status brake/fallback/infeasible, or braked "
              "by the sim)")
    assert column in header and "optimality gap (median)" in header
    assert "worst miss of a collision row 0.00e+00 m/s^2" in md


def test_a_charged_grid_says_its_charge_and_its_controls_go_stale(
        short_ex3: Path, tmp_path: Path, sweeps: dict[str, list[dict[str, Any]]]) -> None:
    """20 ms a round on one core shared by five robots, at dt 50 ms: a step's rounds no
    longer fit in it, so robots skip ticks and the sim braked controls grown older than
    their age bound, which the free grid's robots sent in time."""
    out = tmp_path / "exp"
    result = runner.invoke(app, ["experiment", str(short_ex3), "--latency-ms", "20",
                                 "--drop", "0.3", "--seeds", "1", "--in-memory",
                                 "--compute-cost", "20@1", "--no-report", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "--in-memory --compute-cost 20@1`" in (out / "experiment.md").read_text()
    [charged] = read_csv(out / CSV_NAME)
    free = next(r for r in sweeps["first"] if r["seed"] == 0)
    assert charged["stale"] > free["stale"] and charged["braked"] > free["braked"]
    assert charged["collisions"] == 0


def test_several_scenarios_get_a_table_each(short_ex3: Path, tmp_path: Path) -> None:
    rigid = with_duration(SCENARIOS / "paper_ex1_rigid.toml", 0.5, tmp_path / "ex1.toml")
    out = tmp_path / "exp"
    result = runner.invoke(app, ["experiment", str(short_ex3), str(rigid), "--latency-ms",
                                 "20", "--drop", "0.3", "--seeds", "1", "--in-memory",
                                 "--no-report", "--out", str(out)])
    assert result.exit_code == 0, result.output
    for path in (short_ex3, rigid):
        name = load_scenario(path).name
        rows = read_csv(out / name / CSV_NAME)
        assert [(r["scenario"], r["runner"]) for r in rows] == [(name, "inmemory")]
    twice = runner.invoke(app, ["experiment", str(rigid), str(rigid), "--in-memory",
                                "--out", str(tmp_path / "twice")])
    assert twice.exit_code == 2 and "scenarios of the same name" in twice.output


@pytest.mark.parametrize(("args", "message"), [
    (["--jobs", "0"], "--jobs must be at least 1, not 0"),
    (["--jobs", "-3", "--in-memory"], "--jobs must be at least 1, not -3"),
    (["--jobs", "2"], "--jobs > 1 needs --in-memory: real-process runs are timed by the wall"),
    (["--in-memory", "--timeout-s", "5"], "--in-memory runs no processes"),
    (["--compute-cost", "8@2"], "--compute-cost charges the robots' computing in memory"),
    (["--in-memory", "--compute-cost", "8@0"], "compute cost '8@0'"),
])
def test_bad_options_are_one_line_and_exit_2(short_ex3: Path, tmp_path: Path,
                                             args: list[str], message: str) -> None:
    result = runner.invoke(app, ["experiment", str(short_ex3), "--out", str(tmp_path / "x"),
                                 *args])
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], lines
    assert not (tmp_path / "x").exists()  # refused before anything ran


def test_in_memory_and_real_process_sweeps_stay_apart(
        short_ex3: Path, tmp_path: Path, sweeps: dict[str, list[dict[str, Any]]]) -> None:
    in_memory = sweeps["first"]
    real = [dict(r, runner="processes") for r in in_memory]
    with pytest.raises(ExperimentFileError, match="runners"):
        merge_rows(real, in_memory)
    write_csv(tmp_path / CSV_NAME, real)
    with pytest.raises(ExperimentFileError, match=r"\(realtime, real processes\), not .*"
                                                  r"\(realtime, in memory\)"):
        earlier_rows(_options(short_ex3, tmp_path), in_memory[0]["scenario"])


def test_a_table_from_before_the_runner_column_reads_as_real_processes() -> None:
    old = SCENARIOS.parent / "docs" / "experiments" / "paper_ex1_rigid"
    rows = read_csv(old / CSV_NAME)
    assert rows and all(r["runner"] == "processes" and r["fallback_fraction"] is None
                        for r in rows)
