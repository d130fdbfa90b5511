"""The Python API of a run: start it, follow it live, act on it, await its end.

    async with start_run("paper_ex2_scale_rotate", out=tmp_path / "ex2", drop=0.2) as run:
        async for step in run.steps():
            ...                                  # states, controls, statuses, ADMM figures
        result = await run.finished()            # the summary and the loaded record

``start_run`` takes what ``safeform run`` takes (``coordinator.run.request.RunRequest``: one
model for both): a scenario file, a shipped scenario's name or a ``Scenario`` built in
Python, the mode, the faults, the key, the router, ``in_memory``, ... A request the command
line would refuse raises ``RunRequestError`` with the line it prints after ``error:``,
before anything starts.

A run of processes is launched in this process's event loop by the launcher of ``safeform
run`` (``coordinator.run.launcher.launch_run``: the embedded router on a free loopback port,
multicast scouting off, the sim and one process per robot), recorded to ``run.mcap`` and
summarised as the command line's. While it goes, ``steps()`` and ``events()`` yield what the
coordinator receives, and ``command``, ``kill_robot``, ``hang_robot``, ``resume_robot`` and
``restart_robot`` act on it. An in-memory run (``in_memory=True``) is computed before it is
shown: it is recorded as the command line records it and then replayed to ``steps()``; it
takes no action while it goes. A ``--hosts`` run (``hosts=True``) is run by a process of its
own (``python -m coordinator.run.hosts``: the namespaces must outlive the coordinator), as
``safeform run --hosts`` runs it, its coordinator linked back to this process
(``coordinator.run.apilink``): what that coordinator records comes over the link as it
records it (``steps()`` and ``events()`` live, as for a run in this loop), commands are sent
from its namespace, and ``partition`` takes a robot's link down while the run goes (only a
``--hosts`` run has links to cut), played as a planned one (``partition=[...]``).

What a step or an event means in time: it is shown once the coordinator has handled it
(before it records it), and the coordinator is not in the robots' loop: in lock-step the
sim waits for every robot's control, never for the coordinator. A run of processes is
coordinated in this event loop (a ``--hosts`` run's coordinator is a process of its own:
then only what reaches this one waits), so whatever holds the loop holds the coordinator
while the sim steps on. Measured here (BENCHMARKS.md, "How far behind the sim a wait returns"): with
the loop free the coordinator had handled the sim's newest tick at each of 40 samples, with
two busy loops beside the run; a 0.5 s blocking call in the loop let the sim go on 20 to 98
steps, and the coordinator then handed on what had queued at once. So
``wait_for_step(k)`` returns the newest step handled, which is where the run is as far as
the coordinator knows (0 or 1 step behind the sim after that block), and an action taken
then lands at that step or later, never before k. What must happen at an exact step is a
runtime command (every robot applies it at its ``at_step``).

Leaving the ``async with`` block ends a run still going (as Ctrl-C ends ``safeform run``:
every process stopped and reaped, the session closed, the record written), also on an
exception or a cancelled task. Every wait is bounded and its timeout names what it waited
for (``RunTimeout``).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import itertools
import logging
import math
import os
import signal
import socket
import sys
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, get_args

import numpy as np
import zenoh

from coordinator.record.reader import LoadedRun, load_run
from coordinator.reference.inmemory import RunRecord
from coordinator.run.events import EventKind, classify_event, started_pids
from coordinator.run.launcher import (
    LaunchOptions,
    RunOutcome,
    StartedRun,
    default_timeout_s,
    launch_run,
    read_json_object,
)
from coordinator.run.monitor import EventLevel, ForwardingRecorder, Recorder
from coordinator.run.request import PreparedRun, RunRequest, RunRequestError, prepare_run
from coordinator.run.supervisor import Supervisor
from protocol import zconfig
from protocol.arrays import FloatArray
from protocol.messages import Command, Control, Telemetry, Tick
from protocol.scenario import Scenario, load_scenario
from protocol.scenario_catalog import find_scenario
from protocol.scenario_toml import revised
from protocol.transport import resolve_run_key

__all__ = [
    "RobotControl",
    "RunActionError",
    "RunError",
    "RunEvent",
    "RunRequest",
    "RunRequestError",
    "RunResult",
    "RunStartError",
    "RunTimeout",
    "SafeformRun",
    "Step",
    "load",
    "shortened",
    "start_run",
]

logger = logging.getLogger("safeform.api")

STARTUP_TIMEOUT_S = 60.0  # every process spawned and the session open
END_MARGIN_S = 60.0  # past the launcher's own timeout: the record and the summary
CLOSE_TIMEOUT_S = 60.0  # leaving the block: time for the run to stop and write its record
COMMAND_LEAD_STEPS = 10  # safeform cmd's default
RESTART_TIMEOUT_S = 30.0

# --------------------------------------------------------------------------- errors


class RunError(Exception):
    """Something a run could not do (the message says what, in one line)."""


class RunStartError(RunError):
    """The run could not start (Zenoh, network namespaces): the command line's line."""


class RunTimeout(RunError, TimeoutError):
    """A bounded wait ran out; the message names what was waited for."""


class RunActionError(RunError):
    """An action this run does not allow (a command to an in-memory run, a restart of a run
    without ``restart_crashed``, an unknown robot)."""


# --------------------------------------------------------------------------- what a run shows


