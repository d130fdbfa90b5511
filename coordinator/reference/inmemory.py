"""The in-memory reference: every robot's step machine and the sim's world, no Zenoh, no
processes, on a virtual clock.

Each robot is an ``agent.step.RobotStep`` and the sim a ``sim.world.SimWorld``: the very
machines the robot and sim processes run, so lock-step collection, the deadline, braking, the
real-time latch and age bound, refused controls and resuming from a checkpoint are one copy of
the rules. Every receiving end applies the seeded channel model itself
(``protocol.channel``), as in a run, so latency, drops, bursts, round timeouts, deadlines and
missed ticks behave as in a real run but reproducibly, and a real-time run with faults can be
replayed and debugged without processes.

Time: a discrete-event loop over the machines' timers (the world's: its controls in flight,
its lock-step deadline or next real-time boundary). At an instant shared with anything else
the world's step timer comes last: what arrives at a boundary is latched there. Messages with
no injected latency are delivered at once, in the order they were sent. By default computing
costs no virtual time, so what a step costs here is what the network costs; with ``compute``
(``ComputeCost``: measured CPU time, or a cost per ADMM round) each robot is busy while it
computes and its messages leave when it is done, which is what real processes at a given
latency do.

Process faults (``InMemoryFaults``), played as the launcher and the sim process see them: a
robot whose process dies (its token goes: the world brakes it, the others take it whole) and
optionally a restarted process of it, controls that fail the sim's checks (signed: refused and
braked at once; unsigned: dropped, so a lock-step world waits out its deadline), and a sim that
dies after writing a tick's checkpoint and is restarted from it (the robots wait, then brake to
rest). A run the world ends on an error of its own raises ``InMemoryRunFailed``.

Every commit's shares are checked against the other end's: ``RunRecord.share_violation_mps2``
is, per step, the worst amount by which a pair's two committed shares, or the committed controls
of two robots that both reported ``ok``, miss a collision row (0 when every row holds); a
control's miss within its commit slack (``Scenario.commit_slack_mps2``, which the row was built
to absorb) is no miss.
"""

from __future__ import annotations

import functools
import heapq
import itertools
import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from agent.admm import RobotAdmm, StepResult
from agent.hearing import PresenceToken
from agent.local_qp import COMMIT_FEASIBILITY_TOL_MPS2
from agent.rows import HeldRows
from agent.schedules import FormationSchedule
from agent.step import Output, RobotStep
from coordinator.reference.central import (
    active_collision_rows,
    build_problem,
    held_problem,
    joint_cost,
    optimality_gap,
    rows_cost,
    solve_central,
    solve_rows,
)
from coordinator.reference.compute import FREE, ComputeCost
from protocol.arrays import FloatArray
from protocol.channel import ChannelModel
from protocol.dynamics import segment_min_distance
from protocol.messages import Command, Control, RobotState, ShareBundle, Telemetry, Tick
from protocol.scenario import Scenario
from protocol.sensing import Sensors
from sim import checkpoint as ckpt
from sim.world import Publish, SimWorld, Stepped


class InMemoryRunFailed(RuntimeError):
    """The world ended the run on an error of its own (``sim.world``: a robot's controls
    refused, or missing by the deadline, too many steps running)."""



