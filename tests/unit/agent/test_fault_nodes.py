"""Fault handling of the agent, sim and monitor shells without Zenoh: lost robots, a lost and
resumed sim, the real-time latch and its age bound, and who may publish on which key.
Real-time tests assert invariants that hold whatever the timing. The robot's step lifecycle
(missed ticks, timeouts, deliveries after commit) is tested on a virtual clock in
``tests/unit/test_step.py``."""

from __future__ import annotations

import asyncio
from typing import Any

import numpy as np
import pytest

from agent.hearing import PresenceToken
from agent.node import RobotNode
from coordinator.run.monitor import PlainProgress, RunMonitor
from protocol import keys
from protocol.channel import ChannelModel
from protocol.codec import RejectReason
from protocol.dynamics import braking_mps2
from protocol.messages import (
    Command,
    Control,
    RobotState,
    ShareBundle,
    ShareRound,
    Telemetry,
    Tick,
    pack,
)
from protocol.scenario import Scenario
from protocol.transport import Inbound, Outbound
from sim import checkpoint as ckpt
from sim.node import SimNode
from tests.support import make_scenario

RUN = "unit"
DT = 0.05


class Recorded:
    """An outbox for one robot or the sim that keeps what was sent, and wakes waiters."""

    def __init__(self) -> None:
        self.admm_sent: list[ShareBundle] = []
        self.states_sent: list[RobotState] = []
        self.controls: list[Control] = []
        self.telemetry_sent: list[Telemetry] = []
        self.tokens: list[PresenceToken] = []
        self.ticks: list[Tick] = []
        self.changed = asyncio.Event()

    def admm(self, message: ShareBundle) -> None:
        self.admm_sent.append(message)

    def state(self, message: RobotState) -> None:
        self.states_sent.append(message)

    def control(self, message: Control) -> None:
        self.controls.append(message)
        self.changed.set()

    def telemetry(self, message: Telemetry) -> None:
        self.telemetry_sent.append(message)

    def presence(self, token: PresenceToken) -> None:
        self.tokens.append(token)

    def tick(self, message: Tick) -> None:
        self.ticks.append(message)
        self.changed.set()

    async def until(self, predicate: Any, timeout_s: float) -> None:
        async def wait() -> None:
            while not predicate():
                self.changed.clear()
                await self.changed.wait()

        await asyncio.wait_for(wait(), timeout_s)


def _scenario(n: int, mode: str = "lockstep", duration_s: float = 0.5,
              dt_s: float = DT) -> Scenario:
    positions = np.array([[3.0 * i, 0.0] for i in range(n)])
    return make_scenario(n, 2, positions, mode=mode, duration_s=duration_s, dt_s=dt_s)


def _robot(sc: Scenario, i: int, loop: asyncio.AbstractEventLoop) -> tuple[RobotNode, Recorded]:
    out = Recorded()
    node = RobotNode(i, sc, channel=ChannelModel(sc.network, sc.seed), outbox=out,
                     inbound=Inbound(f"robot/{i}", key=None), loop=loop)
    return node, out


def _tick(sc: Scenario, step: int, v: float = 0.0, age_bound_s: float = 0.0) -> Tick:
    p, vel = sc.initial_state()
    vel = vel + v
    return Tick(step=step, t_s=step * sc.dt_s, n_robots=sc.n_robots, dim=sc.dim, p=pack(p),
                v=pack(vel), age_bound_s=age_bound_s)


SIM = Outbound("sim", key=None)


def _view(sc: Scenario, tick: Tick, robot: int) -> Tick:
    """Robot ``robot``'s sensor sample of ``tick``, as the sim sends it."""
    return tick.sensor_sample(robot)


# --------------------------------------------------------------------------- agent


