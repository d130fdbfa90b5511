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
from pathlib import Path
from typing import Any

from coordinator.record.reader import LoadedRun
from coordinator.testing.asserts import assert_reproduces
from protocol.scenario import load_scenario
from protocol.scenario_toml import revised, write_scenario
from tests.support import reference_prefix

REPO = Path(__file__).resolve().parents[2]
SCENARIOS = REPO / "scenarios"
PAPER_SCENARIOS = ("paper_ex1_rigid", "paper_ex2_scale_rotate", "paper_ex3_circle_to_triangle")
_PIDS = re.compile(r"started (.*); router ")
_PID = re.compile(r"([\w-]+) \(pid (\d+)\)")
_ROUTER = re.compile(r"started .*; router (\S+)")


EX3 = SCENARIOS / "paper_ex3_circle_to_triangle.toml"


def ex3_morph_early(morph_start_s: float, duration_s: float, out_path: Path) -> Path:
    """Example 3 with its circle-to-triangle morph from ``morph_start_s`` instead of 3 s, cut
    to ``duration_s``; every other field as in the file. The morph is where collision rows
    bind (in the lock-step reference from the step after it starts, for four steps, whether
    it starts at 0, 0.5, 1 or 3 s), so a run with faults reaches them after ``morph_start_s``
    rather than after 3 s of plain travel. The lock-step tests that read it (drops, forged
    messages) assert that rows did bind."""
    sc = load_scenario(EX3)
    assert sc.formation is not None and sc.formation.morph is not None
    morph = sc.formation.morph.model_copy(update={"start_s": morph_start_s})
    early = revised(sc, duration_s=duration_s,
                    formation=sc.formation.model_copy(update={"morph": morph}))
    return write_scenario(early, out_path)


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


class CoordinatorProcess:
    """A running ``python -m coordinator run ...`` and its output so far.

    A background task drains the coordinator's stdout from the start: a test that waits on
    something else (a ``safeform cmd`` subprocess, a kill) must not leave the pipe to fill up,
    or the coordinator blocks on its next progress line and the run stalls.
    """

    def __init__(self, process: asyncio.subprocess.Process, out_dir: Path,
                 args: tuple[str, ...] = ()) -> None:
        self.process = process
        self.out_dir = out_dir
        self.args = args
        self.lines: list[str] = []
        self._changed = asyncio.Condition()
        self._eof = False
        self._pump = asyncio.create_task(self._drain())

    async def _drain(self) -> None:
        assert self.process.stdout is not None
        async for raw in self.process.stdout:
            async with self._changed:
                self.lines.append(raw.decode(errors="replace"))
                self._changed.notify_all()
        async with self._changed:
            self._eof = True
            self._changed.notify_all()

    async def output_closed(self) -> None:
        """Wait for the drain task (the pipe closes when the process group is gone)."""
        with contextlib.suppress(Exception):
            await asyncio.wait_for(self._pump, 5.0)

    @property
    def pgid(self) -> int:
        return self.process.pid  # start_new_session: the coordinator leads its group

    async def read_until(self, pattern: str, timeout_s: float) -> str:
        """Wait until an output line matches ``pattern``; returns it."""
        regex = re.compile(pattern)
        seen = 0

        async def scan() -> str:
            nonlocal seen
            async with self._changed:
                while True:
                    for line in self.lines[seen:]:
                        if regex.search(line):
                            return line
                    seen = len(self.lines)
                    if self._eof:
                        raise AssertionError(f"coordinator exited before printing {pattern!r}:"
                                             "\n" + "".join(self.lines[-40:]))
                    await self._changed.wait()

        return await asyncio.wait_for(scan(), timeout_s)

    async def finish(self, timeout_s: float) -> int:
        """Wait for the rest of the output and the exit status."""

        async def drain() -> int:
            await asyncio.shield(self._pump)  # a timeout here must not stop the pump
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
    await coord.output_closed()


class Launcher:
    """Starts coordinators for one test and guarantees their teardown."""

    def __init__(self, base_dir: Path) -> None:
        self.base_dir = base_dir
        self.started: list[CoordinatorProcess] = []

    async def start(self, name: str, *args: str,
                    env_extra: dict[str, str] | None = None) -> CoordinatorProcess:
        out_dir = self.base_dir / name
        env = {**os.environ, "CI": "1", "PYTHONUNBUFFERED": "1", **(env_extra or {})}
        env.pop("SAFEFORM_ZENOH_CONNECT", None)
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "coordinator", "run", *args, "--out", str(out_dir),
            stdin=asyncio.subprocess.DEVNULL, stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.STDOUT, env=env, start_new_session=True)
        coord = CoordinatorProcess(proc, out_dir, args)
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
        if any("--hosts" in coord.args for coord in self.started):
            # A --hosts run killed here could not remove its namespaces: do it for it.
            from coordinator.run.hosts import sweep_stale

            sweep_stale()


# A lock-step run over a perfect channel is deterministic: the processes must reproduce the
# in-memory reference (the same step machines on a virtual clock) to this, at every tick.
REPRODUCTION_TOLERANCE_M = 1e-9


def assert_reproduces_reference(run: LoadedRun, *, rounds: bool = True) -> None:
    """``run`` (loaded from its record) equals the in-memory reference of the scenario that ran,
    with its runtime commands: positions at every tick and the applied accelerations to
    ``REPRODUCTION_TOLERANCE_M``, and (``rounds``) every robot's ADMM round count. The
    reference of a short cut is the start of the full-length run of its file where a unit
    test made that one already (``tests.support.reference_prefix``)."""
    assert_reproduces(run, reference_prefix(run.scenario, run.commands),
                      tolerance_m=REPRODUCTION_TOLERANCE_M, rounds=rounds)
