"""Baselines on the same rows as the robots: the centralized QP and the half-split filter.

Two central problems, assembled by one function (``solve_rows``): the *full-information* one
(``solve_central``: every pair's rows from the true states, no age margins, every pair
coupled), and the one of the rows the robots *held* (``solve_held``, ``agent.rows``: their
margins, their coupling, their rows taken whole), which is what their ADMM solves in pieces
and so the like-for-like yardstick of a faulty, real-time or proximity-coupled run. With no
faults in lock-step and every pair coupled they have the same optimum (a robot leaves out
only rows its reach test proves cannot bind).

The full-information QP:
``min sum_i |u_i - u_des_i|^2/2 + W sum_r (sigma_ri + sigma_rj)`` subject to every
collision row (hard), every formation row with one slack per end (soft), and every robot's
input polytope (each robot's own bound). The half split is the classic decentralized barrier
certificate: each robot takes its part of every row, with no rounds; the part is the robots'
initial split (``agent.hocbf.initial_split``: by authority, exactly half between robots of
one bound), so it is what the ADMM starts from.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import osqp
import scipy.sparse as sp

from agent.coupling import formation_neighbours
from agent.hocbf import (
    CouplingRow,
    HocbfGains,
    LocalRow,
    initial_split,
    obstacle_rows,
    pair_rows,
)
from agent.local_qp import OSQP_SETTINGS, CommitQP, SlotRow
from agent.nominal import nominal_control
from agent.rows import HeldRows, OwnRow, local_row
from agent.schedules import FormationReference, FormationSchedule
from protocol.arrays import FloatArray
from protocol.polytope import input_polytope
from protocol.scenario import Scenario

GAP_COST_FLOOR = 1e-6


@dataclass(frozen=True, slots=True)
class StepProblem:
    """Everything the filter sees at one tick: states, reference, nominal controls, rows."""

    p: FloatArray
    v: FloatArray
    u_des: FloatArray
    rows: list[CouplingRow]
    reference: FormationReference
    local_rows: list[LocalRow] = field(default_factory=list)  # obstacles, per robot


def build_problem(scenario: Scenario, t_s: float, p: FloatArray, v: FloatArray,
                  schedule: FormationSchedule | None = None,
                  u_des: FloatArray | None = None) -> StepProblem:
    """Rows of every pair (``i < j``, canonical order) and every robot's ``u_des`` (the
    formation-tracking controller's unless given, (N, dim))."""
    schedule = schedule or FormationSchedule(scenario)
    ref = schedule.at(t_s)
    n = scenario.n_robots
    edges = set(scenario.formation_edges())
    adj = formation_neighbours(sorted(edges), n)
    gains = HocbfGains.from_safety(scenario.safety)
    fleet = scenario.fleet()
    offsets = (ref.offsets, ref.offsets_d1, ref.offsets_d2)
    slack_mps2 = scenario.commit_slack_mps2()
    rows: list[CouplingRow] = []
    for i in range(n):
        for j in range(i + 1, n):
            rows += pair_rows(i, j, p, v, scenario.safety, gains,
                              offsets if (i, j) in edges else None,
                              disturbance_mps2=scenario.disturbance.max_mps2,
                              dt_s=scenario.dt_s, pair=fleet.pair(i, j),
                              commit_slack_mps2=slack_mps2)
    local_rows: list[LocalRow] = []
    for i in range(n):
        local_rows += obstacle_rows(i, t_s, p[i], v[i], scenario, gains, fleet)
    if u_des is None:
        u_des = np.stack([
            nominal_control(i, p, v, ref, adj[i], scenario.nominal,
                            float(fleet.u_max_mps2[i]))
            for i in range(n)
        ])
    return StepProblem(p, v, np.asarray(u_des, dtype=np.float64), rows, ref, local_rows)


def joint_cost(u: FloatArray, problem: StepProblem, slack_weight: float) -> float:
    """The centralized objective at ``u`` with the best slacks for it."""
    return rows_cost(u, rows_of(problem), slack_weight)


def collision_violation(u: FloatArray, rows: list[CouplingRow]) -> float:
    """Worst violation (m/s^2) of any collision row by the joint control ``u``; 0 if none."""
    worst = 0.0
    for r in rows:
        if r.kind == "collision":
            worst = max(worst, r.b - float(r.g @ (u[r.i] - u[r.j])))
    return worst