@dataclass
class RunRecord:
    """A run as arrays: states at every tick (T+1), controls per step (T)."""

    scenario: Scenario
    t: FloatArray
    p: FloatArray
    v: FloatArray
    u: FloatArray  # committed by the robots
    u_des: FloatArray
    rounds: NDArray[np.int64]
    primal_residual: FloatArray
    status: NDArray[np.str_]
    min_pair_distance: FloatArray  # per step, over the continuous segment
    active_collision_rows: NDArray[np.int64]
    optimality_gap: FloatArray  # to the full-information central QP; nan where not computed
    messages: dict[str, int] = field(default_factory=dict)
    wall_time_s: float = 0.0
    commands: tuple[Command, ...] = ()
    u_applied: FloatArray = field(default_factory=lambda: np.zeros(0))  # plus disturbance
    # Per step: worst miss of a collision row by committed shares or ok controls (m/s^2).
    share_violation_mps2: FloatArray = field(default_factory=lambda: np.zeros(0))
    # Real time: the sim's counters (held, braked, late, stale controls), as the sim process.
    sim_counts: dict[str, int] = field(default_factory=dict)
    # Per step and robot (T, N): the world gave the robot its braking control, for want of
    # one of its own (``sim.world.Stepped.braked``).
    sim_braked: NDArray[np.bool_] = field(default_factory=lambda: np.zeros((0, 0), dtype=bool))
    # Per step: this process's CPU time (s) for the step's iteration of the run loop (every
    # robot's machine and the sim's rules), without the bookkeeping after the loop, so
    # ``safeform bench`` can compare it with a distributed robot's CPU per step.
    step_cpu_s: FloatArray = field(default_factory=lambda: np.zeros(0))
    # Per step: the CPU time of that iteration inside OSQP's compiled calls, every robot's
    # (``agent.local_qp.SolveStats.native_cpu_s``): what the step would cost with no Python.
    solver_cpu_s: FloatArray = field(default_factory=lambda: np.zeros(0))
    # Per step: the gap to the central QP of the rows the robots held (``central.solve_held``,
    # like for like); nan where not computed or where a robot did not commit.
    held_gap: FloatArray = field(default_factory=lambda: np.zeros(0))
    # Per tick (T+1): the state-age bound it announced (s; real time, ``sim.age``; 0 in
    # lock-step and on the final tick).
    age_bound_s: FloatArray = field(default_factory=lambda: np.zeros(0))

    def final_goal_error_m(self) -> float:
        """See ``coordinator.analysis.summary.final_goal_error_m``."""
        from coordinator.analysis.summary import final_goal_error_m  # summary imports this module

        return final_goal_error_m(self.scenario, self.p[-1], self.commands)

    def formation_errors_m(self) -> FloatArray:
        """See ``coordinator.analysis.summary.formation_errors_m``."""
        from coordinator.analysis.summary import formation_errors_m

        return formation_errors_m(self.scenario, self.t, self.p, self.commands)



@dataclass
class _Commit:
    result: StepResult
    first: dict[int, bool]  # neighbour -> whether this robot is the pair's first end
    rows: dict[int, list[tuple[FloatArray, float]]]  # neighbour -> collision rows (g, b)
    agreed: dict[int, bool]  # neighbour -> whether the pair traded its rows (``agent.admm``)
    held: HeldRows  # every row the commit held (``agent.rows``), for the like-for-like gap
    status: str = ""  # the status the robot published with it (brake, fallback, ...)


@dataclass(frozen=True, slots=True)
class RobotLoss:
    """Robot ``robot``'s process dies just before tick ``at_step`` goes out (its token goes
    with it: the world brakes it, the others take its rows whole); with ``back_step``, a
    restarted process of it joins just before tick ``back_step`` goes out."""

    robot: int
    at_step: int
    back_step: int | None = None


@dataclass(frozen=True, slots=True)
class RefusedControls:
    """Robot ``robot``'s controls of steps ``from_step..to_step`` fail the sim's checks (a
    non-finite number). ``signed``: the run has a key, so a lock-step world refuses them and
    brakes the robot at once; unsigned (or real time) they are only dropped and counted."""

    robot: int
    from_step: int
    to_step: int
    signed: bool = True


@dataclass(frozen=True, slots=True)
class SimCrash:
    """The sim dies after writing tick ``at_step``'s checkpoint, before publishing it; a
    restarted sim resumes from that checkpoint ``down_s`` later (``sim.checkpoint``)."""

    at_step: int
    down_s: float


@dataclass(frozen=True, slots=True)
class InMemoryFaults:
    """Process faults of an in-memory run, on top of the channel model's link faults."""

    robots: tuple[RobotLoss, ...] = ()
    refused: tuple[RefusedControls, ...] = ()
    sim_crashes: tuple[SimCrash, ...] = ()

    def __bool__(self) -> bool:
        return bool(self.robots or self.refused or self.sim_crashes)


def _solves(robot: RobotStep) -> int:
    return robot.machine.local.stats.solves + robot.machine.commit_qp.stats.solves


_Call = Callable[[RobotStep, float], None]


