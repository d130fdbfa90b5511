"""Start and supervise one distributed run: the Zenoh router, the sim and N agents.

The coordinator opens an embedded Zenoh session in router mode on ``tcp/127.0.0.1:<free
port>`` (or connects as a client to ``--router``), subscribes to ticks, controls, telemetry
and commands, and with ``record_admm`` to the ADMM traffic (feeding the ``RunRecorder``,
through bounded queues drained in batches: ``Intake``) and to liveliness, and only then
starts the sim and
one ``python -m agent`` per robot as subprocesses (never a fork after ``zenoh.open``; one per
``robots_per_process`` robots with that option, named ``robots-<a>-<b>``). Each
child's output goes to ``<out>/logs/<name>.log``; the sim writes its counters to
``<out>/logs/sim-stats.json``.

With ``launch=False`` (``safeform run --no-launch``, e.g. under docker compose) it records and
monitors a run whose processes are started elsewhere; without ``--router`` it then embeds its
router at the default address ``tcp/127.0.0.1:7447``.

The run ends when the sim's final tick arrives (completed), on an interrupt, at the timeout,
or when the sim exits before the final tick (failed). Shutdown is always complete: a
``cmd/stop`` command, time to exit on their own, SIGTERM, SIGKILL, and every child reaped;
then the session is closed and the record written. On an interrupt (Ctrl-C, SIGTERM) the
user wants the prompt back, so it is quick: the stop command and SIGTERM go out together
(every child handles SIGTERM as a stop), SIGKILL follows as soon as a child's liveliness
token is gone (it is closing its session, all it had to write is written) or after
``INTERRUPT_TERM_GRACE_S``,
what is still queued is read for at most ``INTERRUPT_FLUSH_S``, and the summary skips the
central comparison (``safeform report`` computes it later from the record).

Faults. A robot that crashes (exits with an error or a signal before the final tick) does not
end the run: its liveliness token goes with it, the others take its rows whole and the sim
brakes it. The loss is reported at once, an event on the record and a console line, dated
when the coordinator's Zenoh thread saw the token go (for a killed process: the router sees
its connection close, a few ms). With ``restart_crashed`` the coordinator starts it again
(same arguments, the log appended); the new process rejoins from the sim's next tick. A
process whose token went away while it still runs is hung (its keep-alives stopped: the 1 s
lease of ``protocol.zconfig``); with ``restart_crashed`` it is killed after ``HUNG_GRACE_S``
and restarted like a crashed one (the grace, on top of the lease, keeps an overloaded but
healthy process whose lease lapsed from being killed the moment it is back). The sim writes
``<out>/checkpoint.json`` at every tick; a crashed sim is restarted with ``--resume`` on it,
without ``restart_crashed`` it ends the run.
Each process is restarted at most ``MAX_RESTARTS`` times. The summary's ``faults`` lists what
crashed and what was restarted; a run with a process that crashed and stayed down exits 1.
A run whose processes were started elsewhere (``launch=False``) has no exits to see: its
``faults`` are read off liveliness and controls instead (``unlaunched_faults``), with the same
exit status.

Across network namespaces (``hosts``, ``safeform run --hosts``: ``coordinator.run.hosts`` made
them and started this process in the coordinator's): the router is a child of its own in its
namespace, started first and stopped last (``coordinator.run.netfaults``), the coordinator is
its client, every other child starts in its own namespace and connects to the router's
address, and the partitions and router restarts play on the run's clock; the summary's
``faults`` adds what each did.

Keys and settings. The run key (``--key-file`` or ``$SAFEFORM_KEY``) reaches the children in
their environment only; ``--zenoh-config`` is passed on to every child and applied to the
coordinator's own session too (an embedded router listens where the file says, if it says).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import os
import signal
import time
from collections.abc import Awaitable, Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import zenoh

from coordinator.analysis.recorded import summarize_and_close
from coordinator.analysis.sampling import DEFAULT_CENTRAL_STEPS, CentralSteps
from coordinator.run.monitor import ProgressView, Recorder, RunMonitor
from coordinator.run.netfaults import NetworkControl
from coordinator.run.netplan import HostsPlan, Partition
from coordinator.run.registry import advertise_run, withdraw_run
from coordinator.run.supervisor import Child, Supervisor, cancel_tasks, live_supervisors
from protocol import keys, zconfig
from protocol.codec import Rejection, RejectReason
from protocol.messages import Command
from protocol.run_options import (
    Mode,
    RunArgs,
    effective_scenario,
    format_robot_ids,
    robot_groups,
    robot_process_name,
    robot_process_spec,
)
from protocol.scenario import Scenario
from protocol.transport import (
    DEFAULT_CONNECT,
    Inbound,
    Outbound,
    SampleQueue,
    ZenohEndpoint,
    child_environment,
    client_config,
    free_tcp_port,
    resolve_run_key,
    router_config,
)
from sim.node import EXIT_STOPPED as SIM_EXIT_STOPPED

logger = logging.getLogger("safeform.launcher")
_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_INTERRUPTED = 130
SETTLE_S = 2.0  # after a child exits, time for the final tick to land
COMPLETED_GRACE_S = 5.0  # after the final tick, time for the children to leave on their own
STOPPED_GRACE_S = 1.0  # after a stop command
# On an interrupt: SIGTERM at once, SIGKILL once a child's token is gone or after this.
# A child stops on SIGTERM within milliseconds; what takes time is closing its Zenoh
# session, more than 2 s with 20 robots on 2 busy cores, and a process killed there loses
# nothing the record needs (end_children_on_interrupt).
INTERRUPT_TERM_GRACE_S = 2.0
HUNG_GRACE_S = 1.0  # token gone, process still running: hung (a crash exits within ms)
INTAKE_FLUSH_S = 10.0  # at the end, time to read what is still queued before counting it
INTERRUPT_FLUSH_S = 0.5  # the same after an interrupt: the rest is counted as overflow
MAX_RESTARTS = 3  # per process: a robot that crashes on start-up must not loop forever
CHECKPOINT_NAME = "checkpoint.json"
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
    restart_crashed: bool = False
    key_file: Path | None = None  # None: $SAFEFORM_KEY, or unsigned
    zenoh_config: Path | None = None
    # What the start-state check found and the user let through (--allow-unsafe-start); the
    # summary records it, so an unsafe start is never mistaken for a failure of the filter.
    unsafe_start: tuple[str, ...] = ()
    # False: the summary skips its per-step QP re-solves (the bench times its own).
    summary_gaps: bool = True
    # The steps whose central QP and half split the summary re-solves: at most this many,
    # evenly spaced, or "all" (coordinator.analysis.sampling).
    central_steps: CentralSteps = DEFAULT_CENTRAL_STEPS
    # Debugging: also subscribe to the robots' ADMM messages and record them (the recorder's
    # record_admm); off, the coordinator never decodes them.
    record_admm: bool = False
    scene_hz: float | None = None  # the recorder's scene and metrics rate; None: its default
    # A run across network namespaces (``safeform run --hosts``, coordinator.run.hosts): where
    # each process lives. The launcher then starts the router in its namespace, connects to
    # it as a client, starts every process in its own, and plays the network faults.
    hosts: HostsPlan | None = None
    partitions: tuple[Partition, ...] = ()
    router_restarts: tuple[float, ...] = ()  # run times (s) of planned router restarts
    # Robots each robot process hosts (``protocol.run_options.robot_groups``, the process named
    # by ``robot_process_name``): 1, one process per robot, is the default.
    robots_per_process: int = 1


@dataclass(frozen=True, slots=True)
class RunOutcome:
    exit_reason: str
    completed: bool
    interrupted: bool
    summary: dict[str, object]
    out_dir: Path
    wall_time_s: float
    pids: dict[str, int] = field(default_factory=dict)
    down: tuple[str, ...] = ()  # processes that crashed and were not restarted

    @property
    def contacts(self) -> int:
        """Steps with a robot in contact with an obstacle (0 without obstacles)."""
        value = self.summary.get("obstacle_contacts", 0)
        return value if isinstance(value, int) else 0

    @property
    def exit_code(self) -> int:
        """0 only for a completed run with no collision, no obstacle contact and no process
        left down."""
        if self.interrupted:
            return EXIT_INTERRUPTED
        if self.completed and self.summary.get("collisions") == 0 and self.contacts == 0 \
                and not self.down:
            return EXIT_OK
        return EXIT_FAILED


@dataclass(frozen=True, slots=True)
class StartedRun:
    """A run whose processes are up, for a caller that acts on it while it goes
    (``coordinator.api``, ``coordinator.run.apilink``): where its processes connect, its run
    key, its children (``pids`` is updated when one is restarted) and, across namespaces,
    its network (``partition_now``)."""

    run_id: str
    connect: str
    key: bytes | None
    supervisor: Supervisor
    pids: dict[str, int]
    network: NetworkControl | None = None


def default_timeout_s(scenario: Scenario) -> float:
    """A bound no healthy run reaches: every step at the sim's lock-step deadline."""
    return 60.0 + scenario.steps * (2.0 * scenario.admm.step_deadline_s + scenario.dt_s)