@dataclass(frozen=True, slots=True)
class RobotControl:
    """One robot's control of one step and its ADMM figures (from its telemetry; None where
    its telemetry had not reached the coordinator)."""

    robot: int
    step: int
    u_mps2: FloatArray
    u_des_mps2: FloatArray
    status: str
    rounds: int | None = None
    primal_residual_mps2: float | None = None
    dual_residual_mps2: float | None = None
    active_collision_rows: int | None = None


@dataclass(frozen=True, slots=True)
class Step:
    """Tick ``step``: every robot's state at ``t_s``, the accelerations the sim applied over
    the step before (``u_applied_mps2``, zeros at step 0) and the robots' controls of that
    step as they had reached the coordinator when the tick did (the record, ``RunResult``,
    has them all)."""

    step: int
    t_s: float
    p_m: FloatArray  # (N, dim)
    v_mps: FloatArray
    u_applied_mps2: FloatArray
    controls: dict[int, RobotControl]
    min_pair_distance_m: float  # at the tick
    final: bool = False


@dataclass(frozen=True, slots=True)
class RunEvent:
    """An event of the run's record (``/run/events``): a join, a loss, a crash, a restart, a
    partition, ... ``process`` is the process it is about (``robot-3``, ``sim``), if any."""

    t_ns: int
    level: EventLevel
    text: str
    kind: EventKind
    process: str | None = None


def _min_pair_distance_m(p: FloatArray) -> float:
    if len(p) < 2 or not np.all(np.isfinite(p)):
        return float("nan")
    iu, ju = np.triu_indices(len(p), k=1)
    return float(np.min(np.linalg.norm(p[iu] - p[ju], axis=1)))


@dataclass(frozen=True, slots=True)
class RunResult:
    """A run that ended: how (``outcome``: exit reason, completed, exit code, faults left
    down), its ``summary`` (``summary.json``) and its ``record`` (``load_run`` of
    ``run.mcap``). An in-memory run also holds its ``reference`` (the in-memory arrays) and
    the worst miss of a collision row by committed shares (m/s^2, 0 when safe)."""

    outcome: RunOutcome
    record: LoadedRun
    reference: RunRecord | None = None
    worst_share_miss_mps2: float | None = None

    @property
    def summary(self) -> dict[str, Any]:
        return dict(self.outcome.summary)

    @property
    def out_dir(self) -> Path:
        return self.outcome.out_dir

    @property
    def completed(self) -> bool:
        return self.outcome.completed

    @property
    def exit_code(self) -> int:
        """``safeform run``'s exit status for this run."""
        if self.worst_share_miss_mps2:
            return 1
        return self.outcome.exit_code


# --------------------------------------------------------------------------- the feed

class _Feed:
    """Everything a run showed, in order, for any number of followers: a follower reads
    from the start and waits for more until the feed is closed."""

    def __init__(self) -> None:
        self.items: list[Step | RunEvent] = []
        self.closed = False
        self._more: asyncio.Future[None] = asyncio.get_running_loop().create_future()

    def put(self, item: Step | RunEvent) -> None:
        self.items.append(item)
        self._wake()

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self._wake()

    def _wake(self) -> None:
        if not self._more.done():
            self._more.set_result(None)
        self._more = asyncio.get_running_loop().create_future()

    async def follow(self) -> AsyncIterator[Step | RunEvent]:
        i = 0
        while True:
            while i < len(self.items):
                yield self.items[i]
                i += 1
            if self.closed:
                return
            await asyncio.shield(self._more)


class _Steps:
    """What the coordinator is handed, as the feed shows it: a tick becomes a ``Step`` with
    the controls (and telemetry) of the step before that had reached the coordinator; an
    event line a ``RunEvent``. Fed by ``_Tap`` in a run of this loop, by the link of a
    ``--hosts`` run (``coordinator.run.apilink``) otherwise."""

    def __init__(self, feed: _Feed) -> None:
        self.feed = feed
        self._last_step = -1
        self._controls: dict[int, dict[int, Control]] = {}
        self._telemetry: dict[int, dict[int, Telemetry]] = {}

    def on_tick(self, tick: Tick) -> None:
        if tick.step <= self._last_step:  # a resumed sim's checkpointed tick, again
            return
        self._last_step = tick.step
        prev = tick.step - 1
        controls = self._controls.pop(prev, {})
        telemetry = self._telemetry.pop(prev, {})
        for book in (self._controls, self._telemetry):
            for old in [k for k in book if k < prev]:
                del book[old]
        p, v = tick.positions(), tick.velocities()
        u = np.asarray(tick.u_applied, dtype=float).reshape(p.shape) if tick.u_applied \
            else np.zeros_like(p)
        self.feed.put(Step(step=tick.step, t_s=tick.t_s, p_m=p, v_mps=v, u_applied_mps2=u,
                           controls={i: _robot_control(c, telemetry.get(i))
                                     for i, c in sorted(controls.items())},
                           min_pair_distance_m=_min_pair_distance_m(p), final=tick.final))

    def on_control(self, control: Control) -> None:
        if control.step >= self._last_step:
            self._controls.setdefault(control.step, {})[control.robot] = control

    def on_telemetry(self, telemetry: Telemetry) -> None:
        if telemetry.step >= self._last_step:
            self._telemetry.setdefault(telemetry.step, {})[telemetry.robot] = telemetry

    def on_event(self, text: str, t_ns: int, level: EventLevel) -> RunEvent:
        kind, process = classify_event(text)
        event = RunEvent(t_ns=t_ns, level=level, text=text, kind=kind, process=process)
        self.feed.put(event)
        return event


