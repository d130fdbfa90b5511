"""The robot's step machine (``agent.step.RobotStep``) on a virtual clock: no event loop, no
wall time, so every timer is exercised exactly and nothing depends on how busy the machine
is. Missed samples, the others' states, round timeouts and deadlines, lost neighbours, the
sim's silence, orphans, deliveries after a commit, and a non-finite nominal."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from agent.hearing import Hearing
from agent.step import LOST_ONSET_SLACK_STEPS, MISSED_TICK_FACTOR, Phase, RobotStep
from protocol.channel import ChannelModel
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
from protocol.reach import SILENT_AFTER_S
from protocol.scenario import Scenario, parse_scenario
from tests.support import make_scenario, scenario_dict

DT = 0.05


def _scenario(n: int, mode: str = "lockstep", **over: object) -> Scenario:
    positions = np.array([[3.0 * i, 0.0] for i in range(n)])
    return make_scenario(n, 2, positions, mode=mode, duration_s=2.0, dt_s=DT, **over)


def _machine(sc: Scenario, i: int = 0) -> RobotStep:
    return RobotStep(i, sc, channel=ChannelModel(sc.network, sc.seed), orphan_grace_s=1.0)


def _tick(sc: Scenario, step: int, v: float = 0.0, age_bound_s: float = 0.0,
          final: bool = False) -> Tick:
    p, vel = sc.initial_state()
    return Tick(step=step, t_s=step * sc.dt_s, n_robots=sc.n_robots, dim=sc.dim, p=pack(p),
                v=pack(vel + v), age_bound_s=age_bound_s, final=final)


def _sample(sc: Scenario, robot: int, step: int, v: float = 0.0,
            age_bound_s: float = 0.0) -> Tick:
    """Robot ``robot``'s own sensor sample of ``step``."""
    return _tick(sc, step, v, age_bound_s).sensor_sample(robot)


def _state(sc: Scenario, robot: int, step: int, v: float = 0.0) -> RobotState:
    """Robot ``robot``'s own state of ``step``, as it sends it to the others."""
    p, vel = sc.initial_state()
    return RobotState(step=step, t_s=step * sc.dt_s, robot=robot, p=pack(p[robot]),
                      v=pack(vel[robot] + v))


def _of(outputs: list[object], kind: type) -> list:  # type: ignore[type-arg]
    """The outputs of ``kind``; for ``ShareRound`` every entry of every bundle, in order."""
    if kind is ShareRound:
        return [r for o in outputs if isinstance(o, ShareBundle) for r in o.rounds()]
    return [o for o in outputs if isinstance(o, kind)]


def test_a_missed_sample_is_planned_on_from_the_propagated_state_not_braked() -> None:
    sc = _scenario(3, "realtime")
    robot = _machine(sc)
    robot.liveliness("robot", "1", True, 0.0)
    robot.liveliness("robot", "2", True, 0.0)
    robot.liveliness("robot", "1", False, 0.0)  # its neighbours are gone: no rounds at step 0
    robot.liveliness("robot", "2", False, 0.0)
    robot.receive_tick(_sample(sc, 0, 0, v=0.4, age_bound_s=0.1), 0.0)
    out = robot.take_outputs()
    assert [s.step for s in _of(out, RobotState)] == [0]  # its own state, to the others
    assert [c.step for c in _of(out, Control)] == [0] and robot.phase is Phase.IDLE
    # Sample 1 never comes: at 1.5 dt the machine wants to run, and plans step 1 without it.
    due = robot.get_timer()
    assert due == pytest.approx(MISSED_TICK_FACTOR * DT)
    robot.handle_timer(due - 1e-6)
    assert not robot.take_outputs()  # not a moment early
    robot.handle_timer(due)
    out = robot.take_outputs()
    control = _of(out, Control)[0]
    assert control.step == 1 and control.status == "ok"  # a lost sample is not a brake
    assert robot.missed_ticks == 1 and not robot.machine.pairs
    braking = -sc.nominal.kd_per_s * np.array([0.4, 0.4])
    assert np.linalg.norm(np.asarray(control.u_des) - braking) > 0.1  # the formation's
    assert not _of(out, RobotState)  # no measured state to send
    withdrawals = _of(out, ShareRound)  # the lost neighbours are still told
    assert sorted(m.dst for m in withdrawals) == [1, 2]
    assert all(m.done and m.history == () for m in withdrawals)
    assert not _of(out, Telemetry)[-1].fallback
    # The late sample 1 changes nothing; sample 2 is a normal step.
    robot.receive_tick(_sample(sc, 0, 1), due + 0.001)
    assert not _of(robot.take_outputs(), Control)
    robot.receive_tick(_sample(sc, 0, 2), 2 * DT)
    controls = _of(robot.take_outputs(), Control)
    assert [c.step for c in controls] == [2] and controls[0].status == "ok"


