"""``safeform``: the operator's command line (typer).

One module-level ``app``; each subcommand is a function that parses its options and hands a
plain options object to the code that does the work, so ``report``, ``bench``, ``experiment``
and ``cmd`` can be added next to ``run`` without touching it.

Exit status of ``safeform run``: 0 when the run completed with no collision, 1 when it did
not complete or had a collision, 2 for a bad scenario file or bad options, 130 when
interrupted (Ctrl-C / SIGTERM).
"""

from __future__ import annotations

import asyncio
import re
import signal
import time
from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer
import zenoh
from rich.console import Console

from coordinator.launcher import LaunchOptions, RunOutcome, launch_run
from coordinator.monitor import ProgressView, make_progress
from coordinator.record import RunRecorder
from protocol import keys
from protocol.scenario import Scenario, ScenarioError, load_scenario
from sim.channel import parse_latency_spec
from sim.options import Mode

EXIT_USAGE = 2
REPO_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_SCENARIO = REPO_ROOT / "scenarios" / "paper_ex3_circle_to_triangle.toml"

app = typer.Typer(
    name="safeform",
    help="Safe, elastic formation control over Eclipse Zenoh.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


@app.callback()
def _root() -> None:
    """Safe, elastic formation control over Eclipse Zenoh."""


class ModeChoice(StrEnum):
    lockstep = "lockstep"
    realtime = "realtime"


_MODES: dict[ModeChoice, Mode] = {ModeChoice.lockstep: "lockstep",
                                  ModeChoice.realtime: "realtime"}


# --------------------------------------------------------------------------- run


def default_out_dir(scenario: Scenario, now: float | None = None) -> Path:
    """``runs/<scenario-name>-<timestamp>``, with a counter if that exists already."""
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(now))
    base = Path("runs") / f"{scenario.name}-{stamp}"
    candidate, k = base, 2
    while candidate.exists():
        candidate, k = base.with_name(f"{base.name}-{k}"), k + 1
    return candidate


def run_id_for(out_dir: Path) -> str:
    """A valid run id (letters, digits, '-', '_') from the run directory's name."""
    text = re.sub(r"[^A-Za-z0-9_-]+", "-", out_dir.resolve().name).strip("-") or "run"
    return text[-64:]


def _print_summary(console: Console, outcome: RunOutcome) -> None:
    s = outcome.summary

    def num(key: str, fmt: str = ".3f") -> str:
        value = s.get(key)
        return format(value, fmt) if isinstance(value, int | float) else "n/a"

    def stat(key: str, field: str, fmt: str = ".1f") -> str:
        value = s.get(key)
        inner = value.get(field) if isinstance(value, dict) else None
        return format(inner, fmt) if isinstance(inner, int | float) else "n/a"

    verdict = "completed" if outcome.completed else f"did not complete ({outcome.exit_reason})"
    console.print(f"run {s.get('scenario', '?')}: {verdict} in {outcome.wall_time_s:.1f} s "
                  f"wall, {s.get('steps', '?')} steps, {s.get('mode', '?')}, "
                  f"seed {s.get('seed', '?')}", highlight=False, markup=False)
    console.print(f"  min pair distance {num('min_pair_distance_m')} m (d_min "
                  f"{num('d_min_m')} m); collisions {s.get('collisions', 'n/a')}; steps with an "
                  f"active collision row {s.get('active_collision_steps', 'n/a')}",
                  highlight=False, markup=False)
    console.print(f"  final goal error {num('final_goal_error_m', '.4f')} m; final formation "
                  f"error {num('final_formation_error_m', '.4f')} m",
                  highlight=False, markup=False)
    console.print(f"  ADMM rounds median {stat('admm_rounds', 'median')} / max "
                  f"{stat('admm_rounds', 'max', '.0f')}; step latency median "
                  f"{stat('step_latency_ms', 'median')} ms / p99 "
                  f"{stat('step_latency_ms', 'p99')} ms", highlight=False, markup=False)
    msgs = s.get("messages")
    if isinstance(msgs, dict):
        console.print("  messages " + ", ".join(f"{k} {v}" for k, v in msgs.items()),
                      highlight=False, markup=False)
    console.print(f"  record {outcome.out_dir}", highlight=False, markup=False)


async def _run_async(options: LaunchOptions, scenario: Scenario,
                     progress: ProgressView) -> RunOutcome:
    loop = asyncio.get_running_loop()
    interrupt = asyncio.Event()

    def on_signal(name: str) -> None:
        if not interrupt.is_set():
            progress.note(f"{name}: stopping the run")
            interrupt.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, on_signal, sig.name)
    try:
        return await launch_run(options, scenario, progress, recorder_factory=RunRecorder,
                                interrupt=interrupt)
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)


