"""coordinator.analysis.export: long-format tables that round-trip the recorded arrays."""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import numpy as np
import pytest

from coordinator.analysis.export import ExportError, export_run, step_series
from coordinator.record.reader import LoadedRun, load_run


@pytest.fixture(scope="module")
def run(run_dir: Path) -> LoadedRun:
    return load_run(run_dir)


@pytest.fixture(scope="module")
def csv_paths(run_dir: Path) -> list[Path]:
    return export_run(run_dir, fmt="csv")


def _read(path: Path) -> dict[str, list[str]]:
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return {name: [r[name] for r in rows] for name in rows[0]}


def _floats(values: list[str]) -> np.ndarray:
    return np.array([float(v) for v in values])


def test_files_and_columns(csv_paths: list[Path], run_dir: Path) -> None:
    assert [p.relative_to(run_dir).as_posix() for p in csv_paths] == [
        "export/robots.csv", "export/steps.csv"]
    robots = _read(csv_paths[0])
    assert list(robots)[:7] == ["step", "t_s", "robot", "p_x_m", "p_y_m", "v_x_mps",
                                "v_y_mps"]
    assert {"u_x_mps2", "u_des_y_mps2", "u_committed_x_mps2", "rounds",
            "primal_residual_mps2", "status"} <= set(robots)
    assert "p_z_m" not in robots  # a 2D run has no z columns
    assert list(_read(csv_paths[1]))[:6] == ["step", "t_s", "min_pair_distance_m",
                                             "formation_error_m", "step_latency_ms",
                                             "optimality_gap"]


def test_robot_table_round_trips_the_recorded_arrays(csv_paths: list[Path],
                                                     run: LoadedRun) -> None:
    robots = _read(csv_paths[0])
    n_t, n = run.n_ticks, run.scenario.n_robots
    assert len(robots["step"]) == n_t * n

    def grid(column: str) -> np.ndarray:
        return _floats(robots[column]).reshape(n_t, n)

    np.testing.assert_array_equal(grid("step"), np.repeat(np.arange(n_t), n).reshape(n_t, n))
    np.testing.assert_array_equal(grid("robot"), np.tile(np.arange(n), (n_t, 1)))
    np.testing.assert_allclose(grid("t_s")[:, 0], run.t, rtol=0, atol=1e-12)
    for prefix, arr, unit in (("p", run.p, "m"), ("v", run.v, "mps"), ("u", run.u, "mps2"),
                              ("u_committed", run.u_committed, "mps2"),
                              ("u_des", run.u_des, "mps2")):
        for d, axis in enumerate("xy"):
            # NaN where the recorded array is NaN (the final tick's controls), else equal.
            np.testing.assert_allclose(grid(f"{prefix}_{axis}_{unit}"), arr[:, :, d],
                                       rtol=0, atol=1e-12, equal_nan=True)
    np.testing.assert_allclose(grid("rounds"), run.rounds, rtol=0, atol=1e-12,
                               equal_nan=True)
    np.testing.assert_allclose(grid("primal_residual_mps2"), run.primal_residual, rtol=0,
                               atol=1e-12, equal_nan=True)
    assert np.array(robots["status"]).reshape(n_t, n).tolist() == run.status.tolist()
    assert np.all(np.isnan(grid("u_x_mps2")[-1])) and np.all(np.isfinite(grid("u_x_mps2")[0]))


def test_step_table_is_the_series_the_summary_summarises(csv_paths: list[Path],
                                                         run: LoadedRun) -> None:
    steps = _read(csv_paths[1])
    assert len(steps["step"]) == run.n_ticks
    assert run.summary is not None
    gap = _floats(steps["optimality_gap"])
    assert np.isnan(gap[-1])  # the final tick has no step
    # The same sample as the summary: gaps exactly on the steps it compared (60 steps, more
    # than the default 50), NaN on the others.
    comparison = run.summary["central_comparison"]
    assert comparison["compared_steps"] == 50 < comparison["comparable_steps"] == run.n_steps
    assert np.flatnonzero(np.isfinite(gap)).tolist() == comparison["steps"]
    compared = gap[np.isfinite(gap)]
    # One computation: the summary's statistics are those of the exported per-step values.
    assert float(np.median(compared)) == pytest.approx(
        run.summary["optimality_gap"]["median"], rel=1e-12)
    assert float(np.max(compared)) == pytest.approx(run.summary["optimality_gap"]["max"],
                                                    rel=1e-12)
    half = _floats(steps["half_split_gap"])
    assert float(np.nanmax(half)) == pytest.approx(run.summary["half_split_gap"]["max"],
                                                   rel=1e-12)
    dist = _floats(steps["min_pair_distance_m"])
    assert float(dist.min()) == pytest.approx(run.summary["min_pair_distance_m"], rel=1e-12)
    assert float(np.nanmax(_floats(steps["formation_error_m"]))) == pytest.approx(
        run.summary["max_formation_error_m"], rel=1e-12)
    assert np.all(np.isnan(_floats(steps["step_latency_ms"])))  # in-memory: not measured
    np.testing.assert_array_equal(_floats(steps["max_rounds"])[:-1],
                                  np.max(run.rounds[:-1], axis=1))
    series = step_series(run, compute_gaps=False)
    np.testing.assert_allclose(dist, series.min_pair_distance_m, rtol=0, atol=1e-12)
    assert np.all(np.isnan(series.optimality_gap))


def test_out_dir_and_skipped_gaps(run_dir: Path, tmp_path: Path) -> None:
    paths = export_run(run_dir, fmt="csv", out_dir=tmp_path / "tables", compute_gaps=False)
    assert [p.parent for p in paths] == [tmp_path / "tables"] * 2
    assert all(v == "nan" for v in _read(paths[1])["optimality_gap"])


def test_parquet_without_pyarrow_says_how_to_get_it(run_dir: Path, tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    # A None entry in sys.modules makes the import fail, as if pyarrow were not installed.
    monkeypatch.setitem(sys.modules, "pyarrow", None)
    monkeypatch.setitem(sys.modules, "pyarrow.parquet", None)
    with pytest.raises(ExportError, match="pip install pyarrow"):
        export_run(run_dir, fmt="parquet", out_dir=tmp_path / "pq")
    assert not (tmp_path / "pq").exists()  # failed before doing any work


def test_unknown_format_is_rejected(run_dir: Path) -> None:
    with pytest.raises(ValueError, match="csv"):
        export_run(run_dir, fmt="xlsx")  # type: ignore[arg-type]


def test_parquet_round_trip(run_dir: Path, run: LoadedRun, tmp_path: Path) -> None:
    import pyarrow.parquet as pq  # type: ignore[import-not-found, unused-ignore]

    robots_path, steps_path = export_run(run_dir, fmt="parquet", out_dir=tmp_path,
                                         compute_gaps=False)
    robots = pq.read_table(robots_path).to_pydict()
    n_t, n = run.n_ticks, run.scenario.n_robots
    np.testing.assert_allclose(np.array(robots["p_x_m"]).reshape(n_t, n), run.p[:, :, 0],
                               rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.array(robots["u_des_y_mps2"], dtype=float).reshape(n_t, n),
                               run.u_des[:, :, 1], rtol=0, atol=1e-12, equal_nan=True)
    assert robots["status"][:n] == run.status[0].tolist()
    assert pq.read_table(steps_path).num_rows == n_t
