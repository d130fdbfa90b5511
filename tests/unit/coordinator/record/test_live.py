"""The live view (``coordinator.record.live``) seen by a client of the Foxglove WebSocket
protocol, fed by an in-memory run recorded through the real recorder: what arrives is what
the record holds, byte for byte; clients coming and going change nothing in the record; a
port in use is refused before anything starts."""

from __future__ import annotations

import asyncio
import json
import socket
import threading
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from typer.testing import CliRunner

from coordinator.cli import app
from coordinator.record.channels import TOPIC_EVENTS, TOPIC_METRICS, TOPIC_SUMMARY
from coordinator.record.foxglove import TOPIC_SCENE, robot_pose_topic
from coordinator.record.layout import layout_json
from coordinator.record.live import ChannelSchema, LiveUnavailable, LiveView
from coordinator.record.reader import load_run
from coordinator.record.writer import live_channels
from coordinator.reference.inmemory import RunRecord, run_inmemory
from coordinator.reference.replay import record_inmemory
from coordinator.run.viewcommands import (
    CommandArgs,
    CommandRefused,
    command_services,
    parse_request,
    registry_sender,
)
from protocol.messages import Command
from protocol.scenario import load_scenario
from tests.foxglove_client import FoxgloveClient
from tests.foxglove_support import record_messages
from tests.support import OTHER_RUN_KEY, RUN_KEY

ROOT = Path(__file__).resolve().parents[4]
EX1 = ROOT / "scenarios" / "paper_ex1_rigid.toml"
STEPS = 20
TIMEOUT_S = 30.0  # any one wait of a client; a busy machine needs milliseconds


@pytest.fixture(scope="module")
def record() -> RunRecord:
    return run_inmemory(load_scenario(EX1), steps=STEPS)


@pytest.fixture
def view(record: RunRecord) -> Iterator[LiveView]:
    # Any free port, with the run's channels, as safeform run --live makes it.
    with LiveView(0, channels=live_channels(record.scenario.n_robots)) as live:
        yield live


class GatedView:
    """The real live view, with the recorder's first message held until ``open`` is set:
    the test's client has subscribed by then, so it must receive every message."""

    def __init__(self, view: LiveView, gate: threading.Event) -> None:
        self.view = view
        self.gate = gate

    def shows(self, topic: str) -> bool:
        return self.view.shows(topic)

    def advertise(self, topic: str, schema: ChannelSchema) -> None:
        self.view.advertise(topic, schema)

    def set_params(self, params: Mapping[str, Any]) -> None:
        self.view.set_params(params)

    def publish(self, topic: str, schema: ChannelSchema, data: bytes, log_time_ns: int) -> None:
        if not self.gate.wait(TIMEOUT_S):
            raise AssertionError("the client never subscribed (the recorder's gate)")
        self.view.publish(topic, schema, data, log_time_ns)


async def _until(what: str, done: Callable[[], bool]) -> None:
    async def loop() -> None:
        while not done():
            await asyncio.sleep(0.01)

    try:
        await asyncio.wait_for(loop(), TIMEOUT_S)
    except TimeoutError:
        raise AssertionError(f"waited {TIMEOUT_S} s for {what}") from None


def _replay_in_thread(record: RunRecord, out: Path, live: Any) -> tuple[threading.Thread,
                                                                          list[BaseException]]:
    errors: list[BaseException] = []

    def work() -> None:
        try:
            record_inmemory(record, out, scenario_path=str(EX1), run_id="live-test", live=live)
        except BaseException as err:  # the test thread reports it
            errors.append(err)

    thread = threading.Thread(target=work, name="replay")
    thread.start()
    return thread, errors