def active_collision_rows(problem: StepProblem) -> int:
    """Collision rows the nominal controls would violate: the filter had to act on them."""
    return sum(1 for r in problem.rows
               if r.kind == "collision" and float(r.g @ (problem.u_des[r.i] - problem.u_des[r.j]))
               < r.b)


@dataclass(frozen=True, slots=True)
class CentralResult:
    u: FloatArray
    cost: float
    status: str
    solve_time_s: float

    @property
    def feasible(self) -> bool:
        return self.status.startswith("solved")


@dataclass(frozen=True, slots=True)
class CentralRows:
    """A joint problem: every robot's nominal control (N, dim), the rows coupling two robots
    and the rows on one robot's control, as ``(robot, row)``."""

    u_des: FloatArray
    coupling: list[CouplingRow]
    own: list[tuple[int, OwnRow]]


def rows_of(problem: StepProblem) -> CentralRows:
    """The full-information problem: every pair's rows from the true states, and every
    robot's obstacle rows."""
    return CentralRows(problem.u_des, list(problem.rows),
                       [(r.robot, local_row(r)) for r in problem.local_rows])


def held_problem(held: Sequence[HeldRows]) -> CentralRows:
    """The robots' own problem from what each held (``agent.rows``; one entry a robot, in
    robot order): a pair's rows once, from an end that traded them (both ends that did built
    the very same rows), and every row each robot enforced on its own control."""
    coupling: dict[tuple[int, int, str], CouplingRow] = {}
    own: list[tuple[int, OwnRow]] = []
    for rows in held:
        for r in rows.shared:
            coupling.setdefault((r.i, r.j, r.kind), r)
        own += [(rows.robot, r) for r in rows.own]
    u_des = np.stack([rows.u_des for rows in held])
    return CentralRows(u_des, list(coupling.values()), own)


def rows_cost(u: FloatArray, rows: CentralRows, slack_weight: float) -> float:
    """The objective of ``rows`` at the joint control ``u`` with the best slacks for it."""
    cost = 0.5 * float(np.sum((u - rows.u_des) ** 2))
    for r in rows.coupling:
        if r.soft:
            cost += slack_weight * max(0.0, r.b - float(r.g @ (u[r.i] - u[r.j])))
    for robot, o in rows.own:
        if o.soft:
            cost += slack_weight * max(0.0, o.lower - float(o.a @ u[robot]))
    return cost


def solve_central(scenario: Scenario, problem: StepProblem) -> CentralResult:
    """The centralized QP over all robots with the same rows."""
    return solve_rows(scenario, rows_of(problem))


def solve_held(scenario: Scenario, held: Sequence[HeldRows]) -> CentralResult:
    """The centralized QP of the rows the robots held (``held_problem``): what the robots'
    ADMM solves in pieces, to compare their joint control with like for like."""
    return solve_rows(scenario, held_problem(held))


