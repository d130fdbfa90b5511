"""The in-memory reference: every robot's step machine and the sim's rules, no Zenoh, no
processes, on a virtual clock.

Each robot is an ``agent.step.RobotStep``, the very machine a robot process runs; the sim is
reproduced here with the sim process's own rules (lock-step collection with braking for a
missing control; in real time ``sim.latch`` at tick boundaries with ``sim.age``'s bound).
Every receiving end applies the seeded channel model itself (``protocol.channel``), as in a run, so
latency, drops, bursts, round timeouts, deadlines and missed ticks behave as in a real run but
reproducibly, and a real-time run with faults can be replayed and debugged without processes.

Time: a discrete-event loop over the machines' timers, the sim's pending controls and, in real
time, the tick boundaries ``k dt``. Computing costs no virtual time, so what a step costs here
is what the network costs. Messages with no injected latency are delivered at once, in the
order they were sent.

Lock-step: tick k goes to every robot; the sim integrates once every robot's control of step k
arrived, or at ``LOCKSTEP_DEADLINE_FACTOR`` times the robots' step deadline (virtual), braking
a missing one. Real time: tick k goes out at ``k dt``; controls reach the sim over the link
``robot/i -> sim`` and are latched at the next boundary.

Every commit's shares are checked against the other end's: ``RunRecord.share_violation_mps2``
is, per step, the worst amount by which a pair's two committed shares, or the committed controls
of two robots that both reported ``ok``, miss a collision row (0 when every row holds).
"""

from __future__ import annotations

import functools
import heapq
import itertools
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from agent.admm import RobotAdmm, StepResult
from agent.local_qp import COMMIT_FEASIBILITY_TOL_MPS2
from agent.rows import HeldRows
from agent.schedules import FormationSchedule
from agent.step import RobotStep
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
from protocol.arrays import FloatArray
from protocol.channel import DETERMINISTIC_STEP_DEADLINE_S, ChannelModel, is_deterministic
from protocol.dynamics import braking_mps2, disturbance_mps2, segment_min_distance, zoh_step
from protocol.messages import Command, Control, RobotState, ShareBundle, Telemetry, Tick, pack
from protocol.scenario import Scenario
from protocol.sensing import Sensors
from sim.age import AgeBound
from sim.latch import RealtimeLatch, SimCounters

LOCKSTEP_DEADLINE_FACTOR = 2.0  # as the sim process: robots' deadline plus commit and transport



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


