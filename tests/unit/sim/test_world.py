"""The world's rules without IO (``sim.world.SimWorld``): driven by hand on a virtual clock,
as the sim process's shell and the in-memory reference drive it."""

from __future__ import annotations

import numpy as np
import pytest

from protocol.channel import ChannelModel
from protocol.dynamics import braking_mps2, zoh_step
from protocol.messages import Control, Tick
from protocol.scenario import FixedLatency, LinkFaults, Scenario
from sim.checkpoint import Checkpoint
from sim.world import (
    FAILED_PREFIX,
    MISSED_STEPS_LIMIT,
    REFUSED_STEPS_LIMIT,
    Publish,
    SimWorld,
    Stepped,
)
from tests.support import make_scenario

DT = 0.05


def _scenario(mode: str = "lockstep", duration_s: float = 0.25) -> Scenario:
    positions = np.array([[0.0, 0.0], [3.0, 0.0]])
    sc = make_scenario(2, 2, positions, duration_s=duration_s, dt_s=DT)
    return sc.model_copy(update={"mode": mode, "robots": sc.robots.model_copy(update={
        "velocities_mps": [[0.0, 0.0], [0.5, 0.0]]})})


def _world(sc: Scenario, channel: ChannelModel | None = None,
           resume: Checkpoint | None = None) -> SimWorld:
    world = SimWorld(sc, channel=channel or ChannelModel(sc.network, sc.seed), resume=resume)
    for i in range(sc.n_robots):
        world.robot_alive(i, True, 0.0)
    return world


def _ticks(world: SimWorld) -> list[Tick]:
    return [out.tick for out in world.take_outputs() if isinstance(out, Publish)]


def _control(step: int, robot: int, u: tuple[float, float]) -> Control:
    return Control(step=step, robot=robot, u=u, u_des=u)


def test_lockstep_integrates_a_step_once_every_control_is_in() -> None:
    sc = _scenario()
    world = _world(sc)
    world.start(0.0)
    assert [t.step for t in _ticks(world)] == [0]
    world.receive_control(_control(0, 0, (1.0, 0.0)), 0.01)
    assert world.take_outputs() == [] and world.missing() == [1]
    world.receive_control(_control(0, 1, (0.0, -1.0)), 0.02)
    out = world.take_outputs()
    stepped = [o for o in out if isinstance(o, Stepped)]
    ticks = [o.tick for o in out if isinstance(o, Publish)]
    assert [s.step for s in stepped] == [0] and [t.step for t in ticks] == [1]
    p0, v0 = sc.initial_state()
    p1, v1 = zoh_step(p0, v0, np.array([[1.0, 0.0], [0.0, -1.0]]), DT)
    np.testing.assert_array_equal(ticks[0].positions(), p1)
    np.testing.assert_array_equal(ticks[0].velocities(), v1)
    assert world.step_timer_s() == pytest.approx(0.02 + world.lockstep_deadline_s)


def test_lockstep_a_lost_robot_is_not_waited_for_and_brakes() -> None:
    sc = _scenario()
    world = _world(sc)
    world.start(0.0)
    world.take_outputs()
    world.receive_control(_control(0, 0, (1.0, 0.0)), 0.01)
    world.robot_alive(1, False, 0.02)  # its token went: the step goes on without it
    out = world.take_outputs()
    stepped = next(o for o in out if isinstance(o, Stepped))
    np.testing.assert_allclose(stepped.u_applied_mps2[1],
                               braking_mps2(np.array([0.5, 0.0]), 2.8, 2.0))
    assert world.counters.braked == 1 and world.expected == {0}
    # The step and the next tick name it: what the record counts robot-step by robot-step.
    assert stepped.braked == (1,)
    assert next(o.tick for o in out if isinstance(o, Publish)).braked == (1,)