@pytest.mark.asyncio
async def test_a_lost_sim_makes_the_robot_wait_then_brake_to_rest() -> None:
    loop = asyncio.get_running_loop()
    sc = _scenario(1)
    node, out = _robot(sc, 0, loop)
    node.on_liveliness(keys.alive(RUN, "sim", 0), True)
    node.on_tick_payload(SIM.encode(_view(sc, _tick(sc, 0, v=0.5), node.robot)))
    await out.until(lambda: len(out.controls) == 1, 2.0)
    assert out.controls[0].status == "ok"
    node.on_liveliness(keys.alive(RUN, "sim", 0), False)
    assert node.step.waiting and out.telemetry_sent[-1].waiting
    # The restarted sim resumes from its checkpoint: the same tick again. The robot plans it
    # afresh (no cached answer) with a braking nominal.
    node.on_tick_payload(SIM.encode(_view(sc, _tick(sc, 0, v=0.5), node.robot)))
    await out.until(lambda: len(out.controls) == 2, 2.0)
    assert not node.step.waiting and out.controls[1].step == 0
    assert out.controls[1].status == "brake"
    np.testing.assert_allclose(out.controls[1].u_des, [-1.4, -1.4])
    node.on_tick_payload(SIM.encode(_view(sc, _tick(sc, 1, v=0.0), node.robot)))  # at rest
    await out.until(lambda: len(out.controls) == 3, 2.0)
    assert out.controls[2].status == "ok" and not node.step.rest_brake.active
    node.stop("test over")


@pytest.mark.asyncio
async def test_a_robot_takes_messages_only_from_their_owners() -> None:
    loop = asyncio.get_running_loop()
    sc = _scenario(3)
    node, _ = _robot(sc, 0, loop)
    msg = ShareBundle.of([ShareRound(step=0, src=2, dst=0, history=((0, (0.0,)),), ack=-1,
                                     converged=(False,))])
    node.on_admm_payload(Outbound("robot/2", key=None).encode(msg), 1)  # on robot 1's key
    node.on_admm_payload(Outbound("robot/1", key=None).encode(msg), 2)  # src is not sender
    node.on_command_payload(Outbound("robot/1", key=None).encode(Command(name="stop")))
    node.on_tick_payload(Outbound("coordinator", key=None).encode(_tick(sc, 0)))
    assert node.inbound.rejections.counts == {RejectReason.unknown_sender: 4}
    # Authentic sim content on the wrong key (a replay moved there): the full tick, or
    # another robot's view.
    node.on_tick_payload(SIM.encode(_tick(sc, 0)))
    node.on_tick_payload(SIM.encode(_view(sc, _tick(sc, 0), 1)))
    assert node.inbound.rejections.counts[RejectReason.invalid_body] == 2
    assert not node.stopped.is_set() and node.machine.step == -1
    node.on_command_payload(Outbound("operator", key=None).encode(Command(name="stop")))
    assert node.stopped.is_set()


# --------------------------------------------------------------------------- sim


class _Answering:
    """Robots that answer every tick with a control ``u = (step, robot)``."""

    def __init__(self, sim: SimNode, robots: list[int], delay_s: Any = 0.0) -> None:
        self.sim, self.robots, self.delay_s = sim, robots, delay_s
        self.out = {i: Outbound(f"robot/{i}", key=None) for i in robots}

    def on_tick(self, tick: Tick) -> None:
        if tick.final:
            return
        loop = asyncio.get_running_loop()
        for i in self.robots:
            ctl = Control(step=tick.step, robot=i, u=(float(tick.step), float(i)),
                          u_des=(0.0, 0.0))
            payload = self.out[i].encode(ctl)
            delay = self.delay_s(tick.step, i) if callable(self.delay_s) else self.delay_s
            if delay is None:
                continue
            loop.call_later(delay, self.sim.on_control_payload, payload,
                            keys.robot_control(RUN, i))


class _SimOutbox(Recorded):
    def __init__(self) -> None:
        super().__init__()
        self.listener: _Answering | None = None

    def tick(self, message: Tick) -> None:
        super().tick(message)
        if self.listener is not None:
            self.listener.on_tick(message)


def _sim(sc: Scenario, **kw: Any) -> tuple[SimNode, _SimOutbox]:
    loop = asyncio.get_running_loop()
    out = _SimOutbox()
    sim = SimNode(sc, channel=ChannelModel(sc.network, sc.seed), outbox=out,
                  inbound=Inbound("sim", key=None), loop=loop, run=RUN, linger_s=0.2, **kw)
    for i in range(sc.n_robots):
        sim.on_liveliness(keys.alive(RUN, "robot", i), True)
    return sim, out


