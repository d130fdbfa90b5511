"""Start and supervise one distributed run: the Zenoh router, the sim and N agents.

The coordinator opens an embedded Zenoh session in router mode on ``tcp/127.0.0.1:<free
port>`` (or connects as a client to ``--router``), subscribes to ticks, controls, telemetry and
ADMM traffic (feeding the ``RunRecorder``) and to liveliness, and only then starts the sim and
one ``python -m agent`` per robot as subprocesses (never a fork after ``zenoh.open``). Each
child's output goes to ``<out>/logs/<name>.log``; the sim writes its counters to
``<out>/logs/sim-stats.json``.

With ``launch=False`` (``safeform run --no-launch``, e.g. under docker compose) it records and
monitors a run whose processes are started elsewhere; without ``--router`` it then embeds its
router at the default address ``tcp/127.0.0.1:7447``.

The run ends when the sim's final tick arrives (completed), on an interrupt, at the timeout,
or when a child exits before the final tick (failed). Shutdown is
always the same and always complete: a ``cmd/stop`` command, time to exit on their own,
SIGTERM, SIGKILL, and every child reaped; then the session is closed and the record written.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import zenoh

from coordinator.monitor import ProgressView, Recorder, RunMonitor
from protocol import keys
from protocol.messages import Command
from protocol.scenario import Scenario
from protocol.transport import (
    DEFAULT_CONNECT,
    Inbound,
    Outbound,
    ZenohEndpoint,
    client_config,
    free_tcp_port,
    router_config,
    run_key_from_env,
)
from sim.node import EXIT_STOPPED as SIM_EXIT_STOPPED
from sim.options import Mode, RunArgs, effective_scenario

logger = logging.getLogger("safeform.launcher")

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_INTERRUPTED = 130
SETTLE_S = 2.0  # after a child exits, time for the final tick to land
COMPLETED_GRACE_S = 5.0  # after the final tick, time for the children to leave on their own
STOPPED_GRACE_S = 1.0  # after a stop command
TERM_GRACE_S = 3.0  # after SIGTERM, before SIGKILL
_ROUTER_ATTEMPTS = 5


@dataclass(frozen=True, slots=True)
class LaunchOptions:
    scenario_path: Path
    out_dir: Path
    run_id: str
    seed: int | None = None
    mode: Mode | None = None
    drop: float | None = None
    latency_ms: str | None = None
    router: str | None = None
    timeout_s: float | None = None  # None: a generous bound from the scenario
    launch: bool = True  # False: record and monitor only; the processes are started elsewhere


@dataclass(frozen=True, slots=True)
class RunOutcome:
    exit_reason: str
    completed: bool
    interrupted: bool
    summary: dict[str, object]
    out_dir: Path
    wall_time_s: float
    pids: dict[str, int] = field(default_factory=dict)

    @property
    def exit_code(self) -> int:
        """0 only for a completed run with no collision."""
        if self.interrupted:
            return EXIT_INTERRUPTED
        if self.completed and self.summary.get("collisions") == 0:
            return EXIT_OK
        return EXIT_FAILED


def default_timeout_s(scenario: Scenario) -> float:
    """A bound no healthy run reaches: every step at the sim's lock-step deadline."""
    return 60.0 + scenario.steps * (2.0 * scenario.admm.step_deadline_s + scenario.dt_s)


# --------------------------------------------------------------------------- children


@dataclass
class _Child:
    name: str
    process: asyncio.subprocess.Process
    log: IO[bytes]
    waiter: asyncio.Task[int]


