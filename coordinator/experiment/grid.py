"""The grid of a sweep: latency and drop lists as the CLI takes them, cell names, the options
and the runs they plan."""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from coordinator.reference.compute import ComputeCost
from protocol import keys
from protocol.channel import parse_latency_spec
from protocol.run_options import Mode
from protocol.scenario import Scenario

# --------------------------------------------------------------------------- the grid


def parse_latency_list(text: str) -> list[str]:
    """``"0,5,20,50"`` (or any ``--latency-ms`` specs, comma-separated) as a list of specs;
    raises ValueError for an empty list or a bad spec."""
    specs = [part.strip() for part in text.split(",") if part.strip()]
    if not specs:
        raise ValueError("--latency-ms needs at least one value")
    for spec in specs:
        parse_latency_spec(spec)
    return specs


def parse_drop_list(text: str) -> list[float]:
    """``"0,0.1,0.3"`` as drop probabilities in [0, 1]; raises ValueError otherwise."""
    out = []
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        try:
            value = float(part)
        except ValueError:
            raise ValueError(f"drop probability {part!r} is not a number") from None
        if not 0.0 <= value <= 1.0:
            raise ValueError(f"drop probability {value} is outside [0, 1]")
        out.append(value)
    if not out:
        raise ValueError("--drop needs at least one value")
    return out


def cell_name(latency_ms: str, drop: float) -> str:
    """A directory name for one cell, e.g. ``lat20_drop0.3``."""
    lat = re.sub(r"[^A-Za-z0-9.-]+", "-", latency_ms)
    return f"lat{lat}_drop{drop:g}"


Runner = Literal["processes", "inmemory"]
RUNNERS: tuple[Runner, ...] = ("processes", "inmemory")


@dataclass(frozen=True)
class ExperimentOptions:
    """A sweep. ``in_memory``: every run through the in-memory reference (one process, a
    virtual clock) instead of real processes; ``jobs``: how many runs at once (in memory
    only: real-process runs are timed by the wall clock, see ``check``); ``compute_cost``:
    what the robots' computing costs in memory (``ComputeCost.parse``'s text; None:
    nothing)."""

    scenario_path: Path
    out_dir: Path
    latencies_ms: tuple[str, ...]
    drops: tuple[float, ...]
    seeds: int = 1
    first_seed: int = 0  # seeds are first_seed .. first_seed + seeds - 1 (to extend a sweep)
    mode: Mode = "realtime"
    report: bool = True  # each run's figures and report.md
    timeout_s: float | None = None  # per run; None: the launcher's bound
    key_file: Path | None = None
    zenoh_config: Path | None = None
    in_memory: bool = False
    jobs: int = 1
    compute_cost: str | None = None

    def __post_init__(self) -> None:
        self.check()

    @property
    def runner(self) -> Runner:
        return "inmemory" if self.in_memory else "processes"

    def check(self) -> None:
        """Raise ValueError (one line) for options that do not go together."""
        if self.jobs < 1:
            raise ValueError(f"--jobs must be at least 1, not {self.jobs}")
        if self.jobs > 1 and not self.in_memory:
            # Each real run would have its own router port and run id, but real-time runs
            # are timed by the wall clock: N at once share the CPU and measure each other.
            raise ValueError("--jobs > 1 needs --in-memory: real-process runs are timed by "
                             "the wall clock, and runs side by side would share the CPU and "
                             "measure each other's load")
        if self.in_memory and (self.timeout_s is not None or self.key_file is not None
                               or self.zenoh_config is not None):
            raise ValueError("--in-memory runs no processes: it takes none of --timeout-s, "
                             "--key-file, --zenoh-config")
        if self.compute_cost is not None:
            if not self.in_memory:
                raise ValueError("--compute-cost charges the robots' computing in memory: it "
                                 "needs --in-memory")
            ComputeCost.parse(self.compute_cost)  # its ValueError names the option's text

    def cells(self) -> list[tuple[str, float]]:
        return [(lat, drop) for drop in self.drops for lat in self.latencies_ms]

    def seed_range(self) -> range:
        return range(self.first_seed, self.first_seed + self.seeds)


@dataclass(frozen=True)
class PlannedRun:
    """One run of a sweep: its cell, its seed, where it is written and its run id."""

    index: int  # 0-based position in the sweep's order (cells, then seeds)
    latency_ms: str
    drop: float
    seed: int
    run_dir: Path
    run_id: str


def planned_runs(options: ExperimentOptions, scenario_name: str) -> list[PlannedRun]:
    """Every run of the sweep in its order; run ids differ between runs (they name the
    scenario, cell and seed), so no two runs of a sweep share their Zenoh keys."""
    name = re.sub(r"[^A-Za-z0-9_-]+", "-", scenario_name)[:24]
    out: list[PlannedRun] = []
    for lat, drop in options.cells():
        for seed in options.seed_range():
            run_id = keys.check_run_id(
                re.sub(r"[^A-Za-z0-9_-]+", "-", f"x{name}-l{lat}-d{drop:g}-s{seed}")[:64])
            out.append(PlannedRun(index=len(out), latency_ms=lat, drop=drop, seed=seed,
                                  run_dir=options.out_dir / cell_name(lat, drop) / f"seed{seed}",
                                  run_id=run_id))
    return out


# One in-memory run of example 3 (5 robots, 480 steps, real time, 20 ms, 10 % drops) on a
# busy 2-core machine: 8.5 s for the run, its record and its summary comparing every step with
# the central QP; its figures and report.md 13 s more.
INMEMORY_S_PER_ROBOT_STEP = 0.0035
INMEMORY_REPORT_S = 13.0


def estimate_s(scenario: Scenario, options: ExperimentOptions,
               overhead_s: float = 12.0) -> float:
    """A rough wall-time estimate of the sweep: per real-process run the sim time (real time)
    plus start-up, summary and report (``overhead_s``, measured on a 2-core machine); per
    in-memory run ``INMEMORY_S_PER_ROBOT_STEP`` a robot-step and ``INMEMORY_REPORT_S`` for its
    report, ``jobs`` runs at once (at most one per core)."""
    runs = len(options.cells()) * options.seeds
    if options.in_memory:
        at_once = min(options.jobs, os.cpu_count() or 1)
        robot_steps = scenario.steps * scenario.n_robots
        per_run = INMEMORY_S_PER_ROBOT_STEP * robot_steps + (
            INMEMORY_REPORT_S if options.report else 0.0)
        return runs * per_run / at_once
    per_run = (scenario.duration_s if options.mode == "realtime" else 0.5 * scenario.duration_s)
    return runs * (per_run + overhead_s)