# --------------------------------------------------------------------------- the run


def open_coordinator_session(router: str | None, loop: asyncio.AbstractEventLoop, *,
                             listen: str | None = None,
                             user: zconfig.JsonDict | None = None
                             ) -> tuple[ZenohEndpoint, str]:
    """A client of ``router``, else an embedded router listening on ``listen`` (default: the
    endpoints the ``user`` settings name, else a free loopback port); and the endpoint the
    run's processes connect to."""
    if router is not None:
        return ZenohEndpoint.open(client_config(router, user), loop), router
    named = zconfig.user_listen_endpoints(user)
    if listen is None and named:
        return ZenohEndpoint.open(router_config([], user), loop), named[0]
    if listen is not None:
        return ZenohEndpoint.open(router_config(listen, user), loop), listen
    last: zenoh.ZError | None = None
    for _ in range(_ROUTER_ATTEMPTS):  # the free port may be taken before zenoh binds it
        endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        try:
            return ZenohEndpoint.open(router_config(endpoint, user), loop), endpoint
        except zenoh.ZError as err:
            last = err
    assert last is not None
    raise last


class Intake:
    """The coordinator's subscriptions: the run's ticks in one bounded queue, everything
    else it records (controls, telemetry, commands; ADMM messages only with ``record_admm``)
    in another, each drained by its own task. Robot states are not subscribed: the record
    does not hold them (the sim's ticks are the truth)."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self.ticks = SampleQueue(loop)
        self.traffic = SampleQueue(loop)
        self._tasks: list[asyncio.Task[None]] = []
        self._handler: Callable[[str, bytes, int], None] | None = None

    @staticmethod
    def subscriptions_of(run: str, *, record_admm: bool = False
                         ) -> tuple[tuple[str, list[str]], ...]:
        """The key expressions the coordinator reads: ticks, and the rest. The ADMM keys only
        with ``record_admm``: they carry most of a run's messages, and decoding them was most
        of the coordinator's work per step."""
        admm = [keys.all_robots(run, "admm")] if record_admm else []
        return (("ticks", [keys.sim_tick(run)]),
                ("traffic", [keys.all_robots(run, "control"), keys.all_robots(run, "telemetry"),
                             *admm, keys.all_commands(run)]))

    def subscriptions(self, run: str, *, record_admm: bool = False
                      ) -> list[tuple[SampleQueue, list[str]]]:
        queues = {"ticks": self.ticks, "traffic": self.traffic}
        return [(queues[name], exprs)
                for name, exprs in self.subscriptions_of(run, record_admm=record_admm)]

    def start(self, handler: Callable[[str, bytes, int], None]) -> None:
        self._handler = handler
        self._tasks = [asyncio.create_task(q.drain(handler), name=f"intake-{name}")
                       for name, q in (("ticks", self.ticks), ("traffic", self.traffic))]

    async def pause(self) -> None:
        """Stop the drain tasks; samples keep queueing (up to the queues' bound, the rest is
        counted as overflow) and ``stop`` reads them. On an interrupt the backlog of a busy
        run (every loop iteration handing a batch per queue to the recorder) would otherwise
        slow every step of the shutdown to one batch's time."""
        await cancel_tasks(self._tasks)
        self._tasks = []

    async def stop(self, monitor: RunMonitor, *, budget_s: float = INTAKE_FLUSH_S) -> None:
        """Once the session is closed (nothing more arrives): stop the drain tasks, read
        what is still queued for at most ``budget_s`` (it arrived during the run), and count
        the rest, and whatever never fit, as ``overflow``."""
        await self.pause()
        deadline = time.monotonic() + budget_s
        for queue in (self.ticks, self.traffic):
            while self._handler is not None and len(queue) and time.monotonic() < deadline:
                for key, payload, t_ns in queue.take(256):
                    self._handler(key, payload, t_ns)
                await asyncio.sleep(0)
            queue.close()
            monitor.inbound.rejections.add(
                Rejection(RejectReason.overflow, "the coordinator could not keep up"),
                queue.overflow)


