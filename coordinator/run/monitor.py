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
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Literal, Protocol, TextIO

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from protocol import keys
from protocol.codec import Envelope, Rejection, RejectReason
from protocol.messages import (
    Command,
    Control,
    Message,
    RobotState,
    ShareBundle,
    ShareRound,
    Telemetry,
    Tick,
)
from protocol.transport import Inbound

if TYPE_CHECKING:  # the reader pulls in mcap; only its type is needed here
    from coordinator.record.reader import LoadedRun

MESSAGE_COUNTERS = ("sent", "received", "dropped_injected", "rejected")
# Keys whose owner and kind the monitor remembers: a run has a few per robot; the bound keeps a
# flood of made-up keys under a subscribed pattern from growing the cache without end.
_ROUTE_CACHE_MAX = 4096
Route = tuple[tuple[str, ...], tuple[int, str] | None]  # owners, (robot, leaf) of a key
EventLevel = Literal["debug", "info", "warning", "error"]


class Recorder(Protocol):
    """What the monitor needs of ``coordinator.record.writer.RunRecorder``."""

    def on_tick(self, tick: Tick, t_recv_ns: int) -> None: ...
    def on_control(self, control: Control, t_recv_ns: int) -> None: ...
    def on_telemetry(self, telemetry: Telemetry, t_recv_ns: int) -> None: ...
    def on_admm(self, msg: ShareRound, t_recv_ns: int) -> None: ...
    def on_command(self, command: Command, t_recv_ns: int) -> None: ...
    def on_event(self, text: str, t_ns: int, level: EventLevel = "info") -> None: ...
    # Closing (the launcher's, through coordinator.analysis.recorded.summarize_and_close):
    def stop(self) -> LoadedRun: ...
    def record_stats(self, run: LoadedRun) -> dict[str, object]: ...
    def close(self, summary: dict[str, object] | None = None) -> None: ...


class ForwardingRecorder:
    """A recorder in front of another (``inner``): every call goes on to it. A subclass taps
    the calls it needs first (the API's live feed, ``coordinator.api``; the link of a
    ``--hosts`` run's coordinator back to the API, ``coordinator.run.apilink``)."""

    def __init__(self, inner: Recorder) -> None:
        self.inner = inner

    def on_tick(self, tick: Tick, t_recv_ns: int) -> None:
        self.inner.on_tick(tick, t_recv_ns)

    def on_control(self, control: Control, t_recv_ns: int) -> None:
        self.inner.on_control(control, t_recv_ns)

    def on_telemetry(self, telemetry: Telemetry, t_recv_ns: int) -> None:
        self.inner.on_telemetry(telemetry, t_recv_ns)

    def on_admm(self, msg: ShareRound, t_recv_ns: int) -> None:
        self.inner.on_admm(msg, t_recv_ns)

    def on_command(self, command: Command, t_recv_ns: int) -> None:
        self.inner.on_command(command, t_recv_ns)

    def on_event(self, text: str, t_ns: int, level: EventLevel = "info") -> None:
        self.inner.on_event(text, t_ns, level)

    def stop(self) -> LoadedRun:
        return self.inner.stop()

    def record_stats(self, run: LoadedRun) -> dict[str, object]:
        return self.inner.record_stats(run)

    def close(self, summary: dict[str, object] | None = None) -> None:
        self.inner.close(summary)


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


def _robot_field(body: Message) -> int:
    """The robot a control, telemetry or state is about (-1: not such a message)."""
    robot = getattr(body, "robot", -1)
    return robot if isinstance(robot, int) else -1


def _src_field(body: Message) -> int:
    """The sending robot of an ADMM message (-1: not one)."""
    return body.src if isinstance(body, ShareBundle) else -1



