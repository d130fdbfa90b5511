"""A partition asked for while a ``--hosts`` run goes (``NetworkControl.partition_now``, the
API's through ``coordinator.run.apilink``) is played by the code that plays a planned one:
the link goes down at once and comes back after its duration, the hang watch excuses the
robot meanwhile, the run's events and the summary's ``faults.partitions`` say so. The ``ip``
commands are recorded here instead of run (tests/integration/test_hosts.py runs them)."""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest

from coordinator.run.monitor import EventLevel
from coordinator.run.netfaults import NetworkControl
from coordinator.run.netplan import link_command, plan_hosts


class Clock:
    def __init__(self, step: int) -> None:
        self.last_step = step
        self.events: list[str] = []

    def event(self, text: str, level: EventLevel = "info", *, t_ns: int | None = None
              ) -> None:
        self.events.append(text)


def _network(tmp_path: Path) -> tuple[NetworkControl, list[list[str]]]:
    network = NetworkControl(plan_hosts(3, owner_pid=4242), tmp_path, env={},
                             zenoh_config=None, restart_crashed=True)
    ran: list[list[str]] = []

    async def ip(argv: list[str]) -> None:
        ran.append(argv)

    network._ip = ip  # type: ignore[method-assign]
    return network, ran


def test_a_live_partition_is_played_as_a_planned_one(tmp_path: Path) -> None:
    async def go() -> None:
        network, ran = _network(tmp_path)
        with pytest.raises(ValueError, match="schedule has not started"):
            await network.partition_now(1, 0.2)
        clock = Clock(step=40)
        network.start_schedule(clock, 0.05, (), ())
        with pytest.raises(ValueError, match="no robot 7"):
            await network.partition_now(7, 0.2)
        with pytest.raises(ValueError, match="positive number of seconds"):
            await network.partition_now(1, float("nan"))
        assert await network.partition_now(1, 0.2) == 40
        assert ran == [link_command(network.plan, "robot-1", up=False)]
        assert network.link_down("robot-1") and network.excused("robot-1")
        assert not network.excused("robot-2")
        with pytest.raises(ValueError, match="robot-1's link is down already"):
            await network.partition_now(1, 0.2)
        clock.last_step = 44
        while network.link_down("robot-1"):
            await asyncio.sleep(0.01)
        assert ran[-1] == link_command(network.plan, "robot-1", up=True)
        assert network.excused("robot-1")  # the grace after it, for the session to come back
        assert clock.events == ["partition: robot-1's link is down at step 40 for 0.2 s",
                                "partition: robot-1's link is up again at step 44"]
        [part] = network.summary([])["partitions"]  # type: ignore[misc]
        assert part["planned"] is False and part["played"] is True
        assert (part["robot"], part["at_s"], part["down_step"], part["up_step"]) == \
            (1, 2.0, 40, 44)
        assert part["session_lost"] is False  # the presence log had no loss
        await network.stop_router()

    asyncio.run(go())


def test_a_live_partition_whose_ip_fails_says_why(tmp_path: Path) -> None:
    async def go() -> None:
        network, _ = _network(tmp_path)

        async def failing(argv: list[str]) -> None:
            raise RuntimeError("ip: Operation not permitted")

        network._ip = failing  # type: ignore[method-assign]
        clock = Clock(step=3)
        network.start_schedule(clock, 0.05, (), ())
        with pytest.raises(RuntimeError, match="Operation not permitted"):
            await network.partition_now(0, 1.0)
        assert not network.link_down("robot-0")
        assert clock.events == ["partition of robot-0 failed: ip: Operation not permitted"]
        await network.stop_router()

    asyncio.run(go())
