"""The coordinator's live view of a run: decode what the run publishes, feed the recorder,
report liveliness joins and losses, show progress, and add up the message counters.

``RunMonitor`` runs on the asyncio loop (``protocol.transport.ZenohEndpoint`` hands payloads
over); it never raises on a bad payload (decode, count, go on). Progress is a rich bar when
stdout is a terminal and ``CI`` is not set, else plain lines about every 10% of the steps.
"""

from __future__ import annotations

import asyncio
import os
import sys
import time
from collections.abc import Mapping
from typing import Protocol, TextIO

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from protocol import keys
from protocol.messages import Control, ShareRound, Telemetry, Tick
from protocol.transport import Inbound

MESSAGE_COUNTERS = ("sent", "received", "dropped_injected", "rejected")


class Recorder(Protocol):
    """What the monitor needs of ``coordinator.record.RunRecorder``."""

    def on_tick(self, tick: Tick, t_recv_ns: int) -> None: ...
    def on_control(self, control: Control, t_recv_ns: int) -> None: ...
    def on_telemetry(self, telemetry: Telemetry, t_recv_ns: int) -> None: ...
    def on_admm(self, msg: ShareRound, t_recv_ns: int) -> None: ...
    def on_event(self, text: str, t_ns: int) -> None: ...
    def close(self, *, exit_reason: str, wall_time_s: float,
              messages: dict[str, int], compute_gaps: bool = True) -> dict[str, object]: ...


# --------------------------------------------------------------------------- progress


class ProgressView(Protocol):
    def start(self, total_steps: int, label: str) -> None: ...
    def advance(self, step: int) -> None: ...
    def note(self, text: str) -> None: ...
    def stop(self) -> None: ...


class PlainProgress:
    """Plain lines for logs and CI: one about every 10% of the steps, one per note."""

    def __init__(self, stream: TextIO | None = None) -> None:
        self._stream = stream
        self._total = 0
        self._next_pct = 10
        self._label = ""

    def _print(self, text: str) -> None:
        print(text, file=self._stream or sys.stdout, flush=True)

    def start(self, total_steps: int, label: str) -> None:
        self._total, self._label = max(total_steps, 1), label
        self._print(f"{label}: {total_steps} steps")

    def advance(self, step: int) -> None:
        pct = 100 * step // self._total
        if pct >= self._next_pct:
            self._print(f"{self._label}: step {step}/{self._total} ({pct}%)")
            self._next_pct = (pct // 10 + 1) * 10

    def note(self, text: str) -> None:
        self._print(text)

    def stop(self) -> None:
        pass


class RichProgress:
    """A live progress bar; notes print above it."""

    def __init__(self, console: Console) -> None:
        self._progress = Progress(TextColumn("{task.description}"), BarColumn(),
                                  MofNCompleteColumn(), TextColumn("steps"),
                                  TimeElapsedColumn(), console=console)
        self._task: int | None = None

    def start(self, total_steps: int, label: str) -> None:
        self._progress.start()
        self._task = int(self._progress.add_task(label, total=total_steps))

    def advance(self, step: int) -> None:
        if self._task is not None:
            self._progress.update(self._task, completed=step)  # type: ignore[arg-type]

    def note(self, text: str) -> None:
        self._progress.console.print(text, highlight=False, markup=False)

    def stop(self) -> None:
        self._progress.stop()


def make_progress(console: Console) -> ProgressView:
    if sys.stdout.isatty() and not os.environ.get("CI"):
        return RichProgress(console)
    return PlainProgress()


# --------------------------------------------------------------------------- monitor


class RunMonitor:
    """Decodes the run's traffic for the recorder and keeps what the launcher needs to know."""

    def __init__(self, n_robots: int, total_steps: int, recorder: Recorder,
                 progress: ProgressView, *, inbound: Inbound) -> None:
        self.n = n_robots
        self.total_steps = total_steps
        self.recorder = recorder
        self.progress = progress
        self.inbound = inbound
        self.final = asyncio.Event()  # the sim's final tick arrived
        self.final_step: int | None = None
        self.last_step = -1
        self.everyone_up = asyncio.Event()
        self._present: set[tuple[str, str]] = set()
        self._latest_telemetry: dict[int, Telemetry] = {}

    # ------------------------------------------------------------------ traffic

    def on_tick_payload(self, payload: bytes, t_recv_ns: int) -> None:
        env = self.inbound.accept(payload, Tick.KIND)
        if env is None or not isinstance(env.body, Tick):
            return
        tick = env.body
        self.recorder.on_tick(tick, t_recv_ns)
        if tick.step > self.last_step:
            self.last_step = tick.step
            self.progress.advance(min(tick.step, self.total_steps))
        if tick.final and self.final_step is None:
            self.final_step = tick.step
            self.final.set()

    def on_control_payload(self, payload: bytes, t_recv_ns: int) -> None:
        env = self.inbound.accept(payload, Control.KIND)
        if env is not None and isinstance(env.body, Control):
            self.recorder.on_control(env.body, t_recv_ns)

    def on_telemetry_payload(self, payload: bytes, t_recv_ns: int) -> None:
        env = self.inbound.accept(payload, Telemetry.KIND)
        if env is None or not isinstance(env.body, Telemetry):
            return
        tel = env.body
        self.recorder.on_telemetry(tel, t_recv_ns)
        latest = self._latest_telemetry.get(tel.robot)
        if latest is None or tel.step >= latest.step:
            self._latest_telemetry[tel.robot] = tel

    def on_admm_payload(self, payload: bytes, t_recv_ns: int) -> None:
        env = self.inbound.accept(payload, ShareRound.KIND)
        if env is not None and isinstance(env.body, ShareRound):
            self.recorder.on_admm(env.body, t_recv_ns)

    # ------------------------------------------------------------------ liveliness

    def on_liveliness(self, key: str, alive: bool) -> None:
        parsed = keys.parse_alive(key)
        if parsed is None or parsed[0] == "coordinator":
            return
        role, ident = parsed
        if alive == (parsed in self._present):
            return
        if alive:
            self._present.add(parsed)
            text = f"{role} {ident} joined"
        else:
            self._present.discard(parsed)
            text = f"{role} {ident} left" + ("" if self.final.is_set() else
                                             f" at step {max(self.last_step, 0)}")
        self.event(text)
        robots = sum(1 for r, _ in self._present if r == "robot")
        if alive and not self.everyone_up.is_set() and robots >= self.n \
                and ("sim", "0") in self._present:
            self.everyone_up.set()
            self.event(f"all {self.n} robots and the sim are up")

    def event(self, text: str) -> None:
        self.recorder.on_event(text, time.time_ns())
        self.progress.note(text)

    # ------------------------------------------------------------------ totals

    def message_totals(self, sim_stats: Mapping[str, object] | None) -> dict[str, int]:
        """The run's counters: each robot's last (cumulative) telemetry, the sim's counters
        and the coordinator's own rejections."""
        totals = dict.fromkeys(MESSAGE_COUNTERS, 0)
        for tel in self._latest_telemetry.values():
            totals["sent"] += tel.messages_sent
            totals["received"] += tel.messages_received
            totals["dropped_injected"] += tel.messages_dropped_injected
            totals["rejected"] += tel.messages_rejected
        for name in MESSAGE_COUNTERS:
            value = (sim_stats or {}).get(name)
            if isinstance(value, int):
                totals[name] += value
        totals["rejected"] += self.inbound.rejected
        return totals
