"""``safeform``: the operator's command line (typer).

One module-level ``app``; each subcommand is a function that parses its options and hands a
plain options object to the code that does the work, so ``report``, ``bench``, ``experiment``
and ``cmd`` can be added next to ``run`` without touching it.

Exit status of ``safeform run``: 0 when the run completed with no collision and no obstacle
contact (and no process crashed without being restarted), 1 when it did not complete, had a
collision or an obstacle contact or lost a process for good, 2 for a bad scenario file
(including a start outside a barrier's safe set, unless ``--allow-unsafe-start``), key file,
Zenoh config or options, 130 when
interrupted (Ctrl-C / SIGTERM). ``safeform experiment``: 0 when every run completed with no
collision (and, in memory, no committed share off its collision row), 1 otherwise, 2 and
130 likewise.
"""

from __future__ import annotations

import asyncio
import functools
import json
import time
from enum import StrEnum
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
import zenoh
from rich.console import Console

from coordinator.analysis.keeping_up import keeps_up, missed_shares
from coordinator.analysis.sampling import DEFAULT_CENTRAL_STEPS, CentralSteps, parse_central_steps
from coordinator.record.channels import DEFAULT_SCENE_HZ
from coordinator.reference.compute import METAVAR as COMPUTE_COST_METAVAR
from coordinator.run.launcher import (
    LaunchOptions,
    RunOutcome,
    launch_run,
    read_json_object,
    signals_handled,
)
from coordinator.run.monitor import ProgressView, make_progress
from coordinator.run.request import (
    PreparedRun,
    RunRequest,
    RunRequestError,
    check_run_inputs,
    default_out_dir,
    prepare_run,
)
from protocol import zconfig
from protocol.channel import ChannelModel
from protocol.run_options import Mode
from protocol.scenario import Scenario, ScenarioError, load_scenario
from protocol.scenario_catalog import DEFAULT_SCENARIO_NAME, find_scenario, shipped_descriptions
from protocol.transport import resolve_run_key

if TYPE_CHECKING:  # the live view pulls in the Foxglove SDK; only --live needs it
    from coordinator.record.live import LiveView
    from coordinator.run.liveforward import LiveForward

EXIT_USAGE = 2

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

# ``--zenoh-config FILE`` of every command that opens Zenoh sessions (run, router, experiment,
# cmd), read by ``zconfig.load_user_config``.
ZenohConfigOption = Annotated[Path | None, typer.Option(help=zconfig.OPTION_HELP)]


# --------------------------------------------------------------------------- run

_CENTRAL_STEPS_HELP = ("steps on which the optimality gap re-solves the centralized QP and "
                       "the half split: at most N evenly spaced steps (0: none), or 'all' "
                       "(slow at scale: about 0.1 s a step at 20 robots)")


ROBOTS_PER_PROCESS_HELP = ("host K robots in each robot process, on one event loop and one "
                           "Zenoh session (each still its own robot: its keys, token, "
                           "subscriptions and step machine); default 1, one process per "
                           "robot. Not with --hosts, --restart-crashed, --in-memory or "
                           "--no-launch")


def _central_steps(text: str) -> CentralSteps:
    try:
        return parse_central_steps(text)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from None


