"""Shared builders for tests: scenarios made in code and random filter problems."""

from __future__ import annotations

import heapq
import itertools
import shutil
import tomllib
import typing
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from hypothesis import strategies as st
from pydantic import BaseModel

from agent.admm import RobotAdmm, StepResult
from agent.hearing import Hearing
from agent.local_qp import COMMIT_FEASIBILITY_TOL_MPS2
from coordinator.reference.central import StepProblem, build_problem
from coordinator.reference.inmemory import RunRecord
from coordinator.testing.plugin import SESSION_REFERENCES, ReferencePrefix
from protocol import messages as wire
from protocol.arrays import FloatArray
from protocol.channel import ChannelModel
from protocol.messages import Command, ShareRound
from protocol.scenario import Scenario, parse_scenario
from protocol.scenario_catalog import find_scenario

# Run keys as ``secrets.token_hex(32)`` makes them (fixed, so a failure reproduces): the text
# is the HMAC key (``protocol.transport.parse_run_key``).
RUN_KEY = "ab2932440489a2c24f676e8fd364e1dd132bf2c53e6366ab30fd90d75e06282e"
OTHER_RUN_KEY = "ea7c7a7a77f8bc1468c5f6471d10266f26b8c41cb80f74f04e329924b9a5eb18"

CHECKOUT = Path(__file__).resolve().parents[1]
# What a build never reads: git data, venvs, records, caches, old builds, docs and tests.
NOT_SOURCE = (".git", ".venv", "venv", "runs", "build", "dist", "*.egg-info", "__pycache__",
              ".*_cache", ".hypothesis", "docs", "tests")


def copy_source_tree(dest: Path) -> Path:
    """A copy of the checkout's buildable files at ``dest``: a wheel or an image is built from
    it, never in the checkout (pip builds in its source tree, and a stale ``build/`` there
    would ship modules deleted since)."""
    shutil.copytree(CHECKOUT, dest, symlinks=True, ignore=shutil.ignore_patterns(*NOT_SOURCE))
    return dest


def scenario_dict(n: int, dim: int, positions: FloatArray | None = None,
                  **over: Any) -> dict[str, Any]:
    """A minimal valid scenario as a dict, robots on explicit positions."""
    if positions is None:
        ang = 2 * np.pi * np.arange(n) / n
        positions = np.zeros((n, dim))
        positions[:, 0] = 3 * np.cos(ang)
        positions[:, 1] = 3 * np.sin(ang)
    zero = [0.0] * dim
    data: dict[str, Any] = {
        "name": "test",
        "dim": dim,
        "dt_s": 0.05,
        "duration_s": 1.0,
        "seed": 0,
        "robots": {"count": n, "positions_m": positions.tolist()},
        "formation": {
            "initial_shape": "here",
            "edges": "ring",
            "shapes": {"here": {"shape": {"kind": "points", "points_m": positions.tolist()}}},
            "trajectory": {"start_m": zero, "goal_m": zero},
        },
        "safety": {"d_min_m": 0.5, "u_max_mps2": 2.0, "input_facets": 16 if dim == 2 else 14},
        "admm": {"max_rounds": 30},
    }
    for key, value in over.items():
        node = data
        parts = key.split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = value
    return data


def make_scenario(n: int, dim: int, positions: FloatArray | None = None, **over: Any) -> Scenario:
    return parse_scenario(scenario_dict(n, dim, positions, **over))


# The in-memory references of this session: the pytest plugin's (``safeform_reference``), so
# the suite's own tests and those that use the fixture share every run.
Reference = ReferencePrefix


def reference_run(scenario: Scenario, commands: Sequence[Command] = (), *,
                  steps: int | None = None) -> RunRecord:
    """``run_inmemory(scenario, commands=commands, steps=steps)``, computed once per test
    session (``coordinator.testing.plugin.ReferenceRuns.run``): several tests need the same
    one (the full-length example 3 is the paper test's and the distributed run's reference).
    The record is shared: read it, never modify it."""
    return SESSION_REFERENCES.run(scenario, commands, steps=steps)


def reference_prefix(scenario: Scenario, commands: Sequence[Command] = ()) -> Reference:
    """The in-memory run of ``scenario`` with ``commands``, all its steps; in lock-step taken
    from a longer run of the same scenario this session if there is one
    (``ReferenceRuns.prefix``)."""
    return SESSION_REFERENCES.prefix(scenario, commands)


@dataclass(frozen=True)
class RandomCase:
    scenario: Scenario
    p: FloatArray
    v: FloatArray
    u_des: FloatArray
    problem: StepProblem


