"""The issue's performance targets as ratios measured inside one ``safeform bench`` run.

This machine's speed varies several-fold from day to day, so every target is a ratio of two
numbers taken in the same run: a robot's CPU against the in-memory runner's on the same
scenario, the coordinator's CPU in the same unit, the step time against its floor, the
per-robot cost at N against the 5-robot ring's. ``size_ratios`` computes them per run (N,
mode), ``evaluate_targets`` checks ``TARGETS`` (the one table of target numbers) against
them. Pure: no IO.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any, Literal

from coordinator.analysis.summary import json_safe
from coordinator.bench.results import BenchReport, SizeResult

# The N-vs-5 ratios divide by the 5-robot ring in lock-step: the same formation and coupling
# as every other N, so the ratio measures growth with N and not a change of workload.
BASE_ROBOTS = 5
BASE_MODE = "lockstep"

Metric = Literal["io_overhead", "coordinator_cpu_in_robot_steps", "step_over_floor",
                 "cpu_per_robot_vs_5", "bytes_in_per_robot_vs_5", "missed_percent",
                 "inmemory_over_solver", "inmemory_rounds"]
Unit = Literal["x", "%", "rounds"]


def safe_ratio(numerator: float, denominator: float) -> float:
    """``numerator / denominator`` of two costs; NaN unless both are finite and positive (a
    zero cost is a run that measured nothing, not a free one)."""
    if not (math.isfinite(numerator) and math.isfinite(denominator)) \
            or numerator <= 0.0 or denominator <= 0.0:
        return math.nan
    return numerator / denominator


@dataclass(frozen=True, slots=True)
class SizeRatios:
    """The target figures of one run (one N in one clock mode); NaN where not measurable."""

    n_robots: int
    mode: str
    workload: str
    reference: bool
    completed: bool  # a run that stopped early counts for no target
    # A robot's CPU per step (median over robots) over the in-memory runner's CPU per
    # robot-step on the same scenario, mode and steps: what the processes and IO add.
    io_overhead: float
    # The coordinator's CPU per step in the same unit: how many in-memory robot-steps of work
    # recording one step costs.
    coordinator_cpu_in_robot_steps: float
    step_over_floor: float  # median over steps of step time / its floor
    # Ring lock-step runs only: per-robot CPU per step and bytes in per robot per step over
    # the 5-robot ring lock-step run of the same bench (NaN when that run is not in it).
    cpu_per_robot_vs_5: float
    bytes_in_per_robot_vs_5: float
    # Real time: (step, robot) pairs without a fresh control of the robot's own, held or
    # braked (``SizeResult.missed_fraction``), %; NaN in lock-step.
    missed_percent: float
    # The in-memory runner's CPU per robot-step over the part of it inside OSQP's compiled
    # calls: what the step machine costs beyond its solves.
    inmemory_over_solver: float
    inmemory_rounds: float  # the in-memory runner's mean ADMM rounds per robot-step


def ring_base(sizes: Sequence[SizeResult]) -> SizeResult | None:
    """The run the N-vs-5 ratios divide by: the 5-robot ring in lock-step that completed
    (the first, if several), or None when the bench did not run it."""
    for r in sizes:
        if r.n_robots == BASE_ROBOTS and r.mode == BASE_MODE and r.workload == "ring" \
                and r.completed:
            return r
    return None


def size_ratios(result: SizeResult, base: SizeResult | None) -> SizeRatios:
    in_memory_ms = result.inmemory.cpu_ms_per_robot_step
    comparable = base is not None and result.workload == "ring" and result.mode == BASE_MODE
    return SizeRatios(
        n_robots=result.n_robots, mode=result.mode, workload=result.workload,
        reference=result.reference, completed=result.completed,
        io_overhead=safe_ratio(result.cpu_ms_per_robot_step.median, in_memory_ms),
        coordinator_cpu_in_robot_steps=safe_ratio(result.coordinator_cpu_ms_per_step,
                                                  in_memory_ms),
        step_over_floor=result.floor_ratio.median,
        cpu_per_robot_vs_5=(safe_ratio(result.cpu_ms_per_robot_step.median,
                                       base.cpu_ms_per_robot_step.median)
                            if comparable and base is not None else math.nan),
        bytes_in_per_robot_vs_5=(safe_ratio(result.traffic.bytes_in, base.traffic.bytes_in)
                                 if comparable and base is not None else math.nan),
        missed_percent=(100.0 * result.missed_fraction if result.mode == "realtime"
                        else math.nan),
        inmemory_over_solver=safe_ratio(in_memory_ms,
                                        result.inmemory.solver_cpu_ms_per_robot_step),
        inmemory_rounds=result.inmemory.rounds_mean,
    )


def report_ratios(sizes: Sequence[SizeResult]) -> list[SizeRatios]:
    """``size_ratios`` of every run, in the report's order."""
    base = ring_base(sizes)
    return [size_ratios(r, base) for r in sizes]


