"""In-memory bus and runner: every robot's ADMM machine and the dynamics, no Zenoh.

Messages between robots go through the seeded channel model on a virtual clock (a discrete
event queue), so latency, drops and round timeouts behave as in a real run but reproducibly.
Ticks (sim -> robot) and controls (robot -> sim) are delivered reliably, as in lock-step mode.
This runner is the reference the distributed processes must reproduce.
"""

from __future__ import annotations

import heapq
import itertools
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agent.admm import RobotAdmm, StepResult
from agent.schedules import FormationSchedule
from coordinator.reference.central import (
    active_collision_rows,
    build_problem,
    joint_cost,
    optimality_gap,
    solve_central,
)
from protocol.messages import Command, ShareRound
from protocol.scenario import Scenario
from sim.channel import ChannelModel
from sim.dynamics import disturbance_mps2, zoh_step

FloatArray = NDArray[np.float64]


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
    optimality_gap: FloatArray  # nan where not computed
    messages: dict[str, int] = field(default_factory=dict)
    wall_time_s: float = 0.0
    commands: tuple[Command, ...] = ()
    u_applied: FloatArray = field(default_factory=lambda: np.zeros(0))  # plus disturbance

    def final_goal_error_m(self) -> float:
        """See ``coordinator.summary.final_goal_error_m``."""
        from coordinator.analysis.summary import final_goal_error_m  # summary imports this module

        return final_goal_error_m(self.scenario, self.p[-1], self.commands)

    def formation_errors_m(self) -> FloatArray:
        """See ``coordinator.summary.formation_errors_m``."""
        from coordinator.analysis.summary import formation_errors_m

        return formation_errors_m(self.scenario, self.t, self.p, self.commands)


def segment_min_distance(p: FloatArray, v: FloatArray, u: FloatArray, dt_s: float,
                         substeps: int = 8) -> float:
    """Smallest pair distance over one ZOH step, sampled at ``substeps`` instants and the ends."""
    n = len(p)
    best = np.inf
    iu, ju = np.triu_indices(n, k=1)
    for s in range(substeps + 1):
        tau = dt_s * s / substeps
        q = p + v * tau + 0.5 * u * tau * tau
        d = np.linalg.norm(q[iu] - q[ju], axis=1)
        if len(d):
            best = min(best, float(d.min()))
    return best


class InMemoryBus:
    """Discrete-event delivery of ShareRound messages through the channel model."""

    def __init__(self, robots: list[RobotAdmm], channel: ChannelModel,
                 round_timeout_s: float) -> None:
        self.robots = robots
        self.channel = channel
        self.round_timeout_s = round_timeout_s
        self._queue: list[tuple[float, int, str, Any]] = []
        self._seq = itertools.count()
        self.now = 0.0
        self.sent = self.received = self.dropped = 0

    def _push(self, at: float, kind: str, payload: Any) -> None:
        heapq.heappush(self._queue, (at, next(self._seq), kind, payload))

    def send(self, messages: list[ShareRound]) -> None:
        for m in messages:
            self.sent += 1
            latency = self.channel.link(f"robot/{m.src}", f"robot/{m.dst}").transmit()
            if latency is None:
                self.dropped += 1
                continue
            self._push(self.now + latency, "msg", m)

    def _arm(self, robot: RobotAdmm, before: int) -> None:
        if not robot.finished and robot.round != before:
            self._push(self.now + self.round_timeout_s, "timeout",
                       (robot.robot, robot.step, robot.round))

    def run_step(self, step: int, t_s: float, p: FloatArray, v: FloatArray,
                 deadline_s: float, u_des: FloatArray | None = None) -> None:
        """One step of every robot's rounds, until all finished or the deadline (virtual s)."""
        start = self.now
        for r in self.robots:
            before = r.round if r.step == step else -2
            nominal = None if u_des is None else u_des[r.robot]
            self.send(r.begin_step(step, t_s, p, v, u_des=nominal))
            self._arm(r, before)
        deadline = start + deadline_s
        while self._queue and not all(r.finished for r in self.robots):
            at, _, kind, payload = heapq.heappop(self._queue)
            if at > deadline:
                heapq.heappush(self._queue, (at, next(self._seq), kind, payload))
                break
            self.now = at
            if kind == "msg":
                robot = self.robots[payload.dst]
                self.received += 1
                before = robot.round
                self.send(robot.on_message(payload))
                self._arm(robot, before)
            else:
                rid, st, rnd = payload
                robot = self.robots[rid]
                if robot.step == st:
                    before = robot.round
                    self.send(robot.on_round_timeout(rnd))
                    self._arm(robot, before)
        for r in self.robots:
            if not r.finished:
                r.abort()
        self.now = max(self.now, start)
        # Messages of a finished step are stale; later steps ignore them anyway.
        self._queue = [e for e in self._queue if e[2] == "msg" and e[3].step > step]
        heapq.heapify(self._queue)


