"""``coordinator.experiment.sweep``'s pure parts: the grid, one run's row, aggregation, tables."""

from __future__ import annotations

from pathlib import Path

import pytest

from coordinator.experiment.grid import (
    ExperimentOptions,
    cell_name,
    parse_drop_list,
    parse_latency_list,
)
from coordinator.experiment.sweep import earlier_rows
from coordinator.experiment.table import (
    CSV_NAME,
    ExperimentFileError,
    aggregate,
    markdown_report,
    markdown_table,
    merge_rows,
    merge_tables,
    read_csv,
    run_row,
    write_csv,
    write_outputs,
)

SCENARIOS = Path(__file__).resolve().parents[4] / "scenarios"


def test_grid_lists_parse_and_reject_bad_values() -> None:
    assert parse_latency_list("0, 5,20,lognormal:10:0.5") == ["0", "5", "20", "lognormal:10:0.5"]
    assert parse_drop_list("0,0.1, 0.5") == [0.0, 0.1, 0.5]
    for bad in ("", "x", "5-"):
        with pytest.raises(ValueError):
            parse_latency_list(bad)
    for bad in ("", "1.5", "-0.1", "a"):
        with pytest.raises(ValueError):
            parse_drop_list(bad)
    assert cell_name("20", 0.3) == "lat20_drop0.3" and cell_name("5-20", 0.0) == "lat5-20_drop0"


def _summary(min_d: float, collisions: int, rounds: float) -> dict[str, object]:
    return {"scenario": "s", "mode": "realtime", "exit": "completed", "wall_time_s": 30.0,
            "steps": 100, "min_pair_distance_m": min_d, "collisions": collisions,
            "active_collision_steps": 3, "final_goal_error_m": 0.1,
            "final_formation_error_m": 0.02, "max_formation_error_m": 0.3,
            "admm_rounds": {"median": rounds, "p99": 9.0, "max": 12.0},
            "optimality_gap": {"median": 0.01, "p99": 0.2, "max": 0.3},
            "fallback_steps": 4, "infeasible_steps": 0,
            "step_latency_ms": {"median": 30.0, "p99": 80.0, "max": 90.0},
            "messages": {"sent": 10, "received": 9, "dropped_injected": 1, "rejected": 0}}


def _rows() -> list[dict[str, object]]:
    rows = []
    for lat, drop, seed, d, c in (("0", 0.0, 0, 1.2, 0), ("0", 0.0, 1, 1.0, 0),
                                  ("50", 0.5, 0, 0.6, 2), ("50", 0.5, 1, 0.7, 1)):
        rows.append(run_row(_summary(d, c, 3.0 + seed), latency_ms=lat, drop=drop, seed=seed,
                            brake_steps=seed, age_bound_max_s=0.1,
                            sim_stats={"held": 4, "late": 1, "stale": seed, "braked": 0},
                            run_dir=f"/r/{lat}/{drop}/{seed}"))
    return rows


def test_cells_aggregate_their_seeds() -> None:
    cells = aggregate(_rows())
    assert [(c["latency_ms"], c["drop"]) for c in cells] == [("0", 0.0), ("50", 0.5)]
    worst = cells[1]
    assert worst["runs"] == 2 and worst["completed"] == 2
    assert worst["min_pair_distance_m"] == pytest.approx(0.6)  # the smallest over the seeds
    assert worst["collisions"] == 3  # the total
    assert worst["admm_rounds_median"] == pytest.approx(3.5)  # the mean of the medians
    assert worst["brake_steps"] == pytest.approx(0.5) and worst["stale"] == pytest.approx(0.5)
    assert worst["step_latency_p99_ms"] == pytest.approx(80.0)
    table = markdown_table(cells)
    lines = table.strip().splitlines()
    assert len(lines) == 4 and lines[2].startswith("| 0 | 0 | 2/2 | 1.000 | 0 |")