class InMemoryWorld:
    """The robots' step machines and the sim on one virtual clock (see the module docstring)."""

    def __init__(self, scenario: Scenario, channel: ChannelModel, *,
                 max_rounds: int | None = None, realtime: bool = False) -> None:
        self.scenario = scenario
        self.channel = channel
        self.realtime = realtime
        run_scenario = scenario.model_copy(update={"mode": "realtime" if realtime
                                                   else "lockstep"})
        self.commits: dict[int, dict[int, _Commit]] = {}  # step -> robot -> commit
        self.robots = [RobotStep(i, run_scenario, channel=channel, max_rounds=max_rounds,
                                 on_commit=self._record_commit) for i in range(scenario.n_robots)]
        self.now = 0.0
        self.controls: dict[int, dict[int, Control]] = {}  # step -> robot -> control received
        self.telemetry: list[Telemetry] = []
        self.counts = SimCounters()
        # (destination, message): bundles to their partners, states to every other robot.
        self._inflight: deque[tuple[int, ShareBundle | RobotState]] = deque()
        # Real time: controls on their way to the sim (arrival, order, control).
        self._to_sim: list[tuple[float, int, Control]] = []
        self._order = itertools.count()
        self.sensors = Sensors(scenario.obstacles, scenario.fleet().sensing_range_m)
        self._current_step = -1
        self.latch = RealtimeLatch(scenario.n_robots, scenario.dt_s, AgeBound(scenario.dt_s),
                                   lambda robot, v: self.braking(robot, v))
        deadline_s = scenario.admm.step_deadline_s
        if is_deterministic(run_scenario.mode, channel):
            deadline_s = max(deadline_s, DETERMINISTIC_STEP_DEADLINE_S)
        self.lockstep_deadline_s = LOCKSTEP_DEADLINE_FACTOR * deadline_s

    def braking(self, robot: int, v: FloatArray) -> FloatArray:
        """The sim's braking control of ``robot`` (m/s^2, within its own bound), for a missing
        control."""
        sc = self.scenario
        return braking_mps2(v, sc.nominal.kd_per_s, float(sc.fleet().u_max_mps2[robot]))

    def _record_commit(self, machine: RobotAdmm, result: StepResult) -> None:
        rows = {j: [(r.g, r.b) for r in pair.rows if r.kind == "collision"]
                for j, pair in machine.pairs.items()}
        first = {j: pair.first for j, pair in machine.pairs.items()}
        agreed = {j: pair.agreed and not pair.disagreed for j, pair in machine.pairs.items()}
        self.commits.setdefault(result.step, {})[machine.robot] = _Commit(
            result, first, rows, agreed, machine.held_rows())

    # ------------------------------------------------------------------ routing

    def _route(self, robot: RobotStep) -> None:
        for out in robot.take_outputs():
            if isinstance(out, ShareBundle):
                self._inflight.extend((dst, out) for dst in out.destinations())
            elif isinstance(out, RobotState):
                self._inflight.extend((dst, out) for dst in range(len(self.robots))
                                      if dst != out.robot)
            elif isinstance(out, Control):
                commit = self.commits.get(out.step, {}).get(out.robot)
                if commit is not None and not commit.status:
                    commit.status = out.status
                self._to_sim_link(out)
            else:
                self.telemetry.append(out)

    def _to_sim_link(self, ctl: Control) -> None:
        if not self.realtime:  # lock-step: controls are the reliable control plane
            self._sim_receives(ctl)
            return
        latency_s = self.channel.link(f"robot/{ctl.robot}", "sim").transmit()
        if latency_s is None:
            self.counts.dropped_injected += 1
        else:
            heapq.heappush(self._to_sim, (self.now + latency_s, next(self._order), ctl))

    def _sim_receives(self, ctl: Control) -> None:
        """A control reaches the sim: kept per step (the first of each robot), and in real
        time handed to the latch."""
        self.controls.setdefault(ctl.step, {}).setdefault(ctl.robot, ctl)
        if self.realtime:
            self.latch.take(ctl, self.now, self._current_step, self.counts)

    def _drain(self) -> None:
        while self._inflight:
            dst, msg = self._inflight.popleft()
            robot = self.robots[dst]
            if isinstance(msg, RobotState):
                robot.receive_state(msg, self.now)
            else:
                robot.receive_share(msg, self.now)
            self._route(robot)

    def _next_event(self) -> float | None:
        times = [t for t in (r.get_timer() for r in self.robots) if t is not None]
        if self._to_sim:
            times.append(self._to_sim[0][0])
        return min(times) if times else None

    def run_until(self, until_s: float, done: Callable[[], bool] = lambda: False) -> None:
        """Run every event due by ``until_s`` (virtual), earliest first; the clock is then at
        ``until_s``. With ``done``: stop as soon as it holds, the clock where it came true."""
        while True:
            if done():
                return
            at = self._next_event()
            if at is None or at > until_s:
                break
            self.now = max(self.now, at)
            while self._to_sim and self._to_sim[0][0] <= self.now:
                _, _, ctl = heapq.heappop(self._to_sim)
                self._sim_receives(ctl)
            for robot in self.robots:
                timer = robot.get_timer()
                if timer is not None and timer <= self.now:
                    robot.handle_timer(self.now)
                    self._route(robot)
                    self._drain()
        self.now = max(self.now, until_s)

    def solver_cpu_s(self) -> float:
        """CPU time (s) every robot's QPs have spent inside OSQP's compiled calls so far."""
        return sum(r.machine.local.stats.native_cpu_s + r.machine.commit_qp.stats.native_cpu_s
                   for r in self.robots)

    def has_every_control(self, step: int) -> bool:
        return len(self.controls.get(step, {})) == self.scenario.n_robots

    def publish(self, tick: Tick) -> None:
        self._current_step = tick.step
        for i, robot in enumerate(self.robots):
            robot.receive_tick(self.sensors.sample(tick, i), self.now)
            self._route(robot)
            self._drain()

    # ------------------------------------------------------------------ checks

    def share_violation_mps2(self, step: int) -> float:
        """Worst miss (m/s^2, 0 if none) of a collision row at ``step``. A pair that traded
        its rows at both ends: its two committed shares out of order, or the committed
        controls of two ``ok`` robots off the row. Any other pair (its ends built other rows,
        or one took them whole): the controls of two ``ok`` robots off the rows of *both*
        ends (one end's rows kept is the pair kept, ``agent.admm``)."""
        commits = self.commits.get(step, {})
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
                        worst = max(worst, _row_miss(ci.rows[j], du))
                elif both_ok and ci.rows[j] and cj.rows[i]:
                    worst = max(worst, min(_row_miss(ci.rows[j], du),
                                           _row_miss(cj.rows[i], du)))
        return max(worst, 0.0)