@app.command()
def run(
    scenario: Annotated[Path | None, typer.Argument(
        help="scenario TOML (default: the paper's example 3)", show_default=False)] = None,
    out: Annotated[Path | None, typer.Option(
        help="run directory (default: runs/<scenario>-<timestamp>)", show_default=False)] = None,
    seed: Annotated[int | None, typer.Option(help="channel model seed override")] = None,
    mode: Annotated[ModeChoice | None, typer.Option(help="clock mode override")] = None,
    drop: Annotated[float | None, typer.Option(
        min=0.0, max=1.0, help="drop probability on every link")] = None,
    latency_ms: Annotated[str | None, typer.Option(
        help="latency on every link: '10', '5-20' or 'lognormal:10:0.5'")] = None,
    router: Annotated[str | None, typer.Option(
        help="connect to this Zenoh router instead of embedding one")] = None,
    run_id: Annotated[str | None, typer.Option(help="run id (default: from --out)")] = None,
    timeout_s: Annotated[float | None, typer.Option(
        min=0.0, help="give up after this many seconds (default: a bound from the scenario)")
    ] = None,
    no_launch: Annotated[bool, typer.Option(
        "--no-launch", help="record and monitor only: the sim and the robots are started "
        "elsewhere (e.g. docker compose)")] = False,
    no_report: Annotated[bool, typer.Option(
        "--no-report", help="skip the figures and report.md at the end")] = False,
    gif: Annotated[bool, typer.Option("--gif", help="also write run.gif")] = False,
) -> None:
    """Launch the sim and one agent per robot over Zenoh, record the run, print a summary."""
    console = Console(soft_wrap=True)  # a summary line is one line, also in a log file
    err = Console(stderr=True, soft_wrap=True)
    path = scenario if scenario is not None else DEFAULT_SCENARIO
    try:
        loaded = load_scenario(path)
        if latency_ms is not None:
            parse_latency_spec(latency_ms)
    except (ScenarioError, ValueError) as exc:
        err.print(f"error: {exc}", highlight=False, markup=False)
        raise typer.Exit(EXIT_USAGE) from None
    out_dir = out if out is not None else default_out_dir(loaded)
    try:
        rid = keys.check_run_id(run_id if run_id is not None else run_id_for(out_dir))
    except ValueError as exc:
        err.print(f"error: {exc}", highlight=False, markup=False)
        raise typer.Exit(EXIT_USAGE) from None
    options = LaunchOptions(
        scenario_path=path, out_dir=out_dir, run_id=rid, seed=seed,
        mode=None if mode is None else _MODES[mode], drop=drop, latency_ms=latency_ms,
        router=router, timeout_s=timeout_s or None, launch=not no_launch)
    progress = make_progress(console)
    try:
        outcome = asyncio.run(_run_async(options, loaded, progress))
    except zenoh.ZError as exc:
        err.print(f"error: zenoh: {exc}", highlight=False, markup=False)
        raise typer.Exit(1) from None
    _print_summary(console, outcome)
    if not no_report and not outcome.interrupted:
        _report(console, err, out_dir, gif=gif)
    raise typer.Exit(outcome.exit_code)


def _report(console: Console, err: Console, run_dir: Path, *, gif: bool) -> bool:
    from coordinator.report import write_report  # matplotlib: only when a report is made

    try:
        result = write_report(run_dir, gif=gif)
    except (OSError, ValueError) as exc:
        err.print(f"error: report: {exc}", highlight=False, markup=False)
        return False
    console.print(f"  report: {result.report_md}" + (f", {result.gif}" if result.gif else ""),
                  highlight=False, markup=False)
    return True


@app.command()
def report(
    run_dir: Annotated[Path, typer.Argument(help="a run directory (with run.mcap)")],
    gif: Annotated[bool, typer.Option("--gif", help="also write run.gif")] = False,
) -> None:
    """Figures (PNG) and report.md for a recorded run; --gif adds an animation."""
    console, err = Console(soft_wrap=True), Console(stderr=True, soft_wrap=True)
    if not (run_dir / "run.mcap").is_file():
        err.print(f"error: {run_dir} has no run.mcap", highlight=False, markup=False)
        raise typer.Exit(EXIT_USAGE)
    raise typer.Exit(0 if _report(console, err, run_dir, gif=gif) else 1)


@app.command()
def export(
    run_dir: Annotated[Path, typer.Argument(help="a run directory (with run.mcap)")],
    csv: Annotated[bool, typer.Option("--csv", help="CSV tables (default)")] = False,
    parquet: Annotated[bool, typer.Option("--parquet", help="parquet tables (needs pyarrow)")
                       ] = False,
) -> None:
    """Per-robot and per-step tables for pandas: DIR/export/robots.* and steps.*."""
    from coordinator.export import ExportError, export_run

    err = Console(stderr=True, soft_wrap=True)
    if csv and parquet:
        err.print("error: choose one of --csv and --parquet", highlight=False, markup=False)
        raise typer.Exit(EXIT_USAGE)
    if not (run_dir / "run.mcap").is_file():
        err.print(f"error: {run_dir} has no run.mcap", highlight=False, markup=False)
        raise typer.Exit(EXIT_USAGE)
    try:
        paths = export_run(run_dir, fmt="parquet" if parquet else "csv")
    except ExportError as exc:
        err.print(f"error: {exc}", highlight=False, markup=False)
        raise typer.Exit(1) from None
    for path in paths:
        print(path)


def main() -> None:
    """Console script entry point (``safeform``)."""
    app()


if __name__ == "__main__":
    main()