def test_lockstep_deadline_brakes_the_missing_and_ends_a_run_that_keeps_missing() -> None:
    sc = _scenario(duration_s=1.0)
    world = _world(sc)
    world.lockstep_deadline_s = 0.1
    world.start(0.0)
    for k in range(MISSED_STEPS_LIMIT):
        assert not world.finished
        world.receive_control(_control(k, 0, (0.0, 0.0)), world.step_timer_s() - 0.05)
        world.handle_timer(world.step_timer_s() - 1e-6)  # not yet
        assert world.step == k
        world.handle_timer(world.step_timer_s())
    assert world.end_reason.startswith(FAILED_PREFIX) and "robot 1 sent no valid control" \
        in world.end_reason
    assert world.counters.braked == MISSED_STEPS_LIMIT - 1


def test_lockstep_refused_controls_brake_at_once_and_end_the_run_when_they_go_on() -> None:
    sc = _scenario(duration_s=2.0)
    world = _world(sc)
    world.start(0.0)
    for k in range(REFUSED_STEPS_LIMIT):
        world.receive_control(_control(k, 0, (0.0, 0.0)), 0.0)
        world.refuse(1, k + 1, "non_finite", "a step ahead: not this step's", 0.0)
        assert world.step == k
        world.refuse(1, k, "non_finite", "u.0 is not a finite number", 0.0)
    assert world.end_reason.startswith(FAILED_PREFIX) and "robot 1's controls failed" \
        in world.end_reason
    assert world.counters.refused == REFUSED_STEPS_LIMIT - 1 == world.counters.braked


def test_realtime_latches_at_the_boundary_after_the_link_delay() -> None:
    sc = _scenario("realtime")
    # A delayed actuator link (the robot's own: network.actuator, not the network's faults).
    slow = sc.network.model_copy(update={"actuator": LinkFaults(latency=FixedLatency(ms=30.0))})
    world = _world(sc, ChannelModel(slow, sc.seed))
    world.start(10.0)  # any clock: boundaries at 10 + k dt
    assert [t.step for t in _ticks(world)] == [0]
    world.receive_control(_control(0, 0, (1.0, 0.0)), 10.01)  # reaches the sim at 10.04
    assert world.next_arrival_s() == pytest.approx(10.04)
    assert world.get_timer() == pytest.approx(10.04)
    world.handle_timer(10.04)
    assert world.next_arrival_s() is None and world.step == 0
    world.handle_timer(10.05)
    world.handle_timer(10.10)
    out = world.take_outputs()
    stepped = [o for o in out if isinstance(o, Stepped)]
    assert [s.step for s in stepped] == [0, 1]
    np.testing.assert_array_equal(stepped[0].u_applied_mps2, np.zeros((2, 2)))  # not yet
    np.testing.assert_array_equal(stepped[1].u_applied_mps2[0], [1.0, 0.0])
    assert world.counters.held == 1 and world.counters.late == 0  # held at boundary 2


@pytest.mark.parametrize("sends_first", [False, True])
def test_realtime_a_robot_without_a_control_of_its_own_brakes_from_its_velocity_each_step(
        sends_first: bool) -> None:
    """A robot that has no control of its own in effect (none yet, or none since it was lost
    and came back) gets the braking control of its velocity at every boundary: it comes to
    rest and stays there. A braking control kept from the step it was lost in would, once it
    stopped, drive it back the way it came at that acceleration for as long as no control
    came (a 50-robot real-time run on an overloaded machine drove a robot so into a resting
    one)."""
    sc = _scenario("realtime", duration_s=3.0)
    world = _world(sc)
    world.start(0.0)
    if sends_first:
        world.receive_control(_control(0, 1, (1.0, 0.0)), 0.01)  # speeds robot 1 up
    t = 0.0
    stepped: list[Stepped] = []
    for k in range(1, sc.steps):
        t = k * DT
        if k == 5:
            world.robot_alive(1, False, t - 0.01)  # its token went ...
        if k == 8:
            world.robot_alive(1, True, t - 0.01)  # ... and came back; no control since
        world.handle_timer(t)
        stepped += [o for o in world.take_outputs() if isinstance(o, Stepped)]
    assert len(stepped) == sc.steps - 1
    speeds = [float(s.v_mps[1][0]) for s in stepped]
    # Its one control acts from boundary 1 until its token goes; without it, braked at once.
    first_braked = 5 if sends_first else 1
    for s in stepped[first_braked:]:
        np.testing.assert_allclose(s.u_applied_mps2[1], braking_mps2(s.v_mps[1], 2.8, 2.0),
                                   err_msg=f"step {s.step}")
        assert s.braked == (0, 1), s.step  # and says so (robot 0 never sends a control)
    assert all(s.braked == (0,) for s in stepped[1:first_braked])  # its own control acted
    assert stepped[0].braked == ()  # step 0: every robot starts on the zero control
    assert all(v >= 0.0 for v in speeds), "robot 1 reversed"
    assert all(b <= a for a, b in zip(speeds[first_braked:], speeds[first_braked + 1:],
                                      strict=False))
    assert speeds[-1] < 1e-3