class _Tap(ForwardingRecorder):
    """A recorder in front of the run's ``RunRecorder``: everything goes on to it, and the
    ticks, controls, telemetry and events also to the feed, first (a follower waits for
    the coordinator's handling of a tick, not for its recording as well)."""

    def __init__(self, inner: Recorder, feed: _Feed) -> None:
        super().__init__(inner)
        self.steps = _Steps(feed)

    def on_tick(self, tick: Tick, t_recv_ns: int) -> None:
        self.steps.on_tick(tick)
        self.inner.on_tick(tick, t_recv_ns)

    def on_control(self, control: Control, t_recv_ns: int) -> None:
        self.steps.on_control(control)
        self.inner.on_control(control, t_recv_ns)

    def on_telemetry(self, telemetry: Telemetry, t_recv_ns: int) -> None:
        self.steps.on_telemetry(telemetry)
        self.inner.on_telemetry(telemetry, t_recv_ns)

    def on_event(self, text: str, t_ns: int, level: EventLevel = "info") -> None:
        self.inner.on_event(text, t_ns, level)
        self.steps.on_event(text, t_ns, level)


def _robot_control(control: Control, telemetry: Telemetry | None) -> RobotControl:
    return RobotControl(
        robot=control.robot, step=control.step, u_mps2=np.asarray(control.u, dtype=float),
        u_des_mps2=np.asarray(control.u_des, dtype=float), status=control.status,
        rounds=None if telemetry is None else telemetry.rounds,
        primal_residual_mps2=None if telemetry is None else telemetry.primal_residual_mps2,
        dual_residual_mps2=None if telemetry is None else telemetry.dual_residual_mps2,
        active_collision_rows=None if telemetry is None else telemetry.active_collision_rows)


def _replayed_steps(record: RunRecord) -> list[Step]:
    """An in-memory run's ticks as the feed shows a run of processes'."""
    n_steps = len(record.u)
    applied = record.u_applied if record.u_applied.size else record.u
    out = []
    for k in range(n_steps + 1):
        controls = {} if k == 0 else {
            i: RobotControl(robot=i, step=k - 1, u_mps2=record.u[k - 1, i],
                            u_des_mps2=record.u_des[k - 1, i],
                            status=str(record.status[k - 1, i]),
                            rounds=int(record.rounds[k - 1, i]),
                            primal_residual_mps2=float(record.primal_residual[k - 1, i]),
                            active_collision_rows=None)
            for i in range(record.scenario.n_robots)}
        out.append(Step(step=k, t_s=float(record.t[k]), p_m=record.p[k], v_mps=record.v[k],
                        u_applied_mps2=np.zeros_like(record.p[k]) if k == 0
                        else applied[k - 1], controls=controls,
                        min_pair_distance_m=_min_pair_distance_m(record.p[k]),
                        final=k == n_steps))
    return out


_LEVELS: frozenset[str] = frozenset(get_args(EventLevel))


class _HostsLink:
    """This process's end of a ``--hosts`` run's link (``coordinator.run.apilink``): a
    request goes out with an id, and its reply comes back with it."""

    def __init__(self, writer: asyncio.StreamWriter) -> None:
        self.writer = writer
        self._ids = itertools.count(1)
        self._pending: dict[int, asyncio.Future[dict[str, Any]]] = {}

    async def request(self, what: str, body: dict[str, Any], *, timeout_s: float,
                      run_id: str) -> dict[str, Any]:
        """Send request ``what``; its reply (RunActionError for a reply with an error)."""
        from coordinator.run.apilink import encode

        if self.writer.is_closing():
            raise RunActionError(f"run {run_id!r} has ended")
        ident = next(self._ids)
        answer = asyncio.get_running_loop().create_future()
        self._pending[ident] = answer
        try:
            self.writer.write(encode({"id": ident, what: body}))
            reply: dict[str, Any] = await asyncio.wait_for(answer, timeout_s)
        except TimeoutError:
            raise RunTimeout(f"run {run_id!r}: no answer to {what} within {timeout_s:g} s") \
                from None
        finally:
            self._pending.pop(ident, None)
        if reply.get("error"):
            raise RunActionError(f"{what}: {reply['error']}")
        return reply

    def on_reply(self, item: dict[str, Any]) -> None:
        answer = self._pending.get(item.get("id"))  # type: ignore[arg-type]
        if answer is not None and not answer.done():
            answer.set_result(item)

    def close(self) -> None:
        for answer in self._pending.values():
            if not answer.done():
                answer.set_result({"error": "the run ended first"})
        self.writer.close()


@dataclass
class _Processes:
    """A run's processes as the API acts on them: children of this process's launcher
    (``supervisor``), or of a ``--hosts`` coordinator in the namespace ``netns`` (signalled
    by pid; the pid namespace is the machine's)."""

    run_id: str
    connect: str
    key: bytes | None
    pids: dict[str, int]
    supervisor: Supervisor | None = None
    netns: str | None = None
    link: _HostsLink | None = None  # a --hosts run's

    def send(self, name: str, sig: signal.Signals) -> bool:
        """Send ``sig`` to process ``name`` if it runs; whether it did."""
        if self.supervisor is not None:
            return self.supervisor.send(name, sig)
        pid = self.pids.get(name)
        if pid is None:
            return False
        try:
            os.kill(pid, sig)
        except ProcessLookupError:
            return False
        return True

    def kill_all(self) -> None:
        if self.supervisor is not None:
            for child in self.supervisor.running():
                self.supervisor.kill(child.name)
        else:
            for name in self.pids:
                self.send(name, signal.SIGKILL)