def random_case(rng: np.random.Generator, n: int, dim: int, *, tolerance: float = 1e-5,
                max_rounds: int = 30, speed_mps: float = 0.4,
                mixed: bool = False, commit_slack_mps2: float = 0.0) -> RandomCase:
    """Robots packed densely (rows bind), moving at random, with random nominal controls.
    ``mixed``: every robot of its own radius (0.1-0.5 m) and input bound (0.5-3 m/s^2),
    with a clearance of 0.05 m (robots that differ, ``protocol.fleet``).
    ``commit_slack_mps2``: the robots' commit slack (``Scenario.commit_slack_mps2``)."""
    d_min = 0.5
    over: dict[str, Any] = {"admm.commit_slack_mps2": commit_slack_mps2}
    radius = np.full(n, d_min / 2.0)
    if mixed:
        radius = rng.uniform(0.1, 0.5, size=n)
        over |= {"robots.radius_m": radius.tolist(),
                 "robots.u_max_mps2": rng.uniform(0.5, 3.0, size=n).tolist(),
                 "safety.clearance_m": 0.05}
    extent = 0.9 * 2.0 * float(radius.max()) * max(n, 2) ** (1.0 / dim) + 0.5
    p = np.zeros((n, dim))
    placed = 0
    while placed < n:
        cand = rng.uniform(-extent, extent, size=dim)
        barrier = radius[:placed] + radius[placed] + (0.05 if mixed else 0.0)
        if placed == 0 or np.all(np.linalg.norm(p[:placed] - cand, axis=1) > barrier + 0.1):
            p[placed] = cand
            placed += 1
    v = rng.normal(scale=speed_mps, size=(n, dim))
    u_des = rng.normal(scale=1.0, size=(n, dim))
    sc = make_scenario(n, dim, p, **{"admm.tolerance_mps2": tolerance,
                                     "admm.max_rounds": max_rounds, **over})
    return RandomCase(sc, p, v, u_des, build_problem(sc, 0.0, p, v, u_des=u_des))


def pair_allowance_mps2(scenario: Scenario) -> float:
    """How far two ``ok`` commits may miss a collision row as the robots built it: each end
    its commit slack (the row asks that much more of each) and the commit's round-off
    tolerance. Beyond it the row itself is broken."""
    return 2.0 * (COMMIT_FEASIBILITY_TOL_MPS2 + scenario.commit_slack_mps2())


def admm_step(case: RandomCase, *, max_rounds: int, channel: ChannelModel | None = None,
              round_timeout_s: float = 0.01, deadline_s: float = 1e6) -> list[StepResult]:
    """One filter step of every robot's ADMM machine for a random case (``admm_step_at``)."""
    return admm_step_at(case.scenario, case.p, case.v, case.u_des, max_rounds=max_rounds,
                        channel=channel, round_timeout_s=round_timeout_s, deadline_s=deadline_s)


def admm_step_at(sc: Scenario, p: FloatArray, v: FloatArray, u_des: FloatArray, *,
                 max_rounds: int, channel: ChannelModel | None = None,
                 round_timeout_s: float = 0.01, deadline_s: float = 1e6,
                 step: int = 0, robots: Sequence[RobotAdmm] | None = None) -> list[StepResult]:
    """One filter step of every robot's ADMM machine on a virtual clock: messages through the
    channel model, round timeouts, a deadline; each robot commits as soon as its own rounds
    are over (or at the deadline) and goes on answering whatever still arrives, as a robot
    process does. ``robots``: the machines of the steps before (a robot process keeps its
    machine from step to step, warm starts included); None: new machines (made with
    ``max_rounds``)."""
    if robots is None:
        robots = [RobotAdmm(i, sc, max_rounds=max_rounds) for i in range(sc.n_robots)]
    channel = channel or ChannelModel(sc.network, sc.seed)
    # Without faults every link delivers at once, whatever its streams (``Link.transmit``):
    # no link is made and drawn from (a tenth of the ADMM convergence study).
    perfect = channel.is_perfect
    queue: list[tuple[float, int, str, Any]] = []
    order = itertools.count()
    results: dict[int, StepResult] = {}

    def send(now: float, messages: list[ShareRound]) -> None:
        for m in messages:
            latency = 0.0 if perfect else \
                channel.link(f"robot/{m.src}", f"robot/{m.dst}").transmit()
            if latency is not None:
                heapq.heappush(queue, (now + latency, next(order), "msg", m))

    def after(now: float, robot: RobotAdmm, before: int) -> None:
        if robot.finished and robot.robot not in results:
            results[robot.robot] = robot.commit()
        elif not robot.finished and robot.round != before:
            heapq.heappush(queue, (now + round_timeout_s, next(order), "timeout",
                                   (robot.robot, robot.round)))

    for r in robots:
        send(0.0, r.begin_step(step, step * sc.dt_s, p, v, u_des=u_des[r.robot]))
        after(0.0, r, -2)
    heapq.heappush(queue, (deadline_s, next(order), "deadline", None))
    while queue:
        now, _, kind, payload = heapq.heappop(queue)
        if kind == "deadline":
            for r in robots:
                if r.robot not in results:
                    r.abort()
                    results[r.robot] = r.commit()
            continue
        if kind == "msg":
            robot = robots[payload.dst]
            before = robot.round
            send(now, robot.on_message(payload))
        else:
            robot = robots[payload[0]]
            before = robot.round
            send(now, robot.on_round_timeout(payload[1]))
        after(now, robot, before)
    return [results[i] for i in range(sc.n_robots)]


