"""From a recorded bench run to its numbers: the committed controls against the centralized QP
on the same states (timed), and one ``SizeResult``; the paper checks in the in-memory runner."""

from __future__ import annotations

import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agent.schedules import FormationSchedule
from coordinator.analysis.keeping_up import keeps_up, missed_shares
from coordinator.analysis.numbers import Distribution
from coordinator.analysis.summary import step_comparisons
from coordinator.bench.results import (
    InMemoryCost,
    PaperCheck,
    ProcessUse,
    SizeResult,
    Traffic,
    floor_ms,
    floor_ratio,
)
from coordinator.bench.scenarios import mean_partners
from coordinator.record.reader import LoadedRun
from coordinator.reference.central import (
    build_problem,
    joint_cost,
    optimality_gap,
    solve_central,
    solve_half_split,
)
from coordinator.reference.inmemory import run_inmemory
from protocol.arrays import FloatArray
from protocol.run_options import parse_robot_ids, robot_process_spec
from protocol.scenario import load_scenario
from protocol.scenario_catalog import shipped_path

GAP_TARGET = 1e-3


@dataclass(frozen=True, slots=True)
class StepComparison:
    """Per measured step: the committed controls' and the half split's relative cost gaps to
    the centralized QP, and that QP's OSQP solve time and total time (rows + set-up + solve)."""

    gap: FloatArray
    half_split_gap: FloatArray
    central_solve_ms: FloatArray
    central_total_ms: FloatArray


def compare_with_central(run: LoadedRun, steps: Sequence[int]) -> StepComparison:
    """For each of ``steps``: the committed joint control's gap to the centralized QP on the
    recorded state and ``u_des``, the half split's gap, and the central QP's times."""
    sc = run.scenario
    schedule = FormationSchedule(sc)
    weight = sc.safety.formation_slack_weight
    n = len(steps)
    gap, half, solve_ms, total_ms = (np.full(n, np.nan) for _ in range(4))
    for idx, k in enumerate(steps):
        if not (np.all(np.isfinite(run.p[k])) and np.all(np.isfinite(run.u_des[k]))
                and np.all(np.isfinite(run.u_committed[k]))):
            continue
        t0 = time.perf_counter()
        problem = build_problem(sc, float(run.t[k]), run.p[k], run.v[k], schedule, run.u_des[k])
        central = solve_central(sc, problem)
        total_ms[idx] = (time.perf_counter() - t0) * 1e3
        solve_ms[idx] = central.solve_time_s * 1e3
        if not central.feasible:
            continue
        gap[idx] = optimality_gap(joint_cost(run.u_committed[k], problem, weight), central.cost)
        half[idx] = optimality_gap(solve_half_split(sc, problem).cost, central.cost)
    return StepComparison(gap, half, solve_ms, total_ms)


def per_robot_use(usage: dict[str, ProcessUse], n_robots: int) -> list[ProcessUse]:
    """Each robot's share of its process's CPU and memory, in robot order: a process hosting
    several robots (``robots-<a>-<b>``) counts once for each, divided among them."""
    shares: list[tuple[int, ProcessUse]] = []
    for name, use in usage.items():
        if not name.startswith("robot"):
            continue
        ids = parse_robot_ids(robot_process_spec(name), n_robots)
        k = len(ids)
        share = use if k == 1 else ProcessUse(use.cpu_s_per_step / k,
                                              use.main_cpu_s_per_step / k,
                                              use.peak_rss_mib / k)
        shares += [(i, share) for i in ids]
    return [use for _, use in sorted(shares, key=lambda s: s[0])]


