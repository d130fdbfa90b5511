"""``safeform run --live`` with real processes (lock-step): a Foxglove WebSocket client that
connects while the run starts receives the scene and the metrics as the run goes, and every
message it received is the record's, byte for byte, at the same log time.

The client connects as soon as the coordinator prints the live view's address, before it
starts the sim and the robots, so it is subscribed seconds before the first tick; the checks
do not depend on how fast the run goes.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from mcap.reader import make_reader

from coordinator.record.channels import TOPIC_METRICS, TOPIC_SUMMARY
from coordinator.record.foxglove import TOPIC_SCENE
from protocol.scenario_toml import with_duration
from tests.foxglove_client import FoxgloveClient
from tests.integration.harness import SCENARIOS, Launcher

pytestmark = [pytest.mark.integration, pytest.mark.asyncio(loop_scope="module")]

DURATION_S = 3.0
CONNECT_TIMEOUT_S = 60.0
RUN_TIMEOUT_S = 120.0


async def test_a_live_client_sees_the_run_as_it_goes(launcher: Launcher, tmp_path: Path) -> None:
    scenario = with_duration(SCENARIOS / "paper_ex1_rigid.toml", DURATION_S,
                             tmp_path / "ex1_cut.toml")
    coord = await launcher.start("live", str(scenario), "--live", "0", "--no-report",
                                 "--timeout-s", str(RUN_TIMEOUT_S))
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