async def _pause_on(interrupt: asyncio.Event, intake: Intake) -> None:
    await interrupt.wait()
    await intake.pause()


async def _wait_any(events: list[asyncio.Event], timeout_s: float | None) -> None:
    waits = [asyncio.create_task(e.wait()) for e in events]
    try:
        await asyncio.wait(waits, timeout=timeout_s, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for w in waits:
            w.cancel()


@dataclass
class Faults:
    """What went wrong with the run's processes, for the summary."""

    crashed: list[dict[str, object]] = field(default_factory=list)
    restarted: list[str] = field(default_factory=list)
    hung: list[str] = field(default_factory=list)
    down: set[str] = field(default_factory=set)
    restarts: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict[str, object]:
        return {"crashed": self.crashed, "restarted": self.restarted, "hung": self.hung,
                "down": sorted(self.down)}


def control_silence_steps(dt_s: float) -> int:
    """Steps without a control after which a robot of a run not launched here counts as lost:
    one Zenoh lease (a process silent that long on its connection would have lost its
    token), at least 2 steps (a robot need not answer the final tick)."""
    return max(2, math.ceil(zconfig.LEASE_MS / 1000.0 / dt_s))


def unlaunched_faults(monitor: RunMonitor, n_robots: int, silence_steps: int) -> Faults:
    """The ``faults`` of a run whose processes were started elsewhere (``--no-launch``), read
    off the monitor as a launched run reads its children's exits.

    Every loss of a process's liveliness token before the final tick was read is a crash
    (``code`` None: the exit code is not ours to see), except a robot's last one when it
    answered to the end (its controls reach the last ``silence_steps`` steps): that robot left
    when the final tick reached it, before the coordinator read that tick; likewise the sim's
    last one in a completed run. A token that came back is a restart (compose's restart
    policy, or a reconnect). Down at the end: a process that never joined, a robot whose
    controls stopped ``silence_steps`` or more before the last tick (its token gone or not:
    a live process that stopped answering is as lost), and the sim gone before the end."""
    faults = Faults()
    end = monitor.last_step
    completed = monitor.final_step is not None
    for who in [("sim", "0"), *(("robot", str(i)) for i in range(n_robots))]:
        name = _process_name(*who)
        losses = monitor.loss_steps.get(who, [])
        gone = who in monitor.lost_at_ns
        if who[0] == "robot":
            answered = end >= 0 and monitor.last_control_step.get(int(who[1]), -1) >= \
                end - silence_steps
            lost = not answered if end >= 0 else gone
            departed = gone and answered
        else:
            departed, lost = gone and completed, gone and not completed
        if who not in monitor.joined_at_ns:
            lost = True
        crashes = losses[:-1] if departed else losses
        faults.crashed += [{"process": name, "code": None, "step": step} for step in crashes]
        faults.restarted += [name] * (len(losses) - (1 if gone else 0))
        if lost:
            faults.down.add(name)
    return faults


def _describe_down(name: str, monitor: RunMonitor) -> str:
    who = ("sim", "0") if name == "sim" else ("robot", name.removeprefix("robot-"))
    if who not in monitor.joined_at_ns:
        return f"{name} is down at the end: it never joined"
    token = (f"its token went at step {monitor.loss_steps[who][-1]} and did not come back"
             if who in monitor.lost_at_ns else "its token stayed")
    if who[0] == "sim":
        return f"{name} is down at the end: {token}"
    last = monitor.last_control_step.get(int(who[1]), -1)
    return (f"{name} is down at the end: {token}; its controls stopped "
            + ("before the first step" if last < 0 else f"after step {last}"))


def _exit_text(code: int) -> str:
    if code < 0:
        with contextlib.suppress(ValueError):
            return f"killed by {signal.Signals(-code).name}"
    return f"exit code {code}"


def _process_name(role: str, ident: str) -> str:
    return "sim" if role == "sim" else f"{role}-{ident}"


Restarter = Callable[[str], Awaitable[int]]


async def _supervise(monitor: RunMonitor, supervisor: Supervisor, interrupt: asyncio.Event,
                     timeout_s: float, *, restart: Restarter | None = None,
                     faults: Faults | None = None, network: NetworkControl | None = None
                     ) -> str:
    """Until the final tick, an interrupt, the timeout or a fatal exit (also of the router,
    across namespaces); handles crashed and hung processes on the way (see the module
    docstring). ``restart``: start a process again by name and return its pid (None: no
    restarts). ``network``: a process cut off by a network fault is not hung."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    faults = faults if faults is not None else Faults()
    killing: set[str] = set()  # hung processes killed, their exit not handled yet
    while True:
        if monitor.final.is_set():
            return "completed"
        if interrupt.is_set():
            return "interrupted"
        if network is not None and network.failed is not None:
            return network.failed
        for name, code in supervisor.new_exits():
            if code == 0 or (name == "sim" and code == SIM_EXIT_STOPPED):
                # Children leave when they see the final tick, which the coordinator may not
                # have handled yet: give it a moment.
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(monitor.final.wait(), SETTLE_S)
                if monitor.final.is_set():
                    return "completed"
                if name == "sim":
                    return f"{name} exited with code {code} before the end"
                faults.down.add(name)
                monitor.event(f"{name} left the run early ({_exit_text(code)}); the run goes "
                              "on without it", "warning")
                continue
            step = max(monitor.last_step, 0)
            faults.crashed.append({"process": name, "code": code, "step": step})
            count = faults.restarts.get(name, 0)
            if restart is not None and count < MAX_RESTARTS:
                faults.restarts[name] = count + 1
                monitor.event(f"{name} crashed ({_exit_text(code)}) at step {step}; "
                              "restarting it", "error")
                pid = await restart(name)
                killing.discard(name)
                faults.restarted.append(name)
                faults.down.discard(name)
                monitor.event(f"restarted {name} (pid {pid})")
            elif name == "sim":
                monitor.event(f"sim crashed ({_exit_text(code)}) at step {step}", "error")
                return f"sim crashed ({_exit_text(code)}) before the end"
            else:
                faults.down.add(name)
                monitor.event(f"{name} crashed ({_exit_text(code)}) at step {step}; the run "
                              "goes on without it (its rows are taken whole, the sim brakes "
                              "it)", "error")
        next_check: float | None = None
        if restart is not None:
            now_ns = time.time_ns()
            running = {c.name: c.started_ns for c in supervisor.running()}
            for (role, ident), lost_ns in list(monitor.lost_at_ns.items()):
                name = _process_name(role, ident)
                # Only a token this very process declared (it joined after it was spawned): a
                # restarted one has no token yet while it starts up, and the loss of its
                # predecessor may be reported just after the restart.
                joined_ns = monitor.joined_at_ns.get((role, ident))
                if name not in running or name in killing or joined_ns is None \
                        or joined_ns < running[name]:
                    continue
                if network is not None and network.excused(name, now_ns):
                    # Cut off by the network: look again once the fault's grace is over.
                    next_check = min(next_check or HUNG_GRACE_S, HUNG_GRACE_S)
                    continue
                left_s = HUNG_GRACE_S - (now_ns - lost_ns) / 1e9
                if left_s <= 0.0:
                    faults.hung.append(name)
                    killing.add(name)
                    monitor.event(f"{name} is hung (token gone, process running): killing it "
                                  "to restart it", "error")
                    supervisor.kill(name)
                else:
                    next_check = left_s if next_check is None else min(next_check, left_s)
        remaining = deadline - loop.time()
        if remaining <= 0.0:
            return "timeout"
        supervisor.changed.clear()
        monitor.liveliness_changed.clear()
        wait_s = remaining if next_check is None else min(remaining, next_check)
        await _wait_any([monitor.final, interrupt, supervisor.changed,
                         monitor.liveliness_changed,
                         *([network.failure] if network is not None else [])], wait_s)


class Liveliness(Protocol):
    """What ``end_children_on_interrupt`` reads of the run's liveliness (``RunMonitor``)."""

    lost_at_ns: dict[tuple[str, str], int]
    liveliness_changed: asyncio.Event


async def end_children_on_interrupt(supervisor: Supervisor, monitor: Liveliness, *,
                                    grace_s: float = INTERRUPT_TERM_GRACE_S) -> None:
    """SIGTERM every child at once, SIGKILL each as soon as its liveliness token is gone
    (or after ``grace_s``), and reap them all.

    A child that stops (on SIGTERM as on the stop command) has written what it leaves
    behind (the sim its counters) before it closes its Zenoh session, and closing undeclares
    its token first. The close itself can take seconds with 20 robots on 2 busy cores and
    yields nothing the record needs, so it is cut short there."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + grace_s
    supervisor.terminate()

    def closing(child: Child) -> bool:
        # Only this very process's token: a restarted one's predecessor may have left too.
        return any(_process_name(role, ident) == child.name and lost_ns >= child.started_ns
                   for (role, ident), lost_ns in monitor.lost_at_ns.items())

    try:
        while True:
            running = supervisor.running()
            left_s = deadline - loop.time()
            if not running or left_s <= 0.0 or all(closing(c) for c in running):
                break
            supervisor.changed.clear()
            monitor.liveliness_changed.clear()
            await _wait_any([supervisor.changed, monitor.liveliness_changed], left_s)
        for child in supervisor.running():
            supervisor.kill(child.name)
        await supervisor.wait_all(None)
    finally:
        supervisor.close_logs()


def read_json_object(path: Path) -> dict[str, Any] | None:
    """A JSON object a process left behind (sim stats, a summary); None if the file is
    missing, unreadable, not JSON or not an object."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


@contextlib.contextmanager
def signals_handled(handler: Callable[[str], None]) -> Iterator[None]:
    """While inside, SIGINT and SIGTERM call ``handler(signal name)`` on the running loop
    instead of killing the process (a run then stops cleanly and keeps its record), and
    first, in the signal handler itself, send SIGTERM to every child of every live
    ``Supervisor`` (``forward_stop``).

    Why not ``loop.add_signal_handler``: its callback waits for the loop, and a coordinator
    that cannot keep up with a 20-robot run on 2 busy cores (a backlog handed to the recorder
    a batch per iteration) took 30 s to get there, while the robots it should have stopped
    went on taking the CPU it needed. A Python signal handler runs in the main thread at the
    next bytecode, whatever the loop is doing; it only sends signals and schedules
    ``handler`` (``call_soon_threadsafe`` also wakes a loop that is idle)."""
    loop = asyncio.get_running_loop()

    def on_signal(signum: int, _frame: object) -> None:
        for supervisor in live_supervisors():
            supervisor.forward_stop()
        with contextlib.suppress(RuntimeError):  # the loop closed meanwhile: nothing to tell
            loop.call_soon_threadsafe(handler, signal.Signals(signum).name)

    previous = {sig: signal.signal(sig, on_signal) for sig in _STOP_SIGNALS}
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


async def launch_run(options: LaunchOptions, scenario: Scenario, progress: ProgressView, *,
                     recorder_factory: Callable[..., Recorder],
                     interrupt: asyncio.Event,
                     on_started: Callable[[StartedRun], None] | None = None) -> RunOutcome:
    """Run ``scenario`` (as loaded from ``options.scenario_path``, CLI overrides not yet
    applied) end to end; setting ``interrupt`` stops it. ``recorder_factory`` is called like
    ``RunRecorder(out_dir, scenario, scenario_path=, run_id=, mode=, seed=, record_admm=)``
    (and ``scene_hz=`` when the options set it) with the effective scenario.

    ``on_started`` is called once every process is started (or, with ``launch=False``,
    once the coordinator listens).

    The record is summarised and closed (``summary.json`` written) whatever happens, also
    when this raises.
    """
    loop = asyncio.get_running_loop()
    wall0 = time.perf_counter()
    run = keys.check_run_id(options.run_id)
    eff = effective_scenario(scenario, seed=options.seed, mode=options.mode, drop=options.drop,
                             latency_ms=options.latency_ms)
    key = resolve_run_key(options.key_file)
    user = None if options.zenoh_config is None else zconfig.load_user_config(
        options.zenoh_config)
    child_env = child_environment(os.environ, key)
    out_dir = options.out_dir
    log_dir = out_dir / "logs"
    stats_path = log_dir / "sim-stats.json"
    scenario_path = options.scenario_path.resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    stats_path.unlink(missing_ok=True)  # never read an earlier run's counters
    zenoh_config = None if options.zenoh_config is None else options.zenoh_config.resolve()
    network: NetworkControl | None = None
    pids: dict[str, int] = {}
    if options.hosts is not None:
        # Across namespaces the router is a process of its own, in its own namespace, and
        # the coordinator one of its clients, as on several machines.
        network = NetworkControl(options.hosts, log_dir, env=child_env,
                                 zenoh_config=zenoh_config,
                                 restart_crashed=options.restart_crashed)
        pids["router"] = await network.start_router()
        try:
            endpoint, connect = open_coordinator_session(options.hosts.router_endpoint, loop,
                                                         user=user)
        except BaseException:
            await network.stop_router()
            raise
    else:
        # Processes started by hand find an embedded router at the default address.
        endpoint, connect = open_coordinator_session(
            options.router, loop, listen=None if options.launch else DEFAULT_CONNECT,
            user=user)
    try:
        scene = {} if options.scene_hz is None else {"scene_hz": options.scene_hz}
        recorder = recorder_factory(out_dir, eff, scenario_path=str(scenario_path), run_id=run,
                                    mode=eff.mode, seed=eff.seed,
                                    record_admm=options.record_admm, **scene)
    except BaseException:
        endpoint.close()
        if network is not None:
            await network.stop_router()
        raise
    senders = ["sim", *keys.COMMAND_SENDERS, *(f"robot/{i}" for i in range(eff.n_robots))]
    monitor = RunMonitor(eff.n_robots, eff.steps, recorder, progress,
                         inbound=Inbound("coordinator", key=key, senders=senders), run=run)
    supervisor = Supervisor(log_dir)
    intake = Intake(loop)
    faults = Faults()
    checkpoint_path = out_dir / CHECKPOINT_NAME
    checkpoint_path.unlink(missing_ok=True)  # never resume from an earlier run's state
    exit_reason = "failed to start"
    stop_pub: zenoh.Publisher | None = None
    pauser: asyncio.Task[None] | None = None
    try:
        try:
            # What the coordinator records is subscribed before any process exists. Samples
            # go through bounded queues drained in batches (``SampleQueue``): a flood on the
            # run's keys costs bounded work per loop iteration, and ticks have their own
            # queue, so the final tick is seen and the run ends whatever else arrives.
            for queue, key_exprs in intake.subscriptions(run, record_admm=options.record_admm):
                for key_expr in key_exprs:
                    endpoint.subscribe_queued(key_expr, queue)
            intake.start(monitor.on_sample)
            # On an interrupt the loop must turn fast (see Intake.pause): stop the drain as
            # soon as the loop sees it, before the supervision loop gets there.
            pauser = asyncio.create_task(_pause_on(interrupt, intake), name="intake-pauser")
            replaced = advertise_run(run, connect, out_dir, netns=None if options.hosts is None
                                     else options.hosts.host("coordinator").netns)
            if replaced is not None:
                monitor.event(f"another live run has the id {run!r} (pid {replaced['pid']}, "
                              f"{replaced.get('out_dir')}): `safeform cmd --run {run}` reaches "
                              f"this run from now on", "warning")
            endpoint.watch_liveliness_timed(keys.all_alive(run), monitor.on_liveliness)
            stop_pub = endpoint.publisher(keys.command(run, "stop"))
            endpoint.declare_token(keys.alive(run, "coordinator", 0))
            progress.start(eff.steps, f"{eff.name} ({eff.mode}, seed {eff.seed})")
            child_args = RunArgs(scenario_path=scenario_path, run=run, connect=connect,
                                 seed=options.seed, mode=options.mode, drop=options.drop,
                                 latency_ms=options.latency_ms,
                                 zenoh_config=zenoh_config).to_argv()
            hosts = options.hosts

            def prefix_of(name: str) -> list[str]:
                return [] if hosts is None else hosts.exec_prefix(name)

            def argv_of(name: str) -> list[str]:
                if name == "sim":
                    argv = ["-m", "sim", *child_args, "--stats", str(stats_path),
                            "--checkpoint", str(checkpoint_path)]
                    if checkpoint_path.exists():  # a restart: go on from the last tick
                        argv += ["--resume", str(checkpoint_path)]
                    return argv
                return ["-m", "agent", "--id", robot_process_spec(name), *child_args]

            async def restart(name: str) -> int:
                pids[name] = await supervisor.spawn(name, argv_of(name), env=child_env,
                                                    prefix=prefix_of(name))
                return pids[name]

            if options.launch:
                groups = robot_groups(eff.n_robots, options.robots_per_process)
                for name in ["sim", *(robot_process_name(format_robot_ids(ids))
                                      for ids in groups)]:
                    await restart(name)
                where = "" if hosts is None else \
                    f" (each in its own network namespace, {hosts.router.netns} the router's)"
                monitor.event("started " + ", ".join(f"{n} (pid {p})" for n, p in pids.items())
                              + f"; router {connect}{where}")
            else:
                monitor.event(f"recording run {run!r} on {connect}; waiting for the sim and "
                              f"{eff.n_robots} robots (not launching them)")
            if network is not None:  # before on_started: a caller may add a partition
                network.start_schedule(monitor, eff.dt_s, options.partitions,
                                       options.router_restarts)
            if on_started is not None:
                on_started(StartedRun(run_id=run, connect=connect, key=key,
                                      supervisor=supervisor, pids=pids, network=network))
            timeout_s = options.timeout_s or default_timeout_s(eff)
            exit_reason = await _supervise(
                monitor, supervisor, interrupt, timeout_s, faults=faults, network=network,
                restart=restart if options.launch and options.restart_crashed else None)
            if not options.launch:
                faults = unlaunched_faults(monitor, eff.n_robots,
                                           control_silence_steps(eff.dt_s))
                for name in sorted(faults.down):
                    monitor.event(_describe_down(name, monitor), "error")
        finally:
            try:
                completed = exit_reason == "completed"
                interrupted = exit_reason == "interrupted"
                if interrupted:
                    await intake.pause()  # a responsive loop first: see Intake.pause
                if not completed and stop_pub is not None:
                    with contextlib.suppress(zenoh.ZError):
                        stop_pub.put(Outbound("coordinator", key=key).encode(
                            Command(name="stop")))
                if interrupted:
                    await end_children_on_interrupt(supervisor, monitor)
                else:
                    await supervisor.shutdown(grace_s=COMPLETED_GRACE_S if completed
                                              else STOPPED_GRACE_S)
                exits = supervisor.new_exits()
                if interrupted:
                    # Killed while closing their sessions, on purpose: one line, not one each.
                    killed = [n for n, code in exits if code == -signal.SIGKILL]
                    monitor.event(f"ended {len(exits)} processes" + (
                        f" ({len(killed)} killed while closing their Zenoh session)"
                        if killed else ""))
                for name, code in exits if not interrupted else []:
                    # The sim exits with EXIT_STOPPED when told to stop early: expected.
                    if code != 0 and not (name == "sim" and code == SIM_EXIT_STOPPED):
                        monitor.event(f"{name} exited with code {code}")
            finally:
                if pauser is not None:
                    pauser.cancel()
                withdraw_run(run)
                endpoint.close()  # children are gone (or the router is not ours): close now
                if network is not None:
                    await network.stop_router()  # last: everyone closed through it
                await intake.stop(monitor, budget_s=INTERRUPT_FLUSH_S
                                  if exit_reason == "interrupted" else INTAKE_FLUSH_S)
                progress.stop()
    except BaseException as err:
        exit_reason = f"error: {type(err).__name__}: {err}"
        raise
    finally:
        wall_time_s = time.perf_counter() - wall0
        # The summary re-solves the central QP on a sample of steps: say why there is a pause.
        progress.note(f"{exit_reason}; writing the record and summary to {out_dir}")
        # After Ctrl-C the user wants the prompt back: skip the per-step QP re-solves (the
        # summary says none were compared; `safeform report` can compare them later).
        sim_stats = read_json_object(stats_path)
        summary = summarize_and_close(
            recorder, exit_reason=exit_reason, wall_time_s=wall_time_s,
            messages=monitor.message_totals(sim_stats),
            compute_gaps=options.summary_gaps and exit_reason != "interrupted",
            central_steps=options.central_steps, sim_controls=sim_stats,
            extra={"faults": faults.as_dict() if network is None else
                   {**faults.as_dict(), **network.summary(monitor.presence_log)},
                   "rejections": monitor.rejection_counts(),
                   "signed": key is not None, "unsafe_start": list(options.unsafe_start)})
    return RunOutcome(exit_reason=exit_reason, completed=exit_reason == "completed",
                      interrupted=exit_reason == "interrupted", summary=summary,
                      out_dir=out_dir, wall_time_s=wall_time_s, pids=pids,
                      down=tuple(sorted(faults.down)))
