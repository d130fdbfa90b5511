"""docker-compose.yml and the Dockerfile without a docker engine: parse them, check every
service's command with the real command-line parsers of the processes it starts, and what a
user relies on (versions pinned together, restarts, grace, key, volumes, a non-root user).
The stack itself runs in tests/integration/test_compose_stack.py where an engine exists."""

from __future__ import annotations

import argparse
import importlib
import importlib.metadata
import importlib.util
import re
import tomllib
from pathlib import Path
from typing import Any

import pytest
import typer.main
import yaml
from packaging.requirements import Requirement

from coordinator.run.launcher import MAX_RESTARTS
from protocol.scenario import load_scenario
from protocol.scenario_catalog import DEFAULT_SCENARIO_NAME, find_scenario

ROOT = Path(__file__).resolve().parents[3]
ROUTER = "tcp/zenohd:7447"


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    out: dict[str, Any] = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    return out


@pytest.fixture(scope="module")
def services(compose: dict[str, Any]) -> dict[str, dict[str, Any]]:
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


def test_router_image_and_client_are_one_pinned_version(
        services: dict[str, dict[str, Any]]) -> None:
    """pyproject.toml pins the client exactly; the router image is that release; this venv
    runs it (the image installs the same wheel)."""
    image = services["zenohd"]["image"]
    match = re.fullmatch(r"eclipse/zenoh:(\d+\.\d+\.\d+)", image)
    assert match, f"{image} is not pinned to an x.y.z tag (no latest/nightly)"
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    (zenoh_req,) = (Requirement(r) for r in project["dependencies"]
                    if Requirement(r).name == "eclipse-zenoh")
    assert str(zenoh_req.specifier) == f"=={match.group(1)}", (zenoh_req, image)
    assert importlib.metadata.version("eclipse-zenoh") == match.group(1)
    assert "--listen" in _command(services["zenohd"])


def test_every_robot_of_the_default_scenario_has_one_agent(
        services: dict[str, dict[str, Any]]) -> None:
    n = load_scenario(find_scenario(DEFAULT_SCENARIO_NAME)).n_robots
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
        # A shipped scenario by name: the image has no source tree to take a path from.
        assert ns.scenario == DEFAULT_SCENARIO_NAME, name


def test_coordinator_command_parses_with_no_launch(services: dict[str, dict[str, Any]],
                                                   monkeypatch: pytest.MonkeyPatch,
                                                   tmp_path: Path) -> None:
    cli = importlib.import_module("coordinator.cli")
    (cmd,) = _clients(services, ["safeform", "run"]).values()
    monkeypatch.chdir(tmp_path)  # no source tree here, as in the image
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
    assert str(params["scenario"]) == DEFAULT_SCENARIO_NAME
    assert find_scenario(params["scenario"]).is_file()  # found by name, from anywhere


def test_the_image_installs_the_wheel_runs_as_a_user_and_checks_outside_any_source() -> None:
    dockerfile = (ROOT / "Dockerfile").read_text()
    stages = re.split(r"^FROM ", dockerfile, flags=re.M)[1:]
    assert all(stage.startswith("python:3.11-slim") for stage in stages)
    build, final = stages[0], stages[-1]
    assert "pip wheel --no-deps" in build
    assert "COPY . " not in final and "pip install /wheels/" in final
    users = re.findall(r"^USER (\S+)$", final, re.M)
    assert users and users[-1] not in ("root", "0")
    uid = re.search(r"^ARG SAFEFORM_UID=(\d+)$", final, re.M)
    assert uid and int(uid.group(1)) != 0
    # The import check runs as that user, in a directory without a source tree.
    after_user = final[final.index(f"USER {users[-1]}"):]
    check = after_user.index("import zenoh")
    workdirs = re.findall(r"^WORKDIR (\S+)$", after_user[:check], re.M)
    assert workdirs and workdirs[-1] in ("/", "/tmp")
    assert "VOLUME" not in dockerfile  # an anonymous volume per container per `up`


def test_the_stack_survives_a_robot_and_gives_the_coordinator_its_grace(
        compose: dict[str, Any], services: dict[str, dict[str, Any]]) -> None:
    assert compose["name"] == "safeform"  # top-level name: Compose v2 (README says so)
    agents = _clients(services, ["python", "-m", "agent"])
    for name in agents:
        assert services[name]["restart"] == f"on-failure:{MAX_RESTARTS}", name
    # A restarted coordinator or sim would start the run's record or its clock over.
    for name in ("coordinator", "sim"):
        assert services[name].get("restart", "no") == "no", name
    grace = re.fullmatch(r"(\d+)s", services["coordinator"]["stop_grace_period"])
    assert grace and int(grace.group(1)) >= 20  # writing the record took 4 s measured
    assert services["coordinator"]["volumes"] == ["./runs:/runs"]  # a bind mount


def test_the_key_is_passed_through_never_interpolated(
        services: dict[str, dict[str, Any]]) -> None:
    """``SAFEFORM_KEY: ${SAFEFORM_KEY:-}`` reached the containers literally under
    podman-compose 1.0.3: the bare name passes the variable through where it is set."""
    assert "${" not in (ROOT / "docker-compose.yml").read_text()
    for name, svc in services.items():
        if name != "zenohd":
            assert svc["environment"] == ["SAFEFORM_KEY"], name


def test_the_readme_runs_compose_as_the_file_and_the_stack_test_say() -> None:
    """One compose command sequence: the README's block is the file's header and the
    sequence the stack test runs."""
    from tests.integration.test_compose_stack import readme_compose_commands

    commands = readme_compose_commands()
    assert commands == ["mkdir -p runs/compose", "docker compose up --build --detach",
                        "docker compose wait --down-project coordinator"]
    header = (ROOT / "docker-compose.yml").read_text().split("\nname:")[0]
    assert all(f"#   {c}" in header for c in commands)
    assert all("--abort-on-container-exit" not in c and "--exit-code-from" not in c
               for c in commands)