class Supervisor:
    """Child processes of one run: spawn, watch, stop, reap."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self.children: dict[str, _Child] = {}
        self.changed = asyncio.Event()  # some child exited
        self._reported: set[str] = set()

    async def spawn(self, name: str, args: list[str]) -> int:
        """Start ``python <args>`` (the same interpreter); returns its pid."""
        self.log_dir.mkdir(parents=True, exist_ok=True)
        log = open(self.log_dir / f"{name}.log", "wb")  # noqa: SIM115 - closed in shutdown()
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        try:
            proc = await asyncio.create_subprocess_exec(
                sys.executable, *args, stdin=asyncio.subprocess.DEVNULL, stdout=log,
                stderr=asyncio.subprocess.STDOUT, env=env)
        except BaseException:
            log.close()
            raise
        waiter = asyncio.create_task(self._watch(proc), name=f"wait-{name}")
        self.children[name] = _Child(name, proc, log, waiter)
        return proc.pid

    async def _watch(self, proc: asyncio.subprocess.Process) -> int:
        code = await proc.wait()
        self.changed.set()
        return code

    def new_exits(self) -> list[tuple[str, int]]:
        """Children that exited since the last call, with their exit codes."""
        out = []
        for name, child in self.children.items():
            if child.waiter.done() and name not in self._reported:
                self._reported.add(name)
                out.append((name, child.waiter.result()))
        return out

    def running(self) -> list[_Child]:
        return [c for c in self.children.values() if not c.waiter.done()]

    async def wait_all(self, timeout_s: float | None) -> bool:
        """Whether every child exited within ``timeout_s``."""
        pending = [c.waiter for c in self.running()]
        if not pending:
            return True
        _, still = await asyncio.wait(pending, timeout=timeout_s)
        return not still

    def _signal(self, sig: signal.Signals) -> None:
        for child in self.running():
            with contextlib.suppress(ProcessLookupError):  # exited meanwhile
                child.process.send_signal(sig)

    async def shutdown(self, *, grace_s: float, term_s: float = TERM_GRACE_S) -> None:
        """Wait ``grace_s`` for the children to exit, then SIGTERM, then SIGKILL after
        ``term_s``; returns only when every child is reaped."""
        try:
            if not await self.wait_all(grace_s):
                logger.warning("sending SIGTERM to %s", [c.name for c in self.running()])
                self._signal(signal.SIGTERM)
                if not await self.wait_all(term_s):
                    logger.warning("sending SIGKILL to %s", [c.name for c in self.running()])
                    self._signal(signal.SIGKILL)
                    await self.wait_all(None)
        finally:
            for child in self.children.values():
                child.log.close()


# --------------------------------------------------------------------------- the run


def open_coordinator_session(router: str | None, loop: asyncio.AbstractEventLoop, *,
                             listen: str | None = None) -> tuple[ZenohEndpoint, str]:
    """A client of ``router``, else an embedded router listening on ``listen`` (default: a
    free loopback port); and the endpoint the run's processes connect to."""
    if router is not None:
        return ZenohEndpoint.open(client_config(router), loop), router
    if listen is not None:
        return ZenohEndpoint.open(router_config(listen), loop), listen
    last: zenoh.ZError | None = None
    for _ in range(_ROUTER_ATTEMPTS):  # the free port may be taken before zenoh binds it
        endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        try:
            return ZenohEndpoint.open(router_config(endpoint), loop), endpoint
        except zenoh.ZError as err:
            last = err
    assert last is not None
    raise last