def _print_summary(console: Console, outcome: RunOutcome, *,
                   perfect_network: bool = False) -> None:
    """The run's summary, a few lines; ``perfect_network``: no fault was injected, so a
    real-time run that missed its ticks did so for want of CPU, and the lines say so."""
    s = outcome.summary

    def num(key: str, fmt: str = ".3f") -> str:
        value = s.get(key)
        return format(value, fmt) if isinstance(value, int | float) else "n/a"

    def stat(key: str, field: str, fmt: str = ".1f") -> str:
        value = s.get(key)
        inner = value.get(field) if isinstance(value, dict) else None
        return format(inner, fmt) if isinstance(inner, int | float) else "n/a"

    if not outcome.completed:
        verdict = f"did not complete ({outcome.exit_reason})"
    elif s.get("collisions") or outcome.contacts:
        verdict = "completed, but not safely"
    else:
        verdict = "completed"
    console.print(f"run {s.get('scenario', '?')}: {verdict} in {outcome.wall_time_s:.1f} s "
                  f"wall, {s.get('steps', '?')} steps, {s.get('mode', '?')}, "
                  f"seed {s.get('seed', '?')}", highlight=False, markup=False)
    console.print(f"  min pair distance {num('min_pair_distance_m')} m (d_min "
                  f"{num('d_min_m')} m); collisions {s.get('collisions', 'n/a')}; steps with an "
                  f"active collision row {s.get('active_collision_steps', 'n/a')}",
                  highlight=False, markup=False)
    if "obstacle_contacts" in s:
        console.print(f"  obstacle contacts {outcome.contacts} (steps with a robot inside an "
                      f"obstacle); min obstacle clearance {num('min_obstacle_clearance_m')} m",
                      highlight=False, markup=False)
    unsafe = s.get("unsafe_start")
    if isinstance(unsafe, list) and unsafe:
        console.print(f"  unsafe start allowed (--allow-unsafe-start): {unsafe[0]}",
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
    console.print(f"  robot-steps braking instead of following a plan "
                  f"{_percent(s.get('fallback_fraction'))}", highlight=False, markup=False)
    _print_missed(console, s, perfect_network)
    faults = s.get("faults")
    if isinstance(faults, dict) and any(faults.get(k) for k in ("crashed", "hung", "down")):
        crashed = faults.get("crashed") or []
        names = [str(c.get("process")) for c in crashed if isinstance(c, dict)]
        console.print(f"  faults: crashed {', '.join(names) or 'none'}; restarted "
                      f"{', '.join(map(str, faults.get('restarted') or [])) or 'none'}; "
                      f"down at the end {', '.join(map(str, faults.get('down') or [])) or 'none'}",
                      highlight=False, markup=False)
    console.print(f"  record {outcome.out_dir}", highlight=False, markup=False)


def _percent(fraction: object) -> str:
    return f"{100 * fraction:.1f} %" if isinstance(fraction, int | float) else "n/a"


def _print_missed(console: Console, s: dict[str, object], perfect_network: bool) -> None:
    """Real time: the controls that missed their tick (``coordinator.analysis.keeping_up``),
    and, where no fault was injected and too many did, why and what to do."""
    sim, steps, n = s.get("sim_controls"), s.get("steps"), s.get("n_robots")
    if s.get("mode") != "realtime" or not isinstance(sim, dict) or not isinstance(steps, int) \
            or not isinstance(n, int):
        return
    held, braked = missed_shares(sim, steps * n)
    console.print(f"  controls that missed their tick {_percent(held + braked)} of the "
                  f"robot-steps (the sim held the previous one {_percent(held)}, braked the "
                  f"robot {_percent(braked)})", highlight=False, markup=False)
    if perfect_network and not keeps_up("realtime", held, braked):
        console.print("  real time did not keep up, and no fault was injected: this machine "
                      "is short of CPU for these robots. A run keeps up while all its "
                      "processes' CPU for a step, over the cores, stays below dt (`safeform "
                      "bench --mode lockstep` reports it as the CPU floor); run fewer robots, "
                      "on more cores, or in lock-step.", highlight=False, markup=False)


async def _run_async(options: LaunchOptions, scenario: Scenario,
                     progress: ProgressView, live: LiveView | None = None) -> RunOutcome:
    # Local: the recorder pulls in the analysis (scipy, OSQP), which `safeform cmd` and the
    # other light commands do not need at start-up.
    from coordinator.record.writer import RunRecorder

    interrupt = asyncio.Event()

    def on_signal(name: str) -> None:
        if not interrupt.is_set():
            progress.note(f"{name}: stopping the run")
            interrupt.set()

    with signals_handled(on_signal):
        # The live view is fed by the recorder, from what the coordinator receives anyway.
        factory = RunRecorder if live is None else functools.partial(RunRecorder, live=live)
        return await launch_run(options, scenario, progress, recorder_factory=factory,
                                interrupt=interrupt)


@app.command()
def run(
    scenario: Annotated[Path | None, typer.Argument(
        help="scenario TOML file, or the name of a shipped scenario (safeform scenarios; "
        f"default: {DEFAULT_SCENARIO_NAME}, the paper's example 3)", show_default=False)
    ] = None,
    out: Annotated[Path | None, typer.Option(
        help="run directory (default: runs/<scenario>-<timestamp>)", show_default=False)] = None,
    seed: Annotated[int | None, typer.Option(help="channel model seed override")] = None,
    mode: Annotated[ModeChoice | None, typer.Option(help="clock mode override")] = None,
    drop: Annotated[float | None, typer.Option(
        min=0.0, max=1.0, help="drop probability on every network link")] = None,
    latency_ms: Annotated[str | None, typer.Option(
        help="latency on every network link: '10', '5-20' or 'lognormal:10:0.5'")] = None,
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
    restart_crashed: Annotated[bool, typer.Option(
        "--restart-crashed", help="restart a robot or the sim that crashes or hangs (the sim "
        "resumes from its checkpoint)")] = False,
    key_file: Annotated[Path | None, typer.Option(
        help="run key file: sign and check every payload (HMAC-SHA256; default: "
        "$SAFEFORM_KEY)")] = None,
    zenoh_config: ZenohConfigOption = None,
    in_memory: Annotated[bool, typer.Option(
        "--in-memory", help="run everything in this process on a virtual clock: the robots' "
        "own step machines, the sim's rules and the seeded faults, no Zenoh; reproducible, "
        "also in real-time mode")] = False,
    compute_cost: Annotated[str | None, typer.Option(
        "--compute-cost", metavar=COMPUTE_COST_METAVAR,
        help="--in-memory: charge each robot's computing in virtual time: 'measured' (its "
        "CPU time; machine-dependent) or MS milliseconds per ADMM round (reproducible); "
        "'@CORES' (e.g. 2.5@2) makes every robot share that many cores; default none")] = None,
    allow_unsafe_start: Annotated[bool, typer.Option(
        "--allow-unsafe-start", help="run a scenario whose start is outside a barrier's safe "
        "set (robots too close or closing too fast, inside an obstacle), e.g. to study "
        "recovery; the summary records it")] = False,
    central_steps: Annotated[str, typer.Option(
        "--central-steps", metavar="N|all", help=_CENTRAL_STEPS_HELP)
    ] = str(DEFAULT_CENTRAL_STEPS),
    record_admm: Annotated[bool, typer.Option(
        "--record-admm", help="debugging: also subscribe to every ADMM message and record "
        "them (per step and robot); off, the per-step ADMM figures come from telemetry")
    ] = False,
    scene_hz: Annotated[float | None, typer.Option(
        help="rate (Hz of sim time) of the Foxglove scene, poses and live metrics in the "
        f"record (default {DEFAULT_SCENE_HZ:g}; the last tick is always drawn)",
        show_default=False)] = None,
    hosts: Annotated[bool, typer.Option(
        "--hosts", help="run across Linux network namespaces, as on several machines: the "
        "router, the coordinator, the sim and every robot each in its own, linked to the "
        "router's bridge by a veth, all Zenoh clients of the router (needs root; the "
        "namespaces are removed at the end)")] = False,
    partition: Annotated[list[str] | None, typer.Option(
        "--partition", metavar="ROBOT@T:DURATION", help="with --hosts: take robot ROBOT's "
        "link down at T s of run time for DURATION s (repeatable)", show_default=False)
    ] = None,
    router_restart: Annotated[list[str] | None, typer.Option(
        "--router-restart", metavar="T", help="with --hosts: kill the router at T s of run "
        "time and start it again on the same address (repeatable)", show_default=False)
    ] = None,
    live: Annotated[int | None, typer.Option(
        "--live", metavar="PORT", min=0, max=65535, help="watch the run in Foxglove while it "
        "goes: serve the record's scene, poses, metrics, events and parameters over the "
        "Foxglove WebSocket protocol on ws://localhost:PORT (8765 is Foxglove's default; 0: "
        "any free port, printed)", show_default=False)] = None,
    robots_per_process: Annotated[int, typer.Option(
        "--robots-per-process", metavar="K", min=1, help=ROBOTS_PER_PROCESS_HELP)] = 1,
) -> None:
    """Launch the sim and one agent per robot over Zenoh, record the run, print a summary.

    Ctrl-C or SIGTERM stops it within seconds: every process is ended, the summary of what
    was recorded is written (without the central comparison), the figures are skipped."""
    console = Console(soft_wrap=True)  # a summary line is one line, also in a log file
    err = Console(stderr=True, soft_wrap=True)
    request = RunRequest(
        scenario=scenario if scenario is not None else DEFAULT_SCENARIO_NAME, out=out,
        seed=seed, mode=None if mode is None else _MODES[mode], drop=drop,
        latency_ms=latency_ms, router=router, run_id=run_id, timeout_s=timeout_s,
        no_launch=no_launch, restart_crashed=restart_crashed, key_file=key_file,
        zenoh_config=zenoh_config, in_memory=in_memory, compute_cost=compute_cost,
        allow_unsafe_start=allow_unsafe_start,
        central_steps=_central_steps(central_steps), record_admm=record_admm,
        scene_hz=scene_hz, hosts=hosts, partition=tuple(partition or ()),
        router_restart=tuple(router_restart or ()), robots_per_process=robots_per_process)
    try:
        prepared = prepare_run(request)
    except RunRequestError as exc:
        err.print(f"error: {exc}", highlight=False, markup=False)
        raise typer.Exit(EXIT_USAGE) from None
    if prepared.unsafe_start:
        err.print(f"warning: {prepared.path}: {prepared.unsafe_start[0]} "
                  "(--allow-unsafe-start: running anyway)", highlight=False, markup=False)
    loaded, path, out_dir, rid = (prepared.scenario, prepared.path, prepared.out_dir,
                                  prepared.run_id)
    central = request.central_steps
    # Before anything starts: a port in use stops here. A --hosts coordinator serves its
    # view in its own namespace; this process forwards the port to it.
    view = None if hosts else _open_live(live, loaded.n_robots, console, err,
                                         commands=not in_memory)
    forward = _open_live_forward(live, console, err) if hosts else None
    try:
        if in_memory:
            outcome, worst_share_mps2 = _run_in_memory(prepared.effective, path, out_dir, rid,
                                                       central, scene_hz, live=view,
                                                       compute_cost=compute_cost)
            _print_summary(console, outcome)
            console.print(f"  committed shares: worst row miss {worst_share_mps2:.2e} m/s^2",
                          highlight=False, markup=False)
            if not no_report:
                _report(console, err, out_dir, gif=gif)
            raise typer.Exit(outcome.exit_code if worst_share_mps2 == 0.0 else 1)
        options = prepared.launch_options()
        if hosts:
            raise typer.Exit(_run_on_hosts(prepared, err, no_report=no_report, gif=gif,
                                           live=forward))
        perfect = ChannelModel(prepared.effective.network, prepared.effective.seed).is_perfect
        raise typer.Exit(_launch(options, loaded, console, err, no_report=no_report, gif=gif,
                                 live=view, perfect_network=perfect))
    finally:
        if view is not None:
            view.close()
        if forward is not None:
            forward.close()


def _open_live(port: int | None, n_robots: int, console: Console, err: Console, *,
               commands: bool) -> LiveView | None:
    """``--live PORT``: the live view's server with the run's channels, started before the
    run (None without the option); a port it cannot serve on ends the command with one line
    (exit 2). ``commands``: it will offer the run's commands (a run of processes)."""
    if port is None:
        return None
    from coordinator.record.live import LiveUnavailable, LiveView
    from coordinator.record.writer import live_channels

    try:
        view = LiveView(port, channels=live_channels(n_robots), services=commands)
    except LiveUnavailable as exc:
        err.print(f"error: {exc}", highlight=False, markup=False)
        raise typer.Exit(EXIT_USAGE) from None
    console.print(f"live view: {view.url} (Foxglove: Open connection, Foxglove WebSocket; "
                  "layout docs/foxglove_layout.json)", highlight=False, markup=False)
    return view


def _open_live_forward(port: int | None, console: Console, err: Console
                       ) -> LiveForward | None:
    """``--hosts --live PORT``: the port bound here, forwarded into the coordinator's
    namespace once it exists (``coordinator.run.liveforward``); a port in use: one line,
    exit 2."""
    if port is None:
        return None
    from coordinator.record.live import LiveUnavailable
    from coordinator.run.liveforward import LiveForward

    try:
        forward = LiveForward(port)
    except LiveUnavailable as exc:
        err.print(f"error: {exc}", highlight=False, markup=False)
        raise typer.Exit(EXIT_USAGE) from None
    console.print(f"live view: {forward.url} (forwarded into the coordinator's namespace)",
                  highlight=False, markup=False)
    return forward


def _launch(options: LaunchOptions, loaded: Scenario, console: Console, err: Console, *,
            no_report: bool, gif: bool, live: LiveView | None = None,
            perfect_network: bool = False) -> int:
    """Run, print the summary, write the report; returns the exit code."""
    if live is not None:
        # The view's formation, goal and stop, authenticated and sent as safeform cmd.
        from coordinator.run.viewcommands import command_services, registry_sender

        key = resolve_run_key(options.key_file)
        user = None if options.zenoh_config is None else zconfig.load_user_config(
            options.zenoh_config)  # checked by prepare_run already
        live.add_services(command_services(key, registry_sender(options.run_id, key,
                                                                options.router, user=user)))
    progress = make_progress(console)
    try:
        outcome = asyncio.run(_run_async(options, loaded, progress, live))
    except zenoh.ZError as exc:
        err.print(f"error: zenoh: {exc}", highlight=False, markup=False)
        return 1
    _print_summary(console, outcome, perfect_network=perfect_network)
    if not no_report and outcome.interrupted:
        # Interrupted: the prompt back first; the figures and the central comparison can be
        # made from the record at leisure.
        console.print(f"  report skipped (interrupted): safeform report {options.out_dir}",
                      highlight=False, markup=False)
    elif not no_report:
        _report(console, err, options.out_dir, gif=gif)
    return outcome.exit_code


def _run_on_hosts(prepared: PreparedRun, err: Console, *, no_report: bool, gif: bool,
                  live: LiveForward | None = None) -> int:
    """``safeform run --hosts``: the namespaces, and the coordinator inside its own
    (``run-in-namespace``); exit 2 with one line where namespaces cannot be made."""
    import os

    from coordinator.run import hosts as hostnet

    def say(text: str) -> None:
        err.print(text, highlight=False, markup=False)

    try:
        hostnet.check_available()  # before anything is written
        options = prepared.hosts_options(os.getpid())
        assert options.hosts is not None
        job = options.out_dir / hostnet.JOB_NAME
        hostnet.write_job(job, options, no_report=no_report, gif=gif,
                          live_port=None if live is None else live.port)
        if live is not None:
            live.target(options.hosts.host("coordinator").netns)
        return hostnet.run_across_namespaces(options.hosts, job, say)
    except hostnet.HostsUnavailable as exc:
        say(f"error: --hosts: network namespaces unavailable: {exc}")
        return EXIT_USAGE
    except KeyboardInterrupt:  # Ctrl-C while the namespaces were being made (and removed)
        return hostnet.EXIT_INTERRUPTED


@app.command("run-in-namespace", hidden=True)
def run_in_namespace(
    job: Annotated[Path, typer.Argument(help="the job file safeform run --hosts wrote")],
) -> None:
    """The coordinator of a ``--hosts`` run, started inside its namespace by ``safeform run
    --hosts`` (not meant to be called by hand)."""
    from coordinator.run.hosts import read_job

    console = Console(soft_wrap=True)
    err = Console(stderr=True, soft_wrap=True)
    options, extra = read_job(job)
    loaded = load_scenario(options.scenario_path)
    live_port = extra.get("live_port")
    view = _open_live(live_port if isinstance(live_port, int) else None, loaded.n_robots,
                      console, err, commands=True)
    try:
        raise typer.Exit(_launch(options, loaded, console, err,
                                 no_report=bool(extra["no_report"]), gif=bool(extra["gif"]),
                                 live=view))
    finally:
        if view is not None:
            view.close()


@app.command("scenarios")
def list_scenarios() -> None:
    """List the shipped scenarios: what ``safeform run NAME`` takes."""
    console = Console(soft_wrap=True)
    descriptions = shipped_descriptions()
    width = max(map(len, descriptions))
    for name, description in descriptions.items():
        console.print(f"{name:<{width}}  {description}", highlight=False, markup=False)


@app.command()
def router(
    listen: Annotated[str, typer.Option(help="endpoint to listen on, e.g. tcp/0.0.0.0:7447")],
    zenoh_config: ZenohConfigOption = None,
) -> None:
    """A Zenoh router for a run across machines (no zenohd needed): the sim, the robots and
    ``safeform run --router`` connect to it. Stops on Ctrl-C or SIGTERM."""
    from coordinator.run.router import serve

    raise typer.Exit(serve(listen, zenoh_config))


def _run_in_memory(scenario: Scenario, path: Path, out_dir: Path, run_id: str,
                   central_steps: CentralSteps, scene_hz: float | None = None, *,
                   live: LiveView | None = None,
                   compute_cost: str | None = None) -> tuple[RunOutcome, float]:
    """``safeform run --in-memory``: the in-memory reference, recorded like a real run; also
    returns the worst miss of a collision row by committed shares (m/s^2, 0 when safe). With
    a live view the record is replayed at the sim's pace (``record_inmemory(paced=)``)."""
    from coordinator.reference.compute import FREE, ComputeCost
    from coordinator.reference.inmemory import run_inmemory
    from coordinator.reference.replay import record_inmemory

    compute = FREE if compute_cost is None else ComputeCost.parse(compute_cost)
    record = run_inmemory(scenario, compute=compute)
    record_inmemory(record, out_dir, scenario_path=str(path), run_id=run_id,
                    central_steps=central_steps, scene_hz=scene_hz, live=live,
                    paced=live is not None)
    summary = read_json_object(out_dir / "summary.json") or {}
    outcome = RunOutcome(exit_reason="completed", completed=True, interrupted=False,
                         summary=summary, out_dir=out_dir, wall_time_s=record.wall_time_s)
    return outcome, float(record.share_violation_mps2.max(initial=0.0))


def _report(console: Console, err: Console, run_dir: Path, *, gif: bool,
            central_steps: CentralSteps | None = None) -> bool:
    from coordinator.analysis.report import write_report  # matplotlib: only when a report is made

    try:
        result = write_report(run_dir, gif=gif, central_steps=central_steps)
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
    central_steps: Annotated[str | None, typer.Option(
        "--central-steps", metavar="N|all", help=_CENTRAL_STEPS_HELP + "; default: the "
        "run's own selection. A comparison over more steps than summary.json holds "
        "replaces its gap statistics", show_default=False)] = None,
) -> None:
    """Figures (PNG) and report.md for a recorded run; --gif adds an animation."""
    console, err = Console(soft_wrap=True), Console(stderr=True, soft_wrap=True)
    central = None if central_steps is None else _central_steps(central_steps)
    if not (run_dir / "run.mcap").is_file():
        err.print(f"error: {run_dir} has no run.mcap", highlight=False, markup=False)
        raise typer.Exit(EXIT_USAGE)
    raise typer.Exit(0 if _report(console, err, run_dir, gif=gif, central_steps=central)
                     else 1)


