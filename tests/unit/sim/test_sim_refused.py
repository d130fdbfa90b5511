"""A lock-step sim never waits without bound for a robot that will not answer. In a signed
run a control that failed its checks is refused at once: the robot is braked and the run
steps on, and ends with an error when its controls keep failing. Unsigned, a failed control
proves nothing (anyone may claim to be the robot) and changes nothing: the sim waits for a
valid one up to its deadline, and ends the run when a present robot misses it step after
step."""

from __future__ import annotations

import asyncio
import math
from typing import Any

import numpy as np
import pytest

from protocol import keys
from protocol.channel import ChannelModel
from protocol.codec import RejectReason
from protocol.dynamics import braking_mps2
from protocol.messages import Control, Tick
from protocol.scenario import Scenario
from protocol.transport import Inbound, Outbound
from sim.node import FAILED_PREFIX, MISSED_STEPS_LIMIT, REFUSED_STEPS_LIMIT, SimNode
from tests.support import RUN_KEY, make_scenario

RUN = "refused"
DT = 0.05
KEY = RUN_KEY.encode()


class _Robots:
    """Robots answering every tick; robot ``bad`` answers with ``bad_u`` instead."""

    def __init__(self, sim: SimNode, n: int, bad: int, bad_u: tuple[float, ...],
                 key: bytes | None) -> None:
        self.sim, self.n, self.bad, self.bad_u = sim, n, bad, bad_u
        self.out = {i: Outbound(f"robot/{i}", key=key) for i in range(n)}

    def tick(self, tick: Tick) -> None:
        if tick.final:
            return
        loop = asyncio.get_running_loop()
        for i in range(self.n):
            u = self.bad_u if i == self.bad else (0.1, float(i))
            ctl = Control(step=tick.step, robot=i, u=u, u_des=(0.0, 0.0))
            loop.call_soon(self.sim.on_control_payload, self.out[i].encode(ctl),
                           keys.robot_control(RUN, i))


class _Outbox:
    def __init__(self) -> None:
        self.ticks: list[Tick] = []
        self.robots: _Robots | None = None

    def tick(self, message: Tick) -> None:
        self.ticks.append(message)
        if self.robots is not None:
            self.robots.tick(message)


def _sim(sc: Scenario, bad_u: tuple[float, ...],
         key: bytes | None = KEY) -> tuple[SimNode, _Outbox]:
    out = _Outbox()
    sim = SimNode(sc, channel=ChannelModel(sc.network, sc.seed), outbox=out,
                  inbound=Inbound("sim", key=key), loop=asyncio.get_running_loop(), run=RUN,
                  linger_s=0.1)
    # A perfect lock-step channel: the sim would wait 60 s per step for a missing control.
    assert sim.lockstep_deadline_s >= 60.0
    out.robots = _Robots(sim, sc.n_robots, 1, bad_u, key)
    for i in range(sc.n_robots):
        sim.on_liveliness(keys.alive(RUN, "robot", i), True)
    return sim, out


def _scenario(duration_s: float) -> Scenario:
    positions = np.array([[0.0, 0.0], [3.0, 0.0]])
    sc = make_scenario(2, 2, positions, duration_s=duration_s, dt_s=DT)
    return sc.model_copy(update={"robots": sc.robots.model_copy(update={
        "velocities_mps": [[0.0, 0.0], [0.5, 0.0]]})})


@pytest.mark.asyncio
@pytest.mark.parametrize("bad_u", [(math.nan, 0.0), (math.inf, 0.0), (0.0, 0.0, 0.0)],
                         ids=["nan", "inf", "wrong-shape"])
async def test_a_refused_control_is_braked_and_the_run_steps_on(bad_u: Any) -> None:
    sc = _scenario(0.25)  # 5 steps
    sim, out = _sim(sc, bad_u)
    assert await asyncio.wait_for(sim.run(), 10.0) == "completed"
    ticks = {t.step: t for t in out.ticks}
    v1 = 0.5
    for k in range(sc.steps):
        applied = np.asarray(ticks[k + 1].u_applied).reshape(2, 2)
        np.testing.assert_allclose(applied[0], [0.1, 0.0])
        np.testing.assert_allclose(applied[1], braking_mps2(np.array([v1, 0.0]), 2.8, 2.0))
        v1 += float(applied[1, 0]) * DT
    assert sim.counters.refused == sc.steps == sim.counters.braked
    reason = RejectReason.invalid_body if len(bad_u) == 3 else RejectReason.non_finite
    assert sim.inbound.rejections.counts == {reason: sc.steps}


@pytest.mark.asyncio
async def test_controls_refused_step_after_step_end_the_run_with_an_error() -> None:
    sc = _scenario(5.0)  # 100 steps
    sim, out = _sim(sc, (math.nan, 0.0))
    reason = await asyncio.wait_for(sim.run(), 20.0)
    assert reason.startswith(FAILED_PREFIX) and "robot 1" in reason and "non_finite" in reason
    assert max(t.step for t in out.ticks) == REFUSED_STEPS_LIMIT - 1
    assert not any(t.final for t in out.ticks)


@pytest.mark.asyncio
async def test_unsigned_a_failed_control_changes_nothing_until_the_deadline() -> None:
    sc = _scenario(5.0)
    sim, out = _sim(sc, (math.nan, 0.0), key=None)
    sim.lockstep_deadline_s = 0.3  # the test's own bound on each step's wait
    t0 = asyncio.get_running_loop().time()
    reason = await asyncio.wait_for(sim.run(), 20.0)
    waited_s = asyncio.get_running_loop().time() - t0
    assert reason.startswith(FAILED_PREFIX) and "robot 1 sent no valid control" in reason
    # Each step waited out its deadline: the rejected controls did not cut a wait short.
    assert max(t.step for t in out.ticks) == MISSED_STEPS_LIMIT - 1
    assert waited_s >= MISSED_STEPS_LIMIT * 0.3
    assert sim.counters.refused == 0
    assert sim.inbound.rejections.counts[RejectReason.non_finite] >= MISSED_STEPS_LIMIT


@pytest.mark.asyncio
async def test_a_forged_refusal_for_another_robot_does_not_stop_the_wait() -> None:
    # Signed with the run key by robot 0 (a process of the run), but claiming robot 1's
    # control on robot 1's key: not robot 1's refusal.
    sc = _scenario(0.25)
    sim, _ = _sim(sc, (0.1, 0.0))
    sim.world.step, sim.world.expected = 0, {0, 1}
    forged = Outbound("robot/0", key=KEY).encode(
        Control(step=0, robot=1, u=(math.nan, 0.0), u_des=(0.0, 0.0)))
    sim.on_control_payload(forged, keys.robot_control(RUN, 1))
    assert sim.world.missing() == [0, 1]
