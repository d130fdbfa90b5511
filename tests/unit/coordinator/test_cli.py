"""The ``safeform`` commands a user types, without Zenoh: report, export, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import zenoh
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


def test_cmd_opens_its_session_with_the_zenoh_config_files_settings(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``safeform cmd --zenoh-config`` merges the file over safeform's defaults, as every
    process of a run does; the command line's ``--router`` wins over the file's endpoints."""
    import coordinator.run.command as command
    from protocol.transport import client_config

    config = tmp_path / "zenoh.json5"
    config.write_text("{ // a JSON5 file, as the README's\n"
                      "  transport: { link: { tx: { lease: 2500 } } },\n"
                      "  connect: { endpoints: ['tcp/10.0.0.1:7447'] },\n}\n")
    opened: list[zenoh.Config] = []

    def recording(connect: str, user: dict[str, object] | None = None) -> zenoh.Config:
        opened.append(client_config(connect, user))  # Zenoh validates the merged settings
        raise command.CommandError("stopped before connecting")

    monkeypatch.setattr(command, "client_config", recording)
    result = runner.invoke(app, ["cmd", "--run", "r", "--router", "tcp/127.0.0.1:9",
                                 "--zenoh-config", str(config), "stop"])
    assert result.exit_code == 1 and "stopped before connecting" in result.output
    (session,) = opened
    assert json.loads(session.get_json("transport/link/tx/lease")) == 2500  # the file's
    assert json.loads(session.get_json("transport/link/tx/keep_alive")) == 4  # the default
    assert json.loads(session.get_json("connect/endpoints")) == ["tcp/127.0.0.1:9"]


@pytest.mark.parametrize(("text", "problem"), [(None, "cannot read Zenoh config"),
                                               ("{ lease: }", "JSON5 line 1")])
def test_cmd_with_a_bad_zenoh_config_names_the_file_and_exits_2(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, text: str | None,
        problem: str) -> None:
    """As ``safeform run``: one line naming the file, exit 2, before any session or lookup."""
    import coordinator.run.command as command
    import coordinator.run.registry as registry

    def never(*_: object, **__: object) -> None:
        raise AssertionError("reached past the option check")

    monkeypatch.setattr(command, "send_command", never)
    monkeypatch.setattr(registry, "lookup_run", never)
    config = tmp_path / "zenoh.json5"
    if text is not None:
        config.write_text(text)
    result = runner.invoke(app, ["cmd", "--run", "r", "--zenoh-config", str(config),
                                 "formation", "triangle"])
    assert result.exit_code == 2, result.output
    (line,) = result.output.strip().splitlines()
    assert line.startswith("error: ") and str(config) in line and problem in line


def test_cmd_across_namespaces_hands_the_zenoh_settings_to_its_child(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A ``--hosts`` run is reached from a child in its namespace: the job it is given
    carries the loaded settings, and the child opens its session with them."""
    import subprocess

    import coordinator.run.command as command
    from protocol.messages import Command

    user = {"transport": {"auth": {"usrpwd": {"user": "robot", "password": "change-me"}}}}
    argvs: list[list[str]] = []

    def run(argv: list[str], **_: object) -> subprocess.CompletedProcess[str]:
        argvs.append(argv)
        return subprocess.CompletedProcess(argv, 0, "", "")

    monkeypatch.setattr(subprocess, "run", run)
    command.send_from_netns("sf-coord", "r", "tcp/10.0.0.1:7447", "stop", {}, lead_steps=10,
                            user=user)
    (argv,) = argvs
    assert argv[:4] == ["ip", "netns", "exec", "sf-coord"]
    seen: list[object] = []

    async def sent(*_: object, user: object = None, **__: object) -> Command:
        seen.append(user)
        return Command(name="stop")

    monkeypatch.setattr(command, "send_command", sent)
    assert command.main([argv[-1]]) == 0
    assert seen == [user]
