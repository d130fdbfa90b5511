"""One robot: the asyncio + Zenoh shell around ``agent.admm.RobotAdmm`` (DESIGN.md §1, §4).

``RobotNode`` owns timing and message handling and knows nothing about Zenoh: payload bytes
come in through ``on_*_payload``, messages go out through an ``AgentOutbox``. ``run_agent``
wires it to a Zenoh session. Per tick: ``begin_step``, send, answer every delivered message,
close a round when its timeout expires, abort at the step deadline, then commit and publish
the control and the step's telemetry.

Timing. The round timeout is ``scenario.admm.round_timeout_s``, except in lock-step with a
perfect channel: there every message arrives, so a wall-clock timeout could only be an OS
hiccup, and it would make the run differ from the in-memory reference; ``step_deadline_s`` is
used instead. The step deadline is ``step_deadline_s`` from the tick's arrival; in real time it
is capped at ``REALTIME_DEADLINE_FRACTION * dt_s`` so the control can still make the next tick.

Faults. The receiver applies the seeded channel model, after decoding, to every ADMM message
(link ``robot/j -> robot/i``): dropped, or delivered after its latency. Ticks (link
``sim -> robot/i``) are faulted in real time only; lock-step keeps ticks and controls
reliable, as ``coordinator.inmemory`` does. The final tick and commands are control plane and
never faulted.

Counters in ``Telemetry`` are cumulative over the run: ``messages_sent`` ADMM messages and
controls published, ``messages_received`` ticks and ADMM messages delivered (after fault
injection), ``messages_dropped_injected`` the ones the channel model dropped,
``messages_rejected`` payloads that failed decoding or a check.

Stops on a final tick, a ``cmd/stop`` command, SIGINT/SIGTERM, or when the sim's or the
coordinator's liveliness token goes away after it was seen (no orphaned robots). A robot whose
token goes away is passed to the machine as uncooperative (DESIGN.md §4) until it is back.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, Protocol, TypeVar

import numpy as np

from agent.admm import RobotAdmm, StepResult
from protocol import keys
from protocol.codec import Rejection, RejectReason
from protocol.messages import Command, Control, ShareRound, Telemetry, Tick, pack
from protocol.scenario import Scenario
from protocol.transport import (
    Inbound,
    Outbound,
    SignalLatch,
    ZenohEndpoint,
    client_config,
    dst_tag,
)
from sim.channel import ChannelModel

logger = logging.getLogger("safeform.agent")

REALTIME_DEADLINE_FRACTION = 0.8
ControlStatus = Literal["ok", "infeasible", "fallback", "brake"]
_CONTROL_STATUSES: dict[str, ControlStatus] = {
    "ok": "ok", "infeasible": "infeasible", "fallback": "fallback", "brake": "brake"}
_T = TypeVar("_T")


class AgentOutbox(Protocol):
    """Where a robot's messages go (Zenoh in a run, a list in a test)."""

    def admm(self, message: ShareRound) -> None: ...
    def control(self, message: Control) -> None: ...
    def telemetry(self, message: Telemetry) -> None: ...


@dataclass(frozen=True, slots=True)
class AgentTiming:
    round_timeout_s: float
    step_deadline_s: float

    @staticmethod
    def for_run(scenario: Scenario, channel: ChannelModel) -> AgentTiming:
        admm = scenario.admm
        deadline_s = admm.step_deadline_s
        if scenario.mode == "realtime":
            deadline_s = min(deadline_s, REALTIME_DEADLINE_FRACTION * scenario.dt_s)
        deterministic = scenario.mode == "lockstep" and channel.is_perfect
        round_s = admm.step_deadline_s if deterministic else admm.round_timeout_s
        return AgentTiming(round_timeout_s=round_s, step_deadline_s=deadline_s)


def _status(status: str) -> ControlStatus:
    """The machine's status as a Control status (anything unknown counts as a fallback)."""
    return _CONTROL_STATUSES.get(status, "fallback")


