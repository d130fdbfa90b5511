"""The network of a run across namespaces, from inside it: the Zenoh router process, and the
faults injected on real links (``coordinator.run.netplan``: partitions, router restarts).

``NetworkControl`` starts the router in its namespace before anything else, restarts it when
it crashes (with ``--restart-crashed``; without, a crashed router ends the run: nothing gets
through any more), and plays the fault schedule:

- a partition takes a robot's link down at run time T (the sim's clock, from the ticks the
  coordinator sees) for DURATION wall-clock seconds; one asked for while the run goes
  (``partition_now``: the API's, through ``coordinator.run.apilink``) is the same partition
  played at once. Nothing else is done to the robot: its
  Zenoh session loses the router when the lease runs out (``protocol.zconfig``), its liveliness
  token goes, the others take its rows whole and the sim brakes it; when the link is back its
  session reconnects by itself and it rejoins from the next tick.
- a router restart kills the router (SIGKILL) and starts it again at once on the same
  address; every session reconnects.

While a fault is on, and for ``REJOIN_GRACE_S`` after it ended, the processes it cut off are
*excused*: their tokens are gone because of the network, not because they hang, so the
launcher's hung-process watch leaves them alone. What each fault did (when the link went down
and up, at which steps, whether the robot's session was lost and when it was back) goes to
the summary's ``faults``.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

from coordinator.run.monitor import EventLevel
from coordinator.run.netplan import ROUTER, HostsPlan, Partition, link_command, robot_name
from coordinator.run.supervisor import Child, Supervisor, cancel_tasks

REJOIN_GRACE_S = 10.0  # after a fault: time for the sessions it cut to reconnect
POLL_S = 0.02  # how often the schedule looks at the run's clock
MAX_ROUTER_RESTARTS = 3  # crashes, not the planned restarts


PresenceLog = list[tuple[int, tuple[str, str], bool]]  # (t_ns, (role, ident), alive)


class RunClock(Protocol):
    """What the schedule reads of the run (``RunMonitor``): the newest step seen; and where
    it says what it did."""

    last_step: int

    def event(self, text: str, level: EventLevel = "info", *, t_ns: int | None = None
              ) -> None: ...


@dataclass
class _Window:
    names: frozenset[str]
    start_ns: int
    end_ns: int | None = None  # None: still on


@dataclass
class NetworkReport:
    partitions: list[dict[str, object]] = field(default_factory=list)
    router_restarts: list[dict[str, object]] = field(default_factory=list)
    router_crashes: list[dict[str, object]] = field(default_factory=list)


class NetworkControl:
    def __init__(self, plan: HostsPlan, log_dir: Path, *, env: dict[str, str],
                 zenoh_config: Path | None, restart_crashed: bool) -> None:
        self.plan = plan
        # The router goes last, after everyone closed their session through it.
        self.routers = Supervisor(log_dir, stop_on_signal=False)
        self.env = env
        self.zenoh_config = zenoh_config
        self.restart_crashed = restart_crashed
        self.report = NetworkReport()
        self.failed: str | None = None  # set when the router is down for good
        self.failure = asyncio.Event()
        self._planned: set[int] = set()  # router pids the schedule kills
        self._windows: list[_Window] = []
        self._crashes = 0
        self._tasks: list[asyncio.Task[None]] = []
        self._stopping = False
        # Partitions played, for the summary: (record, process, link down, link up).
        self._pending: list[tuple[dict[str, object], tuple[str, str], int, int]] = []
        self._restarts: list[tuple[dict[str, object], int]] = []  # (record, killed at)
        self._clock: RunClock | None = None  # set by start_schedule
        self._dt_s = 0.0

    # ------------------------------------------------------------------ the router

    async def _spawn_router(self) -> int:
        """Start the router in its namespace (again, on a restart: its log is appended)."""
        argv = ["-m", "coordinator.run.router", "--listen", self.plan.router_endpoint]
        if self.zenoh_config is not None:
            argv += ["--zenoh-config", str(self.zenoh_config)]
        return await self.routers.spawn(ROUTER, argv, env=self.env,
                                        prefix=self.plan.exec_prefix(ROUTER))

    async def start_router(self) -> int:
        pid = await self._spawn_router()
        self._tasks.append(asyncio.create_task(self._watch_router(), name="router-watch"))
        return pid

    def _router(self) -> Child:
        return self.routers.children[ROUTER]

    async def _watch_router(self) -> None:
        """Restart a router that crashed (not one the schedule killed: it starts that one
        again itself)."""
        while not self._stopping:
            child = self._router()
            code = await asyncio.shield(child.waiter)
            if self._stopping:
                return
            if child.process.pid in self._planned:
                while self._router() is child and not self._stopping:
                    await asyncio.sleep(POLL_S)  # until the schedule has started the next
                continue
            self.report.router_crashes.append({"code": code, "t_ns": time.time_ns()})
            if not self.restart_crashed or self._crashes >= MAX_ROUTER_RESTARTS:
                self.failed = f"the router exited (code {code}) before the end"
                self.failure.set()
                return
            self._crashes += 1
            # Every session lost the router, none of them hangs.
            window = _Window(frozenset({ROUTER}), time.time_ns())
            self._windows.append(window)
            await self._spawn_router()
            window.end_ns = time.time_ns()

    async def stop_router(self) -> None:
        """Once every other process is gone: stop the router and reap it."""
        self._stopping = True
        await cancel_tasks(self._tasks)
        self._tasks = []
        self.routers.terminate()
        await self.routers.shutdown(grace_s=2.0)

    # ------------------------------------------------------------------ the schedule

    def excused(self, name: str, now_ns: int | None = None) -> bool:
        """Whether ``name``'s token may be gone because of a fault (on, or just over)."""
        now = time.time_ns() if now_ns is None else now_ns
        grace = int(REJOIN_GRACE_S * 1e9)
        return any((name in w.names or ROUTER in w.names) and now >= w.start_ns
                   and (w.end_ns is None or now <= w.end_ns + grace) for w in self._windows)

    def start_schedule(self, clock: RunClock, dt_s: float, partitions: Sequence[Partition],
                       router_restarts: Sequence[float]) -> None:
        self._clock, self._dt_s = clock, dt_s
        for part in partitions:
            self._tasks.append(asyncio.create_task(
                self._partition(clock, dt_s, part), name=f"partition-{part.spec}"))
        for at_s in router_restarts:
            self._tasks.append(asyncio.create_task(
                self._router_restart(clock, dt_s, at_s), name=f"router-restart-{at_s:g}"))

    @staticmethod
    async def _at(clock: RunClock, dt_s: float, at_s: float) -> int:
        """Wait until the run's clock reaches ``at_s``; returns the step."""
        while clock.last_step * dt_s < at_s - 1e-9:
            await asyncio.sleep(POLL_S)
        return clock.last_step

    async def _ip(self, argv: list[str]) -> None:
        proc = await asyncio.create_subprocess_exec(
            *argv, stdin=asyncio.subprocess.DEVNULL, stdout=asyncio.subprocess.DEVNULL,
            stderr=asyncio.subprocess.PIPE)
        _, err = await proc.communicate()
        if proc.returncode != 0:
            raise RuntimeError(f"{' '.join(argv)}: {err.decode(errors='replace').strip()}")

    def link_down(self, name: str) -> bool:
        """Whether a partition holds ``name``'s link down now."""
        return any(name in w.names and w.end_ns is None for w in self._windows)

    async def partition_now(self, robot: int, duration_s: float) -> int:
        """Robot ``robot``'s link down now, for ``duration_s`` wall-clock seconds: played by
        the task that plays a planned partition (the hang watch excuses the robot, the
        summary lists it, with ``planned`` false). Returns the step at which the link went
        down (the newest the coordinator had seen); ValueError for a robot the run does not
        have, a duration that is not a positive number of seconds, a link already down, or
        a run whose schedule has not started; RuntimeError if ``ip`` failed."""
        if self._clock is None:
            raise ValueError("the run's network schedule has not started")
        name = robot_name(robot)
        try:
            self.plan.host(name)
        except KeyError:
            raise ValueError(f"no robot {robot} in this run") from None
        if not (math.isfinite(duration_s) and duration_s > 0.0):
            raise ValueError(f"a partition lasts a positive number of seconds, not "
                             f"{duration_s!r}")
        if self.link_down(name):
            raise ValueError(f"{name}'s link is down already (a partition is on)")
        clock = self._clock
        part = Partition(robot, max(clock.last_step, 0) * self._dt_s, duration_s)
        down: asyncio.Future[int] = asyncio.get_running_loop().create_future()
        self._tasks.append(asyncio.create_task(
            self._partition(clock, self._dt_s, part, planned=False, down=down),
            name=f"partition-{part.spec}-now"))
        return await down

    async def _partition(self, clock: RunClock, dt_s: float, part: Partition, *,
                         planned: bool = True, down: asyncio.Future[int] | None = None
                         ) -> None:
        """Play one partition; ``down`` (a live one's) gets the step its link went down at,
        or the error."""
        name = robot_name(part.robot)
        record: dict[str, object] = {"robot": part.robot, "at_s": part.at_s,
                                     "duration_s": part.duration_s, "planned": planned,
                                     "played": False}
        self.report.partitions.append(record)
        try:
            step = await self._at(clock, dt_s, part.at_s)
            window = _Window(frozenset({name}), time.time_ns())
            self._windows.append(window)
            try:
                await self._ip(link_command(self.plan, name, up=False))
            except RuntimeError as err:
                window.end_ns = time.time_ns()
                record["error"] = str(err)
                clock.event(f"partition of {name} failed: {err}", "error")
                if down is not None and not down.done():
                    down.set_exception(err)
                return
        except BaseException:
            if down is not None and not down.done():  # cancelled: the run ended first
                down.set_exception(RuntimeError("the run ended before the link went down"))
            raise
        down_ns = time.time_ns()
        record.update(played=True, down_step=step)
        clock.event(f"partition: {name}'s link is down at step {step} for "
                    f"{part.duration_s:g} s", "warning")
        if down is not None:
            down.set_result(step)
        try:
            await asyncio.sleep(part.duration_s)
        finally:
            # Also when the run ends meanwhile (this task is cancelled): the link comes back
            # and the partition is reported as it was played.
            with contextlib.suppress(RuntimeError):
                await asyncio.shield(self._ip(link_command(self.plan, name, up=True)))
            up_ns = time.time_ns()
            window.end_ns = up_ns
            record.update(up_step=clock.last_step, down_for_s=(up_ns - down_ns) / 1e9)
            self._pending.append((record, ("robot", str(part.robot)), down_ns, up_ns))
            clock.event(f"partition: {name}'s link is up again at step {clock.last_step}")

    async def _router_restart(self, clock: RunClock, dt_s: float, at_s: float) -> None:
        record: dict[str, object] = {"at_s": at_s, "played": False}
        self.report.router_restarts.append(record)
        step = await self._at(clock, dt_s, at_s)
        window = _Window(frozenset({ROUTER}), time.time_ns())
        self._windows.append(window)
        child = self._router()
        self._planned.add(child.process.pid)
        # Dated before the kill: the sessions see the router go before this loop sees it exit.
        killed_ns = time.time_ns()
        self.routers.kill(ROUTER)
        await asyncio.shield(child.waiter)
        clock.event(f"router killed at step {step} (a planned restart)", "warning")
        self.routers.new_exits()  # planned: not a crash
        pid = await self._spawn_router()
        window.end_ns = time.time_ns()
        record.update(played=True, step=step, pid=pid,
                      started_again_after_s=(window.end_ns - killed_ns) / 1e9)
        self._restarts.append((record, killed_ns))
        clock.event(f"router started again (pid {pid}) on {self.plan.router_endpoint}")

    def summary(self, presence_log: PresenceLog) -> dict[str, object]:
        """For the summary's ``faults``: every partition and router restart as played (with
        what ``partition_outcome`` and ``restart_outcome`` read off the run's presence log),
        and the router's crashes."""
        grace_ns = int(REJOIN_GRACE_S * 1e9)
        for record, process, down_ns, up_ns in self._pending:
            record.update(partition_outcome(presence_log, process, down_ns, up_ns, grace_ns))
        for record, killed_ns in self._restarts:
            record.update(restart_outcome(presence_log, killed_ns))
        return {"partitions": self.report.partitions,
                "router_restarts": self.report.router_restarts,
                "router_crashes": self.report.router_crashes}