def _alone_in_real_time() -> tuple[Scenario, RobotStep]:
    """Robot 0 of three in real time, its neighbours gone (every step's control goes out with
    its tick), after its sample of step 0."""
    sc = _scenario(3, "realtime")
    robot = _machine(sc)
    for other in ("1", "2"):
        robot.liveliness("robot", other, True, 0.0)
        robot.liveliness("robot", other, False, 0.0)
    robot.receive_tick(_sample(sc, 0, 0), 0.0)
    return sc, robot


def test_a_sim_clock_that_moved_once_costs_one_missed_tick_not_every_one() -> None:
    """The sim fell behind at step 0 and moved its clock: from tick 1 on every tick comes
    0.6 dt later than tick 0 promised. The first is missed (planned without it); then the
    robot keeps time from the ticks that do come, and takes every later one. (It used to keep
    its timer on tick 0's phase and planned all of them without their ticks: a run across
    namespaces on a loaded machine never moved.)"""
    sc, robot = _alone_in_real_time()
    late_s = 0.6 * DT
    statuses: dict[int, str] = {}
    for k in range(1, 30):
        arrival = k * DT + late_s
        while (due := robot.get_timer()) is not None and due <= arrival:
            robot.handle_timer(due)
        robot.receive_tick(_sample(sc, 0, k), arrival)
        for c in _of(robot.take_outputs(), Control):
            statuses.setdefault(c.step, c.status)
    assert robot.missed_ticks == 1, robot.missed_ticks
    assert all(statuses[k] == "ok" for k in range(1, 30)), statuses


def test_a_robot_that_got_ahead_during_a_stall_falls_back_into_step() -> None:
    """The sim stalls for three steps once (a busy machine) and then ticks on time again,
    each tick arriving a little after its slot. The robot plans the stalled steps without
    their samples (as it should), and then takes the samples again: a late tick moves its
    timer however many steps ahead the robot got. (It moved it only when one step ahead: two
    steps ahead, every later step was planned without its sample, from the robot's own
    propagated state, for the rest of the run.)"""
    sc, robot = _alone_in_real_time()
    stall_s, late_s = 3 * DT, 0.3 * DT
    missed_after_stall = None
    for k in range(1, 30):
        arrival = k * DT + stall_s + late_s
        while (due := robot.get_timer()) is not None and due <= arrival:
            robot.handle_timer(due)
        robot.receive_tick(_sample(sc, 0, k), arrival)
        robot.take_outputs()
        if k == 6:
            missed_after_stall = robot.missed_ticks
    assert missed_after_stall is not None and missed_after_stall >= 2  # the stall's steps
    assert robot.missed_ticks == missed_after_stall, robot.missed_ticks  # none after it


@pytest.mark.parametrize("gap_m, brakes", [(3.0, True), (200.0, False)], ids=["near", "far"])
def test_a_robot_silent_for_long_makes_its_neighbourhood_brake(gap_m: float,
                                                               brakes: bool) -> None:
    """Robot 1's states stop after step 0 while its token stays (a cut link). Up to
    ``SILENT_AFTER_S`` robot 0 plans on with the old state at its age; after it, robot 0
    brakes if robot 1 is near enough for a row to bind (``agent.step``'s half of the silence
    rule), and does not when it is too far away to matter."""
    # A lossy channel (never losing anything here): the scenario's own short timeouts.
    sc = make_scenario(2, 2, np.array([[0.0, 0.0], [gap_m, 0.0]]), mode="lockstep",
                       duration_s=2.0, dt_s=DT,
                       **{"network.all_links.drop_probability": 0.0001})
    robot = _machine(sc)
    robot.liveliness("robot", "1", True, 0.0)
    silent_steps = round(SILENT_AFTER_S / DT)
    statuses = _statuses(robot, sc, range(silent_steps + 3),
                         {0: lambda now: robot.receive_state(_state(sc, 1, 0), now)})
    assert all(statuses[k] != "brake" for k in range(1, silent_steps + 1)), statuses
    late = [statuses[k] for k in range(silent_steps + 1, silent_steps + 3)]
    assert all((status == "brake") is brakes for status in late), statuses