class InMemoryWorld:
    """The robots' step machines and the sim's world on one virtual clock (see the module
    docstring)."""

    def __init__(self, scenario: Scenario, channel: ChannelModel, *,
                 max_rounds: int | None = None, realtime: bool = False,
                 faults: InMemoryFaults = InMemoryFaults(),
                 commands: Sequence[Command] = (), seed: int | None = None,
                 steps: int | None = None, compute: ComputeCost = FREE) -> None:
        """``seed`` (default the scenario's) draws the world's disturbance; ``steps``
        (default the scenario's) is how many steps the world runs; ``compute``: what a
        robot's computing costs (``ComputeCost``)."""
        self.scenario = scenario
        self.channel = channel
        self.realtime = realtime
        self.faults = faults
        self.commands = tuple(commands)
        self.run_scenario = scenario.model_copy(update={"mode": "realtime" if realtime
                                                        else "lockstep"})
        self.max_rounds = max_rounds
        self.compute = compute
        self._charging = bool(compute)  # asked once: every entry a robot handles asks
        n_robots = scenario.n_robots
        self._busy_until = [0.0] * n_robots  # charged computing: when each robot is free
        self._deferred: list[deque[_Call]] = [deque() for _ in range(n_robots)]
        # Charged computing: outputs leaving when their computing is done (at, order, them).
        self._released: list[tuple[float, int, list[Output]]] = []
        self._order = itertools.count()
        self.charged_s = 0.0  # the computing charged, every robot's (s of virtual time)
        # Charged computing on shared cores: when each core is next free (a heap).
        self._cores_free_at = [0.0] * (compute.cores or 0)
        self._world_scenario = self.run_scenario.model_copy(update={
            "seed": scenario.seed if seed is None else seed})
        self._world_steps = steps
        self.commits: dict[int, dict[int, _Commit]] = {}  # step -> robot -> commit
        n = scenario.n_robots
        self.robots = [self._new_robot(i, channel) for i in range(n)]
        self.retired: list[RobotStep] = []  # machines of robots whose process died
        self.down: set[int] = set()  # robots whose process is gone
        self.down_at: dict[int, frozenset[int]] = {}  # step -> robots down at its tick
        self.age_bound_s: dict[int, float] = {}  # step -> the bound its tick announced
        self.now = 0.0
        self.telemetry: list[Telemetry] = []
        self.rejected = 0  # controls the sim refused or dropped as failing its checks
        # (destination, message): bundles to their partners, states to every other robot.
        self._inflight: deque[tuple[int, ShareBundle | RobotState]] = deque()
        # Each robot's presence token (``agent.hearing.PresenceToken``), seen by every robot.
        self._tokens: dict[int, PresenceToken] = {}
        self.sensors = Sensors(scenario.obstacles, scenario.fleet().sensing_range_m)
        self.world = self._new_world(channel, None)
        self.stepped: dict[int, Stepped] = {}
        # At each step's integration: this process's CPU time and OSQP's (s), cumulative.
        self._cpu_at: dict[int, tuple[float, float]] = {}
        self._cpu_start = (time.process_time(), self.solver_cpu_s())
        self.final: Tick | None = None
        self._checkpoint: ckpt.Checkpoint | None = None
        self._sim_restart_at: float | None = None  # a crashed sim comes back then
        self._crashed: set[int] = set()  # the SimCrash entries already played (by index)
        for i, robot in enumerate(self.robots):
            self._hear_everyone(robot, i)

    def _new_robot(self, robot: int, channel: ChannelModel) -> RobotStep:
        machine = RobotStep(robot, self.run_scenario, channel=channel,
                            max_rounds=self.max_rounds, on_commit=self._record_commit)
        for cmd in self.commands:
            refused = machine.machine.apply_command(cmd)
            if refused:
                raise ValueError(f"command {cmd.name}: {refused}")
        return machine

    def _new_world(self, channel: ChannelModel, resume: ckpt.Checkpoint | None) -> SimWorld:
        world = SimWorld(self._world_scenario, channel=channel, run="inmemory", resume=resume,
                         steps=self._world_steps)
        for i in range(self.scenario.n_robots):
            if i not in self.down:
                world.robot_alive(i, True, self.now)
        return world

    def _hear_everyone(self, robot: RobotStep, i: int) -> None:
        """A robot's liveliness watch sees the tokens present: the sim's and the others'."""
        robot.liveliness("sim", "0", True, self.now)
        for j in range(len(self.robots)):
            if j != i and j not in self.down:
                robot.liveliness("robot", str(j), True, self.now)
        for token in self._tokens.values():
            robot.presence(token.robot, token.cell, token.since_step, True)

    def braking(self, robot: int, v: FloatArray) -> FloatArray:
        """The world's braking control of ``robot`` (m/s^2, within its own bound)."""
        return self.world.braking(robot, v)

    def _record_commit(self, machine: RobotAdmm, result: StepResult) -> None:
        rows = {j: [(r.g, r.b) for r in pair.rows if r.kind == "collision"]
                for j, pair in machine.pairs.items()}
        first = {j: pair.first for j, pair in machine.pairs.items()}
        agreed = {j: pair.agreed and not pair.disagreed for j, pair in machine.pairs.items()}
        self.commits.setdefault(result.step, {})[machine.robot] = _Commit(
            result, first, rows, agreed, machine.held_rows())

    # ------------------------------------------------------------------ routing

    def _route(self, robot: RobotStep) -> None:
        self._route_outputs(robot.take_outputs())

    def _call(self, i: int, call: _Call) -> None:
        """Robot ``i`` handles one entry now; its outputs go out when its computing is done
        (at once when computing costs nothing; while it is busy the entry waits)."""
        robot = self.robots[i]
        if not self._charging:
            call(robot, self.now)
            self._route(robot)
            return
        if self._busy_until[i] > self.now or self._deferred[i]:
            self._deferred[i].append(call)
            return
        self._charged(i, call)

    def _charged(self, i: int, call: _Call) -> None:
        robot = self.robots[i]
        solves, cpu0_s = _solves(robot), time.thread_time()
        call(robot, self.now)
        outputs = robot.take_outputs()
        cost_s = self.compute.charge_s(time.thread_time() - cpu0_s, _solves(robot) - solves)
        if cost_s <= 0.0:
            self._route_outputs(outputs)
            return
        self.charged_s += cost_s
        start_s = self.now
        if self._cores_free_at:  # the first core free, if none is now
            start_s = max(start_s, heapq.heappop(self._cores_free_at))
            heapq.heappush(self._cores_free_at, start_s + cost_s)
        self._busy_until[i] = start_s + cost_s
        heapq.heappush(self._released, (start_s + cost_s, next(self._order), outputs))

    def _run_charged_work(self) -> None:
        """Charged computing: the outputs whose computing is done, and the entries waiting
        for a robot that is free again."""
        while self._released and self._released[0][0] <= self.now:
            _, _, outputs = heapq.heappop(self._released)
            self._route_outputs(outputs)
            self._drain()
        for i in self._live():
            while self._deferred[i] and self._busy_until[i] <= self.now:
                self._charged(i, self._deferred[i].popleft())
                self._drain()

    def _route_outputs(self, outputs: Sequence[Output]) -> None:
        for out in outputs:
            if isinstance(out, ShareBundle):
                self._inflight.extend((dst, out) for dst in out.destinations())
            elif isinstance(out, RobotState):
                self._inflight.extend((dst, out) for dst in range(len(self.robots))
                                      if dst != out.robot)
            elif isinstance(out, PresenceToken):
                self._hold_token(out)
            elif isinstance(out, Control):
                commit = self.commits.get(out.step, {}).get(out.robot)
                if commit is not None and not commit.status:
                    commit.status = out.status
                self._to_sim(out)
            else:
                self.telemetry.append(out)

    def _hold_token(self, token: PresenceToken) -> None:
        """A robot holds a new presence token and gives up its old one (declared first, as
        ``agent.node`` does): every other live robot sees both changes at once."""
        old = self._tokens.get(token.robot)
        self._tokens[token.robot] = token
        for i in self._live():
            if i != token.robot:
                self.robots[i].presence(token.robot, token.cell, token.since_step, True)
                if old is not None:
                    self.robots[i].presence(old.robot, old.cell, old.since_step, False)

    def _to_sim(self, ctl: Control) -> None:
        """A control reaches the sim (real time: the world's link takes it from here)."""
        if self._sim_restart_at is not None:
            return  # the sim is down: nobody hears it
        for refused in self.faults.refused:
            if refused.robot == ctl.robot and refused.from_step <= ctl.step <= refused.to_step:
                self.rejected += 1
                if refused.signed:
                    self.world.refuse(ctl.robot, ctl.step, "non_finite",
                                      "injected by the in-memory run", self.now)
                return
        self.world.receive_control(ctl, self.now)

    def _drain(self) -> None:
        inflight, down = self._inflight, self.down
        while inflight:
            dst, msg = inflight.popleft()
            if dst in down:
                continue  # its process is gone
            if not self._charging:
                # ``_call`` without its wrapping: this runs once per message and recipient.
                robot = self.robots[dst]
                if isinstance(msg, RobotState):
                    robot.receive_state(msg, self.now)
                else:
                    robot.receive_share(msg, self.now)
                self._route(robot)
            elif isinstance(msg, RobotState):
                self._call(dst, functools.partial(_receive_state, msg))
            else:
                self._call(dst, functools.partial(_receive_share, msg))

    def _live(self) -> list[int]:
        return [i for i in range(len(self.robots)) if i not in self.down]

    def _next_event(self) -> tuple[float, bool] | None:
        """The next event's time, and whether it is the world's step timer (which, at an
        instant shared with anything else, comes last: what arrives at a boundary is
        latched there)."""
        times = []
        for i in self._live():
            timer = self.robots[i].get_timer()
            if timer is not None:
                times.append(max(timer, self._busy_until[i]))
            if self._deferred[i]:
                times.append(self._busy_until[i])
        if self._released:
            times.append(self._released[0][0])
        arrival = self.world.next_arrival_s()
        if arrival is not None:
            times.append(arrival)
        if self._sim_restart_at is not None:
            times.append(self._sim_restart_at)
        other = min(times) if times else None
        step = None if self._sim_restart_at is not None else self.world.step_timer_s()
        if step is not None and (other is None or step < other):
            return step, True
        return None if other is None else (other, False)

    def run(self, *, until_s: float = math.inf, to_end: bool = True) -> None:
        """Run every event, earliest first: while the world is not finished (``to_end``), or
        up to ``until_s`` (virtual; the clock is then there)."""
        if not self.world.started and self._sim_restart_at is None:
            self.world.start(self.now)  # every robot is there from the start
        self._flush_world()
        while not (to_end and self.world.finished and self._sim_restart_at is None):
            event = self._next_event()
            if event is None or event[0] > until_s:
                break
            at, is_step = event
            self.now = max(self.now, at)
            if is_step:
                self.world.handle_timer(self.now)
            elif self._sim_restart_at is not None and self._sim_restart_at <= self.now:
                self._restart_sim()
            else:
                self.world.deliver_arrivals(self.now)
                self._run_charged_work()
                for i in self._live():
                    timer = self.robots[i].get_timer()
                    if timer is not None and timer <= self.now \
                            and self._busy_until[i] <= self.now and not self._deferred[i]:
                        self._call(i, _handle_timer)
                        self._drain()
            self._flush_world()
        if math.isfinite(until_s):
            self.now = max(self.now, until_s)

    def _flush_world(self) -> None:
        """Carry out what the world asked for: record its steps, publish its ticks."""
        while outputs := self.world.take_outputs():
            for out in outputs:
                if isinstance(out, Stepped):
                    self.stepped[out.step] = out
                    self._cpu_at[out.step] = (time.process_time(), self.solver_cpu_s())
                elif out.tick.final:
                    self.final = out.tick  # the robots need not see it: the run is over
                elif not self._tick_goes_out(out):
                    return

    def _tick_goes_out(self, out: Publish) -> bool:
        """Tick ``out`` goes out (the process faults due at it first); False when the sim
        died instead."""
        step = out.tick.step
        self._checkpoint = out.checkpoint
        for index, crash in enumerate(self.faults.sim_crashes):
            if crash.at_step == step and index not in self._crashed:
                self._crash_sim(index, crash)
                return False
        for loss in self.faults.robots:
            if loss.at_step == step and loss.robot not in self.down:
                self._lose_robot(loss.robot)
            elif loss.back_step == step and loss.robot in self.down:
                self._restart_robot(loss.robot)
        self.down_at[step] = frozenset(self.down)
        self.age_bound_s[step] = out.tick.age_bound_s
        for i in self._live():
            self._call(i, functools.partial(_receive_tick, self.sensors.sample(out.tick, i)))
            self._drain()
        return True

    # ------------------------------------------------------------------ process faults

    def _lose_robot(self, lost: int) -> None:
        self.down.add(lost)
        self.world.robot_alive(lost, False, self.now)
        token = self._tokens.pop(lost, None)  # its tokens go with its process
        for i in self._live():
            if token is not None:
                self.robots[i].presence(token.robot, token.cell, token.since_step, False)
        for i in self._live():
            self._call(i, functools.partial(_liveliness, "robot", str(lost), False))
            self._drain()

    def _restart_robot(self, back: int) -> None:
        """A fresh process of ``back`` (its own channel model, as a new process draws)."""
        self.retired.append(self.robots[back])
        self.down.discard(back)
        fresh = self._new_robot(back, ChannelModel(self.channel.network, self.channel.seed))
        self.robots[back] = fresh
        self._hear_everyone(fresh, back)
        self.world.robot_alive(back, True, self.now)
        for i in self._live():
            if i != back:
                self.robots[i].liveliness("robot", str(back), True, self.now)

    def _crash_sim(self, index: int, crash: SimCrash) -> None:
        self._crashed.add(index)
        self.world.take_outputs()  # nothing more of the dead sim goes out
        self._sim_restart_at = self.now + crash.down_s
        for i in self._live():
            self._call(i, functools.partial(_liveliness, "sim", "0", False))
            self._drain()

    def _restart_sim(self) -> None:
        """A fresh sim process resumes from the last checkpoint (its own channel model)."""
        assert self._checkpoint is not None
        self._sim_restart_at = None
        self.world = self._new_world(ChannelModel(self.channel.network, self.channel.seed),
                                     self._checkpoint)
        for i in self._live():
            self._call(i, functools.partial(_liveliness, "sim", "0", True))
            self._drain()
        self.world.start(self.now)

    def _per_step(self, n_steps: int, which: int) -> FloatArray:
        out = np.zeros(n_steps)
        before = self._cpu_start[which]
        for k in range(n_steps):
            now = self._cpu_at[k][which]
            out[k], before = now - before, now
        return out

    def step_cpu_s(self, n_steps: int) -> FloatArray:
        """Per step: this process's CPU time (s) from the previous step's integration to this
        one's (every robot's machine and the world's rules)."""
        return self._per_step(n_steps, 0)

    def step_solver_cpu_s(self, n_steps: int) -> FloatArray:
        """Per step, the same window's CPU time inside OSQP's compiled calls."""
        return self._per_step(n_steps, 1)

    def solver_cpu_s(self) -> float:
        """CPU time (s) every robot's QPs have spent inside OSQP's compiled calls so far."""
        return sum(r.machine.local.stats.native_cpu_s + r.machine.commit_qp.stats.native_cpu_s
                   for r in [*self.robots, *self.retired])

    # ------------------------------------------------------------------ checks

    def share_violation_mps2(self, step: int) -> float:
        """Worst miss (m/s^2, 0 if none) of a collision row at ``step``. A pair that traded
        its rows at both ends: its two committed shares out of order, or the committed
        controls of two ``ok`` robots off the row. Any other pair (its ends built other rows,
        or one took them whole): the controls of two ``ok`` robots off the rows of *both*
        ends (one end's rows kept is the pair kept, ``agent.admm``). The controls are allowed
        both ends' commit slack: the rows ask that much more of them."""
        commits = self.commits.get(step, {})
        allowed = 2.0 * self.scenario.commit_slack_mps2()
        worst = 0.0
        for i, ci in commits.items():
            for j, first in ci.first.items():
                cj = commits.get(j)
                if not first or cj is None or i not in cj.first:
                    continue  # each pair once, from its first end, when both ends committed
                both_ok = ci.result.status == "ok" and cj.result.status == "ok"
                du = ci.result.u - cj.result.u
                if ci.agreed[j] and cj.agreed[i]:
                    ti, tj = ci.result.shares[j], cj.result.shares[i]
                    n_coll = len(ci.rows[j])
                    if n_coll:
                        worst = max(worst, float(np.max(tj[:n_coll] - ti[:n_coll])))
                    if both_ok:
                        worst = max(worst, _row_miss(ci.rows[j], du, allowed))
                elif both_ok and ci.rows[j] and cj.rows[i]:
                    worst = max(worst, min(_row_miss(ci.rows[j], du, allowed),
                                           _row_miss(cj.rows[i], du, allowed)))
        return max(worst, 0.0)