async def _wait_any(events: list[asyncio.Event], timeout_s: float | None) -> None:
    waits = [asyncio.create_task(e.wait()) for e in events]
    try:
        await asyncio.wait(waits, timeout=timeout_s, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for w in waits:
            w.cancel()


async def _supervise(monitor: RunMonitor, supervisor: Supervisor, interrupt: asyncio.Event,
                     timeout_s: float) -> str:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while True:
        if monitor.final.is_set():
            return "completed"
        if interrupt.is_set():
            return "interrupted"
        exits = supervisor.new_exits()
        if exits:
            # Children leave when they see the final tick, which the coordinator may not have
            # handled yet: give it a moment. Any other early exit ends the run, since the sim
            # would only crawl on at its deadline with a robot missing.
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(monitor.final.wait(), SETTLE_S)
            if monitor.final.is_set():
                return "completed"
            name, code = exits[0]
            return f"{name} exited with code {code} before the end"
        remaining = deadline - loop.time()
        if remaining <= 0.0:
            return "timeout"
        supervisor.changed.clear()
        await _wait_any([monitor.final, interrupt, supervisor.changed], remaining)


def _read_sim_stats(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


async def launch_run(options: LaunchOptions, scenario: Scenario, progress: ProgressView, *,
                     recorder_factory: Callable[..., Recorder],
                     interrupt: asyncio.Event) -> RunOutcome:
    """Run ``scenario`` (as loaded from ``options.scenario_path``, CLI overrides not yet
    applied) end to end; setting ``interrupt`` stops it. ``recorder_factory`` is called like
    ``RunRecorder(out_dir, scenario, scenario_path=, run_id=, mode=, seed=)`` with the
    effective scenario.

    The record is closed (``summary.json`` written) whatever happens, also when this raises.
    """
    loop = asyncio.get_running_loop()
    wall0 = time.perf_counter()
    run = keys.check_run_id(options.run_id)
    eff = effective_scenario(scenario, seed=options.seed, mode=options.mode, drop=options.drop,
                             latency_ms=options.latency_ms)
    key = run_key_from_env()
    out_dir = options.out_dir
    log_dir = out_dir / "logs"
    stats_path = log_dir / "sim-stats.json"
    scenario_path = options.scenario_path.resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    stats_path.unlink(missing_ok=True)  # never read an earlier run's counters
    # Processes started by hand find an embedded router at the default address.
    endpoint, connect = open_coordinator_session(
        options.router, loop, listen=None if options.launch else DEFAULT_CONNECT)
    try:
        recorder = recorder_factory(out_dir, eff, scenario_path=str(scenario_path), run_id=run,
                                    mode=eff.mode, seed=eff.seed)
    except BaseException:
        endpoint.close()
        raise
    monitor = RunMonitor(eff.n_robots, eff.steps, recorder, progress,
                         inbound=Inbound("coordinator", key=key))
    supervisor = Supervisor(log_dir)
    pids: dict[str, int] = {}
    exit_reason = "failed to start"
    stop_pub: zenoh.Publisher | None = None
    try:
        try:
            # Everything the run publishes is subscribed before any process exists.
            endpoint.subscribe_timed(keys.sim_tick(run), monitor.on_tick_payload)
            endpoint.subscribe_timed(keys.all_robots(run, "control"), monitor.on_control_payload)
            endpoint.subscribe_timed(keys.all_robots(run, "telemetry"),
                                     monitor.on_telemetry_payload)
            endpoint.subscribe_timed(keys.all_robots(run, "admm"), monitor.on_admm_payload)
            endpoint.watch_liveliness(keys.all_alive(run), monitor.on_liveliness)
            stop_pub = endpoint.publisher(keys.command(run, "stop"))
            endpoint.declare_token(keys.alive(run, "coordinator", 0))
            progress.start(eff.steps, f"{eff.name} ({eff.mode}, seed {eff.seed})")
            child_args = RunArgs(scenario_path=scenario_path, run=run, connect=connect,
                                 seed=options.seed, mode=options.mode, drop=options.drop,
                                 latency_ms=options.latency_ms).to_argv()
            if options.launch:
                pids["sim"] = await supervisor.spawn(
                    "sim", ["-m", "sim", *child_args, "--stats", str(stats_path)])
                for i in range(eff.n_robots):
                    pids[f"robot-{i}"] = await supervisor.spawn(
                        f"robot-{i}", ["-m", "agent", "--id", str(i), *child_args])
                monitor.event("started " + ", ".join(f"{n} (pid {p})" for n, p in pids.items())
                              + f"; router {connect}")
            else:
                monitor.event(f"recording run {run!r} on {connect}; waiting for the sim and "
                              f"{eff.n_robots} robots (not launching them)")
            timeout_s = options.timeout_s or default_timeout_s(eff)
            exit_reason = await _supervise(monitor, supervisor, interrupt, timeout_s)
        finally:
            try:
                completed = exit_reason == "completed"
                if not completed and stop_pub is not None:
                    with contextlib.suppress(zenoh.ZError):
                        stop_pub.put(Outbound("coordinator", key=key).encode(
                            Command(name="stop")))
                await supervisor.shutdown(grace_s=COMPLETED_GRACE_S if completed
                                          else STOPPED_GRACE_S)
                for name, code in supervisor.new_exits():
                    # The sim exits with EXIT_STOPPED when told to stop early: expected.
                    if code != 0 and not (name == "sim" and code == SIM_EXIT_STOPPED):
                        monitor.event(f"{name} exited with code {code}")
            finally:
                endpoint.close()  # children are gone (or the router is not ours): close now
                progress.stop()
    except BaseException as err:
        exit_reason = f"error: {type(err).__name__}: {err}"
        raise
    finally:
        wall_time_s = time.perf_counter() - wall0
        # The summary re-solves every recorded step's central QP: say why there is a pause.
        progress.note(f"{exit_reason}; writing the record and summary to {out_dir}")
        # After Ctrl-C the user wants the prompt back: skip the per-step QP re-solves.
        summary = recorder.close(exit_reason=exit_reason, wall_time_s=wall_time_s,
                                 messages=monitor.message_totals(_read_sim_stats(stats_path)),
                                 compute_gaps=exit_reason != "interrupted")
    return RunOutcome(exit_reason=exit_reason, completed=exit_reason == "completed",
                      interrupted=exit_reason == "interrupted", summary=summary,
                      out_dir=out_dir, wall_time_s=wall_time_s, pids=pids)