@app.command()
def export(
    run_dir: Annotated[Path, typer.Argument(help="a run directory (with run.mcap)")],
    csv: Annotated[bool, typer.Option("--csv", help="CSV tables (default)")] = False,
    parquet: Annotated[bool, typer.Option("--parquet", help="parquet tables (needs pyarrow)")
                       ] = False,
) -> None:
    """Per-robot and per-step tables for pandas: DIR/export/robots.* and steps.*."""
    from coordinator.analysis.export import ExportError, export_run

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


@app.command()
def bench(
    robots: Annotated[str, typer.Option(help="robot counts, comma-separated")] = "5,10,20,50",
    steps: Annotated[int, typer.Option(min=10, help="control steps per run")] = 200,
    out: Annotated[Path, typer.Option(help="directory for bench.json, bench.md, runs")] = Path(
        "bench"),
    mode: Annotated[ModeChoice, typer.Option(
        help="clock mode; real time falls back to also running lock-step where it cannot keep "
        "up")] = ModeChoice.realtime,
    paper: Annotated[bool, typer.Option(
        help="also check ADMM rounds and gaps on the paper scenarios (in-memory)")] = True,
    ring: Annotated[bool, typer.Option(
        help="run the ring formation for every N (default: the paper's example 3 for N=5)")
    ] = False,
    ring_reference: Annotated[bool, typer.Option(
        help="with some N > 5, also run the 5-robot ring in lock-step (if not already run) "
        "for the N-vs-5 ratios")] = True,
    ring_spacing_m: Annotated[float | None, typer.Option(
        min=0.5, help="distance between ring neighbours (m; default: the scale_* rings'); a "
        "wide ring spreads the robots over the hearing grid, so each hears its neighbourhood "
        "only")] = None,
    solve_cost: Annotated[bool, typer.Option(
        "--solve-cost", help="only measure what one OSQP solve costs for candidate settings, "
        "on example 3's first --steps steps (in memory): solve_cost.md and .json")] = False,
    least_violation: Annotated[bool, typer.Option(
        "--least-violation", help="only measure what a commit's least-violation solve costs "
        "(DAQP against OSQP), on example 3's first --steps steps at 50 %% loss (in memory): "
        "least_violation.json")] = False,
    robots_per_process: Annotated[int, typer.Option(
        "--robots-per-process", metavar="K", min=1, help=ROBOTS_PER_PROCESS_HELP)] = 1,
) -> None:
    """Benchmark step time, rounds, optimality, CPU, traffic and memory against N."""
    if least_violation:
        from coordinator.bench.least_violation_cost import least_violation_command

        raise typer.Exit(least_violation_command(out, steps))
    if solve_cost:
        from coordinator.bench.solve_cost import solve_cost_command

        raise typer.Exit(solve_cost_command(out, steps))
    from coordinator.bench.runner import bench_command  # heavy imports only for this command

    raise typer.Exit(bench_command(robots, steps, out, _MODES[mode], paper, ring,
                                   ring_reference, ring_spacing_m, robots_per_process))