@dataclass(frozen=True, slots=True)
class Target:
    """One target: ``metric`` of the run with ``n_robots`` robots in ``mode`` (a ring run if
    ``ring``) must be at most ``limit``. ``n_robots`` None: every run in ``mode``, the worst
    one counts."""

    figure: str
    metric: Metric
    n_robots: int | None
    mode: str
    ring: bool
    limit: float
    unit: Unit


MISSED = "real time, controls missed (held or braked)"

# The targets, the only place their numbers are written down.
TARGETS: tuple[Target, ...] = (
    Target("in-memory CPU per robot-step / its time inside OSQP's compiled calls, 5 robots "
           "lock-step", "inmemory_over_solver", 5, "lockstep", False, 4.0, "x"),
    Target("mean ADMM rounds per robot-step over the bench's steps, in memory, 5 robots "
           "lock-step",
           "inmemory_rounds", 5, "lockstep", False, 3.0, "rounds"),
    Target("IO overhead, 5 robots lock-step", "io_overhead", 5, "lockstep", False, 1.5, "x"),
    Target("coordinator CPU per step, in in-memory robot-steps (lock-step, worst N)",
           "coordinator_cpu_in_robot_steps", None, "lockstep", False, 1.0, "x"),
    Target("step median / floor, 5 robots lock-step", "step_over_floor", 5, "lockstep", False,
           5.0, "x"),
    Target("per-robot CPU per step, 50 vs 5 (ring, lock-step)", "cpu_per_robot_vs_5", 50,
           "lockstep", True, 1.3, "x"),
    Target("bytes in per robot per step, 50 vs 5 (ring, lock-step)", "bytes_in_per_robot_vs_5",
           50, "lockstep", True, 1.5, "x"),
    Target(f"{MISSED}, 5 robots", "missed_percent", 5, "realtime", False, 1.0, "%"),
    Target(f"{MISSED}, 10 robots", "missed_percent", 10, "realtime", False, 1.0, "%"),
    Target(f"{MISSED}, 20 robots", "missed_percent", 20, "realtime", False, 2.0, "%"),
    Target(f"{MISSED}, 50 robots (ring)", "missed_percent", 50, "realtime", True, 10.0, "%"),
)


@dataclass(frozen=True, slots=True)
class TargetResult:
    """A target against this bench: ``measured`` (NaN when not available), ``met`` (None when
    not available), and ``source``: the run it was read from, or why there is none."""

    figure: str
    limit: float
    unit: Unit
    measured: float
    met: bool | None
    source: str


def _mode_label(mode: str) -> str:
    return "lock-step" if mode == "lockstep" else "real time"


def _source(r: SizeRatios) -> str:
    return f"N={r.n_robots} {_mode_label(r.mode)}, {r.workload}" + (
        " (5-robot ring reference)" if r.reference else "")


def _missing(target: Target, base_present: bool) -> str:
    """Why a target has no measurement in this bench."""
    if target.metric in ("cpu_per_robot_vs_5", "bytes_in_per_robot_vs_5") and not base_present:
        return ("not available: no 5-robot ring lock-step run in this bench (example 3 is "
                "not compared with a ring; run N > 5 with the ring reference on)")
    needs = " with an in-memory measurement" \
        if target.metric in ("io_overhead", "coordinator_cpu_in_robot_steps",
                             "inmemory_over_solver", "inmemory_rounds") else ""
    who = "" if target.n_robots is None else f"N={target.n_robots} "
    ring = "ring " if target.ring else ""
    return f"not available: no completed {who}{ring}{_mode_label(target.mode)} run{needs}"


def evaluate_target(target: Target, ratios: Sequence[SizeRatios],
                    base_present: bool) -> TargetResult:
    """``target`` against the completed runs' ratios. Of several matching runs the run's own
    workload (not the ring reference) is read; for ``n_robots`` None the worst one."""
    matching = [r for r in ratios if r.completed and r.mode == target.mode
                and (target.n_robots is None or r.n_robots == target.n_robots)
                and (not target.ring or r.workload == "ring")
                and math.isfinite(getattr(r, target.metric))]
    if not matching:
        return TargetResult(target.figure, target.limit, target.unit, math.nan, None,
                            _missing(target, base_present))
    if target.n_robots is None:
        chosen = max(matching, key=lambda r: float(getattr(r, target.metric)))
    else:
        chosen = min(matching, key=lambda r: r.reference)  # False first: the run's own
    value = float(getattr(chosen, target.metric))
    return TargetResult(target.figure, target.limit, target.unit, value, value <= target.limit,
                        _source(chosen))


def evaluate_targets(sizes: Sequence[SizeResult],
                     targets: Sequence[Target] = TARGETS) -> list[TargetResult]:
    ratios = report_ratios(sizes)
    base_present = ring_base(sizes) is not None
    return [evaluate_target(t, ratios, base_present) for t in targets]


def derived_json(report: BenchReport) -> dict[str, Any]:
    """The ratios and targets as ``bench.json`` holds them next to the measurements (derived
    from them: ``load_report`` reads the measurements and these are computed again)."""
    out: dict[str, Any] = json_safe({
        "ratios": [asdict(r) for r in report_ratios(report.sizes)],
        "targets": [asdict(t) for t in evaluate_targets(report.sizes)],
    })
    return out
