"""``safeform bench`` itself: run the ping-pong probe, then every robot count in every clock
mode through ``coordinator.run.launcher.launch_run``, and write ``bench.json``, ``bench.md``
and ``bench.png``. What is measured and how: ``coordinator.bench`` (the package docstring)."""

from __future__ import annotations

import asyncio
import datetime as dt_mod
import os
import sys
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from coordinator.bench.compare import analyse_run, paper_check
from coordinator.bench.inmemory_cost import measure_inmemory
from coordinator.bench.machine import load_average, machine_info
from coordinator.bench.pingpong import PINGPONG_SAMPLES, measure_pingpong
from coordinator.bench.probe import BenchRecorder, WindowProbe
from coordinator.bench.render import render_markdown, write_outputs
from coordinator.bench.results import BenchReport, InMemoryCost, SizeResult
from coordinator.bench.router import BenchRouter
from coordinator.bench.scenarios import (
    PAPER_ROBOTS,
    PAPER_SCENARIOS,
    RING_SPACING_M,
    bench_workload,
    write_bench_scenario,
)
from coordinator.bench.targets import BASE_ROBOTS, size_ratios
from coordinator.record.reader import load_run
from coordinator.run.launcher import (
    LaunchOptions,
    launch_run,
    read_json_object,
    signals_handled,
)
from coordinator.run.monitor import PlainProgress
from protocol.run_options import Mode
from protocol.scenario import Scenario, load_scenario

DEFAULT_ROBOTS = (5, 10, 20, 50)
DEFAULT_STEPS = 200
# The first steps pay one-off costs (first factorisations, imports on first use, page faults):
# they are left out of every statistic and of the CPU window.
WARMUP_STEPS = 5


def parse_robot_counts(text: str) -> list[int]:
    """``"5,10,20,50"`` -> ``[5, 10, 20, 50]`` (each >= 2, no repeats, order kept)."""
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        if not part.isdigit() or int(part) < 2:
            raise ValueError(f"robot count {part!r} is not an integer >= 2")
        if int(part) in out:
            raise ValueError(f"robot count {part} given twice")
        out.append(int(part))
    if not out:
        raise ValueError("no robot counts given")
    return out


@dataclass(frozen=True, slots=True)
class BenchOptions:
    robots: tuple[int, ...] = DEFAULT_ROBOTS
    steps: int = DEFAULT_STEPS
    out_dir: Path = Path("bench")
    modes: tuple[Mode, ...] = ("realtime",)
    lockstep_fallback: bool = True  # also run lock-step where real time cannot keep up
    pingpong_samples: int = PINGPONG_SAMPLES
    paper_check: bool = True
    ring: bool = False  # every N runs the ring formation (5 robots too)
    ring_spacing_m: float = RING_SPACING_M  # between ring neighbours
    # Also run the 5-robot ring in lock-step when the N-vs-5 ratios need it and the run's
    # own 5-robot workload is not that ring (see ``needs_ring_reference``).
    ring_reference: bool = True
    # Robot counts that also run in lock-step when real time keeps up: the targets' 5-robot
    # figures (IO overhead, step / floor) are lock-step figures.
    lockstep_always: tuple[int, ...] = (PAPER_ROBOTS,)
    command: str = "safeform bench"
    robots_per_process: int = 1  # robots each robot process hosts (``safeform run``'s option)


def needs_ring_reference(options: BenchOptions) -> bool:
    """Whether the bench adds a 5-robot ring lock-step run for the N-vs-5 ratios: some N
    above 5 is run, and the 5-robot ring is not already one of the runs (without ``ring``
    the 5-robot workload is example 3, which a ring is not compared with)."""
    if not options.ring_reference or not any(n > BASE_ROBOTS for n in options.robots):
        return False
    return not (options.ring and BASE_ROBOTS in options.robots)


async def run_size(n_robots: int, mode: Mode, options: BenchOptions, router: BenchRouter,
                   one_hop_ms: float, interrupt: asyncio.Event, *,
                   reference: bool = False) -> SizeResult:
    """One distributed run of ``n_robots`` in ``mode``, then the in-memory runner on the same
    scenario file, mode and step window. ``reference``: the 5-robot ring run only for the
    N-vs-5 ratios (the ring whatever ``options.ring`` says)."""
    ring = options.ring or reference
    scenario_path = write_bench_scenario(n_robots, options.steps, options.out_dir / "scenarios",
                                         ring=ring, spacing_m=options.ring_spacing_m)
    scenario = load_scenario(scenario_path)
    name = f"n{n_robots:03d}-{mode}{'-ring-reference' if reference else ''}"
    run_dir = options.out_dir / "runs" / name
    run_id = f"bench-{name}-{os.getpid()}"
    first = min(WARMUP_STEPS, max(scenario.steps - 2, 0))
    last = scenario.steps - 1
    router.count(run_id, n_robots, scenario_path)
    probe = WindowProbe(first, last, router)

    def factory(out_dir: Path, eff: Scenario, **kwargs: Any) -> BenchRecorder:
        recorder = BenchRecorder(out_dir, eff, **kwargs)
        recorder.probe = probe
        return recorder

    # The summary skips its per-step QP re-solves: the bench solves them itself, timed, on
    # the same recorded states.
    launch = LaunchOptions(scenario_path=scenario_path, out_dir=run_dir, run_id=run_id,
                           mode=mode, router=router.endpoint, summary_gaps=False,
                           robots_per_process=options.robots_per_process)
    load_start = load_average()[0]
    try:
        outcome = await launch_run(launch, scenario, PlainProgress(sys.stderr),
                                   recorder_factory=factory, interrupt=interrupt)
    finally:
        traffic = router.report(max(last - first, 1))
    load_end = load_average()[0]
    inmemory = InMemoryCost.missing(mode)
    if not interrupt.is_set():
        inmemory = await measure_inmemory(scenario_path, mode, first, last,
                                          options.out_dir / "logs" / f"inmemory-{name}.log",
                                          interrupt)
    run = load_run(run_dir)
    result = analyse_run(
        run, mode=mode, one_hop_ms=one_hop_ms, usage=probe.usage(), traffic=traffic,
        sim_stats=read_json_object(run_dir / "logs" / "sim-stats.json") or {},
        summary=dict(outcome.summary), first=first, last=last, completed=outcome.completed,
        exit_reason=outcome.exit_reason, wall_time_s=outcome.wall_time_s, run_dir=run_dir,
        workload=bench_workload(n_robots, ring=ring), reference=reference,
        load_1min=(load_start, load_end), inmemory=inmemory)
    return replace(result, robots_per_process=options.robots_per_process)


