"""Robots hosted several to a process (``agent.node.run_agents``): a robot that stops while
others go on on its Zenoh session withdraws its liveliness and presence tokens at once, as a
process of its own does by closing its session; alone on its session it leaves that to the
session's close."""

from __future__ import annotations

import asyncio
from types import SimpleNamespace
from typing import Any, cast

import pytest

from agent import node as node_mod


class _Endpoint:
    def __init__(self) -> None:
        self.undeclared: list[object] = []

    def undeclare(self, entity: object) -> None:
        self.undeclared.append(entity)


class _Outbox:
    def __init__(self) -> None:
        self.withdrawn = 0

    def withdraw(self) -> None:
        self.withdrawn += 1


def _stopped_robot() -> tuple[Any, _Outbox, object]:
    step = SimpleNamespace(stop_reason="stop command", sent=1, received=2, dropped=0,
                           missed_ticks=0, round_timeouts=0, deadline_aborts=0)
    stopped = asyncio.Event()
    stopped.set()
    node = SimpleNamespace(robot=3, step=step, stopped=stopped,
                           inbound=SimpleNamespace(rejected=0))
    outbox, token = _Outbox(), object()
    return node_mod._Started(cast(Any, node), cast(Any, outbox), cast(Any, token)), outbox, token


@pytest.mark.asyncio
@pytest.mark.parametrize("shared", [True, False])
async def test_a_robot_that_stops_on_a_shared_session_withdraws_its_tokens(
        shared: bool) -> None:
    robot, outbox, token = _stopped_robot()
    endpoint = _Endpoint()
    reason = await node_mod._until_stopped(robot, cast(Any, endpoint), shared=shared)
    assert reason == "stop command"
    assert endpoint.undeclared == ([token] if shared else [])
    assert outbox.withdrawn == (1 if shared else 0)
