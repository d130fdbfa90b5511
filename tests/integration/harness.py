"""Harness for integration tests: ``safeform run`` as a real process tree over Zenoh on
loopback (the coordinator embeds a router on a free port, multicast scouting is off).

Every coordinator starts in its own session (process group); its children inherit the group.
Whatever happens in a test (timeout, failed assertion), the group is killed and the
coordinator reaped before the test ends, and a run that leaves any process of its group
behind fails: no orphans, no open sessions in the pytest process (it opens none).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import re
import signal
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]
SCENARIOS = REPO / "scenarios"
PAPER_SCENARIOS = ("paper_ex1_rigid", "paper_ex2_scale_rotate", "paper_ex3_circle_to_triangle")
_PIDS = re.compile(r"started (.*); router ")
_PID = re.compile(r"([\w-]+) \(pid (\d+)\)")
_ROUTER = re.compile(r"started .*; router (\S+)")


def group_alive(pgid: int) -> bool:
    """Whether any process is left in process group ``pgid``."""
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else: cannot be ours, but is alive
        return True
    return True


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def parse_pids(line: str) -> dict[str, int] | None:
    """The child pids from the coordinator's ``started sim (pid N), robot-0 (pid M), ...``."""
    match = _PIDS.search(line)
    if match is None:
        return None
    return {name: int(pid) for name, pid in _PID.findall(match.group(1))}


@dataclass
class CoordinatorProcess:
    """A running ``python -m coordinator run ...`` and its output so far."""

    process: asyncio.subprocess.Process
    out_dir: Path
    lines: list[str]

    @property
    def pgid(self) -> int:
        return self.process.pid  # start_new_session: the coordinator leads its group

    async def read_until(self, pattern: str, timeout_s: float) -> str:
        """Read output lines until one matches ``pattern``; returns it."""
        regex = re.compile(pattern)
        for line in self.lines:
            if regex.search(line):
                return line

        async def scan() -> str:
            assert self.process.stdout is not None
            while True:
                raw = await self.process.stdout.readline()
                if not raw:
                    raise AssertionError(f"coordinator exited before printing {pattern!r}:\n"
                                         + "".join(self.lines[-40:]))
                line = raw.decode(errors="replace")
                self.lines.append(line)
                if regex.search(line):
                    return line

        return await asyncio.wait_for(scan(), timeout_s)

    async def finish(self, timeout_s: float) -> int:
        """Read the rest of the output and wait for the exit status."""
        assert self.process.stdout is not None

        async def drain() -> int:
            assert self.process.stdout is not None
            async for raw in self.process.stdout:
                self.lines.append(raw.decode(errors="replace"))
            return await self.process.wait()

        return await asyncio.wait_for(drain(), timeout_s)

    @property
    def output(self) -> str:
        return "".join(self.lines)

    def pids(self) -> dict[str, int]:
        for line in self.lines:
            found = parse_pids(line)
            if found:
                return found
        raise AssertionError("no 'started ...' line in the coordinator output:\n" + self.output)

    def router(self) -> str:
        """The router endpoint from the coordinator's ``started ...; router ENDPOINT`` line."""
        for line in self.lines:
            match = _ROUTER.search(line)
            if match:
                return match.group(1)
        raise AssertionError("no router in the coordinator output:\n" + self.output)

    def summary(self) -> dict[str, Any]:
        data: dict[str, Any] = json.loads((self.out_dir / "summary.json").read_text())
        return data


async def _kill_group(coord: CoordinatorProcess) -> None:
    if coord.process.returncode is None or group_alive(coord.pgid):
        with contextlib.suppress(ProcessLookupError):
            os.killpg(coord.pgid, signal.SIGKILL)
    if coord.process.returncode is None:
        await coord.process.wait()


class Launcher:
    """Starts coordinators for one test and guarantees their teardown."""

    def __init__(self, base_dir: Path) -> None:
        self.base_dir = base_dir
        self.started: list[CoordinatorProcess] = []

    async def start(self, name: str, *args: str) -> CoordinatorProcess:
        out_dir = self.base_dir / name
        env = {**os.environ, "CI": "1", "PYTHONUNBUFFERED": "1"}
        env.pop("SAFEFORM_ZENOH_CONNECT", None)
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "coordinator", "run", *args, "--out", str(out_dir),
            stdin=asyncio.subprocess.DEVNULL, stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.STDOUT, env=env, start_new_session=True)
        coord = CoordinatorProcess(proc, out_dir, [])
        self.started.append(coord)
        return coord

    async def run(self, name: str, *args: str, timeout_s: float) -> tuple[int, CoordinatorProcess]:
        """Start a run and wait for it; a run leaving processes behind fails here."""
        coord = await self.start(name, *args, "--timeout-s", str(timeout_s))
        code = await coord.finish(timeout_s + 30.0)  # the coordinator's own bound comes first
        assert not group_alive(coord.pgid), f"{name}: processes left behind:\n{coord.output}"
        return code, coord

    async def close(self) -> None:
        for coord in self.started:
            await _kill_group(coord)
