"""The ``safeform`` commands a user types, without Zenoh: report, export, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from coordinator.cli import app
from coordinator.record.reader import load_run
from coordinator.reference.inmemory import run_inmemory
from coordinator.reference.replay import record_inmemory
from protocol.scenario import load_scenario
from protocol.scenario_catalog import DEFAULT_SCENARIO_NAME, shipped_descriptions, shipped_names
from protocol.scenario_toml import with_duration

SCENARIOS = Path(__file__).resolve().parents[3] / "scenarios"
runner = CliRunner()


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = SCENARIOS / "paper_ex3_circle_to_triangle.toml"
    record = run_inmemory(load_scenario(path), steps=40)
    return record_inmemory(record, tmp_path_factory.mktemp("cli") / "ex3", scenario_path=str(path))


def test_report_writes_figures_and_markdown(run_dir: Path) -> None:
    result = runner.invoke(app, ["report", str(run_dir)])
    assert result.exit_code == 0, result.output
    md = (run_dir / "report.md").read_text()
    for name in ("trajectories", "min_distance", "admm", "optimality_gap"):
        assert f"{name}.png" in md
        assert (run_dir / f"{name}.png").stat().st_size > 1000


def test_export_csv_writes_both_tables(run_dir: Path) -> None:
    result = runner.invoke(app, ["export", str(run_dir), "--csv"])
    assert result.exit_code == 0, result.output
    assert {Path(line).name for line in result.output.split()} == {"robots.csv", "steps.csv"}


def test_missing_run_dir_is_a_usage_error(tmp_path: Path) -> None:
    for cmd in ("report", "export"):
        result = runner.invoke(app, [cmd, str(tmp_path / "nope")])
        assert result.exit_code == 2
        assert "no run.mcap" in result.output


def test_bad_scenario_names_the_field_and_exits_2(tmp_path: Path) -> None:
    text = (SCENARIOS / "paper_ex1_rigid.toml").read_text().replace(
        "d_min_m = 0.5", "d_min_m = -0.5")
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    result = runner.invoke(app, ["run", str(bad), "--out", str(tmp_path / "out")])
    assert result.exit_code == 2
    assert "safety.d_min_m" in result.output
    assert not (tmp_path / "out").exists()  # nothing launched, nothing written


def test_run_in_memory_reproduces_a_faulty_real_time_run_without_processes(
        tmp_path: Path) -> None:
    """`safeform run --in-memory` in real time with latency and loss: the same seed writes the
    same record twice, collision-free, and says how the committed shares did."""
    short = with_duration(SCENARIOS / "paper_ex3_circle_to_triangle.toml", 3.0,
                          tmp_path / "ex3.toml")
    outs = []
    for name in ("a", "b"):
        out = tmp_path / name
        result = runner.invoke(app, ["run", str(short), "--in-memory", "--mode", "realtime",
                                     "--latency-ms", "20", "--drop", "0.3", "--seed", "3",
                                     "--out", str(out), "--no-report"])
        assert result.exit_code == 0, result.output
        assert "worst row miss 0.00e+00" in result.output
        outs.append(json.loads((out / "summary.json").read_text()))
    assert outs[0]["collisions"] == 0
    assert outs[0]["min_pair_distance_m"] == outs[1]["min_pair_distance_m"]


def test_run_in_memory_refuses_process_options(tmp_path: Path) -> None:
    result = runner.invoke(app, ["run", "--in-memory", "--no-launch", "--out",
                                 str(tmp_path / "x")])
    assert result.exit_code == 2
    assert "--in-memory runs no processes" in result.output


def test_central_steps_is_all_or_a_count(run_dir: Path, tmp_path: Path) -> None:
    result = runner.invoke(app, ["run", str(SCENARIOS / "paper_ex1_rigid.toml"), "--out",
                                 str(tmp_path / "out"), "--central-steps", "some"])
    assert result.exit_code == 2 and "'all' or a count" in result.output
    assert not (tmp_path / "out").exists()  # refused before anything started
    result = runner.invoke(app, ["report", str(run_dir), "--central-steps", "all"])
    assert result.exit_code == 0, result.output
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["central_comparison"]["selection"] == "all"  # 40 steps: all of them


def test_run_refuses_a_scene_rate_that_is_not_positive(tmp_path: Path) -> None:
    for bad in ("0", "-5", "nan"):
        result = runner.invoke(app, ["run", "--scene-hz", bad, "--out", str(tmp_path / "x")])
        assert result.exit_code == 2, (bad, result.output)
        assert "--scene-hz must be a positive number" in result.output
    assert not (tmp_path / "x").exists()  # nothing launched, nothing written


def test_run_in_memory_refuses_record_admm(tmp_path: Path) -> None:
    result = runner.invoke(app, ["run", "--in-memory", "--record-admm", "--out",
                                 str(tmp_path / "x")])
    assert result.exit_code == 2
    assert "--record-admm" in result.output


def test_run_in_memory_draws_the_scene_at_scene_hz(tmp_path: Path) -> None:
    scenario = with_duration(SCENARIOS / "paper_ex1_rigid.toml", 1.0, tmp_path / "ex1.toml")
    out = tmp_path / "run"
    result = runner.invoke(app, ["run", str(scenario), "--in-memory", "--no-report",
                                 "--scene-hz", "5", "--out", str(out)])
    assert result.exit_code == 0, result.output
    run = load_run(out)
    assert run.params["scene_hz"] == 5.0 and run.params["scene_stride_steps"] == 4


@pytest.mark.parametrize("weak", ["${SAFEFORM_KEY:-}", "0123456789abcdef0123456789abcdef"])
def test_a_weak_run_key_is_refused_in_one_line_before_anything_starts(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, weak: str) -> None:
    from agent.__main__ import main as agent_main
    from sim.__main__ import main as sim_main

    monkeypatch.setenv("SAFEFORM_KEY", weak)
    result = runner.invoke(app, ["run", str(SCENARIOS / "paper_ex1_rigid.toml"), "--out",
                                 str(tmp_path / "out")])
    assert result.exit_code == 2
    (line,) = result.output.strip().splitlines()
    assert line.startswith("error: the run key from $SAFEFORM_KEY") and weak not in line
    assert not (tmp_path / "out").exists()  # nothing launched, nothing written
    key_file = tmp_path / "run.key"
    key_file.write_text(weak + "\n")
    key_file.chmod(0o600)
    monkeypatch.delenv("SAFEFORM_KEY")
    result = runner.invoke(app, ["run", str(SCENARIOS / "paper_ex1_rigid.toml"), "--key-file",
                                 str(key_file), "--out", str(tmp_path / "out")])
    assert result.exit_code == 2 and str(key_file) in result.output
    monkeypatch.setenv("SAFEFORM_KEY", weak)
    args = ["--scenario", "paper_ex1_rigid", "--run", "r", "--connect", "tcp/127.0.0.1:9"]
    assert agent_main(["--id", "0", *args]) == 2
    assert sim_main(args) == 2


def test_the_scenarios_command_lists_each_name_with_its_description() -> None:
    result = runner.invoke(app, ["scenarios"])
    assert result.exit_code == 0, result.output
    rows = [line.split(None, 1) for line in result.output.splitlines()]
    assert [name for name, _ in rows] == shipped_names()
    described = shipped_descriptions()
    assert all(text == described[name] and text for name, text in rows)
    assert described["paper_ex2_scale_rotate"] == load_scenario(
        SCENARIOS / "paper_ex2_scale_rotate.toml").description


def test_run_with_an_unknown_name_exits_2_before_anything_runs(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    result = runner.invoke(app, ["run", "no_such_scenario", "--out", "out"])
    assert result.exit_code == 2
    assert "no shipped scenario" in result.output and DEFAULT_SCENARIO_NAME in result.output
    assert not (tmp_path / "out").exists()
