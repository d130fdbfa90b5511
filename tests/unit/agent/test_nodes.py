"""The agent and sim shells without Zenoh: an in-process bus carries encoded payloads, so the
node logic (timers, codec, checks) runs as in a real run, only the transport is fake."""

from __future__ import annotations

import asyncio
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from agent.hearing import PresenceToken
from agent.node import RobotNode
from coordinator.reference.inmemory import run_inmemory
from protocol import keys
from protocol.channel import ChannelModel
from protocol.messages import (
    Control,
    RobotState,
    ShareBundle,
    ShareRound,
    Telemetry,
    Tick,
    pack,
)
from protocol.scenario import Scenario, load_scenario
from protocol.transport import Inbound, Outbound
from sim.node import SimNode

SCENARIOS = Path(__file__).resolve().parents[3] / "scenarios"
RUN = "unit"


class LoopBus:
    """Pub/sub on one loop: ``put`` queues each subscriber's handler with ``call_soon``,
    as ``ZenohEndpoint`` hands samples over (FIFO per publisher)."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop
        self.subs: dict[str, list[Callable[[bytes], None]]] = defaultdict(list)
        self.published: dict[str, int] = defaultdict(int)
        # Presence tokens (liveliness): every watcher sees every change, as over Zenoh.
        self.presence_watchers: list[Callable[[int, tuple[int, ...], int, bool], None]] = []

    def presence(self, token: PresenceToken, present: bool) -> None:
        for watcher in self.presence_watchers:
            self.loop.call_soon(watcher, token.robot, token.cell, token.since_step, present)

    def subscribe(self, key: str, handler: Callable[[bytes], None]) -> None:
        self.subs[key].append(handler)

    def put(self, key: str, payload: bytes) -> None:
        self.published[key] += 1
        target = zenoh.KeyExpr(key)
        for sub, handlers in self.subs.items():
            if zenoh.KeyExpr(sub).intersects(target):  # Zenoh's own matching (``$*`` too)
                for handler in handlers:
                    self.loop.call_soon(handler, payload)


class BusRobotOutbox:
    def __init__(self, bus: LoopBus, robot: int) -> None:
        self.bus, self.robot = bus, robot
        self.out = Outbound(f"robot/{robot}", key=None)
        self.telemetry_seen: list[Telemetry] = []
        self.token: PresenceToken | None = None

    def presence(self, token: PresenceToken) -> None:
        self.bus.presence(token, True)
        if self.token is not None:
            self.bus.presence(self.token, False)
        self.token = token

    def admm(self, message: ShareBundle) -> None:
        self.bus.put(keys.robot_admm_to(RUN, self.robot, message.destinations()),
                     self.out.encode(message))

    def state(self, message: RobotState) -> None:
        self.bus.put(keys.robot_state(RUN, self.robot), self.out.encode(message))

    def control(self, message: Control) -> None:
        self.bus.put(keys.robot_control(RUN, self.robot), self.out.encode(message))

    def telemetry(self, message: Telemetry) -> None:
        self.telemetry_seen.append(message)


class BusSimOutbox:
    def __init__(self, bus: LoopBus) -> None:
        self.bus = bus
        self.out = Outbound("sim", key=None)
        self.ticks: list[Tick] = []

    def tick(self, message: Tick) -> None:
        self.ticks.append(message)
        self.bus.put(keys.sim_tick(RUN), self.out.encode(message))
        for i in range(message.n_robots):
            self.bus.put(keys.sim_sensor(RUN, i), self.out.encode(message.sensor_sample(i)))


def _robot(sc: Scenario, i: int, bus: LoopBus, loop: asyncio.AbstractEventLoop) -> RobotNode:
    return RobotNode(i, sc, channel=ChannelModel(sc.network, sc.seed),
                     outbox=BusRobotOutbox(bus, i),
                     inbound=Inbound(f"robot/{i}", key=None), loop=loop, orphan_grace_s=0.05)


async def _run_world(sc: Scenario) -> tuple[BusSimOutbox, list[RobotNode]]:
    loop = asyncio.get_running_loop()
    bus = LoopBus(loop)
    sim_out = BusSimOutbox(bus)
    sim = SimNode(sc, channel=ChannelModel(sc.network, sc.seed), outbox=sim_out,
                  inbound=Inbound("sim", key=None), loop=loop, linger_s=1.0)
    robots = [_robot(sc, i, bus, loop) for i in range(sc.n_robots)]
    for i, node in enumerate(robots):
        bus.subscribe(keys.sim_sensor(RUN, i), node.on_tick_payload)
        bus.subscribe(keys.all_robots(RUN, "state"), node.on_state_payload)
        bus.subscribe(keys.admm_inbox(RUN, i), node.on_admm_payload)
        bus.subscribe(keys.robot_control(RUN, i), sim.on_control_payload)
        bus.presence_watchers.append(node.on_presence)

    async def leave(i: int, node: RobotNode) -> None:
        await node.stopped.wait()  # a stopped robot's token goes away
        sim.on_liveliness(keys.alive(RUN, "robot", i), False)

    leaving = [asyncio.create_task(leave(i, node)) for i, node in enumerate(robots)]
    for i in range(sc.n_robots):
        sim.on_liveliness(keys.alive(RUN, "robot", i), True)
    reason = await asyncio.wait_for(sim.run(), timeout=60)
    await asyncio.wait_for(asyncio.gather(*leaving), timeout=5)
    assert reason == "completed"
    return sim_out, robots


@pytest.mark.asyncio
async def test_nodes_on_a_loop_bus_reproduce_the_inmemory_run() -> None:
    sc = load_scenario(SCENARIOS / "paper_ex3_circle_to_triangle.toml")
    short = sc.model_copy(update={"duration_s": 1.5})  # 30 steps
    sim_out, robots = await _run_world(short)
    ref = run_inmemory(short)
    ticks = {t.step: t for t in sim_out.ticks}
    assert sorted(ticks) == list(range(short.steps + 1))
    assert ticks[short.steps].final
    p = np.stack([ticks[k].positions() for k in range(short.steps + 1)])
    np.testing.assert_allclose(p, ref.p, rtol=0, atol=1e-12)
    applied = np.stack([np.asarray(ticks[k + 1].u_applied).reshape(short.n_robots, short.dim)
                        for k in range(short.steps)])
    np.testing.assert_allclose(applied, ref.u, rtol=0, atol=1e-12)
    for node in robots:
        assert node.step.stop_reason == f"final tick {short.steps}"
        tel = node.outbox.telemetry_seen  # type: ignore[attr-defined]
        assert [t.step for t in tel] == list(range(short.steps))
        assert tel[-1].messages_rejected == 0 and tel[-1].messages_dropped_injected == 0


@pytest.mark.asyncio
async def test_malformed_and_forged_payloads_are_counted_not_raised() -> None:
    loop = asyncio.get_running_loop()
    sc = load_scenario(SCENARIOS / "paper_ex1_rigid.toml")
    bus = LoopBus(loop)
    robot = _robot(sc, 1, bus, loop)
    sim = SimNode(sc, channel=ChannelModel(sc.network, sc.seed), outbox=BusSimOutbox(bus),
                  inbound=Inbound("sim", key=None), loop=loop)
    garbage = [b"", b"\xc1", b"\x00" * 10, msgpack.packb({"v": 1}), msgpack.packb([1, 2, 3])]
    for payload in garbage:
        robot.on_tick_payload(payload)
        robot.on_admm_payload(payload)
        robot.on_command_payload(payload)
        sim.on_control_payload(payload)
    assert robot.inbound.rejected == 3 * len(garbage)
    assert sim.inbound.rejected == len(garbage)

    # Well-formed but forged or misfit: a control claiming another robot, a tick from a robot,
    # a tick of the wrong size, an ADMM message whose src is not its sender, states that are
    # not their sender's own.
    n, dim = sc.n_robots, sc.dim
    forged = Outbound("robot/2", key=None)
    sim.on_control_payload(forged.encode(Control(step=0, robot=3, u=(0.0, 0.0),
                                                 u_des=(0.0, 0.0))))
    sim.on_control_payload(forged.encode(Control(step=0, robot=2, u=(0.0,), u_des=(0.0,))))
    tick = Tick(step=0, t_s=0.0, n_robots=n, dim=dim, p=pack(np.zeros(n * dim)),
                v=pack(np.zeros(n * dim)))
    robot.on_tick_payload(forged.encode(tick))
    robot.on_tick_payload(Outbound("sim", key=None).encode(
        tick.model_copy(update={"p": (0.0,)})))
    robot.on_admm_payload(forged.encode(ShareBundle.of([ShareRound(
        step=0, src=0, dst=1, history=((0, (0.0,)),), ack=-1, converged=(False,))])))
    # A state claiming another robot, one on another robot's key, one of the wrong size.
    robot.on_state_payload(forged.encode(RobotState(step=0, t_s=0.0, robot=3, p=(0.0, 0.0),
                                                    v=(0.0, 0.0))), 3)
    robot.on_state_payload(forged.encode(RobotState(step=0, t_s=0.0, robot=2, p=(0.0, 0.0),
                                                    v=(0.0, 0.0))), 4)
    robot.on_state_payload(forged.encode(RobotState(step=0, t_s=0.0, robot=2, p=(0.0,),
                                                    v=(0.0,))), 2)
    # An ADMM bundle of robot 2's whose own state is of the wrong size.
    robot.on_admm_payload(forged.encode(ShareBundle.of([ShareRound(
        step=0, src=2, dst=1, history=((0, (0.0,)),), ack=-1, converged=(False,))],
        RobotState(step=0, t_s=0.0, robot=2, p=(0.0,), v=(0.0,)))), 2, (1,))
    assert sim.inbound.rejected == len(garbage) + 2
    assert robot.inbound.rejected == 3 * len(garbage) + 7
    assert robot.step.peers.latest_step(2) == robot.step.peers.latest_step(3) == -1
    assert robot.machine.step == -1  # nothing reached the machine
    assert not robot.stopped.is_set()


@pytest.mark.asyncio
async def test_liveliness_marks_lost_robots_waits_when_the_sim_leaves() -> None:
    loop = asyncio.get_running_loop()
    # A run of 0.5 s: a robot whose coordinator is gone stops after its grace plus the run's
    # remaining time (a robot cut off from everyone must still be there to rejoin).
    sc = load_scenario(SCENARIOS / "paper_ex1_rigid.toml").model_copy(
        update={"duration_s": 0.5})
    robot = _robot(sc, 0, LoopBus(loop), loop)
    robot.on_liveliness(keys.alive(RUN, "sim", 0), False)  # never seen: start-up, not a loss
    robot.on_liveliness(keys.alive(RUN, "robot", 3), False)
    assert not robot.stopped.is_set() and robot.step.lost_robots == set()
    for role, ident in (("sim", 0), ("robot", 3), ("robot", 4)):
        robot.on_liveliness(keys.alive(RUN, role, ident), True)
    robot.on_liveliness(keys.alive(RUN, "robot", 3), False)
    assert robot.step.lost_robots == {3}
    robot.on_liveliness(keys.alive(RUN, "robot", 3), True)  # restarted
    assert robot.step.lost_robots == set()
    robot.on_liveliness(keys.alive(RUN, "sim", 0), False)  # the sim crashed: wait for it
    assert not robot.stopped.is_set() and robot.step.waiting
    tel = robot.outbox.telemetry_seen  # type: ignore[attr-defined]
    assert tel and tel[-1].waiting
    robot.on_liveliness(keys.alive(RUN, "coordinator", 0), True)
    robot.on_liveliness(keys.alive(RUN, "coordinator", 0), False)  # a lapsed lease ...
    robot.on_liveliness(keys.alive(RUN, "coordinator", 0), True)  # ... that came back
    await asyncio.sleep(0.7)  # longer than grace + run: the timer must have been cancelled
    assert not robot.stopped.is_set()
    robot.on_liveliness(keys.alive(RUN, "coordinator", 0), False)  # gone for good
    await asyncio.wait_for(robot.stopped.wait(), 5.0)
    assert robot.step.stop_reason == "coordinator left the run and the run's time is over"


@pytest.mark.asyncio
async def test_deterministic_runs_never_cut_admm_short() -> None:
    """Lock-step over a perfect channel must equal the in-memory runner however busy the
    machine is: no round timeout or step deadline a slow step could reach. With faults, or in
    real time, the scenario's (or the step's) deadlines hold."""
    from agent.step import REALTIME_DEADLINE_FRACTION, StepTiming
    from protocol.channel import DETERMINISTIC_STEP_DEADLINE_S, is_deterministic
    from sim.node import LOCKSTEP_DEADLINE_FACTOR

    sc = load_scenario(SCENARIOS / "paper_ex3_circle_to_triangle.toml")
    perfect = ChannelModel(sc.network, sc.seed)
    lossy = perfect.with_overrides(drop_probability=0.1)
    assert is_deterministic("lockstep", perfect) and not is_deterministic("lockstep", lossy)
    assert not is_deterministic("realtime", perfect)

    timing = StepTiming.for_run(sc, perfect)
    assert timing.step_deadline_s == timing.round_timeout_s == DETERMINISTIC_STEP_DEADLINE_S
    assert sc.admm.step_deadline_s < DETERMINISTIC_STEP_DEADLINE_S
    faulty = StepTiming.for_run(sc, lossy)
    assert faulty.step_deadline_s == sc.admm.step_deadline_s
    assert faulty.round_timeout_s == sc.admm.round_timeout_s
    realtime = StepTiming.for_run(sc.model_copy(update={"mode": "realtime"}), perfect)
    assert realtime.step_deadline_s == pytest.approx(REALTIME_DEADLINE_FRACTION * sc.dt_s)

    loop = asyncio.get_running_loop()

    def sim_wait_s(channel: ChannelModel) -> float:
        sim = SimNode(sc, channel=channel, outbox=BusSimOutbox(LoopBus(loop)),
                      inbound=Inbound("sim", key=None), loop=loop)
        return sim.lockstep_deadline_s

    # The sim waits out the robots' deadline with room for commit and transport.
    assert sim_wait_s(perfect) == LOCKSTEP_DEADLINE_FACTOR * DETERMINISTIC_STEP_DEADLINE_S
    assert sim_wait_s(lossy) == LOCKSTEP_DEADLINE_FACTOR * sc.admm.step_deadline_s


@pytest.mark.asyncio
async def test_a_message_a_robot_refuses_never_moves_its_replay_window() -> None:
    """A tick of the wrong size from the sim and an ADMM message on the wrong key, both with a
    seq far above the genuine ones: refused, and the genuine messages after them still count."""
    from protocol.codec import encode

    loop = asyncio.get_running_loop()
    sc = load_scenario(SCENARIOS / "paper_ex1_rigid.toml")
    robot = _robot(sc, 1, LoopBus(loop), loop)
    n, dim = sc.n_robots, sc.dim
    full = Tick(step=0, t_s=0.0, n_robots=n, dim=dim, p=pack(np.zeros(n * dim)),
                v=pack(np.zeros(n * dim)))
    tick = full.sensor_sample(1)  # robot 1's own sample: what its key carries
    sim_out = Outbound("sim", key=None)
    high = sim_out._seq + 1_000  # ahead of the genuine sender, within the allowed skew
    robot.on_tick_payload(encode(tick.model_copy(update={"p": (0.0,)}), "sim", high))
    msg = ShareBundle.of([ShareRound(step=0, src=0, dst=1, history=((0, (0.0,)),), ack=-1,
                                     converged=(False,))])
    r0 = Outbound("robot/0", key=None)
    robot.on_admm_payload(encode(msg, "robot/0", r0._seq + 1_000), 2)  # on robot 2's key
    assert robot.inbound.rejected == 2
    robot.on_tick_payload(sim_out.encode(tick))
    robot.on_admm_payload(r0.encode(msg), 0)
    assert robot.inbound.rejected == 2, robot.inbound.rejections.counts
    assert robot.step.received == 2  # the sample and the bundle reached the machine
    robot.stop("test over")