def test_realtime_a_world_run_late_moves_its_clock_instead_of_catching_up() -> None:
    sc = _scenario("realtime")
    world = _world(sc)
    world.start(0.0)
    world.handle_timer(0.3)  # boundary 1 was due at 0.05: the world paused with the sim
    assert world.counters.overruns == 1 and world.step == 1
    assert world.step_timer_s() == pytest.approx(0.35)


def test_a_resumed_tick_names_the_robots_braked_as_the_tick_it_repeats() -> None:
    sc = _scenario("realtime", duration_s=0.5)
    world = _world(sc)
    world.start(0.0)
    for k in range(3):  # robot 0 sends every step, robot 1 never
        world.receive_control(_control(k, 0, (0.1, 0.0)), k * DT + 0.01)
        world.handle_timer((k + 1) * DT)
    last = [o for o in world.take_outputs() if isinstance(o, Publish)][-1]
    assert last.tick.step == 3 and last.tick.braked == (1,)
    assert last.checkpoint is not None and last.checkpoint.braked == (1,)
    resumed = _world(sc, resume=last.checkpoint)
    resumed.start(5.0)
    assert [t.braked for t in _ticks(resumed)] == [(1,)]


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_a_world_resumed_from_a_checkpoint_goes_on_as_the_one_that_wrote_it(mode: str) -> None:
    sc = _scenario(mode, duration_s=0.5)

    def drive(world: SimWorld, first: int, t0: float) -> list[Tick]:
        ticks: list[Tick] = []
        world.start(t0)
        for k in range(first, sc.steps):
            ticks += _ticks(world)
            for i in range(sc.n_robots):
                world.receive_control(_control(k, i, (0.1 * k, -0.1 * i)), t0 + (k - first)
                                      * DT + 0.01)
            if mode == "realtime":
                world.handle_timer(t0 + (k - first + 1) * DT)
        return ticks + _ticks(world)

    whole = _world(sc)
    ticks = drive(whole, 0, 0.0)
    cut = _world(sc)
    cut.start(0.0)
    for k in range(3):
        for i in range(sc.n_robots):
            cut.receive_control(_control(k, i, (0.1 * k, -0.1 * i)), k * DT + 0.01)
        if mode == "realtime":
            cut.handle_timer((k + 1) * DT)
    checkpoint = [o for o in cut.take_outputs() if isinstance(o, Publish)][-1].checkpoint
    assert checkpoint is not None and checkpoint.step == 3
    resumed = _world(sc, resume=checkpoint)
    again = drive(resumed, 3, 7.0)  # a later clock: the checkpoint holds steps, not times
    assert resumed.counters.resumed == 1
    assert [t.step for t in again] == list(range(3, sc.steps + 1))
    for tick in again:  # the age bound starts afresh: the resumed sim measured no delay yet
        before = ticks[tick.step]
        assert (tick.p, tick.v, tick.u_applied, tick.final, tick.braked) == \
            (before.p, before.v, before.u_applied, before.final, before.braked)