def _statuses(robot: RobotStep, sc: Scenario, steps: range,
              events: dict[int, Callable[[float], None]] | None = None) -> dict[int, str]:
    """Drive robot 0 through ``steps`` in lock-step (``events[k](now)`` just before sample
    k), every timer run as it falls due; each step's control status."""
    statuses: dict[int, str] = {}
    now = 0.0
    for k in steps:
        if events and k in events:
            events[k](now)
        robot.receive_tick(_sample(sc, 0, k), now)
        while not (controls := _of(robot.take_outputs(), Control)):
            due = robot.get_timer()
            assert due is not None
            now = max(now, due)
            robot.handle_timer(now)
        statuses[k] = controls[0].status
        now += DT
    return statuses


@pytest.mark.parametrize("cell, brakes", [((0, 0), True), ((2, 0), False), ((20, 0), False)],
                         ids=["near", "beyond-its-subscriptions", "far"])
def test_a_robot_present_near_that_it_cannot_hear_makes_it_brake(cell: tuple[int, int],
                                                                 brakes: bool) -> None:
    """Robot 1 holds a presence token in ``cell`` from step 0 and none of its states ever
    comes (a link cut from the start; robot 1 starts far away, so robot 0 does not wait for
    it). Robot 0 plans on for ``SILENT_AFTER_S``, then brakes while the token is in a cell it
    subscribes to, and stops braking once the token goes. A token elsewhere changes nothing:
    far away, or two cells off, within what a robot at the speed bound subscribes to but not
    robot 0 at rest, which would never hear a robot there, cut or not (it braked for good
    when tokens were near within the speed bound's cells)."""
    sc = _far_pair()
    assert robot_hears(sc, cell) is brakes
    hearing = Hearing.for_scenario(sc)
    at_speed_bound = (hearing.speed_bound_mps, 0.0)
    assert hearing.hears(sc.initial_state()[0][0], at_speed_bound, cell) is (cell != (20, 0))
    robot = _machine(sc)
    robot.liveliness("robot", "1", True, 0.0)
    silent_steps = round(SILENT_AFTER_S / DT)
    gone = silent_steps + 5
    statuses = _statuses(robot, sc, range(gone + 2), {
        0: lambda now: robot.presence(1, cell, 0, True),
        gone: lambda now: robot.presence(1, cell, 0, False)})
    assert all(statuses[k] != "brake" for k in range(silent_steps + 1)), statuses
    assert all((statuses[k] == "brake") is brakes for k in range(silent_steps + 1, gone)), \
        statuses
    assert all(statuses[k] != "brake" for k in range(gone, gone + 2)), statuses


@pytest.mark.parametrize("since", [0, 3])
@pytest.mark.parametrize("delay_steps", range(14))
def test_a_token_that_comes_late_counts_from_when_its_robot_moved(since: int,
                                                                   delay_steps: int) -> None:
    """Robot 1 moves into robot 0's cell at step ``since`` and none of its states ever comes;
    its token reaches robot 0 ``delay_steps`` steps late (zenoh-python calls each subscriber
    on a thread of its own: in CI one declared before a control came after the tick that
    control made).
    Robot 0 brakes from the step it would have on time, ``SILENT_AFTER_S`` after ``since``,
    or, once that step has passed, from the step the token comes."""
    sc = _far_pair()
    robot = _machine(sc)
    robot.liveliness("robot", "1", True, 0.0)
    silent_steps = round(SILENT_AFTER_S / DT)
    arrives = since + delay_steps
    steps = range(arrives + 3)
    statuses = _statuses(robot, sc, steps, {
        arrives: lambda now: robot.presence(1, (0, 0), since, True)})
    brakes_from = max(since + silent_steps + 1, arrives)
    assert [k for k in steps if statuses[k] == "brake"] == list(range(brakes_from,
                                                                       arrives + 3)), statuses


