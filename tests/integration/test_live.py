"""``safeform run --live`` with real processes (lock-step), on loopback and across network
namespaces (``--hosts``, through the forwarder into the coordinator's namespace): a Foxglove
WebSocket client that connects while the run starts receives the scene and the metrics as
the run goes, and every message it received is the record's, byte for byte, at the same log
time. The ``--hosts`` tests are skipped, with the reason, where namespaces cannot be made.

The client connects as soon as the coordinator prints the live view's address, before it
starts the sim and the robots, so it is subscribed seconds before the first tick; the checks
do not depend on how fast the run goes.
"""

from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.reader import make_reader

from coordinator.record.channels import TOPIC_METRICS, TOPIC_SUMMARY
from coordinator.record.foxglove import TOPIC_SCENE
from coordinator.record.reader import load_run
from coordinator.run.hosts import HostsUnavailable, check_available, list_namespaces, run_ip
from coordinator.run.liveforward import LiveForward
from protocol.scenario_toml import with_duration
from tests.foxglove_client import FoxgloveClient
from tests.integration.harness import SCENARIOS, Launcher

pytestmark = [pytest.mark.integration, pytest.mark.asyncio(loop_scope="module")]

# Example 1 cut to 30 steps: about 15 scene and 15 metrics messages at the default 10 Hz of
# sim time, every one compared with the record's (a 3 s cut, twice the messages and steps).
DURATION_S = 1.5
CONNECT_TIMEOUT_S = 60.0
RUN_TIMEOUT_S = 120.0