def partition_outcome(presence_log: PresenceLog, process: tuple[str, str], down_ns: int,
                      up_ns: int, grace_ns: int) -> dict[str, object]:
    """What a partition did to ``process``'s session. ``session_lost``: its token went
    between the link going down and ``grace_ns`` after it came back (the lease can run out
    after a short partition is over: a 0.25 s one cost the session about 1 s after the link
    went down);
    ``rejoined``: its token was back after that loss (or never went; a later loss, e.g. a
    robot that leaves at its final tick before the coordinator saw it, is not this
    partition's). The delays are seconds from the link going down to the loss, and from the
    link coming back to the rejoin."""
    changes = [(t, alive) for t, who, alive in presence_log if who == process and t >= down_ns]
    losses = [t for t, alive in changes if not alive and t <= up_ns + grace_ns]
    if not losses:
        return {"session_lost": False, "rejoined": True}
    back = [t for t, alive in changes if alive and t > losses[0]]
    out: dict[str, object] = {"session_lost": True, "rejoined": bool(back),
                              "lost_after_down_s": (losses[0] - down_ns) / 1e9}
    if back:
        out["rejoined_after_up_s"] = (back[0] - up_ns) / 1e9
    return out


def restart_outcome(presence_log: PresenceLog, killed_ns: int) -> dict[str, object]:
    """What a router restart did: how many sessions lost it, whether every one came back,
    and when the last one did (s after the kill)."""
    lost = {who for t, who, alive in presence_log if not alive and t >= killed_ns}
    first_back: dict[tuple[str, str], int] = {}
    for t, who, alive in presence_log:
        if alive and t >= killed_ns and who in lost:
            first_back.setdefault(who, t)
    out: dict[str, object] = {"sessions_lost": len(lost), "all_back": lost <= set(first_back)}
    if lost and lost <= set(first_back):
        out["all_back_after_s"] = (max(first_back.values()) - killed_ns) / 1e9
    return out