def _far_pair() -> Scenario:
    """Two robots 200 m apart on a grid (a coupling radius), no formation, over a channel
    that is lossy (the scenario's own short timeouts) but never loses anything here."""
    return make_scenario(2, 2, np.array([[0.0, 0.0], [200.0, 0.0]]), mode="lockstep",
                         duration_s=3.0, dt_s=DT, **{"coupling.radius_m": 2.5,
                                                     "formation.edges": [],
                                                     "network.all_links.drop_probability": 1e-4})


def robot_hears(sc: Scenario, cell: tuple[int, int]) -> bool:
    p0, v0 = sc.initial_state()
    return Hearing.for_scenario(sc).hears(p0[0], v0[0], cell)


def test_a_robot_heard_again_is_no_reason_to_brake() -> None:
    """Robot 1's token is in robot 0's cell and its states stop after step 0: robot 0 brakes
    once they have been missing for longer than ``SILENT_AFTER_S`` and stops braking at the
    first step after one comes again."""
    sc = _far_pair()
    robot = _machine(sc)
    robot.liveliness("robot", "1", True, 0.0)
    silent_steps = round(SILENT_AFTER_S / DT)
    back = silent_steps + 4

    def first(now: float) -> None:
        robot.presence(1, (0, 0), 0, True)
        robot.receive_state(_state(sc, 1, 0), now)

    statuses = _statuses(robot, sc, range(back + 2), {
        0: first, back: lambda now: robot.receive_state(_state(sc, 1, back - 1), now)})
    assert [k for k, s in statuses.items() if s == "brake"] == \
        list(range(silent_steps + 1, back)), statuses


def test_a_robot_named_as_unheard_by_a_robot_it_hears_brakes() -> None:
    """A one-way cut: robot 1 hears robot 0 but says (``RobotState.unheard``) that it cannot
    hear it. Robot 0 brakes while robot 1's newest state names it, and plans on once that
    state is older than ``SILENT_AFTER_S`` (robot 1's silence is then the other rule's) or a
    newer one no longer names it."""
    sc = _far_pair()
    robot = _machine(sc)
    robot.liveliness("robot", "1", True, 0.0)
    p, v = sc.initial_state()

    def state(step: int, unheard: tuple[int, ...]) -> Callable[[float], None]:
        said = RobotState(step=step, t_s=step * DT, robot=1, p=pack(p[1]), v=pack(v[1]),
                          unheard=unheard)
        return lambda now: robot.receive_state(said, now)

    silent_steps = round(SILENT_AFTER_S / DT)
    statuses = _statuses(robot, sc, range(silent_steps + 8), {
        0: state(0, ()), 2: state(2, (0,)), 4: state(4, (0,)), 6: state(6, ())})
    assert [k for k, s in statuses.items() if s == "brake"] == [2, 3, 4, 5], statuses
    aged = _statuses(_named_once(sc), sc, range(silent_steps + 4))
    assert [k for k, s in aged.items() if s == "brake"] == list(range(silent_steps + 1)), aged


def _named_once(sc: Scenario) -> RobotStep:
    """Robot 0 with robot 1's state of step 0, which names it, and nothing more of robot 1."""
    robot = _machine(sc)
    robot.liveliness("robot", "1", True, 0.0)
    p, v = sc.initial_state()
    robot.receive_state(RobotState(step=0, t_s=0.0, robot=1, p=pack(p[1]), v=pack(v[1]),
                                   unheard=(0,)), 0.0)
    return robot


def test_a_silent_neighbour_costs_a_round_timeout_then_the_deadline_commits() -> None:
    sc = _scenario(2, "lockstep", **{"network.all_links.drop_probability": 0.0001})
    robot = _machine(sc)
    timing = robot.timing  # lossy channel: the scenario's own timeouts
    assert timing.round_timeout_s == sc.admm.round_timeout_s
    robot.receive_tick(_sample(sc, 0, 0), 10.0)
    assert robot.phase is Phase.IDLE  # waiting for robot 1's state
    robot.receive_state(_state(sc, 1, 0), 10.0)  # it comes, but robot 1 sends no rounds
    out = robot.take_outputs()
    assert robot.phase is Phase.ROUNDS and len(_of(out, ShareRound)) == 1
    assert robot.get_timer() == pytest.approx(10.0 + timing.round_timeout_s)
    now = 10.0
    while robot.phase is Phase.ROUNDS:  # robot 1 never answers
        due = robot.get_timer()
        assert due is not None
        now = due
        robot.handle_timer(now)
    controls = _of(robot.take_outputs(), Control)
    assert len(controls) == 1 and controls[0].step == 0
    assert robot.round_timeouts >= 1
    assert now <= 10.0 + timing.step_deadline_s + 1e-9