def test_outputs_are_written(tmp_path: Path) -> None:
    options = ExperimentOptions(scenario_path=Path("s.toml"), out_dir=tmp_path,
                                latencies_ms=("0", "50"), drops=(0.0, 0.5), seeds=2)
    out = write_outputs(options, "s", _rows(), 60.0)
    assert out["csv"].read_text().count("\n") == 5
    md = out["md"].read_text()
    assert "Collisions in total: 3 (cells: 50 ms / 0.5)" in md
    assert out["figure"].stat().st_size > 10_000
    report = markdown_report("s", options, aggregate(_rows()[:2]), 60.0)
    assert "every cell is collision-free" in report


def test_a_written_table_reads_back_typed(tmp_path: Path) -> None:
    rows = _rows()
    write_csv(tmp_path / CSV_NAME, rows)
    back = read_csv(tmp_path / CSV_NAME)
    assert back == rows  # every value, with its type (None for what was not measured)
    assert isinstance(back[0]["seed"], int) and back[0]["completed"] is True
    assert back[0]["latency_ms"] == "0" and back[0]["load_avg_1m"] is None


def test_a_bad_table_names_the_line_and_field(tmp_path: Path) -> None:
    write_csv(tmp_path / CSV_NAME, _rows())
    text = (tmp_path / CSV_NAME).read_text().splitlines()
    text[2] = text[2].replace(",1.0,", ",one,", 1)  # min distance of the second run
    (tmp_path / CSV_NAME).write_text("\n".join(text) + "\n")
    with pytest.raises(ExperimentFileError, match=r"experiment.csv:3: field 'min_pair_dist"):
        read_csv(tmp_path / CSV_NAME)
    (tmp_path / "other.csv").write_text("a,b\n1,2\n")
    with pytest.raises(ExperimentFileError, match="not an experiment table"):
        read_csv(tmp_path / "other.csv")
    with pytest.raises(ExperimentFileError, match=r"missing\.csv"):
        read_csv(tmp_path / "missing.csv")


def test_sweeps_merge_by_run_and_refuse_other_scenarios() -> None:
    first, rerun = _rows()[:2], dict(_rows()[1], min_pair_distance_m=0.9)
    merged = merge_rows(first, [rerun, _rows()[2]])
    assert len(merged) == 3  # seed 1 of the first cell is in both: the later one counts
    assert merged[1]["min_pair_distance_m"] == 0.9
    with pytest.raises(ExperimentFileError, match="different scenarios"):
        merge_rows(first, [dict(_rows()[2], scenario="other")])


def test_extending_a_sweep_keeps_the_runs_it_does_not_repeat(tmp_path: Path) -> None:
    write_csv(tmp_path / CSV_NAME, _rows())  # seeds 0 and 1 of two cells
    more = ExperimentOptions(scenario_path=Path("s.toml"), out_dir=tmp_path,
                             latencies_ms=("0",), drops=(0.0,), seeds=2, first_seed=1)
    kept = earlier_rows(more, "s")
    # seed 1 of cell (0, 0) is re-run; the rest stays in the table
    assert sorted((r["latency_ms"], r["seed"]) for r in kept) == [("0", 0), ("50", 0), ("50", 1)]
    with pytest.raises(ExperimentFileError, match="choose another --out"):
        earlier_rows(more, "another_scenario")
    assert earlier_rows(ExperimentOptions(scenario_path=Path("s.toml"),
                                          out_dir=tmp_path / "new", latencies_ms=("0",),
                                          drops=(0.0,)), "s") == []


def test_merged_table_covers_every_seed(tmp_path: Path) -> None:
    rows = _rows()
    write_csv(tmp_path / "a.csv", [r for r in rows if r["seed"] == 0])
    (tmp_path / "b").mkdir()
    write_csv(tmp_path / "b" / CSV_NAME, [r for r in rows if r["seed"] == 1])
    out = merge_tables([tmp_path / "a.csv", tmp_path / "b"], tmp_path / "merged")
    md = out["md"].read_text()
    assert "2 cells, seeds 0, 1 (4 runs)" in md
    assert "| 50 | 0.5 | 2/2 | 0.600 | 3 |" in md
    assert "Collisions in total: 3 (cells: 50 ms / 0.5)" in md
    assert len(read_csv(out["csv"])) == 4 and out["figure"].stat().st_size > 10_000
    with pytest.raises(ExperimentFileError, match="at least one"):
        merge_tables([], tmp_path / "none")
