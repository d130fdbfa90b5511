"""coordinator.run.launcher on an interrupt: the signal reaches the run's children from the
signal handler itself, and each child is ended as soon as its token says it is closing."""

from __future__ import annotations

import asyncio
import os
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from coordinator.run.launcher import Supervisor, end_children_on_interrupt, signals_handled

SLEEPER = ["-c", "import time; time.sleep(120)"]
# Ignores SIGTERM: only SIGKILL ends it (a child stuck in a long session close).
STUBBORN = ["-c", "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
            "print('ready', flush=True); time.sleep(120)"]


def _is_zombie(pid: int) -> bool:
    """Exited but not reaped yet (Linux ``/proc``): dead without the loop's help."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError):
        # Reaped already (asyncio's child watcher thread reaps it while the loop is blocked);
        # an entry read while it goes away raises ESRCH.
        return True
    return stat.rsplit(")", 1)[1].split()[0] == "Z"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.asyncio
async def test_a_signal_stops_the_children_while_the_loop_is_busy(tmp_path: Path) -> None:
    supervisor = Supervisor(tmp_path / "logs")
    pid = await supervisor.spawn("robot-0", SLEEPER)
    seen: list[str] = []
    try:
        with signals_handled(seen.append):
            os.kill(os.getpid(), signal.SIGTERM)
            # The loop is blocked from here on (a coordinator behind on its backlog): the
            # child must still get its SIGTERM, from the handler itself.
            deadline = time.monotonic() + 30.0
            while not _is_zombie(pid) and time.monotonic() < deadline:
                time.sleep(0.01)
            assert _is_zombie(pid), "the child was not signalled while the loop was blocked"
            assert seen == []  # the loop-side handler has not run yet ...
            code = await asyncio.wait_for(supervisor.children["robot-0"].waiter, 30.0)
            await asyncio.sleep(0)
            assert seen == ["SIGTERM"]  # ... and runs once the loop turns
        assert code == -signal.SIGTERM
    finally:
        await supervisor.shutdown(grace_s=0.0, term_s=1.0)


@dataclass
class _Tokens:
    """The run's liveliness as ``end_children_on_interrupt`` reads it."""

    lost_at_ns: dict[tuple[str, str], int] = field(default_factory=dict)
    liveliness_changed: asyncio.Event = field(default_factory=asyncio.Event)


@pytest.mark.asyncio
async def test_a_child_whose_token_is_gone_is_killed_without_waiting(tmp_path: Path) -> None:
    supervisor = Supervisor(tmp_path / "logs")
    await supervisor.spawn("robot-0", STUBBORN)
    child = supervisor.children["robot-0"]
    deadline = time.monotonic() + 30.0  # started (its SIGTERM handler set) before we signal
    while b"ready" not in (tmp_path / "logs" / "robot-0.log").read_bytes():
        assert time.monotonic() < deadline, "the child did not start"
        await asyncio.sleep(0.05)
    tokens = _Tokens()
    # Its token went after it was started: it is closing its session, nothing is left to
    # wait for. A grace far above any machine's delay shows it is not what ends the child.
    tokens.lost_at_ns[("robot", "0")] = time.time_ns()
    t0 = time.monotonic()
    await end_children_on_interrupt(supervisor, tokens, grace_s=600.0)
    assert time.monotonic() - t0 < 60.0
    assert child.waiter.result() == -signal.SIGKILL  # SIGTERM ignored, killed at once
    assert not supervisor.running()