cmd_app = typer.Typer(help="Send a runtime command to a running formation.",
                      no_args_is_help=True)
app.add_typer(cmd_app, name="cmd")


@cmd_app.callback()
def _cmd_root(
    ctx: typer.Context,
    run_id: Annotated[str, typer.Option("--run", help="the run id (as `safeform run` printed)")],
    router: Annotated[str | None, typer.Option(
        help="the run's Zenoh router (default: found from the run id)")] = None,
    lead_steps: Annotated[int, typer.Option(
        min=1, help="steps from now at which every robot applies it")] = 10,
    zenoh_config: ZenohConfigOption = None,
) -> None:
    """Common options of every runtime command."""
    try:  # a bad file: one line naming it, exit 2, before any session (as run does)
        user = None if zenoh_config is None else zconfig.load_user_config(zenoh_config)
    except zconfig.ConfigError as exc:
        Console(stderr=True, soft_wrap=True).print(f"error: {exc}", highlight=False,
                                                   markup=False)
        raise typer.Exit(EXIT_USAGE) from None
    ctx.obj = (run_id, router, lead_steps, user)


def _send(ctx: typer.Context, name: str, args: dict[str, float | int | str | list[float]]
          ) -> None:
    from coordinator.run.command import (
        CommandError,
        inside_netns,
        send_command,
        send_from_netns,
    )
    from coordinator.run.registry import lookup_run

    run_id, router, lead_steps, user = ctx.obj
    err = Console(stderr=True, soft_wrap=True)
    if router is None:
        entry = lookup_run(run_id)
        if entry is None:
            err.print(f"error: no live run {run_id!r} here; pass --router", highlight=False,
                      markup=False)
            raise typer.Exit(EXIT_USAGE)
        router = str(entry["connect"])
        netns = entry.get("netns")
        if isinstance(netns, str) and not inside_netns(netns):
            # A --hosts run: its router is reachable from its namespaces only.
            done = send_from_netns(netns, run_id, router, name, args, lead_steps=lead_steps,
                                   user=user)
            if done.returncode != 0:
                err.print(done.stderr.strip() or f"error: could not reach run {run_id!r} in "
                          f"{netns}", highlight=False, markup=False)
                raise typer.Exit(1)
            sent_json = json.loads(done.stdout.strip().splitlines()[-1])
            print(f"sent {sent_json['name']} {sent_json['args']} to run {run_id}")
            return
    try:
        sent = asyncio.run(send_command(run_id, router, name, args, lead_steps=lead_steps,
                                        user=user))
    except (CommandError, zenoh.ZError, ValueError) as exc:
        err.print(f"error: {exc}", highlight=False, markup=False)
        raise typer.Exit(1) from None
    print(f"sent {sent.name} {dict(sent.args)} to run {run_id}")