@pytest.mark.asyncio
async def test_lockstep_brakes_a_lost_robot_and_does_not_wait_for_it() -> None:
    sc = _scenario(3, duration_s=0.25)  # 5 steps; waiting for robot 2 would take 2 s each
    sc = sc.model_copy(update={"robots": sc.robots.model_copy(update={
        "velocities_mps": [[0.0, 0.0], [0.0, 0.0], [1.0, 0.0]]})})
    sim, out = _sim(sc)
    answering = _Answering(sim, [0, 1])

    class CrashAfterTick0(_Answering):
        def on_tick(self, tick: Tick) -> None:
            answering.on_tick(tick)
            if tick.step == 0:  # robot 2 crashes during step 0
                sim.on_liveliness(keys.alive(RUN, "robot", 2), False)

    out.listener = CrashAfterTick0(sim, [])
    assert await asyncio.wait_for(sim.run(), 3.0) == "completed"
    ticks = {t.step: t for t in out.ticks}
    v2 = 1.0
    for k in range(sc.steps):
        applied = np.asarray(ticks[k + 1].u_applied).reshape(3, 2)
        np.testing.assert_allclose(applied[:2], [[k, 0], [k, 1]])
        np.testing.assert_allclose(applied[2], braking_mps2(np.array([v2, 0.0]), 2.8, 2.0))
        v2 += float(applied[2, 0]) * sc.dt_s
    assert sim.counters.braked == sc.steps and sim.counters.held == 0


@pytest.mark.asyncio
async def test_realtime_applies_controls_only_from_the_next_boundary_within_the_bound() -> None:
    sc = _scenario(2, "realtime", duration_s=0.6)
    rng = np.random.default_rng(7)
    delays = {(k, i): float(rng.choice([0.002, 0.02, 0.07, 0.4]))
              for k in range(sc.steps) for i in range(2)}
    delays[(1, 0)] = 0.4  # arrives at 0.45 s, long before the run ends: surely late
    sim, out = _sim(sc)
    out.listener = _Answering(sim, [0, 1], lambda k, i: delays[(k, i)])
    assert await asyncio.wait_for(sim.run(), 5.0) == "completed"
    ticks = {t.step: t for t in out.ticks}
    assert all(ticks[k].age_bound_s >= sc.dt_s for k in range(sc.steps))
    applied_from: list[int] = []
    previous = [-1, -1]
    stale = 0
    for k in range(1, sc.steps):  # over step k, latched at t_k
        u = np.asarray(ticks[k + 1].u_applied).reshape(2, 2)
        for i in range(2):
            if np.allclose(u[i], 0.0):
                continue  # nothing latched yet
            source = round(float(u[i, 0]))
            assert u[i, 1] == i
            assert source < k, "a control took effect in the step of its own tick"
            assert source >= previous[i], "an older control replaced a newer one"
            if source != previous[i]:  # latched at t_k: its age then is within its bound
                assert (k - source) * sc.dt_s <= ticks[source].age_bound_s + 1e-9
                assert delays[(source, i)] < 0.3  # a 0.4 s late control never takes effect
                applied_from.append(source)
            elif (k - source) * sc.dt_s > ticks[source].age_bound_s + 1e-9:
                stale += 1  # held beyond its bound: the sim must count it
            previous[i] = source
    assert applied_from, "no control was ever applied: the test proves nothing"
    assert sim.counters.late > 0
    assert sim.counters.stale == stale


@pytest.mark.asyncio
async def test_a_resumed_sim_goes_on_from_its_checkpoint(tmp_path: Any) -> None:
    sc = _scenario(2, duration_s=0.25)
    path = tmp_path / "checkpoint.json"
    first, out1 = _sim(sc, checkpoint_path=path)
    # The robots answer ticks 0..2 only: the sim waits at tick 3 (up to its 2 s deadline),
    # where the test kills it.
    answering = _Answering(first, [0, 1], lambda k, i: 0.0 if k < 3 else None)
    out1.listener = answering

    def crash_at_3() -> bool:
        return any(t.step == 3 for t in out1.ticks)

    task = asyncio.create_task(first.run())
    await out1.until(crash_at_3, 3.0)
    first.stop("killed")
    await asyncio.wait_for(task, 2.0)
    cp = ckpt.read(path)
    assert cp.step == 3 and cp.run == RUN
    tick3 = next(t for t in out1.ticks if t.step == 3)
    second, out2 = _sim(sc, checkpoint_path=path, resume=cp)
    out2.listener = _Answering(second, [0, 1])
    assert await asyncio.wait_for(second.run(), 3.0) == "completed"
    assert [t.step for t in out2.ticks][:3] == [3, 4, 5]
    assert out2.ticks[0].p == tick3.p and out2.ticks[0].u_applied == tick3.u_applied
    assert second.counters.resumed == 1 and second.counters.ticks_published > 4