def _row_miss(rows: list[tuple[FloatArray, float]], du: FloatArray) -> float:
    """How far (m/s^2) ``g.(u_i - u_j) >= b`` misses for the worst of ``rows``, beyond the
    commit's feasibility tolerance (<= 0: every row holds)."""
    return max((b - float(g @ du) - COMMIT_FEASIBILITY_TOL_MPS2 for g, b in rows),
               default=0.0)


def run_inmemory(scenario: Scenario, *, max_rounds: int | None = None,
                 compare_central: bool = False, seed: int | None = None,
                 channel: ChannelModel | None = None, steps: int | None = None,
                 commands: Sequence[Command] = (), realtime: bool | None = None,
                 compare_held: bool = False) -> RunRecord:
    """Run ``scenario`` end to end in one process; deterministic for a given seed.

    ``realtime``: simulated real time (default: the scenario's mode). ``commands`` are runtime
    formation/goal commands (each names its ``at_step``), delivered to every robot before the
    run starts, as a reliable command channel would. ``compare_central``: every step's gap
    to the full-information central QP and to the QP of the rows the robots held
    (``held_gap``); ``compare_held``: the latter alone."""
    wall0 = time.perf_counter()
    n, dim, dt = scenario.n_robots, scenario.dim, scenario.dt_s
    n_steps = scenario.steps if steps is None else steps
    run_seed = scenario.seed if seed is None else seed
    channel = channel or ChannelModel(scenario.network, run_seed)
    is_realtime = scenario.mode == "realtime" if realtime is None else realtime
    world = InMemoryWorld(scenario, channel, max_rounds=max_rounds, realtime=is_realtime)
    schedule = FormationSchedule(scenario)
    for cmd in commands:
        for r in world.robots:
            refused = r.machine.apply_command(cmd)
            if refused:
                raise ValueError(f"command {cmd.name}: {refused}")
        schedule.apply_command(cmd.name, dict(cmd.args), scenario.dt_s)
    p, v = scenario.initial_state()
    ps, vs = [p.copy()], [v.copy()]
    us, udes = np.zeros((n_steps, n, dim)), np.zeros((n_steps, n, dim))
    applied = np.zeros((n_steps, n, dim))
    rounds = np.zeros((n_steps, n), dtype=np.int64)
    primal = np.zeros((n_steps, n))
    status = np.empty((n_steps, n), dtype="<U10")
    dmin = np.zeros(n_steps)
    active = np.zeros(n_steps, dtype=np.int64)
    gaps = np.full(n_steps, np.nan)
    held_gaps = np.full(n_steps, np.nan)
    violations = np.zeros(n_steps)
    u_applied_prev: FloatArray | None = None
    u_latched = np.zeros((n, dim))
    source = [-1] * n
    everyone = set(range(n))
    step_cpu = np.zeros(n_steps)
    solver_cpu = np.zeros(n_steps)
    solver_before_s = world.solver_cpu_s()
    for k in range(n_steps):
        cpu0_s = time.process_time()
        t_s = k * dt
        if is_realtime:
            world.run_until(t_s)
            if k > 0:
                u_latched = world.latch.latch(k, world.now, v, u_latched, source, everyone,
                                              world.counts)
            bound = world.latch.publish(k, world.now)
            world.publish(_tick(scenario, k, p, v, u_applied_prev, bound))
            world.run_until(t_s + dt - 1e-12)  # what arrives at t_{k+1} is latched there
            u = u_latched.copy()
        else:
            world.publish(_tick(scenario, k, p, v, u_applied_prev, 0.0))
            got = world.controls.setdefault(k, {})
            world.run_until(world.now + world.lockstep_deadline_s,
                            functools.partial(world.has_every_control, k))
            u = np.stack([np.asarray(got[i].u, dtype=np.float64) if i in got
                          else world.braking(i, v[i]) for i in range(n)])
        u_world = u + disturbance_mps2(run_seed, k, n, dim, scenario.disturbance.max_mps2)
        applied[k] = u_world
        u_applied_prev = u_world
        dmin[k] = segment_min_distance(p, v, u_world, dt) if n > 1 else np.inf
        p, v = zoh_step(p, v, u_world, dt)
        ps.append(p.copy())
        vs.append(v.copy())
        world.controls.pop(k - 2, None)
        step_cpu[k] = time.process_time() - cpu0_s
        solver_now_s = world.solver_cpu_s()
        solver_cpu[k], solver_before_s = solver_now_s - solver_before_s, solver_now_s
    if is_realtime:  # the last step's commits (they come after its tick, by the tick latency)
        world.run_until(world.now + scenario.dt_s)
    for k in range(n_steps):
        commits = world.commits.get(k, {})
        for i in range(n):
            c = commits.get(i)
            if c is None:  # real time: the robot never committed this step (a skipped tick)
                us[k, i], udes[k, i], status[k, i] = applied[k, i], applied[k, i], "held"
                continue
            us[k, i], udes[k, i] = c.result.u, c.result.u_des
            rounds[k, i], primal[k, i] = c.result.rounds, c.result.primal_residual_mps2
            status[k, i] = c.status
        violations[k] = world.share_violation_mps2(k)
        problem = build_problem(scenario, k * dt, ps[k], vs[k], schedule)
        active[k] = active_collision_rows(problem)
        if compare_central:
            central = solve_central(scenario, problem)
            cost = joint_cost(us[k], problem, scenario.safety.formation_slack_weight)
            gaps[k] = optimality_gap(cost, central.cost)
        if (compare_central or compare_held) and len(commits) == n:
            held_gaps[k] = _held_gap(scenario, us[k], [commits[i] for i in range(n)])
    sent = sum(r.sent for r in world.robots)
    received = sum(r.received for r in world.robots)
    dropped = sum(r.dropped for r in world.robots) + world.counts.dropped_injected
    sim_counts = {"held": world.counts.held, "braked": world.counts.braked,
                  "late": world.counts.late, "stale": world.counts.stale} if is_realtime else {}
    return RunRecord(
        scenario=scenario, t=np.arange(n_steps + 1, dtype=np.float64) * dt,
        p=np.stack(ps), v=np.stack(vs),
        u=us, u_des=udes, rounds=rounds, primal_residual=primal, status=status,
        min_pair_distance=dmin, active_collision_rows=active, optimality_gap=gaps,
        messages={"sent": sent, "received": received, "dropped_injected": dropped},
        wall_time_s=time.perf_counter() - wall0, u_applied=applied, commands=tuple(commands),
        share_violation_mps2=violations, sim_counts=sim_counts, step_cpu_s=step_cpu,
        held_gap=held_gaps, solver_cpu_s=solver_cpu,
    )


def _held_gap(scenario: Scenario, u: FloatArray, commits: list[_Commit]) -> float:
    """The committed joint control's gap to the central QP of what the robots held."""
    problem = held_problem([c.held for c in commits])
    central = solve_rows(scenario, problem)
    cost = rows_cost(u, problem, scenario.safety.formation_slack_weight)
    return optimality_gap(cost, central.cost)


def _tick(scenario: Scenario, step: int, p: FloatArray, v: FloatArray,
          u_applied: FloatArray | None, age_bound_s: float) -> Tick:
    return Tick(step=step, t_s=step * scenario.dt_s, n_robots=scenario.n_robots,
                dim=scenario.dim, p=pack(p), v=pack(v),
                u_applied=() if u_applied is None else pack(u_applied), age_bound_s=age_bound_s)