async def _watch_run(launcher: Launcher, tmp_path: Path, name: str, *extra: str) -> None:
    """Run ex1 cut short with ``--live 0`` (and ``extra``), a client subscribed from before
    the first tick; every scene, metrics and summary message it got is the record's."""
    scenario = with_duration(SCENARIOS / "paper_ex1_rigid.toml", DURATION_S,
                             tmp_path / "ex1_cut.toml")
    coord = await launcher.start(name, str(scenario), "--live", "0", "--no-report",
                                 "--timeout-s", str(RUN_TIMEOUT_S), *extra)
    line = await coord.read_until(r"live view: ws://\S+", timeout_s=CONNECT_TIMEOUT_S)
    url = line.split("live view: ")[1].split()[0]
    client = await FoxgloveClient.connect(url, CONNECT_TIMEOUT_S)
    try:
        await client.subscribe([TOPIC_SCENE, TOPIC_METRICS, TOPIC_SUMMARY], CONNECT_TIMEOUT_S)
        # Until the coordinator closes the view at its end (the pump returns on close).
        await client.pump(RUN_TIMEOUT_S + 30.0)
    finally:
        await client.close()
    code = await coord.finish(timeout_s=RUN_TIMEOUT_S + 30.0)
    assert code == 0, coord.output
    recorded: dict[str, list[tuple[int, bytes]]] = {}
    with open(coord.out_dir / "run.mcap", "rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            recorded.setdefault(channel.topic, []).append((message.log_time, message.data))
    for topic in (TOPIC_SCENE, TOPIC_METRICS):
        got = [(r.log_time_ns, r.data) for r in client.of(topic)]
        assert got, f"no {topic} message reached the client during the run"
        # Subscribed before the first tick: every one the record holds, in order.
        assert got == recorded[topic], topic
    assert [(r.log_time_ns, r.data) for r in client.of(TOPIC_SUMMARY)] == \
        recorded[TOPIC_SUMMARY]


async def test_a_live_client_sees_the_run_as_it_goes(launcher: Launcher, tmp_path: Path) -> None:
    await _watch_run(launcher, tmp_path, "live")


async def test_a_command_from_the_view_reaches_the_run(
        launcher: Launcher, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The view's ``formation`` service, called once every process is up: sent as
    ``safeform cmd`` sends it (the router from the run registry), the run records it."""
    registry = str(tmp_path / "registry")
    monkeypatch.setenv("SAFEFORM_RUNS_DIR", registry)
    scenario = with_duration(SCENARIOS / "paper_ex3_circle_to_triangle.toml", 6.0,
                             tmp_path / "ex3_cut.toml")
    coord = await launcher.start("live-cmd", str(scenario), "--live", "0", "--no-report",
                                 "--run-id", "live-cmd", "--timeout-s", str(RUN_TIMEOUT_S),
                                 env_extra={"SAFEFORM_RUNS_DIR": registry})
    line = await coord.read_until(r"live view: ws://\S+", timeout_s=CONNECT_TIMEOUT_S)
    client = await FoxgloveClient.connect(line.split("live view: ")[1].split()[0],
                                          CONNECT_TIMEOUT_S)
    try:
        await coord.read_until(r"all \d+ robots and the sim are up", timeout_s=RUN_TIMEOUT_S)
        answer = await client.call("formation", {"shape": "circle", "over_s": 2.0},
                                   CONNECT_TIMEOUT_S)
    finally:
        await client.close()
    assert isinstance(answer, bytes), answer  # a failure's message otherwise
    sent = json.loads(answer)
    assert sent["name"] == "formation" and sent["args"]["shape"] == "circle"
    code = await coord.finish(timeout_s=RUN_TIMEOUT_S + 30.0)
    assert code == 0, coord.output
    run = load_run(coord.out_dir)
    assert [(c.name, c.args["at_step"]) for c in run.commands] == \
        [("formation", sent["args"]["at_step"])]
    assert any(text.startswith("command formation") for _, _, text in run.events)


def _netns_unavailable() -> str | None:
    try:
        check_available()
    except HostsUnavailable as err:
        return f"network namespaces unavailable: {err}"
    return None


@pytest.mark.skipif(_netns_unavailable() is not None, reason=str(_netns_unavailable()))
async def test_the_hosts_forwarder_reaches_the_coordinators_namespace() -> None:
    """``--hosts --live``: the port bound here is forwarded to the same port on the loopback
    of another namespace (where a --hosts coordinator's view listens); an echo server
    stands in for the view."""
    netns = f"sflive{os.getpid()}"
    forward = LiveForward(0)
    echo: subprocess.Popen[bytes] | None = None
    try:
        run_ip(["ip", "netns", "add", netns])
        run_ip(["ip", "-n", netns, "link", "set", "lo", "up"])
        echo = subprocess.Popen(
            ["ip", "netns", "exec", netns, sys.executable, "-c", _ECHO_SERVER,
             str(forward.port)], stdout=subprocess.PIPE)
        assert echo.stdout is not None
        ready = await asyncio.wait_for(asyncio.to_thread(echo.stdout.readline), 30.0)
        assert ready.strip() == b"listening", "the echo server in the namespace did not start"
        forward.target(netns)
        reader, writer = await asyncio.wait_for(
            asyncio.open_connection("127.0.0.1", forward.port), 10.0)
        try:
            writer.write(b"safeform\n")
            await writer.drain()
            answer = await asyncio.wait_for(reader.readline(), 10.0)
        finally:
            writer.close()
        assert answer == b"safeform\n"
    finally:
        forward.close()
        if echo is not None:
            echo.kill()
            echo.wait()
        run_ip(["ip", "netns", "del", netns], check=False)
    assert netns not in list_namespaces()


@pytest.mark.skipif(_netns_unavailable() is not None, reason=str(_netns_unavailable()))
async def test_a_live_client_sees_a_hosts_run(launcher: Launcher, tmp_path: Path) -> None:
    """The coordinator in its namespace, its view reached through the forwarder."""
    await _watch_run(launcher, tmp_path, "live-hosts", "--hosts")


# One connection: echo one line, then exit. Prints "listening" once bound.
_ECHO_SERVER = """
import socket, sys
s = socket.socket()
s.bind(("127.0.0.1", int(sys.argv[1])))
s.listen()
print("listening", flush=True)
c, _ = s.accept()
c.sendall(c.makefile("rb").readline())
c.close()
"""