@pytest.mark.asyncio
async def test_the_sim_takes_a_control_only_on_its_robots_key() -> None:
    sc = _scenario(3)
    sim, _ = _sim(sc)
    ctl = Control(step=0, robot=1, u=(0.0, 0.0), u_des=(0.0, 0.0))
    sim.on_control_payload(Outbound("robot/1", key=None).encode(ctl), keys.robot_control(RUN, 2))
    sim.on_control_payload(Outbound("robot/2", key=None).encode(ctl), keys.robot_control(RUN, 2))
    sim.on_command_payload(Outbound("robot/1", key=None).encode(Command(name="stop")))
    assert sim.inbound.rejections.counts == {RejectReason.unknown_sender: 3}
    assert not sim.stopping.is_set()


# --------------------------------------------------------------------------- monitor


class _Recorder:
    def __init__(self) -> None:
        self.got: list[str] = []
        self.events: list[tuple[str, int]] = []

    def on_tick(self, tick: Tick, t_recv_ns: int) -> None:
        self.got.append("tick")

    def on_control(self, control: Control, t_recv_ns: int) -> None:
        self.got.append("control")

    def on_telemetry(self, telemetry: Telemetry, t_recv_ns: int) -> None:
        self.got.append("telemetry")

    def on_admm(self, msg: ShareRound, t_recv_ns: int) -> None:
        self.got.append("admm")

    def on_command(self, command: Command, t_recv_ns: int) -> None:
        self.got.append("command")

    def on_event(self, text: str, t_ns: int, level: str = "info") -> None:
        self.events.append((text, t_ns))

    def close(self, **_: Any) -> dict[str, object]:
        return {}


@pytest.mark.asyncio
async def test_the_monitor_records_only_what_came_from_the_keys_owner() -> None:
    sc = _scenario(3)
    rec = _Recorder()
    progress = PlainProgress(open("/dev/null", "w"))  # noqa: SIM115
    progress.start(10, "test")
    monitor = RunMonitor(3, 10, rec, progress, inbound=Inbound("coordinator", key=None),
                         run=RUN)
    r1, r2 = Outbound("robot/1", key=None), Outbound("robot/2", key=None)
    ctl = Control(step=0, robot=1, u=(0.0, 0.0), u_des=(0.0, 0.0))
    msg = ShareBundle.of([ShareRound(step=0, src=1, dst=0, history=((0, (0.0,)),), ack=-1,
                                     converged=(False,))])
    state = RobotState(step=0, t_s=0.0, robot=1, p=(0.0, 0.0), v=(0.0, 0.0))
    good = [(keys.robot_control(RUN, 1), r1.encode(ctl)),
            (keys.robot_admm_to(RUN, 1, [0]), r1.encode(msg)),
            (keys.robot_state(RUN, 1), r1.encode(state)),
            (keys.sim_tick(RUN), SIM.encode(_tick(sc, 0))),
            (keys.command(RUN, "goal"), Outbound("operator", key=None).encode(
                Command(name="goal", args={"goal_m": [1.0, 2.0]})))]
    bad = [(keys.robot_control(RUN, 2), r1.encode(ctl)),  # robot 1 on robot 2's key
           (keys.robot_control(RUN, 2), r2.encode(ctl)),  # body claims robot 1
           (keys.robot_admm_to(RUN, 1, [2]), r1.encode(msg)),  # to 0 on the key to 2
           (keys.robot_state(RUN, 2), r2.encode(state)),
           (keys.sim_tick(RUN), r1.encode(_tick(sc, 0))),
           (keys.sim_tick(RUN), SIM.encode(_view(sc, _tick(sc, 0), 1))),  # a view, moved
           (keys.command(RUN, "stop"), r1.encode(Command(name="stop"))),
           (keys.run_root(RUN) + "/elsewhere", r1.encode(ctl)),
           (keys.robot_telemetry(RUN, 1), b"\x93garbage")]
    for key, payload in good + bad:
        monitor.on_sample(key, payload, 0)
    assert rec.got == ["control", "admm", "tick", "command"]
    assert monitor.inbound.rejected == len(bad)
    monitor.on_liveliness(keys.alive(RUN, "robot", 1), True, 5)
    monitor.on_liveliness(keys.alive(RUN, "robot", 1), False, 123_456_789)
    assert rec.events[-1][1] == 123_456_789 and "lost" in rec.events[-1][0]
    assert monitor.lost_at_ns[("robot", "1")] == 123_456_789


