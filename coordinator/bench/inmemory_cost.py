"""The in-memory runner's CPU per robot-step, the denominator of the bench's IO overhead.

``coordinator.reference.inmemory.run_inmemory`` drives the robots' own step machines and the
sim's rules on a virtual clock in one process, with no IO. ``measure_inmemory`` runs it on
the scenario file a distributed bench run loaded, in the same clock mode and over the same
step window, in a fresh child process (``python -m coordinator.bench.inmemory_cost``): its
CPU is one process's, as a robot's is, and neither the bench process's heap (every run's
record) nor its router's threads count. Only the run loop is timed, step by step
(``RunRecord.step_cpu_s``): not the imports, not the scenario's loading, not the runner's
bookkeeping after the loop.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np

from coordinator.analysis.summary import json_safe
from coordinator.bench.machine import load_average
from coordinator.bench.results import InMemoryCost
from coordinator.reference.inmemory import RunRecord, run_inmemory
from protocol.run_options import Mode
from protocol.scenario import Scenario, load_scenario

INMEMORY_TIMEOUT_S = 900.0  # 50 robots x 200 steps take about a minute on a loaded core


def window_cost(record: RunRecord, mode: str, first: int, last: int,
                load_1min: tuple[float, float]) -> InMemoryCost:
    """CPU per robot-step (ms) and mean rounds per robot-step over steps ``first`` to
    ``last - 1`` of ``record``: the steps a distributed run's CPU window covers (its ticks
    ``first`` to ``last``)."""
    n = record.scenario.n_robots
    stop = min(last, len(record.step_cpu_s))
    steps = max(stop - first, 0)
    if steps == 0 or n == 0:
        return InMemoryCost.missing(mode)
    cpu_s = float(np.sum(record.step_cpu_s[first:stop]))
    solver_s = float(np.sum(record.solver_cpu_s[first:stop])) \
        if len(record.solver_cpu_s) >= stop else float("nan")
    rounds = float(np.mean(record.rounds[first:stop]))
    return InMemoryCost(mode=mode, cpu_ms_per_robot_step=cpu_s * 1e3 / (steps * n),
                        measured_steps=steps, rounds_mean=rounds,
                        load_1min_start=load_1min[0], load_1min_end=load_1min[1],
                        solver_cpu_ms_per_robot_step=solver_s * 1e3 / (steps * n))


def measure(scenario: Scenario, mode: Mode, first: int, last: int) -> InMemoryCost:
    """Run the in-memory runner for ``last`` steps of ``scenario`` in ``mode`` and take the
    window's cost (in this process: the child calls it)."""
    load_start = load_average()[0]
    record = run_inmemory(scenario, steps=last, realtime=mode == "realtime")
    return window_cost(record, mode, first, last, (load_start, load_average()[0]))


async def measure_inmemory(scenario_path: Path, mode: Mode, first: int, last: int,
                           log_path: Path, interrupt: asyncio.Event) -> InMemoryCost:
    """``measure`` in a child process. A child that fails or times out gives a missing cost
    (NaN, "n/a" in the tables) and a line on stderr naming its log, an interrupted one just
    the missing cost: the distributed numbers stand without it."""
    log_path.parent.mkdir(parents=True, exist_ok=True)
    with open(log_path, "wb") as log:
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "coordinator.bench.inmemory_cost",
            "--scenario", str(scenario_path), "--mode", mode, "--first", str(first),
            "--last", str(last), stdin=asyncio.subprocess.DEVNULL,
            stdout=asyncio.subprocess.PIPE, stderr=log)
        output = asyncio.ensure_future(proc.communicate())
        stop = asyncio.ensure_future(interrupt.wait())
        try:
            await asyncio.wait({output, stop}, timeout=INMEMORY_TIMEOUT_S,
                               return_when=asyncio.FIRST_COMPLETED)
        finally:
            stop.cancel()
            if not output.done():
                with contextlib.suppress(ProcessLookupError):
                    proc.kill()
                await output
    stdout, _ = output.result()
    try:
        data = json.loads(stdout.decode()) if proc.returncode == 0 else None
    except ValueError:
        data = None
    if not isinstance(data, dict):
        if interrupt.is_set():
            return InMemoryCost.missing(mode)
        print(f"in-memory measurement of {scenario_path.name} ({mode}) failed "
              f"(exit {proc.returncode}); see {log_path}", file=sys.stderr)
        return InMemoryCost.missing(mode)
    return InMemoryCost.from_json(data, mode)


def _child_main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m coordinator.bench.inmemory_cost")
    parser.add_argument("--scenario", type=Path, required=True)
    parser.add_argument("--mode", choices=("lockstep", "realtime"), required=True)
    parser.add_argument("--first", type=int, required=True)
    parser.add_argument("--last", type=int, required=True)
    ns = parser.parse_args(argv)
    mode: Mode = "realtime" if ns.mode == "realtime" else "lockstep"
    cost = measure(load_scenario(ns.scenario), mode, ns.first, ns.last)
    print(json.dumps(json_safe(asdict(cost))))
    return 0


if __name__ == "__main__":
    sys.exit(_child_main(sys.argv[1:]))
