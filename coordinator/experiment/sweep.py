"""``run_experiment``: every cell and seed of a sweep as one run: real processes one after the
other, or in memory, in this process or in ``jobs`` worker processes."""

from __future__ import annotations

import asyncio
import contextlib
import math
import multiprocessing
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from coordinator.analysis.numbers import fmt
from coordinator.experiment.grid import ExperimentOptions, PlannedRun, planned_runs
from coordinator.experiment.inmemory import CellOutcome, run_in_memory
from coordinator.experiment.table import (
    CSV_NAME,
    ExperimentFileError,
    describe_kind,
    merge_rows,
    read_csv,
    record_extras,
    run_key,
    run_row,
    sweep_kind,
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
from protocol.scenario import Scenario

# --------------------------------------------------------------------------- the sweep


# The tables are rewritten after a run at most this often (s); a real-process run lasts
# longer, so its sweep writes them after every run.
OUTPUTS_EVERY_S = 10.0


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
    """Run every cell and seed: real processes one after the other, or in memory
    (``options.in_memory``) ``options.jobs`` at a time. The outputs are written after a run
    at most every ``OUTPUTS_EVERY_S`` (a stream of in-memory runs is not held up redrawing
    the heat map) and at the end, also when the sweep is interrupted or fails, so it leaves
    the tables of what ran; the rows are in the sweep's order whatever order the runs
    finished in. ``report``: called with each real run's directory when ``options.report``
    (the CLI passes ``coordinator.analysis.report.write_report``; an in-memory run writes its
    own report where it runs)."""
    result = ExperimentResult()
    earlier = earlier_rows(options, scenario.name)
    if earlier:
        say(f"extending the sweep in {options.out_dir}: keeping {len(earlier)} earlier run(s)")
    t0 = time.perf_counter()
    plans = planned_runs(options, scenario.name)
    done: dict[int, dict[str, Any]] = {}
    written_at = -math.inf

    def finished(plan: PlannedRun, row: dict[str, Any], wall_s: float | None) -> None:
        nonlocal written_at
        done[plan.index] = row
        result.rows = [done[k] for k in sorted(done)]
        wall = f", {wall_s:.1f} s" if wall_s is not None else ""
        say(f"[{len(done)}/{len(plans)}] latency {plan.latency_ms} ms, drop {plan.drop:g}, "
            f"seed {plan.seed}: {row['exit']}; min distance "
            f"{fmt(row['min_pair_distance_m'], '.3f')} m, collisions {row['collisions']}, "
            f"braked or fallback {fmt(row['fallback_fraction'], '.1%')} of robot-steps{wall}")
        now = time.perf_counter()
        result.wall_time_s = now - t0
        if now - written_at >= OUTPUTS_EVERY_S:
            result.outputs = write_outputs(options, scenario.name,
                                           merge_rows(earlier, result.rows), result.wall_time_s)
            written_at = time.perf_counter()

    try:
        if options.in_memory:
            result.interrupted = _run_in_memory(options, scenario, plans, finished, say)
        else:
            result.interrupted = _run_processes(options, scenario, plans, finished, say,
                                                interrupt, report)
    finally:
        result.wall_time_s = time.perf_counter() - t0
        if result.rows:
            result.outputs = write_outputs(options, scenario.name,
                                           merge_rows(earlier, result.rows), result.wall_time_s)
    if result.interrupted:
        say(f"interrupted after {len(done)} of {len(plans)} runs")
    return result


_Finished = Callable[[PlannedRun, dict[str, Any], float | None], None]


def _run_processes(options: ExperimentOptions, scenario: Scenario, plans: list[PlannedRun],
                   finished: _Finished, say: Callable[[str], None],
                   interrupt: asyncio.Event | None,
                   report: Callable[[Path], object] | None) -> bool:
    """Each planned run with real processes, one after the other; returns whether the sweep
    was interrupted."""
    for plan in plans:
        run_dir = plan.run_dir
        launch = LaunchOptions(
            scenario_path=options.scenario_path, out_dir=run_dir, run_id=plan.run_id,
            seed=plan.seed, mode=options.mode, drop=plan.drop, latency_ms=plan.latency_ms,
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
            return True
        if options.report and report is not None:
            try:
                report(run_dir)
            except (OSError, ValueError) as err:
                say(f"  report of {run_dir} failed: {err}")
        brake, age_max = record_extras(run_dir)
        row = run_row(outcome.summary, latency_ms=plan.latency_ms, drop=plan.drop,
                      seed=plan.seed, brake_steps=brake, age_bound_max_s=age_max,
                      sim_stats=read_json_object(run_dir / "logs" / "sim-stats.json"),
                      run_dir=str(run_dir), load_avg_1m=load)
        finished(plan, row, outcome.wall_time_s)
    return False


def _run_in_memory(options: ExperimentOptions, scenario: Scenario, plans: list[PlannedRun],
                   finished: _Finished, say: Callable[[str], None]) -> bool:
    """Each planned run in memory: in this process with one job, else in ``options.jobs``
    spawned worker processes; returns whether the sweep was interrupted (Ctrl-C or SIGTERM:
    the runs under way, and the few the pool already queued to its workers, finish and are
    kept; the others are not started)."""
    delivered: set[int] = set()

    def one_done(outcome: CellOutcome) -> None:
        if outcome.report_error is not None:
            say(f"  report of {outcome.plan.run_dir} failed: {outcome.report_error}")
        delivered.add(outcome.plan.index)
        wall = outcome.row.get("wall_time_s")
        finished(outcome.plan, outcome.row, wall if isinstance(wall, float) else None)

    with _interrupts_raise():
        if options.jobs == 1:
            try:
                for plan in plans:
                    one_done(run_in_memory(options, scenario, plan))
            except KeyboardInterrupt:
                return True
            return False
        # Spawn, never fork: a forked child of a process that has used zenoh can hang.
        pool = ProcessPoolExecutor(max_workers=options.jobs,
                                   mp_context=multiprocessing.get_context("spawn"),
                                   initializer=_ignore_interrupts)
        with _single_threaded_children():
            futures = [pool.submit(run_in_memory, options, scenario, plan) for plan in plans]
        try:
            for future in as_completed(futures):
                one_done(future.result())
        except KeyboardInterrupt:
            # The workers ignore the signal: what they hold finishes, and is kept.
            pool.shutdown(wait=True, cancel_futures=True)
            for future in futures:
                if future.done() and not future.cancelled() and future.exception() is None \
                        and future.result().plan.index not in delivered:
                    one_done(future.result())
            return True
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
        return False


# The numerical libraries' thread pools: the workers are the parallelism, one run each.
_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@contextlib.contextmanager
def _single_threaded_children() -> Iterator[None]:
    """While inside, processes started inherit one thread per numerical library (unless the
    user set a number): N workers with a BLAS pool each would oversubscribe the cores."""
    previous = {name: os.environ.get(name) for name in _THREAD_VARIABLES}
    for name, value in previous.items():
        if value is None:
            os.environ[name] = "1"
    try:
        yield
    finally:
        for name, value in previous.items():
            if value is None:
                os.environ.pop(name, None)


def _ignore_interrupts() -> None:
    """A worker's initializer: Ctrl-C reaches the whole process group, and the parent
    decides (it lets the runs under way finish)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


@contextlib.contextmanager
def _interrupts_raise() -> Iterator[None]:
    """While inside, SIGTERM stops an in-memory sweep as Ctrl-C does (KeyboardInterrupt), so
    the tables of the runs that finished are written."""
    if threading.current_thread() is not threading.main_thread():
        yield  # signal handlers can only be set from the main thread
        return

    def on_term(_signum: int, _frame: object) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, on_term)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def earlier_rows(options: ExperimentOptions, scenario: str) -> list[dict[str, Any]]:
    """The rows already in ``out_dir/experiment.csv`` that this sweep will not re-run, so that
    extending a sweep (``--first-seed``, more cells) into the same directory keeps them in the
    table instead of overwriting them. Raises ExperimentFileError when the directory holds a
    sweep of another scenario, mode or runner (or a file that is not an experiment table)."""
    path = options.out_dir / CSV_NAME
    if not path.exists():
        return []
    rows = read_csv(path)
    kind = (scenario, options.mode, options.runner)
    other = {sweep_kind(r) for r in rows} - {kind}
    if other:
        listed = ", ".join(describe_kind(k) for k in sorted(other))
        raise ExperimentFileError(f"{options.out_dir} holds a sweep of {listed}, not "
                                  f"{describe_kind(kind)}: choose another --out")
    planned = {(lat, drop, seed) for lat, drop in options.cells()
               for seed in options.seed_range()}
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
