"""``run_experiment``: every cell and seed of a sweep as one real run, one after the other."""

from __future__ import annotations

import asyncio
import os
import re
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from coordinator.analysis.numbers import fmt
from coordinator.experiment.grid import ExperimentOptions, cell_name
from coordinator.experiment.table import (
    CSV_NAME,
    ExperimentFileError,
    merge_rows,
    read_csv,
    record_extras,
    run_key,
    run_row,
    write_outputs,
)
from coordinator.record.writer import RunRecorder
from coordinator.run.launcher import (
    LaunchOptions,
    RunOutcome,
    launch_run,
    read_json_object,
    signals_handled,
)
from coordinator.run.monitor import PlainProgress, ProgressView
from protocol import keys
from protocol.scenario import Scenario

# --------------------------------------------------------------------------- the sweep


class _RunLog(PlainProgress):
    """A run's progress lines go to its own log file, not the experiment's console."""


@dataclass
class ExperimentResult:
    rows: list[dict[str, Any]] = field(default_factory=list)
    outputs: dict[str, Path] = field(default_factory=dict)
    interrupted: bool = False
    wall_time_s: float = 0.0

    @property
    def collisions(self) -> int:
        return int(sum(int(r.get("collisions") or 0) for r in self.rows))


def run_experiment(options: ExperimentOptions, scenario: Scenario, *,
                   say: Callable[[str], None] = print,
                   interrupt: asyncio.Event | None = None,
                   report: Callable[[Path], object] | None = None) -> ExperimentResult:
    """Run every cell and seed, sequentially; write the outputs after every run (so an
    interrupted sweep leaves the tables of what ran). ``report``: called with each run's
    directory when ``options.report`` (the CLI passes
    ``coordinator.analysis.report.write_report``)."""
    result = ExperimentResult()
    earlier = earlier_rows(options, scenario.name)
    if earlier:
        say(f"extending the sweep in {options.out_dir}: keeping {len(earlier)} earlier run(s)")
    t0 = time.perf_counter()
    total = len(options.cells()) * options.seeds
    index = 0
    name = re.sub(r"[^A-Za-z0-9_-]+", "-", scenario.name)[:24]
    for lat, drop in options.cells():
        for seed in range(options.first_seed, options.first_seed + options.seeds):
            index += 1
            run_dir = options.out_dir / cell_name(lat, drop) / f"seed{seed}"
            run_id = keys.check_run_id(
                re.sub(r"[^A-Za-z0-9_-]+", "-", f"x{name}-l{lat}-d{drop:g}-s{seed}")[:64])
            launch = LaunchOptions(
                scenario_path=options.scenario_path, out_dir=run_dir, run_id=run_id,
                seed=seed, mode=options.mode, drop=drop, latency_ms=lat,
                timeout_s=options.timeout_s, key_file=options.key_file,
                zenoh_config=options.zenoh_config,
                # Every step, as the committed tables were made: a cell's gap median and p99
                # stay comparable with earlier sweeps that experiment-table merges in.
                central_steps="all")
            run_dir.mkdir(parents=True, exist_ok=True)
            load = os.getloadavg()[0]  # real-time runs share the machine: say how busy it was
            with open(run_dir / "progress.log", "w") as log:
                progress: ProgressView = _RunLog(log)
                outcome = asyncio.run(_launch(launch, scenario, progress, interrupt))
            if outcome.interrupted:
                result.interrupted = True
                say(f"[{index}/{total}] interrupted")
                break
            if options.report and report is not None:
                try:
                    report(run_dir)
                except (OSError, ValueError) as err:
                    say(f"  report of {run_dir} failed: {err}")
            brake, age_max = record_extras(run_dir)
            row = run_row(outcome.summary, latency_ms=lat, drop=drop, seed=seed,
                          brake_steps=brake, age_bound_max_s=age_max,
                          sim_stats=read_json_object(run_dir / "logs" / "sim-stats.json"),
                          run_dir=str(run_dir), load_avg_1m=load)
            result.rows.append(row)
            say(f"[{index}/{total}] latency {lat} ms, drop {drop:g}, seed {seed}: "
                f"{outcome.exit_reason}; min distance {fmt(row['min_pair_distance_m'], '.3f')}"
                f" m, collisions {row['collisions']}, brake steps {row['brake_steps']}, "
                f"{outcome.wall_time_s:.1f} s")
            result.wall_time_s = time.perf_counter() - t0
            result.outputs = write_outputs(options, scenario.name,
                                           merge_rows(earlier, result.rows), result.wall_time_s)
        if result.interrupted:
            break
    result.wall_time_s = time.perf_counter() - t0
    if result.rows:
        result.outputs = write_outputs(options, scenario.name, merge_rows(earlier, result.rows),
                                       result.wall_time_s)
    return result


def earlier_rows(options: ExperimentOptions, scenario: str) -> list[dict[str, Any]]:
    """The rows already in ``out_dir/experiment.csv`` that this sweep will not re-run, so that
    extending a sweep (``--first-seed``, more cells) into the same directory keeps them in the
    table instead of overwriting them. Raises ExperimentFileError when the directory holds a
    sweep of another scenario or mode (or a file that is not an experiment table)."""
    path = options.out_dir / CSV_NAME
    if not path.exists():
        return []
    rows = read_csv(path)
    other = {(r.get("scenario"), r.get("mode")) for r in rows} - {(scenario, options.mode)}
    if other:
        listed = ", ".join(f"{s} ({m})" for s, m in sorted(other, key=str))
        raise ExperimentFileError(f"{options.out_dir} holds a sweep of {listed}, not "
                                  f"{scenario} ({options.mode}): choose another --out")
    planned = {(lat, drop, seed) for lat, drop in options.cells()
               for seed in range(options.first_seed, options.first_seed + options.seeds)}
    return [r for r in rows if run_key(r) not in planned]


async def _launch(options: LaunchOptions, scenario: Scenario, progress: ProgressView,
                  interrupt: asyncio.Event | None) -> RunOutcome:
    stop = asyncio.Event()
    if interrupt is not None and interrupt.is_set():
        stop.set()

    def on_signal(_name: str) -> None:
        stop.set()
        if interrupt is not None:
            interrupt.set()

    with signals_handled(on_signal):
        return await launch_run(options, scenario, progress, recorder_factory=RunRecorder,
                                interrupt=stop)