def _receive_tick(tick: Tick, robot: RobotStep, now: float) -> None:
    robot.receive_tick(tick, now)


def _receive_state(state: RobotState, robot: RobotStep, now: float) -> None:
    robot.receive_state(state, now)


def _receive_share(bundle: ShareBundle, robot: RobotStep, now: float) -> None:
    robot.receive_share(bundle, now)


def _handle_timer(robot: RobotStep, now: float) -> None:
    robot.handle_timer(now)


def _liveliness(role: str, ident: str, alive: bool, robot: RobotStep, now: float) -> None:
    robot.liveliness(role, ident, alive, now)


def _row_miss(rows: list[tuple[FloatArray, float]], du: FloatArray,
              allowed_mps2: float) -> float:
    """How far (m/s^2) ``g.(u_i - u_j) >= b`` misses for the worst of ``rows``, beyond the
    commit's feasibility tolerance and ``allowed_mps2`` (the two ends' commit slack; <= 0:
    every row holds)."""
    return max((b - float(g @ du) - COMMIT_FEASIBILITY_TOL_MPS2 - allowed_mps2
                for g, b in rows), default=0.0)


def run_inmemory(scenario: Scenario, *, max_rounds: int | None = None,
                 compare_central: bool = False, seed: int | None = None,
                 channel: ChannelModel | None = None, steps: int | None = None,
                 commands: Sequence[Command] = (), realtime: bool | None = None,
                 compare_held: bool = False,
                 faults: InMemoryFaults = InMemoryFaults(),
                 compute: ComputeCost = FREE) -> RunRecord:
    """Run ``scenario`` end to end in one process; deterministic for a given seed.

    ``realtime``: simulated real time (default: the scenario's mode). ``commands`` are runtime
    formation/goal commands (each names its ``at_step``), delivered to every robot before the
    run starts, as a reliable command channel would. ``faults``: robots lost (and restarted),
    controls refused, sim crashes resumed from their checkpoint. ``compute``: what a robot's
    computing costs in virtual time (``ComputeCost``; default nothing). ``compare_central``: every
    step's gap to the full-information central QP and to the QP of the rows the robots held
    (``held_gap``); ``compare_held``: the latter alone."""
    wall0 = time.perf_counter()
    n, dim, dt = scenario.n_robots, scenario.dim, scenario.dt_s
    n_steps = scenario.steps if steps is None else steps
    run_seed = scenario.seed if seed is None else seed
    channel = channel or ChannelModel(scenario.network, run_seed)
    is_realtime = scenario.mode == "realtime" if realtime is None else realtime
    world = InMemoryWorld(scenario, channel, max_rounds=max_rounds, realtime=is_realtime,
                          faults=faults, commands=commands, seed=run_seed, steps=n_steps,
                          compute=compute)
    schedule = FormationSchedule(scenario)
    for cmd in commands:
        schedule.apply_command(cmd.name, dict(cmd.args), scenario.dt_s)
    world.run(to_end=True)
    if is_realtime:  # the last step's commits (they come after its tick, by the tick latency)
        world.run(to_end=False, until_s=((n_steps - 1) * dt + dt - 1e-12) + dt)
    ended = world.world.end_reason
    if ended != "completed":
        raise InMemoryRunFailed(ended)
    us, udes = np.zeros((n_steps, n, dim)), np.zeros((n_steps, n, dim))
    rounds = np.zeros((n_steps, n), dtype=np.int64)
    primal = np.zeros((n_steps, n))
    status = np.empty((n_steps, n), dtype="<U10")
    dmin = np.zeros(n_steps)
    active = np.zeros(n_steps, dtype=np.int64)
    gaps = np.full(n_steps, np.nan)
    held_gaps = np.full(n_steps, np.nan)
    violations = np.zeros(n_steps)
    stepped = [world.stepped[k] for k in range(n_steps)]
    ps = [s.p_m for s in stepped]
    vs = [s.v_mps for s in stepped]
    assert world.final is not None
    ps.append(np.asarray(world.final.p, dtype=np.float64).reshape(n, dim))
    vs.append(np.asarray(world.final.v, dtype=np.float64).reshape(n, dim))
    applied = np.stack([s.u_applied_mps2 for s in stepped]) if n_steps else \
        np.zeros((0, n, dim))
    sim_braked = np.zeros((n_steps, n), dtype=bool)
    for k, s in enumerate(stepped):
        sim_braked[k, list(s.braked)] = True
    for k in range(n_steps):
        dmin[k] = segment_min_distance(ps[k], vs[k], applied[k], dt) if n > 1 else np.inf
        commits = world.commits.get(k, {})
        down = world.down_at.get(k, frozenset())
        for i in range(n):
            c = commits.get(i)
            if c is None:  # real time: the robot never committed this step (a skipped tick);
                # a robot whose process was gone: no control at all
                us[k, i], udes[k, i] = applied[k, i], applied[k, i]
                status[k, i] = "missing" if i in down else "held"
                continue
            us[k, i], udes[k, i] = c.result.u, c.result.u_des
            rounds[k, i], primal[k, i] = c.result.rounds, c.result.primal_residual_mps2
            status[k, i] = c.status or c.result.status  # its control still on its way
        violations[k] = world.share_violation_mps2(k)
        problem = build_problem(scenario, k * dt, ps[k], vs[k], schedule)
        active[k] = active_collision_rows(problem)
        if compare_central:
            central = solve_central(scenario, problem)
            cost = joint_cost(us[k], problem, scenario.safety.formation_slack_weight)
            gaps[k] = optimality_gap(cost, central.cost)
        if (compare_central or compare_held) and len(commits) == n:
            held_gaps[k] = _held_gap(scenario, us[k], [commits[i] for i in range(n)])
    machines = [*world.robots, *world.retired]
    sent = sum(r.sent for r in machines)
    received = sum(r.received for r in machines)
    counts = world.world.counters
    dropped = sum(r.dropped for r in machines) + counts.dropped_injected
    sim_counts = {"held": counts.held, "braked": counts.braked,
                  "late": counts.late, "stale": counts.stale} if is_realtime else {}
    if faults:
        sim_counts |= {"held": counts.held, "braked": counts.braked, "late": counts.late,
                       "stale": counts.stale, "refused": counts.refused,
                       "resumed": counts.resumed, "rejected": world.rejected}
    return RunRecord(
        scenario=scenario, t=np.arange(n_steps + 1, dtype=np.float64) * dt,
        p=np.stack(ps), v=np.stack(vs),
        u=us, u_des=udes, rounds=rounds, primal_residual=primal, status=status,
        min_pair_distance=dmin, active_collision_rows=active, optimality_gap=gaps,
        messages={"sent": sent, "received": received, "dropped_injected": dropped},
        wall_time_s=time.perf_counter() - wall0, u_applied=applied, commands=tuple(commands),
        share_violation_mps2=violations, sim_counts=sim_counts, sim_braked=sim_braked,
        step_cpu_s=world.step_cpu_s(n_steps), held_gap=held_gaps,
        solver_cpu_s=world.step_solver_cpu_s(n_steps),
        age_bound_s=np.array([world.age_bound_s.get(k, 0.0) for k in range(n_steps)] + [0.0]),
    )


def _held_gap(scenario: Scenario, u: FloatArray, commits: list[_Commit]) -> float:
    """The committed joint control's gap to the central QP of what the robots held."""
    problem = held_problem([c.held for c in commits])
    central = solve_rows(scenario, problem)
    cost = rows_cost(u, problem, scenario.safety.formation_slack_weight)
    return optimality_gap(cost, central.cost)