class RunMonitor:
    """Decodes the run's traffic for the recorder and keeps what the launcher needs to know.

    It takes every key it records (``on_sample``, fed in bounded batches by
    ``coordinator.run.launcher.Intake``, which subscribes to the ADMM keys only when they are
    recorded, ``--record-admm``): a message is accepted only from the process that owns
    its key (``protocol.keys.owners_of``) and, for a robot's key, only when
    the body's ``robot`` / ``src`` is that robot; everything else is rejected and counted.
    Liveliness changes are dated when they reached the Zenoh thread (``t_ns``), so a loss is
    reported with the time it was detected.
    """

    def __init__(self, n_robots: int, total_steps: int, recorder: Recorder,
                 progress: ProgressView, *, inbound: Inbound, run: str = "") -> None:
        self.n = n_robots
        self.total_steps = total_steps
        self.recorder = recorder
        self.progress = progress
        self.inbound = inbound
        self.run = run
        self.final = asyncio.Event()  # the sim's final tick arrived
        self.final_step: int | None = None
        self.last_step = -1
        self.everyone_up = asyncio.Event()
        self.liveliness_changed = asyncio.Event()
        self.lost_at_ns: dict[tuple[str, str], int] = {}  # present before, gone now
        self.joined_at_ns: dict[tuple[str, str], int] = {}  # its latest join
        # Every change of presence until the final tick (leaving after it is the normal
        # end), in order: (t_ns, (role, ident), alive).
        self.presence_log: list[tuple[int, tuple[str, str], bool]] = []
        # The step at which each process's token went, every time it went before the final
        # tick; and each robot's latest control step. What a run it did not launch can tell
        # about lost processes (``coordinator.run.launcher.unlaunched_faults``).
        self.loss_steps: dict[tuple[str, str], list[int]] = {}
        self.last_control_step: dict[int, int] = {}
        self._present: set[tuple[str, str]] = set()
        self._latest_telemetry: dict[int, Telemetry] = {}
        self._waiting: set[int] = set()
        # Every sample is routed on its key: its owners and kind are computed once per key.
        self._tick_key = keys.sim_tick(run)
        self._routes: dict[str, Route] = {}
        self._handlers: dict[str, Callable[..., None]] = {
            "control": self.on_control_payload, "telemetry": self.on_telemetry_payload,
            "state": self.on_state_payload}

    # ------------------------------------------------------------------ traffic

    def on_sample(self, key: str, payload: bytes, t_recv_ns: int) -> None:
        """Any sample on the run's keys: dispatch on the key, check the sender owns it."""
        owners, robot = self._route(key)
        if not owners:
            self._reject(RejectReason.unknown_sender, f"a message on {key!r}, which no "
                         "process of the run publishes")
            return
        if key == self._tick_key:
            self.on_tick_payload(payload, t_recv_ns, sender="sim")
        elif robot is not None:
            handler = self._handlers.get(robot[1])
            if robot[1] == "admm":  # subscribed only with --record-admm
                self.on_admm_payload(payload, t_recv_ns, sender=owners[0],
                                     dsts=keys.admm_destinations(key))
            elif handler is None:
                self._reject(RejectReason.unknown_kind, f"a message on {key!r}")
            else:
                handler(payload, t_recv_ns, sender=owners[0])
        else:
            self.on_command_payload(payload, t_recv_ns, senders=owners)

    def _route(self, key: str) -> Route:
        route = self._routes.get(key)
        if route is None:
            route = (keys.owners_of(self.run, key), keys.parse_robot_key(self.run, key))
            if len(self._routes) < _ROUTE_CACHE_MAX:
                self._routes[key] = route
        return route

    def _reject(self, reason: RejectReason, detail: str) -> None:
        self.inbound.reject(Rejection(reason, detail))

    def _accept(self, payload: bytes, kind: str, sender: str | None,
                robot_of: Callable[[Message], int] | None = None,
                dsts: tuple[int, ...] | None = None, full_tick: bool = False
                ) -> Envelope | None:
        """Decode; with ``sender`` (the key's owner), reject an envelope from anyone else, and
        with ``robot_of``, one whose body is about another robot than the key's; with
        ``full_tick``, a robot's view (authentic, but moved from its own key: it would record
        NaN for every robot the view leaves out). The checks run before the replay window
        records the envelope (``Inbound.accept(check=)``), so a message that fails one never
        moves it."""
        def check(env: Envelope) -> Rejection | None:
            if sender is not None and env.sender != sender:
                return Rejection(RejectReason.unknown_sender,
                                 f"{kind} from {env.sender!r} on {sender}'s key")
            if robot_of is not None and sender is not None:
                robot = robot_of(env.body)
                if sender != f"robot/{robot}":
                    return Rejection(RejectReason.unknown_sender,
                                     f"{kind} for robot {robot} from {sender}")
            if dsts is not None and isinstance(env.body, ShareBundle) \
                    and env.body.destinations() != dsts:
                return Rejection(RejectReason.unknown_sender, f"ADMM bundle to "
                                 f"{list(env.body.destinations())} on the key to {list(dsts)}")
            if full_tick and isinstance(env.body, Tick) and env.body.is_view:
                return Rejection(RejectReason.invalid_body, f"robot {env.body.view_of}'s view "
                                 "on the full tick's key")
            return None

        return self.inbound.accept(payload, kind, check=check)

    def on_tick_payload(self, payload: bytes, t_recv_ns: int, sender: str | None = None
                        ) -> None:
        env = self._accept(payload, Tick.KIND, sender, full_tick=True)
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

    def on_control_payload(self, payload: bytes, t_recv_ns: int, sender: str | None = None
                           ) -> None:
        env = self._accept(payload, Control.KIND, sender, _robot_field)
        if env is not None and isinstance(env.body, Control):
            self.recorder.on_control(env.body, t_recv_ns)
            control = env.body
            if control.step > self.last_control_step.get(control.robot, -1):
                self.last_control_step[control.robot] = control.step

    def on_telemetry_payload(self, payload: bytes, t_recv_ns: int,
                             sender: str | None = None) -> None:
        env = self._accept(payload, Telemetry.KIND, sender, _robot_field)
        if env is None or not isinstance(env.body, Telemetry):
            return
        tel = env.body
        if tel.waiting:
            if tel.robot not in self._waiting:
                self._waiting.add(tel.robot)
                self.event(f"robot {tel.robot} is waiting for the sim (no ticks after step "
                           f"{tel.step})", "warning")
        else:
            self._waiting.discard(tel.robot)
        self.recorder.on_telemetry(tel, t_recv_ns)
        latest = self._latest_telemetry.get(tel.robot)
        if latest is None or tel.step >= latest.step:
            self._latest_telemetry[tel.robot] = tel

    def on_admm_payload(self, payload: bytes, t_recv_ns: int, sender: str | None = None,
                        dsts: tuple[int, ...] | None = None) -> None:
        """``dsts``: the destinations the key names (``keys.robot_admm_to``), when it names
        them. The record keeps each entry of a bundle as the message it is for its robot."""
        env = self._accept(payload, ShareBundle.KIND, sender, _src_field, dsts)
        if env is None or not isinstance(env.body, ShareBundle):
            return
        bundle = env.body
        for dst in bundle.destinations():
            for msg in bundle.rounds_for(dst):
                self.recorder.on_admm(msg, t_recv_ns)

    def on_state_payload(self, payload: bytes, t_recv_ns: int, sender: str | None = None
                         ) -> None:
        """Robot states are not part of a run's record (the sim's ticks are the truth), but a
        state on a robot's key must still come from that robot."""
        self._accept(payload, RobotState.KIND, sender, _robot_field)

    def on_command_payload(self, payload: bytes, t_recv_ns: int,
                           senders: tuple[str, ...] = keys.COMMAND_SENDERS) -> None:
        """A runtime command (ours, echoed, or the operator's ``safeform cmd``)."""
        def check(env: Envelope) -> Rejection | None:
            if env.sender not in senders:
                return Rejection(RejectReason.unknown_sender, f"command from {env.sender!r}")
            return None

        env = self.inbound.accept(payload, Command.KIND, check=check)
        if env is None or not isinstance(env.body, Command):
            return
        self.recorder.on_command(env.body, t_recv_ns)

    # ------------------------------------------------------------------ liveliness

    def _run_ended(self) -> bool:
        """The final tick arrived, or the last step's did: a process leaving then is the run's
        normal end. (Every process stops on the final tick, and its token can go before that
        tick reaches this loop: a loss at the last step would then be a false one, and a test
        asking whether a restarted robot came back would read it as its last loss.)"""
        return self.final.is_set() or self.last_step >= self.total_steps - 1

    def on_liveliness(self, key: str, alive: bool, t_ns: int | None = None) -> None:
        parsed = keys.parse_alive(key)
        if parsed is None or parsed[0] == "coordinator":
            return
        role, ident = parsed
        if alive == (parsed in self._present):
            return
        ended = self._run_ended()
        if not ended:
            self.presence_log.append((time.time_ns() if t_ns is None else t_ns, parsed, alive))
        if alive:
            self._present.add(parsed)
            self.lost_at_ns.pop(parsed, None)
            self.joined_at_ns[parsed] = time.time_ns() if t_ns is None else t_ns
            text = f"{role} {ident} joined"
        else:
            self._present.discard(parsed)
            if not ended:
                self.lost_at_ns[parsed] = time.time_ns() if t_ns is None else t_ns
                self.loss_steps.setdefault(parsed, []).append(max(self.last_step, 0))
            text = f"{role} {ident} left" + ("" if ended else
                                             f" at step {max(self.last_step, 0)}")
        lost = not alive and not ended
        self.event(text + (" (liveliness token gone: lost)" if lost else ""),
                   "warning" if lost else "info", t_ns=t_ns)
        self.liveliness_changed.set()
        robots = sum(1 for r, _ in self._present if r == "robot")
        if alive and not self.everyone_up.is_set() and robots >= self.n \
                and ("sim", "0") in self._present:
            self.everyone_up.set()
            self.event(f"all {self.n} robots and the sim are up")

    def present(self, role: str, ident: str) -> bool:
        return (role, ident) in self._present

    def event(self, text: str, level: EventLevel = "info", *, t_ns: int | None = None) -> None:
        """An event on the record (dated ``t_ns``, default now) and a console line."""
        self.recorder.on_event(text, time.time_ns() if t_ns is None else t_ns, level)
        self.progress.note(text)

    # ------------------------------------------------------------------ totals

    def rejection_counts(self) -> dict[str, object]:
        """Rejected payloads: the coordinator's per reason, each robot's total (its last
        telemetry)."""
        return {"coordinator": dict(sorted(self.inbound.rejections.counts.items())),
                "robots": {str(i): tel.messages_rejected
                           for i, tel in sorted(self._latest_telemetry.items())}}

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