@pytest.mark.asyncio
async def test_realtime_keeps_an_early_control_and_brakes_one_held_past_the_cap() -> None:
    """Robot 0 answers every even tick with a control for the *next* step (as a robot that
    took a slow sim for a missed tick, and then ignores that tick): it must take effect once
    that tick is out. Robot 1 answers tick 0 only: its control is held until it is older than
    the age cap, then it brakes."""
    sc = _scenario(2, "realtime", duration_s=0.8)
    sc = sc.model_copy(update={"robots": sc.robots.model_copy(update={
        "velocities_mps": [[0.0, 0.0], [1.0, 0.0]]})})
    sim, out = _sim(sc)
    loop = asyncio.get_running_loop()
    r0, r1 = Outbound("robot/0", key=None), Outbound("robot/1", key=None)

    class Ahead(_Answering):
        def on_tick(self, tick: Tick) -> None:
            if tick.final:
                return
            if tick.step % 2 == 0:
                early = Control(step=tick.step + 1, robot=0, u=(float(tick.step + 1), 0.0),
                                u_des=(0.0, 0.0))
                loop.call_soon(sim.on_control_payload, r0.encode(early),
                               keys.robot_control(RUN, 0))
            if tick.step == 0:
                once = Control(step=0, robot=1, u=(0.5, 0.0), u_des=(0.0, 0.0))
                loop.call_soon(sim.on_control_payload, r1.encode(once),
                               keys.robot_control(RUN, 1))

    out.listener = Ahead(sim, [])
    assert await asyncio.wait_for(sim.run(), 5.0) == "completed"
    ticks = {t.step: t for t in out.ticks}
    cap_steps = round(sim.age.cap_s / sc.dt_s)
    for k in range(2, sc.steps):
        u = np.asarray(ticks[k + 1].u_applied).reshape(2, 2)
        # Robot 0's control for step s arrived before tick s went out; it acts from t_{s+1}
        # (or later, when the sim was slow), never before its own tick.
        assert u[0, 0] <= k - 1
        if k >= 4:
            assert u[0, 0] >= 1, "an early control never took effect"
        age = k  # robot 1's only control is of step 0
        if age <= cap_steps:
            np.testing.assert_allclose(u[1], [0.5, 0.0])  # held
        else:
            v1 = ticks[k].velocities()[1]
            np.testing.assert_allclose(u[1], braking_mps2(v1, 2.8, 2.0))  # braked
    assert sim.counters.braked > 0 and sim.counters.stale >= sim.counters.braked


@pytest.mark.asyncio
async def test_the_sim_waits_for_its_robots_only_within_its_startup_bound() -> None:
    sc = _scenario(3)
    loop = asyncio.get_running_loop()
    sim = SimNode(sc, channel=ChannelModel(sc.network, sc.seed), outbox=_SimOutbox(),
                  inbound=Inbound("sim", key=None), loop=loop, run=RUN, startup_timeout_s=0.2)
    sim.on_liveliness(keys.alive(RUN, "robot", 1), True)  # robots 0 and 2 never come
    reason = await asyncio.wait_for(sim.run(), 10.0)
    assert reason == "robots [0, 2] did not join within 0.2 s"