def models_in(annotation: Any) -> list[type[BaseModel]]:
    """The pydantic models a field annotation can hold (through unions, Annotated, lists,
    dicts): what a walk over a model's schema descends into."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return [annotation]
    out: list[type[BaseModel]] = []
    for arg in typing.get_args(annotation):  # X | Y included: get_args gives its members
        out += models_in(arg)
    return out


def one_of_each_message() -> list[wire.Message]:
    """One valid message of every kind on the wire (fixed values), for codec tests."""
    rng = np.random.default_rng(0)
    pack = wire.pack
    return [
        wire.Tick(step=1, t_s=0.05, n_robots=3, dim=2, p=pack(rng.normal(size=6)),
                  v=pack(rng.normal(size=6))),
        wire.RobotState(step=1, t_s=0.05, robot=0, p=pack([1.0, 2.0]), v=pack([0.0, 0.0])),
        wire.ShareBundle(step=1, src=0, entries=(wire.ShareEntry(
            dst=1, history=((0, pack([0.5])), (1, pack([0.25]))), ack=0, converged=(False,),
            stamps=(1, 1)),), state_step=1, p=pack([1.0, 2.0]), v=pack([0.0, 0.0])),
        wire.Tick(step=1, t_s=0.05, n_robots=3, dim=2, p=pack(rng.normal(size=2)),
                  v=pack(rng.normal(size=2)), view_of=2, robots=(2,)),
        wire.Control(step=1, robot=1, u=pack([0.1, -0.1]), u_des=pack([0.2, 0.0])),
        wire.Telemetry(step=1, robot=1, rounds=3, primal_residual_mps2=0.0,
                       dual_residual_mps2=0.0, solve_time_s=0.0, step_time_s=0.0,
                       active_collision_rows=0),
        wire.Command(name="formation", args={"shape": "line"}),
    ]


def play_message(data: st.DataObject, pool: list[ShareRound], action: str,
                 deliver: Callable[[ShareRound], list[ShareRound]]) -> None:
    """One message of ``pool``, the one hypothesis picks, under ``action``: ``drop`` loses
    it, ``duplicate`` delivers it and keeps it in flight, anything else delivers it;
    ``deliver`` returns the replies, which go in flight."""
    msg = pool[data.draw(st.integers(0, len(pool) - 1))]
    if action != "duplicate":
        pool.remove(msg)
    if action != "drop":
        pool.extend(deliver(msg))


def cut_link_duel(links: list[dict[str, Any]], duration_s: float = 10.0) -> Scenario:
    """Two robots 16 m apart, each bound for the other's start, on a grid of proximity
    coupling (``goal_swap_8`` with two robots), with the network ``links`` faults: the duel
    of tests/unit/coordinator/reference/test_cut_links.py."""
    with open(find_scenario("goal_swap_8"), "rb") as f:
        data = tomllib.load(f)
    data["name"] = "duel"
    data["duration_s"] = duration_s
    data["robots"]["count"] = 2
    data["robots"]["initial"]["shape"]["radius_m"] = 8.0
    data["coupling"] = {"radius_m": 2.5, "hysteresis_m": 0.5, "max_neighbours": 6}
    data["network"] = {"links": links}
    return parse_scenario(data)


def pair_beyond_subscriptions(duration_s: float = 1.5) -> Scenario:
    """Two robots at rest, no formation, on a grid (a coupling radius): robot 1 two and a half
    cells from robot 0 along y, in a cell a robot at rest does not subscribe to but one at the
    speed bound does (``agent.hearing.Hearing.hears``). Neither hears the other, by design."""

    def pair(y_m: float) -> Scenario:
        centre = [1.0, (1.0 + y_m) / 2]  # the formation's centre stays where it starts
        return make_scenario(2, 2, np.array([[1.0, 1.0], [1.0, y_m]]), mode="lockstep",
                             duration_s=duration_s, **{"coupling.radius_m": 2.5,
                                                       "formation.edges": [],
                                                       "formation.trajectory.start_m": centre,
                                                       "formation.trajectory.goal_m": centre})

    cell_m = Hearing.for_scenario(pair(100.0)).cell_m
    return pair(1.0 + 2.5 * cell_m)
