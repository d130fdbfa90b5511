"""The child processes of a run: spawn (optionally inside a network namespace), watch,
stop, reap. Every live ``Supervisor`` is known to ``live_supervisors`` so a signal handler can
pass a stop to every child at once (``coordinator.run.launcher.signals_handled``)."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import signal
import sys
import time
import weakref
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO

logger = logging.getLogger("safeform.launcher")

TERM_GRACE_S = 3.0  # after SIGTERM, before SIGKILL


@dataclass
class Child:
    name: str
    process: asyncio.subprocess.Process
    log: IO[bytes]
    waiter: asyncio.Task[int]
    started_ns: int = 0  # time.time_ns() at spawn


class Supervisor:
    """Child processes of one run: spawn, watch, stop, reap."""

    def __init__(self, log_dir: Path, *, stop_on_signal: bool = True) -> None:
        """``stop_on_signal``: a SIGINT/SIGTERM of the run stops these children at once
        (``live_supervisors``); off for what must outlive the others (the router)."""
        self.log_dir = log_dir
        self.children: dict[str, Child] = {}
        self.changed = asyncio.Event()  # some child exited
        self._reported: set[str] = set()
        if stop_on_signal:
            _LIVE.add(self)  # signals_handled forwards a stop to its children

    def forward_stop(self) -> None:
        """SIGTERM every child not yet reaped, by pid: safe inside a signal handler (no
        ``Popen.poll``, whose ``waitpid`` could race the child watcher's). A pid stays the
        child's until it is reaped, which is when its waiter is done."""
        for child in list(self.children.values()):
            if not child.waiter.done():
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.kill(child.process.pid, signal.SIGTERM)

    async def spawn(self, name: str, args: list[str], env: dict[str, str] | None = None,
                    prefix: Sequence[str] = ()) -> int:
        """Start ``python <args>`` (the same interpreter) with ``env`` (default: ours), behind
        ``prefix`` if given (``ip netns exec NS``, which execs python: the pid is python's);
        returns its pid. Spawning a name again (a restart) appends to its log."""
        self.log_dir.mkdir(parents=True, exist_ok=True)
        old = self.children.get(name)
        if old is not None:
            if not old.waiter.done():
                raise RuntimeError(f"{name} is still running")
            old.log.close()
            self._reported.discard(name)
        log = open(self.log_dir / f"{name}.log",  # noqa: SIM115 - closed in shutdown()
                   "ab" if old is not None else "wb")
        env = {**(os.environ if env is None else env), "PYTHONUNBUFFERED": "1"}
        try:
            proc = await asyncio.create_subprocess_exec(
                *prefix, sys.executable, *args, stdin=asyncio.subprocess.DEVNULL, stdout=log,
                stderr=asyncio.subprocess.STDOUT, env=env)
        except BaseException:
            log.close()
            raise
        waiter = asyncio.create_task(self._watch(proc), name=f"wait-{name}")
        self.children[name] = Child(name, proc, log, waiter, time.time_ns())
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

    def running(self) -> list[Child]:
        return [c for c in self.children.values() if not c.waiter.done()]

    def kill(self, name: str) -> None:
        """SIGKILL one child (a hung one); its exit is then reported like any other."""
        self.send(name, signal.SIGKILL)

    def send(self, name: str, sig: signal.Signals) -> bool:
        """Send ``sig`` to the running child ``name``; whether there was one."""
        child = self.children.get(name)
        if child is None or child.waiter.done():
            return False
        with contextlib.suppress(ProcessLookupError):
            child.process.send_signal(sig)
        return True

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

    def terminate(self) -> None:
        """SIGTERM every running child (each stops on it as on the stop command)."""
        self._signal(signal.SIGTERM)

    def close_logs(self) -> None:
        for child in self.children.values():
            child.log.close()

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
            self.close_logs()


# Every live Supervisor, for signals_handled: a signal stops their children at once.
_LIVE: weakref.WeakSet[Supervisor] = weakref.WeakSet()



def live_supervisors() -> list[Supervisor]:
    return list(_LIVE)


async def cancel_tasks(tasks: Sequence[asyncio.Task[None]]) -> None:
    """Cancel the run's helper tasks and wait until each has ended."""
    for task in tasks:
        task.cancel()
    for task in tasks:
        with contextlib.suppress(asyncio.CancelledError):
            await task
