"""docker-compose.yml without a docker engine: parse it and check every service's command
with the real command-line parsers of the processes it starts."""

from __future__ import annotations

import argparse
import importlib
import importlib.metadata
import importlib.util
import re
from pathlib import Path
from typing import Any

import pytest
import typer.main
import yaml

from protocol.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[3]
DEFAULT_SCENARIO = "scenarios/paper_ex3_circle_to_triangle.toml"
ROUTER = "tcp/zenohd:7447"


@pytest.fixture(scope="module")
def services() -> dict[str, dict[str, Any]]:
    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    out: dict[str, dict[str, Any]] = compose["services"]
    return out


def _command(service: dict[str, Any]) -> list[str]:
    command = service["command"]
    # Exec form only: a shell string would be split by a shell we do not test.
    assert isinstance(command, list) and all(isinstance(a, str) for a in command), command
    return command


def _clients(services: dict[str, dict[str, Any]], program: list[str]) -> dict[str, list[str]]:
    return {name: _command(svc) for name, svc in services.items()
            if name != "zenohd" and _command(svc)[: len(program)] == program}


def _parser(module: str) -> argparse.ArgumentParser:
    parser = importlib.import_module(module).build_parser()
    assert isinstance(parser, argparse.ArgumentParser)
    return parser


def test_router_image_is_pinned_to_the_client_line(services: dict[str, dict[str, Any]]) -> None:
    image = services["zenohd"]["image"]
    match = re.fullmatch(r"eclipse/zenoh:(\d+)\.(\d+)\.(\d+)", image)
    assert match, f"{image} is not pinned to an x.y.z tag (no latest/nightly)"
    client = importlib.metadata.version("eclipse-zenoh").split(".")
    assert match.group(1, 2) == (client[0], client[1]), (image, client)
    assert "--listen" in _command(services["zenohd"])


def test_every_robot_of_the_default_scenario_has_one_agent(
        services: dict[str, dict[str, Any]]) -> None:
    n = load_scenario(ROOT / DEFAULT_SCENARIO).n_robots
    agents = _clients(services, ["python", "-m", "agent"])
    ids = sorted(int(cmd[cmd.index("--id") + 1]) for cmd in agents.values())
    assert ids == list(range(n))
    assert len(_clients(services, ["python", "-m", "sim"])) == 1
    assert len(_clients(services, ["safeform", "run"])) == 1
    # The sim waits for every robot, and for the coordinator so that it records tick 0.
    sim = next(svc for name, svc in services.items() if name == "sim")
    assert set(sim["depends_on"]) >= {*agents, "coordinator", "zenohd"}


def test_clients_are_built_here_and_depend_on_the_router(
        services: dict[str, dict[str, Any]]) -> None:
    dockerfile = (ROOT / "Dockerfile").read_text()
    assert re.search(r"^FROM python:3\.11-slim$", dockerfile, re.M)
    assert "pip install ." in dockerfile
    for name, svc in services.items():
        if name == "zenohd":
            continue
        assert svc["build"]["dockerfile"] == "Dockerfile", name
        assert "zenohd" in svc["depends_on"], name


@pytest.mark.parametrize("module, program", [("agent.__main__", ["python", "-m", "agent"]),
                                             ("sim.__main__", ["python", "-m", "sim"])])
def test_agent_and_sim_commands_parse(services: dict[str, dict[str, Any]], module: str,
                                      program: list[str]) -> None:
    parser = _parser(module)
    commands = _clients(services, program)
    assert commands
    for name, cmd in commands.items():
        ns = parser.parse_args(cmd[len(program):])  # SystemExit (a failure) if it does not
        assert ns.connect == ROUTER, name
        assert ns.run == "compose", name
        assert ns.scenario == DEFAULT_SCENARIO and (ROOT / ns.scenario).is_file(), name


def test_coordinator_command_parses_with_no_launch(services: dict[str, dict[str, Any]],
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    cli = importlib.import_module("coordinator.cli")
    (cmd,) = _clients(services, ["safeform", "run"]).values()
    monkeypatch.chdir(ROOT)  # paths in the command are relative to the image's /app = repo
    group = typer.main.get_command(cli.app)
    root_ctx = group.make_context("safeform", cmd[1:])
    run = group.get_command(root_ctx, cmd[1])  # type: ignore[attr-defined]
    assert run is not None, "safeform has no 'run' command"
    try:
        ctx = run.make_context(cmd[1], cmd[2:], parent=root_ctx)
    except Exception as err:  # click's UsageError; typer does not export its class
        pytest.fail(f"`safeform run` does not accept the compose command: {err} "
                    "(docker-compose.yml needs `--no-launch`: record only, spawn nothing)")
    params = ctx.params
    assert params["no_launch"] is True, "the compose coordinator must not spawn processes"
    assert params["router"] == ROUTER
    assert params["run_id"] == "compose"
    assert str(params["out"]).startswith("/runs")
    assert Path(str(params["scenario"])) == Path(DEFAULT_SCENARIO)
