"""The link of an API's ``--hosts`` run (``coordinator.run.apilink``): what the coordinator's
recorder is handed comes out of the API's end unchanged and in order, and each request is
answered with its id (an error for one the run cannot do), over a real socket pair."""

from __future__ import annotations

import asyncio
import socket
from typing import Any

from coordinator.run import apilink
from coordinator.run.monitor import EventLevel
from protocol.messages import Control, Telemetry, Tick, pack


class Inner:
    def __init__(self) -> None:
        self.seen: list[object] = []

    def on_tick(self, tick: Tick, t_recv_ns: int) -> None:
        self.seen.append(tick)

    def on_control(self, control: Control, t_recv_ns: int) -> None:
        self.seen.append(control)

    def on_telemetry(self, telemetry: Telemetry, t_recv_ns: int) -> None:
        self.seen.append(telemetry)

    def on_event(self, text: str, t_ns: int, level: EventLevel = "info") -> None:
        self.seen.append(text)


def test_what_the_recorder_gets_comes_out_of_the_link() -> None:
    tick = Tick(step=7, t_s=0.35, n_robots=2, dim=2, p=pack([0.0, 1.0, 2.0, float("nan")]),
                v=pack([0.0] * 4), u_applied=pack([0.5, -0.5, 0.0, 1.0]))
    control = Control(robot=1, step=7, u=pack([0.1, 0.2]), u_des=pack([0.3, 0.4]), status="ok")
    telemetry = Telemetry(robot=1, step=7, rounds=4, primal_residual_mps2=1e-4,
                          dual_residual_mps2=2e-4, solve_time_s=0.001, step_time_s=0.01,
                          active_collision_rows=1)

    async def go() -> tuple[list[dict[str, Any]], list[object]]:
        ours, theirs = socket.socketpair()
        reader, kept = await asyncio.open_connection(sock=ours)  # kept: its end stays open
        _, writer = await asyncio.open_connection(sock=theirs)
        inner = Inner()
        recorder = apilink.LinkedRecorder(inner, apilink.LinkSender(writer))  # type: ignore[arg-type]
        recorder.on_tick(tick, 11)
        recorder.on_control(control, 12)
        recorder.on_telemetry(telemetry, 13)
        recorder.on_event("robot 1 joined", 14, "info")
        await recorder.link.close()
        items = [item async for item in apilink.read_items(reader)]
        kept.close()
        return items, inner.seen

    items, recorded = asyncio.run(go())
    assert recorded == [tick, control, telemetry, "robot 1 joined"]
    assert [i["k"] for i in items] == ["tick", "control", "telemetry", "event"]
    assert [i["t"] for i in items] == [11, 12, 13, 14]
    # Compared as packed (the NaN's bits included: NaN is not equal to itself).
    assert [apilink.message_of(i).model_dump() for i in items[:3]] == \
        [m.model_dump() for m in (tick, control, telemetry)]
    assert items[3]["text"] == "robot 1 joined" and items[3]["level"] == "info"


def test_a_request_the_run_cannot_do_is_answered_with_an_error() -> None:
    async def go() -> list[dict[str, Any]]:
        ours, theirs = socket.socketpair()
        api_reader, api_writer = await asyncio.open_connection(sock=ours)
        run_reader, run_writer = await asyncio.open_connection(sock=theirs)
        answering = asyncio.create_task(apilink.answer_requests(
            run_reader, apilink.LinkSender(run_writer), lambda: None))
        api_writer.write(apilink.encode({"id": 1, "partition": {"robot": 0, "duration_s": 1}}))
        api_writer.write(apilink.encode({"id": 2, "reboot": {}}))
        api_writer.write_eof()
        await answering
        run_writer.close()
        return [item async for item in apilink.read_items(api_reader)]

    first, second = asyncio.run(go())
    assert first == {"k": "reply", "id": 1,
                     "error": "this run has no network of its own to partition"}
    assert second["id"] == 2 and "unknown request" in second["error"]