def analyse_run(run: LoadedRun, *, mode: str, one_hop_ms: float, usage: dict[str, ProcessUse],
                traffic: Traffic, sim_stats: dict[str, Any], summary: dict[str, Any],
                first: int, last: int, completed: bool, exit_reason: str,
                wall_time_s: float, run_dir: Path, workload: str, reference: bool,
                load_1min: tuple[float, float], inmemory: InMemoryCost) -> SizeResult:
    sc = run.scenario
    n = sc.n_robots
    window = list(range(first, min(last, run.n_steps)))
    k = np.asarray(window, dtype=np.int64)
    step_ms = run.step_latency_ms[k] if k.size else np.zeros(0)
    rounds = np.nanmax(run.rounds[k], axis=1) if k.size else np.zeros(0)
    robot_rounds = run.rounds[k] if k.size else np.zeros(0)
    robot_rounds_mean = float(np.nanmean(robot_rounds)) \
        if np.any(np.isfinite(robot_rounds)) else math.nan
    # The median robot's solve time, not the slowest one's: with N processes on 2 cores the
    # slowest is usually one that was preempted mid-solve, which says nothing about a floor.
    solve_ms = np.nanmedian(run.solve_time_s[k], axis=1) * 1e3 if k.size else np.zeros(0)
    floor = floor_ms(rounds, one_hop_ms, solve_ms)
    comparison = compare_with_central(run, window)
    gaps = comparison.gap[np.isfinite(comparison.gap)]
    within = float(np.mean(gaps <= GAP_TARGET)) if gaps.size else math.nan
    robots = per_robot_use(usage, n)
    held_fraction, braked_fraction = missed_shares(sim_stats, sc.steps * n)

    def proc(name: str) -> ProcessUse | None:
        return usage.get(name)

    sim_use, coord_use, router_use = proc("sim"), proc("coordinator"), proc("router")
    cpu_total_s = sum(u.cpu_s_per_step for u in usage.values())
    cores = os.cpu_count() or 1
    cpu_floor = cpu_total_s * 1e3 / cores if usage else math.nan
    collisions = summary.get("collisions")
    min_d = summary.get("min_pair_distance_m")
    return SizeResult(
        n_robots=n, mode=mode, scenario=sc.name, workload=workload, reference=reference,
        steps=sc.steps, measured_steps=len(window),
        completed=completed, exit_reason=exit_reason,
        keeps_up=keeps_up(mode, held_fraction, braked_fraction),
        held_fraction=held_fraction, braked_fraction=braked_fraction,
        partners=mean_partners(sc, run.p[k] if k.size else run.p),
        step_ms=Distribution.of(step_ms), rounds=Distribution.of(rounds),
        robot_rounds_mean=robot_rounds_mean,
        local_solve_ms=Distribution.of(solve_ms), floor_ms=Distribution.of(floor),
        floor_ratio=Distribution.of(floor_ratio(step_ms, floor)),
        optimality_gap=Distribution.of(comparison.gap), gap_within_target=within,
        half_split_gap=Distribution.of(comparison.half_split_gap),
        central_solve_ms=Distribution.of(comparison.central_solve_ms),
        central_total_ms=Distribution.of(comparison.central_total_ms),
        cpu_ms_per_robot_step=Distribution.of([u.cpu_s_per_step * 1e3 for u in robots]),
        main_thread_cpu_ms_per_robot_step=Distribution.of(
            [u.main_cpu_s_per_step * 1e3 for u in robots]),
        sim_cpu_ms_per_step=sim_use.cpu_s_per_step * 1e3 if sim_use else math.nan,
        coordinator_cpu_ms_per_step=(coord_use.cpu_s_per_step * 1e3 if coord_use
                                     else math.nan),
        cpu_floor_ms=cpu_floor,
        traffic=traffic,
        peak_rss_mib_robot=Distribution.of([u.peak_rss_mib for u in robots]),
        peak_rss_mib_sim=sim_use.peak_rss_mib if sim_use else math.nan,
        peak_rss_mib_coordinator=coord_use.peak_rss_mib if coord_use else math.nan,
        collisions=int(collisions) if isinstance(collisions, int) else -1,
        min_pair_distance_m=float(min_d) if isinstance(min_d, int | float) else math.nan,
        wall_time_s=wall_time_s, run_dir=str(run_dir),
        load_1min_start=load_1min[0], load_1min_end=load_1min[1], inmemory=inmemory,
        coordinator_main_cpu_ms_per_step=(coord_use.main_cpu_s_per_step * 1e3 if coord_use
                                          else math.nan),
        router_cpu_ms_per_step=router_use.cpu_s_per_step * 1e3 if router_use else math.nan,
    )


def paper_check(name: str) -> PaperCheck:
    """Rounds and gap of the warm-started ADMM on a paper scenario (in-memory runner)."""
    scenario = load_scenario(shipped_path(name))
    record = run_inmemory(scenario)
    _, gap, _ = step_comparisons(scenario, np.asarray(record.t, dtype=np.float64), record.p,
                                 record.v, record.u, record.u_des)
    rounds = np.nanmax(np.asarray(record.rounds, dtype=np.float64), axis=1)
    finite = gap[np.isfinite(gap)]
    within = float(np.mean(finite <= GAP_TARGET)) if finite.size else math.nan
    return PaperCheck(name, scenario.steps, Distribution.of(rounds), Distribution.of(gap),
                      within)
