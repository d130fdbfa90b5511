"""Synthetic bench results for the unit tests: every field set, numbers chosen so each
derived figure is easy to check by hand."""

from __future__ import annotations

import math

from coordinator.analysis.numbers import Distribution
from coordinator.bench.results import (
    BenchReport,
    InMemoryCost,
    PaperCheck,
    PingPong,
    SizeResult,
    Traffic,
)

NAN = math.nan


def dist(median: float) -> Distribution:
    """median m, p90 2m, p99 3m, max 4m, mean m."""
    return Distribution(10, median, 2 * median, 3 * median, 4 * median, median)


def traffic(bytes_in: float = 2500.0) -> Traffic:
    return Traffic(12.0, 13.0, 2000.0, bytes_in, 10.0, 1800.0)


def size_result(n: int, mode: str = "realtime", keeps_up: bool = True, *,
                workload: str | None = None, reference: bool = False,
                cpu_ms: float = 1.25, inmemory_ms: float = 0.5,
                coordinator_ms: float = 2.0, bytes_in: float = 2500.0,
                held_fraction: float | None = None, braked_fraction: float = 0.0,
                floor_ratio: float = 3.3,
                completed: bool = True, solver_ms: float = 0.25,
                inmemory_rounds: float = 2.0) -> SizeResult:
    held = (0.0 if keeps_up else 0.25) if held_fraction is None else held_fraction
    return SizeResult(
        n_robots=n, mode=mode, scenario="s",
        workload=workload or ("paper_ex3" if n == 5 else "ring"), reference=reference,
        steps=100, measured_steps=94, completed=completed,
        exit_reason="completed" if completed else "sim exited", keeps_up=keeps_up,
        held_fraction=held, braked_fraction=braked_fraction, partners=4.0, step_ms=dist(3.0),
        rounds=dist(2.0),
        robot_rounds_mean=2.0, local_solve_ms=dist(0.4), floor_ms=dist(0.9),
        floor_ratio=dist(floor_ratio), optimality_gap=dist(1e-7), gap_within_target=1.0,
        half_split_gap=dist(0.5), central_solve_ms=dist(0.2), central_total_ms=dist(1.5),
        cpu_ms_per_robot_step=dist(cpu_ms), main_thread_cpu_ms_per_robot_step=dist(1.0),
        sim_cpu_ms_per_step=0.3, coordinator_cpu_ms_per_step=coordinator_ms,
        cpu_floor_ms=4.4, traffic=traffic(bytes_in), peak_rss_mib_robot=dist(80.0),
        peak_rss_mib_sim=70.0, peak_rss_mib_coordinator=NAN, collisions=0,
        min_pair_distance_m=0.8, wall_time_s=10.0, run_dir="runs/x",
        load_1min_start=1.5, load_1min_end=2.5,
        inmemory=InMemoryCost(mode, inmemory_ms, 94, inmemory_rounds, 2.5, 2.75, solver_ms))


def report(sizes: list[SizeResult]) -> BenchReport:
    return BenchReport(
        command="safeform bench", date="2026-01-01T00:00:00+00:00",
        machine={"nproc": 2, "cpu_model": "Test CPU", "ram_gib": 24.0, "python": "3.11.7",
                 "os": "Linux", "packages": {}},
        load_before=(0.1, 0.2, 0.3), load_after=(0.4, 0.5, 0.6),
        pingpong=PingPong(1000, 200, dist(0.1)), sizes=sizes,
        paper=[PaperCheck("paper_ex1_rigid", 480, dist(2.0), dist(1e-8), 1.0)])
