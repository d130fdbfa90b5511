"""One run of a sweep through the in-memory reference, recorded and summarised as a real run.

``run_in_memory`` is what ``safeform run --in-memory`` does for one cell and seed: the
scenario with the cell's latency, drop probability, seed and clock mode
(``protocol.run_options.effective_scenario``, as a real run's processes apply them), run by
``coordinator.reference.inmemory.run_inmemory`` on its virtual clock, written by
``coordinator.reference.replay.record_inmemory`` (``run.mcap`` and ``summary.json``, every step
compared with the central QP, as a real sweep does), and turned into the same table row.

It is a module-level function of picklable arguments so that ``--jobs N`` can run it in
worker processes; it depends on nothing but its arguments (the in-memory run is
deterministic for a given seed), so a sweep's table is the same whatever N. What the robots'
machines log goes to the run's ``logs/inmemory.log``. (A ``measured`` compute cost makes a
run depend on the machine and its load after all; a cost per round does not.)
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from coordinator.experiment.grid import ExperimentOptions, PlannedRun
from coordinator.experiment.table import record_extras, run_row
from coordinator.reference.compute import FREE, ComputeCost
from coordinator.reference.inmemory import run_inmemory
from coordinator.reference.replay import record_inmemory
from coordinator.run.launcher import read_json_object
from protocol.run_options import effective_scenario
from protocol.scenario import Scenario

LOG_NAME = "inmemory.log"


@contextlib.contextmanager
def _logs_to(path: Path) -> Iterator[None]:
    """While inside, what the robots' machines log (logger ``safeform``: round timeouts,
    deadlines, ...) goes to ``path``, as a real run's processes write their own log files,
    instead of to the sweep's console (thousands of lines in a lossy lock-step run)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(path)
    handler.setFormatter(logging.Formatter("%(name)s %(levelname)s %(message)s"))
    logger = logging.getLogger("safeform")
    logger.addHandler(handler)
    try:
        yield
    finally:
        logger.removeHandler(handler)
        handler.close()


@dataclass(frozen=True)
class CellOutcome:
    """A finished in-memory run: its table row, and why its report failed (None: it did not,
    or none was asked for)."""

    plan: PlannedRun
    row: dict[str, Any]
    report_error: str | None = None


def run_in_memory(options: ExperimentOptions, scenario: Scenario,
                  plan: PlannedRun) -> CellOutcome:
    """Run, record and summarise ``plan`` in this process (see the module docstring)."""
    effective = effective_scenario(scenario, seed=plan.seed, mode=options.mode,
                                   drop=plan.drop, latency_ms=plan.latency_ms)
    with _logs_to(plan.run_dir / "logs" / LOG_NAME):
        compute = FREE if options.compute_cost is None else \
            ComputeCost.parse(options.compute_cost)
        record = run_inmemory(effective, compare_held=True, compute=compute)
    # Every step compared with the central QP, as the real-process sweep does.
    record_inmemory(record, plan.run_dir, scenario_path=str(options.scenario_path),
                    run_id=plan.run_id, central_steps="all")
    report_error = None
    if options.report:
        from coordinator.analysis.report import write_report  # matplotlib: only when asked

        try:
            write_report(plan.run_dir)
        except (OSError, ValueError) as err:
            report_error = str(err)
    brake, _ = record_extras(plan.run_dir)
    row = run_row(
        read_json_object(plan.run_dir / "summary.json") or {}, latency_ms=plan.latency_ms,
        drop=plan.drop, seed=plan.seed, brake_steps=brake,
        # The replayed ticks carry no age bound (the in-memory record keeps none).
        age_bound_max_s=None,
        sim_stats=record.sim_counts, run_dir=str(plan.run_dir),
        # A virtual clock: how busy the machine was changes nothing in the run.
        load_avg_1m=None, runner="inmemory", mode=options.mode,
        share_violation_max_mps2=float(record.share_violation_mps2.max(initial=0.0)))
    return CellOutcome(plan=plan, row=row, report_error=report_error)