def run_inmemory(scenario: Scenario, *, max_rounds: int | None = None,
                 compare_central: bool = False, seed: int | None = None,
                 channel: ChannelModel | None = None, steps: int | None = None,
                 commands: Sequence[Command] = ()) -> RunRecord:
    """Run ``scenario`` end to end in one process; deterministic for a given seed.

    ``commands`` are runtime formation/goal commands (each names its ``at_step``), delivered to
    every robot before the run starts, as a reliable command channel would."""
    wall0 = time.perf_counter()
    n, dim, dt = scenario.n_robots, scenario.dim, scenario.dt_s
    n_steps = scenario.steps if steps is None else steps
    channel = channel or ChannelModel(scenario.network, scenario.seed if seed is None else seed)
    robots = [RobotAdmm(i, scenario, max_rounds=max_rounds) for i in range(n)]
    schedule = FormationSchedule(scenario)
    for cmd in commands:
        for r in robots:
            refused = r.apply_command(cmd)
            if refused:
                raise ValueError(f"command {cmd.name}: {refused}")
        schedule.apply_command(cmd.name, dict(cmd.args), scenario.dt_s)
    bus = InMemoryBus(robots, channel, scenario.admm.round_timeout_s)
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
    for k in range(n_steps):
        t_s = k * dt
        bus.run_step(k, t_s, p, v, scenario.admm.step_deadline_s)
        results: list[StepResult] = [r.commit() for r in robots]
        u = np.stack([res.u for res in results])
        us[k] = u
        udes[k] = np.stack([res.u_des for res in results])
        rounds[k] = [res.rounds for res in results]
        primal[k] = [res.primal_residual_mps2 for res in results]
        status[k] = [res.status for res in results]
        problem = build_problem(scenario, t_s, p, v, schedule)
        active[k] = active_collision_rows(problem)
        if compare_central:
            central = solve_central(scenario, problem)
            cost = joint_cost(u, problem, scenario.safety.formation_slack_weight)
            gaps[k] = optimality_gap(cost, central.cost)
        u_world = u + disturbance_mps2(scenario.seed if seed is None else seed, k, n, dim,
                                       scenario.disturbance.max_mps2)
        applied[k] = u_world
        dmin[k] = segment_min_distance(p, v, u_world, dt) if n > 1 else np.inf
        p, v = zoh_step(p, v, u_world, dt)
        ps.append(p.copy())
        vs.append(v.copy())
        bus.now += dt
    return RunRecord(
        scenario=scenario, t=np.arange(n_steps + 1, dtype=np.float64) * dt,
        p=np.stack(ps), v=np.stack(vs),
        u=us, u_des=udes, rounds=rounds, primal_residual=primal, status=status,
        min_pair_distance=dmin, active_collision_rows=active, optimality_gap=gaps,
        messages={"sent": bus.sent, "received": bus.received, "dropped_injected": bus.dropped},
        wall_time_s=time.perf_counter() - wall0, u_applied=applied, commands=tuple(commands),
    )