def forced_collision_rows(machine: RobotAdmm, result: StepResult) -> int:
    """Collision rows whose committed share moved this robot off its nominal control.

    The first end of a row promises ``g.u_i >= t``, the second ``g.u_j <= t - b``
    (DESIGN.md §3); the row is counted when ``u_des`` breaks that promise.
    """
    count = 0
    for j, pair in machine.pairs.items():
        shares = result.shares.get(j)
        if shares is None:
            continue
        for row, share in zip(pair.rows, shares, strict=True):
            if row.kind != "collision":
                continue
            nominal = float(row.g @ result.u_des)
            if (nominal < share) if pair.first else (nominal > share - row.b):
                count += 1
    return count


class RobotNode:
    """One robot's timing and messages around its ADMM machine (no Zenoh in here)."""

    def __init__(self, robot_id: int, scenario: Scenario, *, channel: ChannelModel,
                 outbox: AgentOutbox, inbound: Inbound,
                 loop: asyncio.AbstractEventLoop) -> None:
        if not 0 <= robot_id < scenario.n_robots:
            raise ValueError(f"robot id {robot_id} is not in 0..{scenario.n_robots - 1}")
        self.robot = robot_id
        self.name = f"robot/{robot_id}"
        self.scenario = scenario
        self.mode = scenario.mode
        self.channel = channel
        self.outbox = outbox
        self.inbound = inbound
        self.loop = loop
        self.timing = AgentTiming.for_run(scenario, channel)
        self.machine = RobotAdmm(robot_id, scenario)
        self.stopped = asyncio.Event()
        self.stop_reason = ""
        self.sent = 0
        self.received = 0
        self.dropped = 0
        self._active_step: int | None = None
        self._last_control: Control | None = None
        self._step_t0 = 0.0
        self._round_timer: asyncio.TimerHandle | None = None
        self._deadline_timer: asyncio.TimerHandle | None = None
        self._seen_alive: set[str] = set()
        self.lost_robots: set[int] = set()

    # ------------------------------------------------------------------ inputs

    def on_tick_payload(self, payload: bytes) -> None:
        env = self.inbound.accept(payload, Tick.KIND)
        if env is None or self.stopped.is_set():
            return
        tick = env.body
        assert isinstance(tick, Tick)  # decode checked the kind
        if env.sender != "sim":
            self._reject(RejectReason.unknown_sender, f"tick from {env.sender!r}")
            return
        n, dim = self.scenario.n_robots, self.scenario.dim
        if tick.n_robots != n or tick.dim != dim or len(tick.p) != n * dim \
                or len(tick.v) != n * dim:
            self._reject(RejectReason.invalid_body,
                         f"tick {tick.step} does not fit {n} robots in {dim}D")
            return
        if self.mode == "realtime" and not tick.final:
            self._through_link("sim", tick, self._on_tick)
        else:
            self._on_tick(tick)

    def on_admm_payload(self, payload: bytes) -> None:
        env = self.inbound.accept(payload, ShareRound.KIND)
        if env is None or self.stopped.is_set():
            return
        msg = env.body
        assert isinstance(msg, ShareRound)
        if msg.dst != self.robot:
            return  # the sender's key carries its messages to every neighbour
        if env.sender != f"robot/{msg.src}" or msg.src == self.robot \
                or msg.src >= self.scenario.n_robots:
            self._reject(RejectReason.unknown_sender,
                         f"ADMM message from {env.sender!r} claims src {msg.src}")
            return
        self._through_link(f"robot/{msg.src}", msg, self._deliver)

    def on_command_payload(self, payload: bytes) -> None:
        env = self.inbound.accept(payload, Command.KIND)
        if env is None:
            return
        assert isinstance(env.body, Command)
        if env.body.name == "stop":
            self.stop(f"stop command from {env.sender}")

    def on_liveliness(self, key: str, alive: bool) -> None:
        parsed = keys.parse_alive(key)
        if parsed is None:
            return
        role, ident = parsed
        if role == "robot" and ident.isdigit() and int(ident) < self.scenario.n_robots:
            # A robot whose token went away is treated as a non-cooperative obstacle from the
            # next step on (the machine takes its rows whole), until its token is back.
            if alive:
                self.lost_robots.discard(int(ident))
            elif key in self._seen_alive:
                self.lost_robots.add(int(ident))
                logger.warning("robot %s left the run: no shared rows with it from now on",
                               ident)
        if alive:
            self._seen_alive.add(key)
        elif key in self._seen_alive and role in ("sim", "coordinator"):
            self.stop(f"{role} left the run")

    def stop(self, reason: str) -> None:
        if self.stopped.is_set():
            return
        self.stop_reason = reason
        self._cancel_timers()
        self.stopped.set()

    # ------------------------------------------------------------------ plumbing

    def _reject(self, reason: RejectReason, detail: str) -> None:
        self.inbound.reject(Rejection(reason, detail))

    def _through_link(self, src: str, item: _T, deliver: Callable[[_T], None]) -> None:
        """Apply the channel model of ``src -> self`` to one decoded message."""
        latency_s = self.channel.link(src, self.name).transmit()
        if latency_s is None:
            self.dropped += 1
        elif latency_s > 0.0:
            self.loop.call_later(latency_s, deliver, item)
        else:
            deliver(item)  # not call_soon: keeps Zenoh's arrival order, as the in-memory bus

    def _send(self, messages: list[ShareRound]) -> None:
        for msg in messages:
            self.outbox.admm(msg)
        self.sent += len(messages)

    def _cancel_timers(self) -> None:
        for timer in (self._round_timer, self._deadline_timer):
            if timer is not None:
                timer.cancel()
        self._round_timer = self._deadline_timer = None

    # ------------------------------------------------------------------ the step

    def _on_tick(self, tick: Tick) -> None:
        if self.stopped.is_set():
            return
        if tick.final:
            self.stop(f"final tick {tick.step}")
            return
        self.received += 1
        step = tick.step
        if step == self._active_step:
            return  # the sim re-published the tick of the step in progress
        last = self._last_control
        if last is not None and step <= last.step:
            if step == last.step and self.mode == "lockstep":
                # The sim re-publishes a tick while controls are missing (start-up races).
                self.outbox.control(last)
                self.sent += 1
            return
        if self._active_step is not None:
            if step < self._active_step:
                return  # a delayed old tick
            self._finish_step()  # real time: the next tick came first; this control is late
        self._active_step = step
        self._step_t0 = time.perf_counter()
        out = self.machine.begin_step(step, tick.t_s, tick.positions(), tick.velocities(),
                                      uncooperative=sorted(self.lost_robots))
        self._deadline_timer = self.loop.call_later(self.timing.step_deadline_s,
                                                    self._on_deadline, step)
        self._send(out)
        self._progress(before=-2)

    def _deliver(self, msg: ShareRound) -> None:
        if self.stopped.is_set():
            return
        self.received += 1
        machine = self.machine
        before = machine.round
        self._send(machine.on_message(msg))  # after commit this may still answer "done"
        if self._active_step is not None and self._active_step == machine.step:
            self._progress(before)

    def _progress(self, before: int) -> None:
        """After the machine moved: commit when its rounds are over, else re-arm the round
        timeout when a new round started (as ``InMemoryBus._arm``)."""
        machine = self.machine
        if machine.finished:
            self._finish_step()
        elif machine.round != before:
            if self._round_timer is not None:
                self._round_timer.cancel()
            self._round_timer = self.loop.call_later(
                self.timing.round_timeout_s, self._on_round_timeout, machine.step, machine.round)

    def _on_round_timeout(self, step: int, round_index: int) -> None:
        self._round_timer = None
        machine = self.machine
        if self._active_step != step or machine.finished or self.stopped.is_set():
            return
        before = machine.round
        self._send(machine.on_round_timeout(round_index))
        self._progress(before)

    def _on_deadline(self, step: int) -> None:
        self._deadline_timer = None
        if self._active_step == step and not self.stopped.is_set():
            self._finish_step()

    def _finish_step(self) -> None:
        self._cancel_timers()
        machine = self.machine
        if not machine.finished:
            machine.abort()
        result = machine.commit()
        self._active_step = None
        control = Control(step=result.step, robot=self.robot, u=pack(result.u),
                          u_des=pack(result.u_des), status=_status(result.status))
        self._last_control = control
        self.outbox.control(control)
        self.sent += 1
        self.outbox.telemetry(self._telemetry(result))

    def _telemetry(self, result: StepResult) -> Telemetry:
        finite = bool(np.all(np.isfinite(result.u)))
        return Telemetry(
            step=result.step, robot=self.robot, rounds=max(result.rounds, 0),
            primal_residual_mps2=result.primal_residual_mps2,
            dual_residual_mps2=result.dual_residual_mps2,
            solve_time_s=result.solve_time_s,
            step_time_s=time.perf_counter() - self._step_t0,
            active_collision_rows=forced_collision_rows(self.machine, result),
            infeasible=result.status == "infeasible" or not finite,
            fallback=_status(result.status) in ("fallback", "brake"),
            messages_sent=self.sent, messages_received=self.received,
            messages_dropped_injected=self.dropped,
            messages_rejected=self.inbound.rejected,
        )