class _QuietProgress:
    """The launcher's progress view, to the log: a test or a program prints what it wants."""

    def start(self, total_steps: int, label: str) -> None:
        logger.debug("%s: %d steps", label, total_steps)

    def advance(self, step: int) -> None:
        pass

    def note(self, text: str) -> None:
        logger.debug("%s", text)

    def stop(self) -> None:
        pass


# --------------------------------------------------------------------------- the run


class SafeformRun:
    """One run, as an async context manager (``start_run``). See the module docstring."""

    def __init__(self, prepared: PreparedRun, *,
                 startup_timeout_s: float = STARTUP_TIMEOUT_S) -> None:
        self.prepared = prepared
        self.startup_timeout_s = startup_timeout_s
        self._feed: _Feed | None = None
        self._task: asyncio.Task[RunResult] | None = None
        self._interrupt: asyncio.Event | None = None
        self._started: _Processes | None = None
        self._started_event: asyncio.Event | None = None
        self._entered = False

    # ------------------------------------------------------------------ identity

    @property
    def run_id(self) -> str:
        return self.prepared.run_id

    @property
    def out_dir(self) -> Path:
        return self.prepared.out_dir

    @property
    def scenario(self) -> Scenario:
        """The scenario as it runs (the request's seed, mode and faults applied)."""
        return self.prepared.effective

    @property
    def in_memory(self) -> bool:
        return self.prepared.request.in_memory

    @property
    def connect(self) -> str:
        """The router endpoint the run's processes connect to."""
        return self._require_started().connect

    @property
    def pids(self) -> dict[str, int]:
        """The run's processes by name (``sim``, ``robot-<i>``), restarts included."""
        return dict(self._require_started().pids)

    # ------------------------------------------------------------------ lifecycle

    async def __aenter__(self) -> SafeformRun:
        if self._entered:
            raise RunActionError(f"run {self.run_id!r} was started already")
        self._entered = True
        self._feed = _Feed()
        self._interrupt = asyncio.Event()
        self._started_event = asyncio.Event()
        body = self._in_memory() if self.in_memory else \
            self._across_namespaces() if self.prepared.request.hosts else self._launched()
        self._task = asyncio.create_task(body, name=f"safeform-run-{self.run_id}")
        if not self.in_memory:
            try:
                await self._until_started()
            except BaseException:
                await self._close()
                raise
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self._close()

    async def _until_started(self) -> None:
        assert self._task is not None and self._started_event is not None
        waiter = asyncio.ensure_future(self._started_event.wait())
        try:
            await asyncio.wait([waiter, self._task], timeout=self.startup_timeout_s,
                               return_when=asyncio.FIRST_COMPLETED)
        finally:
            waiter.cancel()
        if self._started_event.is_set():
            return
        if self._task.done():
            self._task.result()  # raises what stopped it (RunStartError, ...)
            raise RunStartError(f"run {self.run_id!r} ended before its processes started")
        raise RunTimeout(f"run {self.run_id!r}: its processes were not started within "
                         f"{self.startup_timeout_s:g} s")

    async def _close(self) -> None:
        """Stop a run still going and wait until it has ended, whatever else is cancelled
        meanwhile: every process reaped, the session closed, the record written."""
        task, interrupt = self._task, self._interrupt
        if task is None or interrupt is None:
            return
        interrupt.set()
        cancelled = False
        deadline = time.monotonic() + CLOSE_TIMEOUT_S
        while not task.done():
            left = deadline - time.monotonic()
            if left <= 0.0:
                task.cancel()  # the launcher's own cleanup still runs (finally blocks)
                deadline = time.monotonic() + CLOSE_TIMEOUT_S
            try:
                await asyncio.wait([task], timeout=max(left, 0.1))
            except asyncio.CancelledError:
                cancelled = True  # ours was cancelled: finish the cleanup, then pass it on
        with contextlib.suppress(BaseException):
            task.result()
        if self._feed is not None:
            self._feed.close()
        if cancelled:
            raise asyncio.CancelledError

    async def _launched(self) -> RunResult:
        from coordinator.record.writer import RunRecorder  # scipy, OSQP: only for a run

        assert self._feed is not None and self._interrupt is not None
        feed = self._feed
        options: LaunchOptions = self.prepared.launch_options()

        def recorder(*args: Any, **kwargs: Any) -> Recorder:
            return _Tap(RunRecorder(*args, **kwargs), feed)

        def started(run: StartedRun) -> None:
            self._started = _Processes(run_id=run.run_id, connect=run.connect, key=run.key,
                                       pids=run.pids, supervisor=run.supervisor)
            assert self._started_event is not None
            self._started_event.set()

        try:
            outcome = await launch_run(options, self.prepared.scenario, _QuietProgress(),
                                       recorder_factory=recorder, interrupt=self._interrupt,
                                       on_started=started)
        except zenoh.ZError as exc:
            raise RunStartError(f"zenoh: {exc}") from None
        finally:
            feed.close()
        record = await asyncio.to_thread(load_run, outcome.out_dir)
        return RunResult(outcome=outcome, record=record)

    async def _in_memory(self) -> RunResult:
        from coordinator.reference.compute import FREE, ComputeCost
        from coordinator.reference.inmemory import run_inmemory
        from coordinator.reference.replay import record_inmemory

        assert self._feed is not None
        feed = self._feed
        prepared = self.prepared
        cost = prepared.request.compute_cost
        compute = FREE if cost is None else ComputeCost.parse(cost)
        try:
            reference = await asyncio.to_thread(run_inmemory, prepared.effective,
                                                compute=compute)
            await asyncio.to_thread(
                record_inmemory, reference, prepared.out_dir,
                scenario_path=str(prepared.path), run_id=prepared.run_id,
                central_steps=prepared.request.central_steps,
                scene_hz=prepared.request.scene_hz)
            for step in _replayed_steps(reference):
                feed.put(step)
        finally:
            feed.close()
        summary = read_json_object(prepared.out_dir / "summary.json") or {}
        outcome = RunOutcome(exit_reason="completed", completed=True, interrupted=False,
                             summary=summary, out_dir=prepared.out_dir,
                             wall_time_s=reference.wall_time_s)
        record = await asyncio.to_thread(load_run, prepared.out_dir)
        return RunResult(outcome=outcome, record=record, reference=reference,
                         worst_share_miss_mps2=float(
                             reference.share_violation_mps2.max(initial=0.0)))

    @property
    def going(self) -> bool:
        """Started and not ended yet."""
        return self._task is not None and not self._task.done()

    def kill_processes(self) -> None:
        """SIGKILL every process of the run still running (a last resort, from sync code,
        for a run that was never closed: ``async with`` ends a run properly)."""
        if self._started is not None:
            self._started.kill_all()

    async def _across_namespaces(self) -> RunResult:
        """A ``--hosts`` run: ``python -m coordinator.run.hosts`` makes the namespaces, runs
        the coordinator in its own (``coordinator.run.apilink``: the launcher of ``safeform
        run --hosts``, linked back to this process by a socket pair) and removes them,
        whatever happens. What the coordinator records comes over the link as it records
        it: the run's steps and events, live; partitions go the other way."""
        from coordinator.run import hosts as hostnet

        assert self._feed is not None and self._interrupt is not None
        feed = self._feed
        wall0 = time.perf_counter()
        link: _HostsLink | None = None
        try:
            try:
                hostnet.check_available()
            except hostnet.HostsUnavailable as exc:
                raise RunStartError(f"--hosts: network namespaces unavailable: {exc}") from None
            options = self.prepared.hosts_options(os.getpid())
            plan = options.hosts
            assert plan is not None
            ours, theirs = socket.socketpair()
            try:
                job = options.out_dir / hostnet.JOB_NAME
                hostnet.write_job(job, options, no_report=True, gif=False, live_port=None,
                                  link_fd=theirs.fileno())
                child = await asyncio.create_subprocess_exec(
                    sys.executable, "-m", "coordinator.run.hosts", str(job),
                    stdin=asyncio.subprocess.DEVNULL, stdout=asyncio.subprocess.PIPE,
                    stderr=asyncio.subprocess.STDOUT, env={**os.environ, "CI": "1"},
                    pass_fds=(theirs.fileno(),))
            finally:
                theirs.close()  # the child's now
            reader, writer = await asyncio.open_connection(sock=ours)
            link = _HostsLink(writer)
            processes = _Processes(run_id=self.run_id, connect=plan.router_endpoint,
                                   key=resolve_run_key(options.key_file), pids={},
                                   netns=plan.host("coordinator").netns, link=link)
            lines: list[str] = []
            output = asyncio.create_task(self._read_lines(child, lines))
            linked = asyncio.create_task(self._read_link(reader, processes, _Steps(feed)))
            interrupt = asyncio.create_task(self._interrupt.wait())
            try:
                await asyncio.wait([output, interrupt], return_when=asyncio.FIRST_COMPLETED)
                if interrupt.done() and child.returncode is None:
                    child.send_signal(signal.SIGTERM)  # passed on: the run stops as on Ctrl-C
                try:
                    code = await asyncio.wait_for(child.wait(), hostnet.STOP_GRACE_S + 30.0)
                except TimeoutError:
                    child.kill()
                    code = await child.wait()
                await output
                # Every end of the link but ours is closed once the child is gone.
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(linked, hostnet.STOP_GRACE_S)
            finally:
                interrupt.cancel()
                linked.cancel()
                link.close()
                if child.returncode is None:
                    child.kill()
                    await child.wait()
                # The child removes its namespaces; a child that died cannot have.
                hostnet.remove_namespaces([n for n in plan.namespaces()
                                           if n in hostnet.list_namespaces()])
            summary = read_json_object(options.out_dir / "summary.json")
            if summary is None:
                tail = "".join(lines[-5:]).strip()
                raise RunStartError(tail.splitlines()[-1] if tail else
                                    f"--hosts run {self.run_id!r} wrote no summary")
            record = await asyncio.to_thread(load_run, options.out_dir)
        finally:
            if link is not None:
                link.close()
            feed.close()
        exit_reason = str(summary.get("exit", "unknown"))
        faults = summary.get("faults")
        down = tuple(faults.get("down") or ()) if isinstance(faults, dict) else ()
        outcome = RunOutcome(exit_reason=exit_reason, completed=exit_reason == "completed",
                             interrupted=code == hostnet.EXIT_INTERRUPTED, summary=summary,
                             out_dir=options.out_dir,
                             wall_time_s=time.perf_counter() - wall0,
                             pids=dict(processes.pids), down=down)
        return RunResult(outcome=outcome, record=record)

    @staticmethod
    async def _read_lines(child: asyncio.subprocess.Process, lines: list[str]) -> None:
        """The ``--hosts`` processes' own output (the namespaces made and removed, the
        coordinator's lines): to the log, and kept for the error of a run that could not
        start."""
        assert child.stdout is not None
        async for raw in child.stdout:
            text = raw.decode(errors="replace").rstrip("\n")
            lines.append(text + "\n")
            logger.debug("%s", text)

    async def _read_link(self, reader: asyncio.StreamReader, processes: _Processes,
                         steps: _Steps) -> None:
        """What the ``--hosts`` coordinator sends (``coordinator.run.apilink``): its ticks,
        controls, telemetry and events to the feed, as its recorder gets them; the pids of
        the processes it started (and restarted); the replies to requests."""
        from coordinator.run import apilink

        assert processes.link is not None
        async for item in apilink.read_items(reader):
            kind = item.get("k")
            if kind == "tick" or kind == "control" or kind == "telemetry":
                message = apilink.message_of(item)
                if isinstance(message, Tick):
                    steps.on_tick(message)
                elif isinstance(message, Control):
                    steps.on_control(message)
                else:
                    steps.on_telemetry(message)
            elif kind == "event":
                level = item.get("level", "info")
                event = steps.on_event(str(item.get("text", "")), int(item.get("t", 0)),
                                       level if level in _LEVELS else "info")
                processes.pids.update(started_pids(event.text))  # restarts
            elif kind == "started":
                processes.pids.update({str(n): int(p) for n, p in item["pids"].items()})
                if self._started is None:
                    self._started = processes
                    assert self._started_event is not None
                    self._started_event.set()
            elif kind == "reply":
                processes.link.on_reply(item)

    def _require_started(self) -> _Processes:
        if self.in_memory:
            raise RunActionError("an in-memory run is computed before it is shown: it has "
                                 "no processes to act on")
        if self._started is None:
            raise RunActionError(f"run {self.run_id!r} is not started: use async with "
                                 "start_run(...)")
        return self._started

    def _require_going(self) -> _Processes:
        started = self._require_started()
        if self._task is None or self._task.done():
            raise RunActionError(f"run {self.run_id!r} has ended")
        return started

    # ------------------------------------------------------------------ following

    def updates(self) -> AsyncIterator[Step | RunEvent]:
        """Every step and event, in the order the coordinator got them, from the start of
        the run until its end (each call follows from the start)."""
        if self._feed is None:
            raise RunActionError(f"run {self.run_id!r} is not started: use async with "
                                 "start_run(...)")
        return self._feed.follow()

    async def steps(self) -> AsyncIterator[Step]:
        """Every step (``Step``), from the first tick to the last."""
        async for item in self.updates():
            if isinstance(item, Step):
                yield item

    async def events(self) -> AsyncIterator[RunEvent]:
        """Every event (``RunEvent``) of the record, from the start."""
        async for item in self.updates():
            if isinstance(item, RunEvent):
                yield item

    async def _first(self, what: str, match: Callable[[Step | RunEvent], bool],
                     timeout_s: float) -> Step | RunEvent:
        async def scan() -> Step | RunEvent | None:
            async for item in self.updates():
                if match(item):
                    return item
            return None

        try:
            found = await asyncio.wait_for(scan(), timeout_s)
        except TimeoutError:
            raise RunTimeout(f"run {self.run_id!r}: no {what} within {timeout_s:g} s "
                             f"(last step {self._last_step()})") from None
        if found is None:
            raise RunTimeout(f"run {self.run_id!r} ended without {what} (last step "
                             f"{self._last_step()})")
        return found

    def _newest_step(self) -> Step | None:
        """The newest step the coordinator has handled."""
        for item in reversed(self._feed.items if self._feed is not None else ()):
            if isinstance(item, Step):
                return item
        return None

    def _last_step(self) -> int:
        newest = self._newest_step()
        return -1 if newest is None else newest.step

    async def wait_for_step(self, step: int, *, timeout_s: float = 60.0) -> Step:
        """Once the coordinator has handled a tick at or after ``step``: the newest tick it
        has handled then (``.step`` >= ``step``; shown before it is recorded). RunTimeout if
        none comes within ``timeout_s`` or the run ends first.

        The newest, not the first at or after ``step``: after the coordinator was held up
        (this event loop busy elsewhere: a run of processes is coordinated in it) it hands
        on what queued meanwhile at once, and the newest of that is where the run is as far
        as it knows, so an action taken on the step returned is taken there. The sim may
        still be ahead of it: in lock-step it waits for the robots, never for the
        coordinator (see the module docstring); what must happen at an exact step is a
        runtime command (applied by every robot at its ``at_step``). Every step is in
        ``steps()``."""
        await self._first(f"tick of step {step}",
                          lambda i: isinstance(i, Step) and i.step >= step, timeout_s)
        newest = self._newest_step()
        assert newest is not None and newest.step >= step
        return newest

    async def wait_for_event(self, kind: EventKind, *, process: str | None = None,
                             timeout_s: float = 60.0) -> RunEvent:
        """The first event of ``kind`` (about ``process``, if given), from the start of the
        run; RunTimeout if none comes within ``timeout_s`` or the run ends first."""
        what = f"{kind} event" + (f" of {process}" if process else "")
        found = await self._first(
            what, lambda i: isinstance(i, RunEvent) and i.kind == kind
            and (process is None or i.process == process), timeout_s)
        assert isinstance(found, RunEvent)
        return found

    async def finished(self, *, timeout_s: float | None = None) -> RunResult:
        """The run's end: its outcome, summary and loaded record. ``timeout_s`` (default:
        the launcher's own bound for the scenario, plus time to write the record); a
        RunTimeout leaves the run going (leaving the block ends it)."""
        if self._task is None:
            raise RunActionError(f"run {self.run_id!r} is not started: use async with "
                                 "start_run(...)")
        if timeout_s is None:
            timeout_s = (self.prepared.request.timeout_s
                         or default_timeout_s(self.prepared.effective)) + END_MARGIN_S
        done, _ = await asyncio.wait([self._task], timeout=timeout_s)
        if not done:
            raise RunTimeout(f"run {self.run_id!r} did not end within {timeout_s:g} s (last "
                             f"step {self._last_step()} of {self.scenario.steps})")
        return self._task.result()

    # ------------------------------------------------------------------ acting

    async def command(self, name: Literal["formation", "goal", "stop"], *,
                      lead_steps: int = COMMAND_LEAD_STEPS, wait_s: float = 10.0,
                      **args: float | int | str | list[float]) -> Command:
        """Send a runtime command as ``safeform cmd`` does (every robot applies it at the
        current step + ``lead_steps``; the run's ``zenoh_config`` settings in its session);
        returns it as sent, ``at_step`` included."""
        from coordinator.run.command import CommandError, send_command

        started = self._require_going()
        zenoh_config = self.prepared.request.zenoh_config
        try:  # checked by prepare_run, read again: it may have gone since
            user = None if zenoh_config is None else zconfig.load_user_config(zenoh_config)
        except zconfig.ConfigError as exc:
            raise RunActionError(str(exc)) from None
        if started.netns is not None:
            return await self._command_from_netns(started, name, dict(args), lead_steps, user)
        try:
            return await send_command(started.run_id, started.connect, name, dict(args),
                                      lead_steps=lead_steps, wait_s=wait_s, key=started.key,
                                      user=user)
        except CommandError as exc:
            raise RunActionError(str(exc)) from None
        except ValueError as exc:  # the command's own validation
            raise RunActionError(f"command {name}: {exc}") from None

    @staticmethod
    async def _command_from_netns(started: _Processes, name: str,
                                  args: dict[str, float | int | str | list[float]],
                                  lead_steps: int, user: zconfig.JsonDict | None) -> Command:
        """A ``--hosts`` run's router is reachable from its namespaces only: ``send_command``
        in a child process in the coordinator's, as ``safeform cmd`` sends it (the key from
        ``$SAFEFORM_KEY``)."""
        import json

        from coordinator.run.command import send_from_netns

        assert started.netns is not None
        done = await asyncio.to_thread(send_from_netns, started.netns, started.run_id,
                                       started.connect, name, args, lead_steps=lead_steps,
                                       user=user)
        if done.returncode != 0:
            raise RunActionError(done.stderr.strip().removeprefix("error: ")
                                 or f"could not reach run {started.run_id!r} in "
                                 f"{started.netns}")
        sent = json.loads(done.stdout.strip().splitlines()[-1])
        return Command.model_validate(sent)

    async def formation(self, shape: str, *, over_s: float = 5.0,
                        lead_steps: int = COMMAND_LEAD_STEPS) -> Command:
        """``safeform cmd formation SHAPE --over OVER_S``."""
        return await self.command("formation", shape=shape, over_s=over_s,
                                  lead_steps=lead_steps)

    async def goal(self, *goal_m: float, lead_steps: int = COMMAND_LEAD_STEPS) -> Command:
        """``safeform cmd goal X Y [Z]``."""
        return await self.command("goal", goal_m=list(goal_m), lead_steps=lead_steps)

    async def stop(self) -> Command:
        """``safeform cmd stop``: every process exits; the run ends early."""
        return await self.command("stop")

    def _robot_name(self, robot: int) -> str:
        if not 0 <= robot < self.scenario.n_robots:
            raise RunActionError(f"no robot {robot}: the run has robots 0.."
                                 f"{self.scenario.n_robots - 1}")
        return f"robot-{robot}"

    def _signal(self, robot: int, sig: signal.Signals) -> str:
        started = self._require_going()
        name = self._robot_name(robot)
        if not started.send(name, sig):
            raise RunActionError(f"{name} is not running")
        return name

    async def kill_robot(self, robot: int) -> None:
        """SIGKILL robot ``robot``'s process (a crash): the others take its rows whole, the
        sim brakes it, and with ``restart_crashed`` the coordinator starts it again."""
        self._signal(robot, signal.SIGKILL)

    async def hang_robot(self, robot: int) -> None:
        """SIGSTOP robot ``robot``'s process (a hang): its lease lapses and it is lost; with
        ``restart_crashed`` the coordinator kills and restarts it."""
        self._signal(robot, signal.SIGSTOP)

    async def resume_robot(self, robot: int) -> None:
        """SIGCONT a robot stopped by ``hang_robot``."""
        self._signal(robot, signal.SIGCONT)

    async def restart_robot(self, robot: int, *,
                            timeout_s: float = RESTART_TIMEOUT_S) -> RunEvent:
        """Kill robot ``robot`` and wait until the coordinator has started it again (needs
        ``restart_crashed``); returns the restart's event."""
        if not self.prepared.request.restart_crashed:
            raise RunActionError("restarting a robot needs restart_crashed=True (the "
                                 "coordinator restarts what crashed)")
        name = self._robot_name(robot)
        before = self._count_events("restart", name)
        self._signal(robot, signal.SIGKILL)
        return await self._nth_event("restart", name, before, timeout_s, f"restart of {name}")

    async def partition(self, robot: int, duration_s: float, *,
                        timeout_s: float = 30.0) -> RunEvent:
        """Take robot ``robot``'s link down now, for ``duration_s`` wall-clock seconds: a
        ``--hosts`` run's only, whose links are real. Its coordinator plays it as it plays
        a planned partition (``partition=["ROBOT@T:DURATION"]``): the robot's session is
        lost when its lease runs out, the hang watch leaves it alone, its session comes
        back when the link does, and the summary's ``faults.partitions`` lists it
        (``planned`` false). Returns the partition's event (its text names the step the
        link went down at). RunActionError for any other run, a robot the run does not
        have, a duration that is not a positive number of seconds, or a link already down."""
        what = f"partition of robot {robot}"
        if self.in_memory or not self.prepared.request.hosts:
            this = "is in memory" if self.in_memory else \
                "has its processes on this machine's loopback"
            raise RunActionError(f"{what}: only a --hosts run (hosts=True) has links to cut; "
                                 f"this run {this}")
        name = self._robot_name(robot)
        if not (math.isfinite(duration_s) and duration_s > 0.0):
            raise RunActionError(f"{what}: the duration must be a positive number of "
                                 f"seconds, not {duration_s!r}")
        started = self._require_going()
        assert started.link is not None
        before = self._count_events("partition", name)
        reply = await started.link.request("partition", {"robot": robot,
                                                          "duration_s": float(duration_s)},
                                           timeout_s=timeout_s, run_id=self.run_id)
        return await self._nth_event("partition", name, before, timeout_s,
                                     f"partition event of {name} (down at step "
                                     f"{reply.get('step')})")

    def _count_events(self, kind: EventKind, process: str) -> int:
        feed = self._feed
        return 0 if feed is None else sum(
            1 for i in feed.items if isinstance(i, RunEvent) and i.kind == kind
            and i.process == process)

    async def _nth_event(self, kind: EventKind, process: str, before: int, timeout_s: float,
                         what: str) -> RunEvent:
        """The first event of ``kind`` about ``process`` after the ``before`` there were."""
        count = 0

        def next_one(item: Step | RunEvent) -> bool:
            nonlocal count
            if isinstance(item, RunEvent) and item.kind == kind and item.process == process:
                count += 1
                return count > before
            return False

        found = await self._first(what, next_one, timeout_s)
        assert isinstance(found, RunEvent)
        return found