@cmd_app.command("formation")
def cmd_formation(
    ctx: typer.Context,
    shape: Annotated[str, typer.Argument(help="a shape named in the scenario's formation")],
    over: Annotated[float, typer.Option(min=0.01, help="morph duration (s)")] = 5.0,
) -> None:
    """Morph the formation to SHAPE over --over seconds."""
    _send(ctx, "formation", {"shape": shape, "over_s": over})


@cmd_app.command("goal")
def cmd_goal(
    ctx: typer.Context,
    coords: Annotated[list[float], typer.Argument(help="X Y [Z] of the new goal (m)")],
) -> None:
    """Re-target the formation centre to X Y [Z]."""
    _send(ctx, "goal", {"goal_m": list(coords)})


@cmd_app.command("stop")
def cmd_stop(ctx: typer.Context) -> None:
    """Stop the run (every process exits)."""
    _send(ctx, "stop", {})


@app.command()
def experiment(
    scenarios: Annotated[list[Path], typer.Argument(
        help="scenario TOML file(s), or the names of shipped scenarios; with several, each "
        "gets its own table in <out>/<scenario name>", show_default=False)],
    latency_ms: Annotated[str, typer.Option(
        help="latencies on every network link, comma-separated ('0,5,20,50'; each as run "
        "--latency-ms takes it)")] = "0,5,20,50",
    drop: Annotated[str, typer.Option(
        help="drop probabilities on every network link, comma-separated")] = "0,0.1,0.3,0.5",
    seeds: Annotated[int, typer.Option(min=1, help="seeds per cell (0..seeds-1)")] = 5,
    first_seed: Annotated[int, typer.Option(
        min=0, help="first seed (to extend an earlier sweep with more seeds)")] = 0,
    mode: Annotated[ModeChoice, typer.Option(help="clock mode of every run")
                    ] = ModeChoice.realtime,
    out: Annotated[Path | None, typer.Option(
        help="experiment directory (default: experiments/<scenario>-<timestamp>, with "
        "several scenarios experiments/experiment-<timestamp>)", show_default=False)] = None,
    no_report: Annotated[bool, typer.Option(
        "--no-report", help="skip each run's figures and report.md")] = False,
    timeout_s: Annotated[float | None, typer.Option(
        min=0.0, help="per-run timeout (default: a bound from the scenario)")] = None,
    key_file: Annotated[Path | None, typer.Option(
        help="run key file for every run (default: $SAFEFORM_KEY)")] = None,
    zenoh_config: ZenohConfigOption = None,
    in_memory: Annotated[bool, typer.Option(
        "--in-memory", help="run every cell and seed through the in-memory reference (the "
        "robots' step machines and the sim's rules on a virtual clock, no processes), "
        "recorded and summarised as a real run; deterministic: the same command gives the "
        "same table")] = False,
    jobs: Annotated[int, typer.Option(
        help="runs at once, each in a worker process (with --in-memory only; the table is "
        "the same whatever N)")] = 1,
    compute_cost: Annotated[str | None, typer.Option(
        "--compute-cost", metavar=COMPUTE_COST_METAVAR,
        help="with --in-memory: what each robot's computing costs, as run --compute-cost "
        "takes it (e.g. 8@2: 8 ms a round on 2 shared cores)")] = None,
) -> None:
    """Sweep a latency x drop grid with real processes (or in memory); write
    experiment.csv/.md/.png (one table per scenario)."""
    from dataclasses import replace

    from coordinator.experiment.grid import (
        ExperimentOptions,
        estimate_s,
        parse_drop_list,
        parse_latency_list,
    )
    from coordinator.experiment.sweep import ExperimentResult, earlier_rows, run_experiment
    from coordinator.experiment.table import ExperimentFileError

    console = Console(soft_wrap=True)
    err = Console(stderr=True, soft_wrap=True)
    try:
        scenarios = [find_scenario(path) for path in scenarios]
        loaded = [(path, load_scenario(path)) for path in scenarios]
        names = [sc.name for _, sc in loaded]
        if len(set(names)) < len(names):
            raise ValueError(f"scenarios of the same name ({', '.join(names)}): each needs a "
                             "table of its own")
        if out is not None:
            base = out
        elif len(loaded) == 1:
            base = Path("experiments") / default_out_dir(loaded[0][1]).name
        else:
            base = Path("experiments") / f"experiment-{time.strftime('%Y%m%d-%H%M%S')}"
        grid = ExperimentOptions(
            scenario_path=scenarios[0], latencies_ms=tuple(parse_latency_list(latency_ms)),
            drops=tuple(parse_drop_list(drop)), seeds=seeds, first_seed=first_seed,
            mode=_MODES[mode], out_dir=base,
            report=not no_report, timeout_s=timeout_s or None, key_file=key_file,
            zenoh_config=zenoh_config, in_memory=in_memory, jobs=jobs,
            compute_cost=compute_cost)
        sweeps = [(replace(grid, scenario_path=path,
                           out_dir=base if len(loaded) == 1 else base / sc.name), sc)
                  for path, sc in loaded]
        check_run_inputs(key_file, zenoh_config)
        for options, sc in sweeps:  # a directory holding another sweep: before any run
            earlier_rows(options, sc.name)
    except (ScenarioError, ValueError) as exc:  # ExperimentFileError is a ValueError
        err.print(f"error: {exc}", highlight=False, markup=False)
        raise typer.Exit(EXIT_USAGE) from None

    def report_run(run_dir: Path) -> object:
        from coordinator.analysis.report import (
            write_report,  # matplotlib: only when a report is made
        )

        return write_report(run_dir)

    def say(text: str) -> None:
        console.print(text, highlight=False, markup=False)

    how = f"{grid.mode}, in memory, {jobs} at once" if in_memory else grid.mode
    results: list[ExperimentResult] = []
    for options, sc in sweeps:
        runs = len(options.cells()) * options.seeds
        say(f"experiment {sc.name}: {len(options.cells())} cells x {seeds} seed(s) = {runs} "
            f"runs ({how}), about {_duration_text(estimate_s(sc, options))}; writing "
            f"{options.out_dir}")
        try:
            result = run_experiment(options, sc, say=say, report=report_run)
        except zenoh.ZError as exc:
            err.print(f"error: zenoh: {exc}", highlight=False, markup=False)
            raise typer.Exit(1) from None
        except ExperimentFileError as exc:
            err.print(f"error: {exc}", highlight=False, markup=False)
            raise typer.Exit(EXIT_USAGE) from None
        for name, path in result.outputs.items():
            say(f"  {name}: {path}")
        if result.interrupted:
            raise typer.Exit(130)
        results.append(result)
    rows = [row for result in results for row in result.rows]
    ok = all(r.get("completed") for r in rows) and sum(r.collisions for r in results) == 0 \
        and not any(r.get("share_violation_max_mps2") for r in rows)
    raise typer.Exit(0 if ok else 1)


def _duration_text(seconds: float) -> str:
    return f"{seconds:.0f} s" if seconds < 120 else f"{seconds / 60:.0f} min"


@app.command("experiment-table")
def experiment_table(
    sources: Annotated[list[Path], typer.Argument(
        help="experiment directories (or their experiment.csv) of one scenario and mode")],
    out: Annotated[Path, typer.Option(help="directory for the merged table and heat map")],
) -> None:
    """Merge sweeps of one scenario (e.g. seeds run at different times) into one table."""
    from coordinator.experiment.table import ExperimentFileError, merge_tables

    console = Console(soft_wrap=True)
    err = Console(stderr=True, soft_wrap=True)
    try:
        outputs = merge_tables(sources, out)
    except ExperimentFileError as exc:
        err.print(f"error: {exc}", highlight=False, markup=False)
        raise typer.Exit(EXIT_USAGE) from None
    console.print(outputs["md"].read_text(), highlight=False, markup=False)
    for name, path in outputs.items():
        console.print(f"  {name}: {path}", highlight=False, markup=False)


def main() -> None:
    """Console script entry point (``safeform``)."""
    app()


if __name__ == "__main__":
    main()