# --------------------------------------------------------------------------- Zenoh wiring


class ZenohAgentOutbox:
    """Publishes a robot's messages on its own keys."""

    def __init__(self, endpoint: ZenohEndpoint, run: str, robot_id: int,
                 outbound: Outbound) -> None:
        self._out = outbound
        self._admm = endpoint.publisher(keys.robot_admm(run, robot_id))
        self._control = endpoint.publisher(keys.robot_control(run, robot_id))
        self._telemetry = endpoint.publisher(keys.robot_telemetry(run, robot_id))

    def admm(self, message: ShareRound) -> None:
        self._admm.put(self._out.encode(message), attachment=dst_tag(message.dst))

    def control(self, message: Control) -> None:
        self._control.put(self._out.encode(message))

    def telemetry(self, message: Telemetry) -> None:
        self._telemetry.put(self._out.encode(message))


async def run_agent(robot_id: int, scenario: Scenario, *, run: str, connect: str,
                    key: bytes | None) -> str:
    """Run one robot until it stops; returns why it stopped. ``scenario`` has the CLI
    overrides applied (``sim.options.effective_scenario``)."""
    loop = asyncio.get_running_loop()
    signals = SignalLatch(loop)
    try:
        endpoint = ZenohEndpoint.open(client_config(connect), loop)
        try:
            return await _serve(robot_id, scenario, run, key, endpoint, signals)
        finally:
            endpoint.close()
    finally:
        signals.restore()


