"""A lock-step sim never waits for a control that failed its checks: it brakes that robot
and steps on, and ends the run with an error when a robot's controls keep failing."""

from __future__ import annotations

import asyncio
import math
from typing import Any

import numpy as np
import pytest

from protocol import keys
from protocol.codec import RejectReason
from protocol.messages import Control, Tick
from protocol.scenario import Scenario
from protocol.transport import Inbound, Outbound
from sim.channel import ChannelModel
from sim.dynamics import braking_mps2
from sim.node import FAILED_PREFIX, REFUSED_STEPS_LIMIT, SimNode
from tests.support import make_scenario

RUN = "refused"
DT = 0.05


class _Robots:
    """Robots answering every tick; robot ``bad`` answers with ``bad_u`` instead."""

    def __init__(self, sim: SimNode, n: int, bad: int, bad_u: tuple[float, ...]) -> None:
        self.sim, self.n, self.bad, self.bad_u = sim, n, bad, bad_u
        self.out = {i: Outbound(f"robot/{i}", key=None) for i in range(n)}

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


def _sim(sc: Scenario, bad_u: tuple[float, ...]) -> tuple[SimNode, _Outbox]:
    out = _Outbox()
    sim = SimNode(sc, channel=ChannelModel(sc.network, sc.seed), outbox=out,
                  inbound=Inbound("sim", key=None), loop=asyncio.get_running_loop(), run=RUN,
                  linger_s=0.1)
    # A perfect lock-step channel: the sim would wait 60 s per step for a missing control.
    assert sim.lockstep_deadline_s >= 60.0
    out.robots = _Robots(sim, sc.n_robots, 1, bad_u)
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