def test_messages_after_a_commit_are_answered_with_done_and_no_new_ack() -> None:
    sc = _scenario(2, **{"network.all_links.drop_probability": 0.0001})  # 1 s deadlines
    r0, r1 = _machine(sc, 0), _machine(sc, 1)
    r0.receive_tick(_sample(sc, 0, 0), 0.0)
    r1.receive_tick(_sample(sc, 1, 0), 0.0)
    r1.receive_state(_state(sc, 0, 0), 0.0)
    r0.receive_state(_state(sc, 1, 0), 0.0)
    to_1 = _of(r0.take_outputs(), ShareRound)
    to_0 = _of(r1.take_outputs(), ShareRound)
    r1.handle_timer(r1.timing.step_deadline_s)  # robot 1 hits its deadline and commits
    assert _of(r1.take_outputs(), Control)
    acked_at_commit = set(r1.machine.pairs[0].computed)
    for msg in to_1:
        r1.receive_share(msg, 1.5)  # robot 0's round-0 message comes after the commit
    replies = _of(r1.take_outputs(), ShareRound)
    assert replies and all(m.done for m in replies)
    assert all(m.ack == -1 or m.ack in acked_at_commit for m in replies)
    assert r1.phase is Phase.IDLE and not _of(r1.take_outputs(), Control)
    for msg in to_0 + replies:
        r0.receive_share(msg, 1.5)
    assert _of(r0.take_outputs(), Control)  # robot 0 closes on robot 1's done


def test_a_lost_sim_then_ticks_again_brakes_to_rest_and_takes_replayed_steps_alone() -> None:
    sc = _scenario(2)
    robot = _machine(sc)
    robot.liveliness("sim", "0", True, 0.0)
    robot.receive_tick(_sample(sc, 0, 0, v=0.5), 0.0)
    robot.receive_state(_state(sc, 1, 0, v=0.5), 0.0)
    robot.take_outputs()
    robot.liveliness("sim", "0", False, 0.1)
    assert robot.phase is Phase.WAITING
    assert _of(robot.take_outputs(), Telemetry)[-1].waiting
    # The resumed sim replays step 0: taken alone (rows whole), braking to rest.
    robot.receive_tick(_sample(sc, 0, 0, v=0.5), 1.0)
    robot.receive_state(_state(sc, 1, 0, v=0.5), 1.0)
    out = robot.take_outputs()
    assert robot.phase is Phase.IDLE and not robot.machine.pairs
    assert [m.dst for m in _of(out, ShareRound) if m.done and m.history == ()] == [1]
    assert _of(out, Control)[0].status == "brake"


def test_no_tick_for_the_silence_bound_means_waiting() -> None:
    sc = _scenario(1)
    robot = _machine(sc)
    robot.receive_tick(_sample(sc, 0, 0), 0.0)
    robot.take_outputs()
    assert robot.get_timer() == pytest.approx(robot.timing.sim_silence_s)
    robot.handle_timer(robot.timing.sim_silence_s)
    assert robot.phase is Phase.WAITING


def test_the_coordinator_gone_past_grace_and_run_stops_the_robot_a_lapse_does_not() -> None:
    """A robot cut off for long must still be there to rejoin: it stops only once the
    coordinator has been gone for its grace plus the run's remaining time (2 s here)."""
    sc = _scenario(1)
    robot = _machine(sc)
    robot.liveliness("coordinator", "0", True, 0.0)
    robot.liveliness("coordinator", "0", False, 1.0)
    robot.liveliness("coordinator", "0", True, 1.5)  # the lease came back
    robot.handle_timer(10.0)
    assert robot.phase is not Phase.STOPPED
    robot.liveliness("coordinator", "0", False, 11.0)
    robot.handle_timer(11.0 + 1.0 + 2.0 - 1e-6)
    assert robot.phase is not Phase.STOPPED  # an 8 s partition or a lost lease: it waits
    robot.handle_timer(11.0 + 1.0 + 2.0)
    assert robot.phase is Phase.STOPPED
    assert robot.stop_reason == "coordinator left the run and the run's time is over"