# --------------------------------------------------------------------------- entry points

_FIELDS = frozenset(f.name for f in dataclasses.fields(RunRequest))


def start_run(scenario: Path | str | Scenario | None = None, *,
              startup_timeout_s: float = STARTUP_TIMEOUT_S, **options: Any) -> SafeformRun:
    """A run of ``scenario`` (a TOML file, a shipped name or a model; default: the default
    scenario) with ``options`` as ``safeform run`` takes them (``RunRequest``'s fields:
    ``out``, ``seed``, ``mode``, ``drop``, ``latency_ms``, ``in_memory``, ``key_file``,
    ``restart_crashed``, ...); use it as ``async with start_run(...) as run``.
    RunRequestError, before anything starts, for what ``safeform run`` would refuse."""
    unknown = sorted(set(options) - _FIELDS - {"scenario"})
    if unknown:
        raise RunRequestError(f"no such option: {', '.join(unknown)} (options: "
                              f"{', '.join(sorted(_FIELDS - {'scenario'}))})")
    if scenario is not None:
        options["scenario"] = scenario
    for name in ("out", "key_file", "zenoh_config"):
        if isinstance(options.get(name), str):
            options[name] = Path(options[name])
    for name in ("partition", "router_restart"):
        if name in options:
            options[name] = tuple(options[name])
    return SafeformRun(prepare_run(RunRequest(**options)), startup_timeout_s=startup_timeout_s)


def load(scenario: Path | str) -> Scenario:
    """A scenario file or a shipped scenario's name, loaded and validated (RunRequestError
    with the command line's line)."""
    try:
        return load_scenario(find_scenario(scenario))
    except ValueError as exc:  # ScenarioError is one
        raise RunRequestError(str(exc)) from None


def shortened(scenario: Path | str | Scenario, duration_s: float) -> Scenario:
    """``scenario`` cut (or stretched) to ``duration_s`` of sim time, every other field as it
    is: a short run of a long scenario, for a test."""
    model = scenario if isinstance(scenario, Scenario) else load(scenario)
    try:
        return revised(model, duration_s=duration_s)
    except ValueError as exc:
        raise RunRequestError(str(exc)) from None