async def _serve(robot_id: int, scenario: Scenario, run: str, key: bytes | None,
                 endpoint: ZenohEndpoint, signals: SignalLatch) -> str:
    n = scenario.n_robots
    senders = ["sim", "coordinator", *(f"robot/{j}" for j in range(n))]
    outbox = ZenohAgentOutbox(endpoint, run, robot_id, Outbound(f"robot/{robot_id}", key=key))
    node = RobotNode(robot_id, scenario, channel=ChannelModel(scenario.network, scenario.seed),
                     outbox=outbox,
                     inbound=Inbound(f"robot/{robot_id}", key=key, senders=senders),
                     loop=asyncio.get_running_loop())
    signals.forward_to(node.stop)
    # Subscribers first, token last: whoever sees the token can reach this robot.
    endpoint.subscribe(keys.sim_tick(run), node.on_tick_payload)
    for j in range(n):
        if j != robot_id:  # every other robot shares a collision row with this one
            endpoint.subscribe(keys.robot_admm(run, j), node.on_admm_payload,
                               only_tag=dst_tag(robot_id))
    endpoint.subscribe(keys.command(run, "stop"), node.on_command_payload)
    endpoint.watch_liveliness(keys.all_alive(run), node.on_liveliness)
    endpoint.declare_token(keys.alive(run, "robot", robot_id))
    logger.info("robot %d up (round timeout %.3f s, step deadline %.3f s)", robot_id,
                node.timing.round_timeout_s, node.timing.step_deadline_s)
    await node.stopped.wait()
    logger.info("robot %d stopping: %s (sent %d, received %d, dropped %d, rejected %d)",
                robot_id, node.stop_reason, node.sent, node.received, node.dropped,
                node.inbound.rejected)
    return node.stop_reason