def test_a_stop_command_and_a_final_tick_stop_the_machine() -> None:
    sc = _scenario(1)
    robot = _machine(sc)
    robot.receive_command(Command(name="stop"), "operator")
    assert robot.stopped and "operator" in robot.stop_reason
    other = _machine(sc)
    other.receive_tick(_tick(sc, 40, final=True).sensor_sample(0), 0.0)
    assert other.stopped and other.get_timer() is None


@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
def test_a_non_finite_nominal_brakes_and_reports_infeasible() -> None:
    data = scenario_dict(1, 2)
    sc = parse_scenario(data)
    robot = _machine(sc)
    # A gain overflow inside the nominal controller: inf * 0 is nan.
    robot.machine.scenario = sc.model_copy(update={"nominal": sc.nominal.model_copy(
        update={"kp_per_s2": float("inf")})})
    robot.receive_tick(_sample(sc, 0, 0, v=0.5), 0.0)
    control = _of(robot.take_outputs(), Control)[0]
    assert control.status == "infeasible"
    assert np.all(np.isfinite(control.u)) and np.all(np.isfinite(control.u_des))


def test_a_neighbour_that_leaves_while_its_state_is_awaited_is_not_waited_for() -> None:
    """Robot 0 waits for robot 1's state of the step; robot 1's token goes away (it crashed):
    robot 0 plans at once, taking robot 1 whole, instead of waiting out the state wait (a
    lock-step world would otherwise wait with it for the dead robot's restart)."""
    sc = _scenario(2, "lockstep", **{"network.all_links.drop_probability": 0.0001})
    robot = _machine(sc)
    robot.liveliness("robot", "1", True, 0.0)
    robot.receive_tick(_sample(sc, 0, 0), 0.0)
    robot.receive_state(_state(sc, 1, 0), 0.0)
    robot.take_outputs()
    robot.handle_timer(robot.timing.step_deadline_s)  # step 0 ends without robot 1's rounds
    robot.take_outputs()
    robot.receive_tick(_sample(sc, 0, 1), 1.0)
    assert robot.phase is Phase.IDLE and not _of(robot.take_outputs(), Control)  # waits
    robot.liveliness("robot", "1", False, 1.1)
    controls = _of(robot.take_outputs(), Control)
    assert [c.step for c in controls] == [1]


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_a_robot_seen_leaving_is_planned_as_braked_only_from_a_step_the_world_has_reached(
        mode: str) -> None:
    """Robot 1's token goes 3.2 steps after robot 0's tick of step 5 came. The world brakes a
    robot from the step after it saw its token go: robot 0 plans robot 1 as moving on until
    then (``agent.peers``), so the step it names must be one the world cannot have passed:
    in real time the tick's step moved on by the time since it came, plus the slack for the
    world seeing the token a step later; in lock-step the world waits for robot 0's control
    of step 5, so step 5 plus the slack."""
    sc = _scenario(2, mode)
    robot = _machine(sc)
    robot.liveliness("robot", "1", True, 0.0)
    t5 = 5 * DT
    robot.receive_tick(_sample(sc, 0, 5), t5)
    robot.receive_state(_state(sc, 1, 5), t5)
    robot.take_outputs()
    robot.liveliness("robot", "1", False, t5 + 3.2 * DT)
    ahead = 3 if mode == "realtime" else 0
    assert robot.lost_braked_from == {1: 5 + ahead + LOST_ONSET_SLACK_STEPS}
    robot.liveliness("robot", "1", True, t5 + 4 * DT)  # back: a fresh process
    assert robot.lost_braked_from == {}


def test_the_architecture_states_the_lost_onset_the_code_has() -> None:
    text = (Path(__file__).parents[3] / "docs" / "ARCHITECTURE.md").read_text()
    said = {1: "one step", 2: "two steps", 3: "three steps"}[LOST_ONSET_SLACK_STEPS]
    assert f"{said} past\n   the latest step the receiver knows the world to be in" in text
    assert "`agent.step.LOST_ONSET_SLACK_STEPS`" in text