def solve_rows(scenario: Scenario, rows: CentralRows) -> CentralResult:
    """``min sum_i |u_i - u_des_i|^2/2 + W (slacks)`` subject to ``rows`` and every robot's
    input polytope (its own bound): a coupling row soft with one slack per end, as the two
    ends' local QPs hold it, an own row soft with one slack."""
    n, dim = scenario.n_robots, scenario.dim
    u_max = scenario.fleet().u_max_mps2
    w_slack = scenario.safety.formation_slack_weight
    n_slack = sum(2 for r in rows.coupling if r.soft) + sum(1 for _, o in rows.own if o.soft)
    n_u = n * dim
    n_var = n_u + n_slack
    a_rows: list[tuple[int, int, float]] = []
    lower: list[float] = []
    upper: list[float] = []
    slack_col = n_u
    for r in rows.coupling:
        k = len(lower)
        for d in range(dim):
            a_rows.append((k, r.i * dim + d, float(r.g[d])))
            a_rows.append((k, r.j * dim + d, -float(r.g[d])))
        if r.soft:
            a_rows.append((k, slack_col, 1.0))
            a_rows.append((k, slack_col + 1, 1.0))
            slack_col += 2
        lower.append(r.b)
        upper.append(np.inf)
    for robot, o in rows.own:
        k = len(lower)
        for d in range(dim):
            a_rows.append((k, robot * dim + d, float(o.a[d])))
        if o.soft:
            a_rows.append((k, slack_col, 1.0))
            slack_col += 1
        lower.append(o.lower)
        upper.append(np.inf)
    for s in range(n_slack):
        a_rows.append((len(lower), n_u + s, 1.0))
        lower.append(0.0)
        upper.append(np.inf)
    for i in range(n):
        c_in, h_in = input_polytope(dim, scenario.safety.input_facets, float(u_max[i]))
        for f in range(len(h_in)):
            k = len(lower)
            for d in range(dim):
                a_rows.append((k, i * dim + d, float(c_in[f, d])))
            lower.append(-np.inf)
            upper.append(float(h_in[f]))
    ri, ci, vals = zip(*a_rows, strict=True)
    a_mat = sp.csc_matrix((vals, (ri, ci)), shape=(len(lower), n_var))
    p_mat = sp.diags(np.concatenate([np.ones(n_u), np.zeros(n_slack)]), format="csc")
    q = np.concatenate([-rows.u_des.ravel(), np.full(n_slack, w_slack)])
    solver = osqp.OSQP()
    solver.setup(p_mat, q, a_mat, np.asarray(lower), np.asarray(upper), **OSQP_SETTINGS)
    t0 = time.perf_counter()
    res = solver.solve(raise_error=False)
    elapsed = time.perf_counter() - t0
    status = str(res.info.status)
    if res.x is None or not status.startswith("solved"):
        return CentralResult(rows.u_des.copy(), float("nan"), status, elapsed)
    u = res.x[:n_u].reshape(n, dim).copy()
    return CentralResult(u, rows_cost(u, rows, w_slack), status, elapsed)


@dataclass(frozen=True, slots=True)
class HalfSplitResult:
    u: FloatArray
    cost: float
    infeasible: list[int]  # robots whose half-split commit was infeasible


def solve_half_split(scenario: Scenario, problem: StepProblem) -> HalfSplitResult:
    """Each robot enforces its initial split of every row (``t = b/2`` between robots of one
    bound, by authority otherwise) with the robots' own commit QP."""
    n, dim = scenario.n_robots, scenario.dim
    safety = scenario.safety
    fleet = scenario.fleet()
    adj = formation_neighbours(scenario.formation_edges(), n)
    by_pair: dict[tuple[int, int], list[CouplingRow]] = {}
    for r in problem.rows:
        by_pair.setdefault((r.i, r.j), []).append(r)
    u = np.zeros((n, dim))
    infeasible: list[int] = []
    for i in range(n):
        others = [j for j in range(n) if j != i]
        kc, kf = len(others), len(adj[i])
        hard: list[SlotRow | None] = [None] * kc
        soft: list[SlotRow | None] = [None] * kf
        t = np.zeros(kc + kf)
        for j in others:
            lo, hi = min(i, j), max(i, j)
            first = i == lo
            for r in by_pair[(lo, hi)]:
                row = SlotRow(r.g, 1.0 if first else -1.0, 0.0 if first else r.b)
                if r.kind == "collision":
                    slot = others.index(j)
                    hard[slot] = row
                else:
                    slot = kc + adj[i].index(j)
                    soft[slot - kc] = row
                t[slot] = float(initial_split(np.array([r.b]), fleet.pair(lo, hi))[0])
        mine = [SlotRow(r.g, 1.0, r.b) for r in problem.local_rows if r.robot == i]
        polytope = input_polytope(dim, safety.input_facets, float(fleet.u_max_mps2[i]))
        qp = CommitQP(dim, kc, kf, polytope, safety.formation_slack_weight, len(mine),
                      commit_slack_mps2=scenario.commit_slack_mps2())
        qp.load_step(problem.u_des[i], hard, soft, list(mine))
        res = qp.solve(t, np.zeros(dim))
        u[i] = res.u
        if res.status != "ok":
            infeasible.append(i)
    return HalfSplitResult(u, joint_cost(u, problem, safety.formation_slack_weight), infeasible)


def optimality_gap(cost: float, optimum: float) -> float:
    """Relative cost gap ``(J - J*) / max(J*, 1e-6)``. The floor (a total deviation from
    ``u_des`` of about 1.4e-3 m/s^2) keeps an unconstrained step, where J* is 0 and ADMM stops
    at its residual tolerance, from showing round-off as a huge relative gap."""
    if not np.isfinite(optimum):
        return float("nan")
    return max(0.0, cost - optimum) / max(optimum, GAP_COST_FLOOR)