@pytest.mark.asyncio
async def test_a_client_receives_the_record_as_it_is_written(
        view: LiveView, record: RunRecord, tmp_path: Path) -> None:
    gate = threading.Event()
    watched = [TOPIC_SCENE, TOPIC_METRICS, TOPIC_EVENTS, robot_pose_topic(0), TOPIC_SUMMARY]
    client = await FoxgloveClient.connect(view.url, TIMEOUT_S)
    thread, errors = _replay_in_thread(record, tmp_path, GatedView(view, gate))
    try:
        await client.subscribe(watched, TIMEOUT_S)
        await _until(f"the server to register the subscriptions to {watched}",
                     lambda: all(view.listened(t) for t in watched))
        gate.set()
        await client.wait_for("the run summary", lambda: bool(client.of(TOPIC_SUMMARY)),
                              TIMEOUT_S)
        params = {p["name"]: p["value"] for p in await client.get_parameters(TIMEOUT_S)}
    finally:
        gate.set()
        await client.close()
        thread.join(TIMEOUT_S)
    assert not thread.is_alive() and not errors, errors
    # Every message of a watched channel, in order, byte for byte as the record holds it.
    recorded: dict[str, list[tuple[int, bytes]]] = {}
    with open(tmp_path / "run.mcap", "rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            recorded.setdefault(channel.topic, []).append((message.log_time, message.data))
    for topic in watched:
        got = [(r.log_time_ns, r.data) for r in client.of(topic)]
        assert got == recorded[topic], topic
    assert len(client.of(TOPIC_SCENE)) > 1 and client.of(TOPIC_EVENTS)
    # And it decodes to the run: the scene's robots where the record's states put them.
    run = load_run(tmp_path)
    scenes = [m for topic, _, _, m, _, _ in record_messages(tmp_path / "run.mcap")
              if topic == TOPIC_SCENE]
    last = {e["id"]: e for e in scenes[-1]["entities"]}["robot/1"]
    centre = last["spheres"][0]["pose"]["position"]
    np.testing.assert_array_equal([centre["x"], centre["y"]], run.p[-1, 1])
    # The parameters capability: what /run/params holds, for a client that came late.
    assert params["run_id"] == "live-test" and params["n_robots"] == run.scenario.n_robots
    assert params["dt"] == pytest.approx(run.scenario.dt_s)


@pytest.mark.asyncio
async def test_clients_coming_and_going_change_nothing_in_the_record(
        view: LiveView, record: RunRecord, tmp_path: Path) -> None:
    gate = threading.Event()
    first = await FoxgloveClient.connect(view.url, TIMEOUT_S)
    thread, errors = _replay_in_thread(record, tmp_path / "live", GatedView(view, gate))
    late: FoxgloveClient | None = None
    try:
        await first.subscribe([TOPIC_SCENE, TOPIC_METRICS], TIMEOUT_S)
        await _until("the first client's subscription", lambda: view.listened(TOPIC_SCENE))
        gate.set()
        await first.wait_for("a first scene", lambda: bool(first.of(TOPIC_SCENE)), TIMEOUT_S)
        await first.close()  # leaves mid-run
        late = await FoxgloveClient.connect(view.url, TIMEOUT_S)  # comes mid-run
        await late.subscribe([TOPIC_SCENE], TIMEOUT_S)
    finally:
        gate.set()
        thread.join(TIMEOUT_S)
        if late is not None:
            await late.close()
    assert not thread.is_alive() and not errors, errors
    record_inmemory(record, tmp_path / "alone", scenario_path=str(EX1), run_id="live-test")
    with_clients, alone = load_run(tmp_path / "live"), load_run(tmp_path / "alone")
    for name in ("p", "v", "u", "u_committed", "rounds"):
        np.testing.assert_array_equal(getattr(with_clients, name), getattr(alone, name))
    assert [e[1:] for e in with_clients.events] == [e[1:] for e in alone.events]
    assert with_clients.summary is not None and alone.summary is not None
    assert with_clients.summary["collisions"] == alone.summary["collisions"]


def test_a_port_in_use_is_refused_in_one_line_before_anything_starts(tmp_path: Path) -> None:
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        with pytest.raises(LiveUnavailable, match="cannot serve"):
            LiveView(port)
        out = tmp_path / "run"
        result = CliRunner().invoke(app, ["run", str(EX1), "--in-memory", "--live", str(port),
                                          "--no-report", "--out", str(out)])
    assert result.exit_code == 2, result.output
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and "--live" in lines[0] and str(port) in lines[0], result.output
    assert not out.exists()  # nothing started


def test_the_shipped_layout_is_the_generated_one() -> None:
    shipped = (ROOT / "docs" / "foxglove_layout.json").read_text()
    assert shipped == layout_json(), "regenerate: python -m coordinator.record.layout"
    panels = json.dumps(json.loads(shipped))
    for needed in ('"panelType": "ThreeDee"', '"panelType": "Plot"', '"panelType": "Log"',
                   TOPIC_SCENE, f"{TOPIC_METRICS}.min_pair_distance_m", TOPIC_EVENTS):
        assert needed in panels, needed


@pytest.mark.asyncio
async def test_commands_from_the_view_need_the_run_key_of_a_signed_run() -> None:
    run_key = RUN_KEY.encode()
    sent: list[tuple[str, dict[str, Any]]] = []

    def send(name: str, args: CommandArgs) -> Command:
        sent.append((name, dict(args)))
        return Command(name=name, args={**args, "at_step": 42})  # type: ignore[arg-type]

    with LiveView(0, services=True) as live:
        live.add_services(command_services(run_key, send))
        client = await FoxgloveClient.connect(live.url, TIMEOUT_S)
        try:
            refused = await client.call("formation", {"shape": "circle"}, TIMEOUT_S)
            wrong = await client.call("goal", {"goal_m": [1, 2], "key": OTHER_RUN_KEY},
                                      TIMEOUT_S)
            bad = await client.call("goal", {"goal_m": "far", "key": run_key.decode()},
                                    TIMEOUT_S)
            answer = await client.call("formation", {"shape": "circle", "over_s": 3,
                                                     "key": run_key.decode()}, TIMEOUT_S)
        finally:
            await client.close()
    assert isinstance(refused, str) and "run key" in refused
    assert isinstance(wrong, str) and "run key" in wrong
    assert isinstance(bad, str) and "goal_m" in bad
    assert sent == [("formation", {"shape": "circle", "over_s": 3.0})]  # only that one
    assert isinstance(answer, bytes)
    assert json.loads(answer) == {"name": "formation",
                                  "args": {"shape": "circle", "over_s": 3.0, "at_step": 42}}


def test_an_unsigned_run_takes_a_command_without_a_key() -> None:
    assert parse_request("stop", b"{}", None) == {}
    assert parse_request("goal", b'{"goal_m": [1, 2.5]}', None) == {"goal_m": [1.0, 2.5]}
    with pytest.raises(CommandRefused, match="unknown fields"):
        parse_request("stop", b'{"now": true}', None)
    with pytest.raises(CommandRefused, match="not JSON"):
        parse_request("stop", b"{", None)


def test_the_views_commands_go_out_with_the_runs_zenoh_settings(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """``safeform run --live --zenoh-config``: the view sends from a session with the run's
    settings (TLS, user/password), as ``safeform cmd --zenoh-config`` does."""
    import coordinator.run.viewcommands as viewcommands

    user = {"transport": {"link": {"tx": {"lease": 2500}}}}
    calls: list[tuple[str, dict[str, Any]]] = []

    async def send_command(run: str, connect: str, name: str, args: CommandArgs,
                           **kwargs: Any) -> Command:
        calls.append((connect, kwargs))
        return Command(name=name)

    monkeypatch.setattr(viewcommands, "send_command", send_command)
    sent = registry_sender("r", None, "tcp/127.0.0.1:9", user=user)("stop", {})
    assert sent.name == "stop"
    assert calls == [("tcp/127.0.0.1:9", {"lead_steps": 10, "key": None, "user": user})]
