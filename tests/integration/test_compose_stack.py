"""The compose stack for real: the README's compose commands, verbatim, in a copy of the
checkout, with one robot's process killed inside its container mid-run; the summary must say
it crashed, was restarted by compose, and that the run completed without a collision.

It needs a container engine with Compose v2.17 or later and the two base images
(``python:3.11-slim``, the ``eclipse/zenoh`` image of docker-compose.yml), present or
pullable; without them it is skipped, saying which is missing. Where it runs it builds the
image and runs the whole default scenario: about a minute once the image is built (30 s of
run on a loaded 2-core machine, measured under podman 4.3 with podman-compose 1.0.3 and local
stand-ins for the base images, where `up -d` then `podman wait` replaced the README's two
docker compose commands, which podman-compose 1.0.3 lacks).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import time
from pathlib import Path

import pytest
import yaml

from tests.support import CHECKOUT, copy_source_tree

pytestmark = pytest.mark.integration

KILLED_ROBOT = "agent-2"
# The uid the image runs as (it writes the record): the Dockerfile's default SAFEFORM_UID.
_UID_ARG = re.search(r"^ARG SAFEFORM_UID=(\d+)$", (CHECKOUT / "Dockerfile").read_text(), re.M)
assert _UID_ARG is not None, "the Dockerfile no longer says its uid"
IMAGE_UID = int(_UID_ARG.group(1))
BASE_IMAGE = "python:3.11-slim"
BUILD_TIMEOUT_S = 1200.0  # the image's pip install from the package index, on a slow link
RUN_TIMEOUT_S = 900.0  # the default scenario in lock-step across containers, loaded machine
START_TIMEOUT_S = 300.0  # until every robot and the sim are up, as the coordinator says
KILL_AFTER_UP_S = 3.0  # mid-run: the scenario is 24 s of sim time


def readme_compose_commands() -> list[str]:
    """The commands of the README's compose block ("docker compose" section), in order."""
    text = (CHECKOUT / "README.md").read_text()
    section = text[text.index("### docker compose\n"):]
    block = re.search(r"```bash\n(.*?)```", section, re.S)
    assert block, "the README's compose section has no bash block"
    return [line.split("  #")[0].strip() for line in block.group(1).splitlines()
            if line.strip() and not line.strip().startswith("#")]


def _run(argv: list[str] | str, cwd: Path, env: dict[str, str], timeout_s: float
         ) -> subprocess.CompletedProcess[str]:
    return subprocess.run(argv, cwd=cwd, env=env, shell=isinstance(argv, str),
                          capture_output=True, text=True, timeout=timeout_s, check=False)


def _why_no_engine() -> str | None:
    """None when ``docker compose`` (v2.17+) reaches a running engine, else why not."""
    if shutil.which("docker") is None:
        return "no docker command"
    info = _run(["docker", "info", "--format", "{{.ServerVersion}}"], Path.cwd(),
                dict(os.environ), 60.0)
    if info.returncode != 0:
        lines = (info.stderr or info.stdout).strip().splitlines()
        return "no container engine: " + (lines[-1] if lines else "docker info failed")
    version = _run(["docker", "compose", "version", "--short"], Path.cwd(), dict(os.environ),
                   60.0)
    found = re.match(r"v?(\d+)\.(\d+)", version.stdout.strip())
    if version.returncode != 0 or not found:
        return "no docker compose plugin (Compose v2)"
    if (int(found.group(1)), int(found.group(2))) < (2, 17):
        return f"docker compose {version.stdout.strip()} is older than 2.17 (no `wait`)"
    return None


def _why_no_image(image: str) -> str | None:
    env = dict(os.environ)
    if _run(["docker", "image", "inspect", image], Path.cwd(), env, 60.0).returncode == 0:
        return None
    pulled = _run(["docker", "pull", image], Path.cwd(), env, 600.0)
    if pulled.returncode == 0:
        return None
    lines = (pulled.stderr or pulled.stdout).strip().splitlines()
    return f"base image {image} is not here and cannot be pulled: " + (
        lines[-1] if lines else "docker pull failed")


@pytest.fixture(scope="module")
def engine() -> None:
    reason = _why_no_engine()
    if reason is None:
        router = yaml.safe_load((CHECKOUT / "docker-compose.yml").read_text())[
            "services"]["zenohd"]["image"]
        reason = _why_no_image(BASE_IMAGE) or _why_no_image(router)
    if reason is not None:
        pytest.skip(reason)


def _wait_for_everyone_up(cwd: Path, env: dict[str, str]) -> None:
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        logs = _run(["docker", "compose", "logs", "coordinator"], cwd, env, 60.0).stdout
        if "robots and the sim are up" in logs:
            return
        time.sleep(1.0)
    pytest.fail(f"the robots and the sim were not up within {START_TIMEOUT_S:.0f} s")


def _kill_process_inside(service: str, cwd: Path, env: dict[str, str]) -> None:
    """SIGKILL the robot's python, the one child of the container's init: a crash, which
    the restart policy answers (``docker kill`` would be a stop by hand, never restarted)."""
    killed = _run(["docker", "compose", "exec", "-T", service, "sh", "-c",
                   "kill -9 $(cat /proc/1/task/1/children)"], cwd, env, 60.0)
    assert killed.returncode == 0, killed.stderr


def test_the_readme_stack_survives_a_robot_killed_mid_run(engine: None, tmp_path: Path
                                                         ) -> None:
    commands = readme_compose_commands()
    up = next(i for i, c in enumerate(commands) if c.startswith("docker compose up"))
    wait = next(i for i, c in enumerate(commands) if c.startswith("docker compose wait"))
    assert up < wait == len(commands) - 1
    stack = copy_source_tree(tmp_path / "safeform")
    # Its own project name, so a user's stack on this machine is left alone.
    env = {**os.environ, "COMPOSE_PROJECT_NAME": f"safeform-test-{os.getpid()}"}
    env.pop("SAFEFORM_KEY", None)
    try:
        for command in commands[:up + 1]:
            if command.startswith("docker compose up") and os.getuid() != IMAGE_UID:
                # What the README asks of a user whose uid is not the image's.
                os.chown(stack / "runs" / "compose", IMAGE_UID, IMAGE_UID)
            done = _run(command, stack, env, BUILD_TIMEOUT_S)
            assert done.returncode == 0, f"{command}: {done.stderr[-2000:]}"
        _wait_for_everyone_up(stack, env)
        time.sleep(KILL_AFTER_UP_S)
        _kill_process_inside(KILLED_ROBOT, stack, env)
        for command in commands[up + 1:wait]:
            assert _run(command, stack, env, RUN_TIMEOUT_S).returncode == 0, command
        logs = _run(["docker", "compose", "logs", "--no-color"], stack, env, 120.0).stdout
        finished = _run(commands[wait], stack, env, RUN_TIMEOUT_S)
        summary = json.loads((stack / "runs" / "compose" / "summary.json").read_text())
        assert finished.returncode == 0, (summary.get("exit"), summary.get("faults"),
                                          logs[-4000:])
    finally:
        _run(["docker", "compose", "down", "--remove-orphans", "--timeout", "30"], stack, env,
             300.0)
    assert summary["exit"] == "completed" and summary["collisions"] == 0
    faults = summary["faults"]
    robot = KILLED_ROBOT.replace("agent", "robot")
    assert robot in [c["process"] for c in faults["crashed"]], faults
    assert robot in faults["restarted"] and faults["down"] == [], faults
    assert (stack / "runs" / "compose" / "run.mcap").is_file()