async def run_bench(options: BenchOptions, interrupt: asyncio.Event) -> BenchReport:
    load_before = load_average()
    # One router for everything, a process of its own (``coordinator.bench.router``): the
    # ping-pong and every run use the same setup, and the coordinator is its client.
    router = BenchRouter.launch(options.out_dir / "logs" / "router.log")
    try:
        pingpong = await measure_pingpong(router.endpoint, options.pingpong_samples,
                                          options.out_dir / "logs")
        one_hop = pingpong.one_hop_ms.median
        print(f"one-hop latency: median {one_hop:.3f} ms", file=sys.stderr)
        report = BenchReport(command=options.command,
                             date=dt_mod.datetime.now().astimezone().isoformat(timespec="seconds"),
                             machine=machine_info(), load_before=load_before,
                             load_after=load_before, pingpong=pingpong)

        async def run_one(n: int, mode: Mode, reference: bool = False) -> SizeResult:
            result = await run_size(n, mode, options, router, one_hop, interrupt,
                                    reference=reference)
            report.sizes.append(result)
            _progress(result)
            return result

        # The ring reference first, on the quietest machine the bench will see.
        if needs_ring_reference(options) and not interrupt.is_set():
            await run_one(BASE_ROBOTS, "lockstep", reference=True)
        for n in options.robots:
            for mode in options.modes:
                if interrupt.is_set():
                    break
                result = await run_one(n, mode)
                behind = not result.keeps_up and options.lockstep_fallback
                if mode == "realtime" and (behind or n in options.lockstep_always) \
                        and "lockstep" not in options.modes and not interrupt.is_set():
                    await run_one(n, "lockstep")
    finally:
        router.close()
    if options.paper_check and not interrupt.is_set():
        report.paper = [paper_check(name) for name in PAPER_SCENARIOS]
    report.load_after = load_average()
    return report


def _progress(result: SizeResult) -> None:
    ratios = size_ratios(result, None)
    print(f"N={result.n_robots} {result.mode} ({result.workload}"
          f"{', reference' if result.reference else ''}): "
          f"step median {result.step_ms.median:.2f} ms, "
          f"p99 {result.step_ms.p99:.2f} ms, rounds median {result.rounds.median:.0f}, "
          f"CPU/robot/step {result.cpu_ms_per_robot_step.median:.2f} ms "
          f"(in-memory {result.inmemory.cpu_ms_per_robot_step:.2f} ms, "
          f"IO overhead {ratios.io_overhead:.2f}x), "
          f"{'keeps up' if result.keeps_up else 'cannot keep up'}, "
          f"load {result.load_1min_start:.2f} -> {result.load_1min_end:.2f}", file=sys.stderr)


def bench_main(options: BenchOptions) -> BenchReport:
    """Run the bench with SIGINT/SIGTERM stopping the current run cleanly."""

    async def main() -> BenchReport:
        interrupt = asyncio.Event()
        with signals_handled(lambda _name: interrupt.set()):
            return await run_bench(options, interrupt)

    report = asyncio.run(main())
    write_outputs(report, options.out_dir)
    return report


def bench_command(robots: str, steps: int, out_dir: Path, mode: Mode, paper: bool,
                  ring: bool = False, ring_reference: bool = True,
                  ring_spacing_m: float | None = None, robots_per_process: int = 1) -> int:
    """``safeform bench``: 0 when every run completed without a collision, 1 otherwise,
    2 for bad options, 130 when interrupted."""
    try:
        counts = parse_robot_counts(robots)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    ring_spacing_m = RING_SPACING_M if ring_spacing_m is None else ring_spacing_m
    command = " ".join(["safeform bench", f"--robots {','.join(map(str, counts))}",
                        f"--steps {steps}", f"--out {out_dir}", f"--mode {mode}",
                        "--paper" if paper else "--no-paper", *(["--ring"] if ring else []),
                        *([] if ring_reference else ["--no-ring-reference"]),
                        *([] if ring_spacing_m == RING_SPACING_M
                          else [f"--ring-spacing-m {ring_spacing_m:g}"]),
                        *([] if robots_per_process == 1
                          else [f"--robots-per-process {robots_per_process}"])])
    options = BenchOptions(robots=tuple(counts), steps=steps, out_dir=out_dir, modes=(mode,),
                           paper_check=paper, ring=ring, ring_reference=ring_reference,
                           ring_spacing_m=ring_spacing_m, command=command,
                           robots_per_process=robots_per_process)
    report = bench_main(options)
    print(render_markdown(report))
    print(f"wrote {out_dir / 'bench.json'} and {out_dir / 'bench.md'}", file=sys.stderr)
    if not set(counts) <= {r.n_robots for r in report.sizes if not r.reference}:
        return 130  # interrupted before every robot count ran
    ok = all(r.completed and r.collisions == 0 for r in report.sizes)
    return 0 if ok else 1
