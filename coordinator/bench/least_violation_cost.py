"""What a commit's least-violation solve costs (``agent.local_qp.least_violation``): DAQP, the
robots' solver, against the same QP solved by OSQP at the robots' OSQP settings, on the
problems a faulty run really poses.

``capture`` runs example 3 in memory in real time at 50 % loss (where commits conflict with
the input bound: a lossless lock-step run has none) with ``least_violation`` wrapped, so
every problem a robot solved is kept: its hard rows, its target, its input polytope.
``measure`` solves each again with both solvers, interleaved problem by problem (a load swing
on this shared machine hits both alike), and compares time per call and objective, OSQP's
answer brought back inside the input polytope as the commit does.

Run it with ``safeform bench --least-violation`` (writes ``least_violation.json``).
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import osqp
import scipy.sparse as sp

from agent import local_qp
from coordinator.bench.machine import load_average, machine_info
from protocol.arrays import FloatArray
from protocol.run_options import effective_scenario
from protocol.scenario import load_scenario
from protocol.scenario_catalog import find_scenario

Rows = list[tuple[FloatArray, float]]
Problem = tuple[Rows, FloatArray, FloatArray, FloatArray]
DEFAULT_STEPS = 200


def capture(steps: int = DEFAULT_STEPS) -> list[Problem]:
    """Every least-violation problem of example 3 (real time, 20 ms, 50 % loss, seed 0)."""
    from coordinator.reference.inmemory import run_inmemory

    problems: list[Problem] = []
    solve = local_qp.least_violation

    def recording(hard: Rows, target: FloatArray, c_in: FloatArray,
                  h_in: FloatArray) -> FloatArray:
        problems.append(([(a.copy(), lo) for a, lo in hard], target.copy(), c_in.copy(),
                         h_in.copy()))
        return solve(hard, target, c_in, h_in)

    scenario = effective_scenario(load_scenario(find_scenario("paper_ex3_circle_to_triangle")),
                                  seed=0, mode="realtime", drop=0.5, latency_ms="20")
    local_qp.least_violation = recording
    try:
        run_inmemory(scenario, steps=steps)
    finally:
        local_qp.least_violation = solve
    return problems


def objective(u: FloatArray, hard: Rows, target: FloatArray) -> float:
    """The least-violation objective of ``u`` (its slacks the rows' shortfalls)."""
    tight = local_qp.COMMIT_TIGHTENING_MPS2
    slack = [max(0.0, lo + tight - float(a @ u)) for a, lo in hard]
    return 0.5 * float((u - target) @ (u - target)) \
        + 0.5 * local_qp._VIOLATION_WEIGHT * sum(s * s for s in slack)


def solve_osqp(hard: Rows, target: FloatArray, c_in: FloatArray,
               h_in: FloatArray) -> tuple[FloatArray, str]:
    """The same QP through OSQP at the robots' settings, brought inside the polytope."""
    dim, kc = len(target), len(hard)
    n = dim + kc
    a_rows = np.zeros((2 * kc + len(h_in), n))
    lo = np.full(len(a_rows), -np.inf)
    up = np.full(len(a_rows), np.inf)
    for k, (a_u, need) in enumerate(hard):
        a_rows[k, :dim], a_rows[k, dim + k] = a_u, 1.0
        lo[k] = need + local_qp.COMMIT_TIGHTENING_MPS2
        a_rows[kc + k, dim + k], lo[kc + k] = 1.0, 0.0
    a_rows[2 * kc:, :dim], up[2 * kc:] = c_in, h_in
    weights = np.concatenate([np.ones(dim), np.full(kc, local_qp._VIOLATION_WEIGHT)])
    solver = osqp.OSQP()
    solver.setup(sp.diags(weights, format="csc"), np.concatenate([-target, np.zeros(kc)]),
                 sp.csc_matrix(a_rows), lo, up, **local_qp.OSQP_SETTINGS)
    res = solver.solve(raise_error=False)
    u = np.asarray(res.x[:dim], dtype=np.float64)
    load = c_in @ u
    over = load > h_in
    if np.any(over):
        u = u * float(np.min(h_in[over] / load[over]))
    return u, str(res.info.status)


@dataclass
class Report:
    command: str
    machine: dict[str, object]
    load_before: float
    load_after: float
    problems: int
    daqp_median_us: float
    daqp_p99_us: float
    osqp_median_us: float
    osqp_p99_us: float
    osqp_statuses: dict[str, int]
    daqp_objective_worse: int  # problems where DAQP's objective exceeds OSQP's (rel 1e-9)
    daqp_objective_better: int


def measure(steps: int, command: str) -> Report:
    load_before = load_average()[0]
    problems = capture(steps)
    t_daqp: list[float] = []
    t_osqp: list[float] = []
    statuses: dict[str, int] = {}
    worse = better = 0
    for hard, target, c_in, h_in in problems:
        t0 = time.perf_counter()
        u = local_qp.least_violation(hard, target, c_in, h_in)
        t1 = time.perf_counter()
        u_ref, status = solve_osqp(hard, target, c_in, h_in)
        t2 = time.perf_counter()
        t_daqp.append(t1 - t0)
        t_osqp.append(t2 - t1)
        statuses[status] = statuses.get(status, 0) + 1
        ours, theirs = objective(u, hard, target), objective(u_ref, hard, target)
        scale = 1e-9 * max(1.0, abs(theirs))
        worse += ours > theirs + scale
        better += ours < theirs - scale
    us = 1e6
    return Report(command=command, machine=machine_info(), load_before=load_before,
                  load_after=load_average()[0],
                  problems=len(problems),
                  daqp_median_us=us * float(np.median(t_daqp)) if t_daqp else 0.0,
                  daqp_p99_us=us * float(np.percentile(t_daqp, 99)) if t_daqp else 0.0,
                  osqp_median_us=us * float(np.median(t_osqp)) if t_osqp else 0.0,
                  osqp_p99_us=us * float(np.percentile(t_osqp, 99)) if t_osqp else 0.0,
                  osqp_statuses=statuses, daqp_objective_worse=worse,
                  daqp_objective_better=better)


def least_violation_command(out_dir: Path, steps: int = DEFAULT_STEPS) -> int:
    """``safeform bench --least-violation``: writes ``least_violation.json``."""
    command = f"safeform bench --least-violation --steps {steps} --out {out_dir}"
    report = measure(steps, command)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "least_violation.json"
    path.write_text(json.dumps(asdict(report), indent=2) + "\n")
    print(json.dumps(asdict(report), indent=2))
    print(f"wrote {path}", file=sys.stderr)
    return 0
