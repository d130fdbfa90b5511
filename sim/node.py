"""The world: the asyncio + Zenoh shell that owns the clock and the robots' states.

``SimNode`` knows nothing about Zenoh: controls come in as payload bytes, ticks go out through
a ``SimOutbox``. ``run_sim`` wires it to a Zenoh session.

It waits until every robot's liveliness token is present, then publishes tick 0 (all states;
``u_applied`` is the control applied over the previous step, empty at step 0).

- Lock-step (default, deterministic): the sim integrates step k (``zoh_step``) once all N
  controls of step k arrived, then publishes tick k+1. If a control is still missing after
  ``LOCKSTEP_DEADLINE_FACTOR * step_deadline_s`` (robots abort their rounds at
  ``step_deadline_s`` and then commit, the rest covers commit and transport) the sim goes on
  and holds that robot's last applied control (zero before its first one). While controls are
  missing and none arrived for ``republish_s``, the current tick is re-published: a robot
  whose subscription was not routed yet when it was first sent (start-up race) gets it again,
  and a robot that already committed answers with its cached control.
- Real time: tick k goes out at wall-clock ``t0 + k dt``; at ``t0 + (k+1) dt`` step k is
  integrated with the controls of step k that arrived by then. A control that misses its tick
  is not applied: the robot's last applied control is held.

Faults: the channel model is applied to controls (link ``robot/i -> sim``) in real time only;
lock-step keeps ticks and controls reliable, as ``coordinator.inmemory`` does.

After ``scenario.steps`` steps it publishes the final tick (``final=True``, step = steps,
the last state) and waits up to ``linger_s`` for the robots' tokens to go (re-publishing the
final tick meanwhile), then exits. It stops early on SIGINT/SIGTERM, a ``cmd/stop`` command,
or when the coordinator's token goes away after it was seen.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Protocol, TypeVar

import numpy as np
from numpy.typing import NDArray

from protocol import keys
from protocol.codec import Rejection, RejectReason
from protocol.messages import Command, Control, Tick, pack
from protocol.scenario import Scenario
from protocol.transport import Inbound, Outbound, SignalLatch, ZenohEndpoint, client_config
from sim.channel import ChannelModel
from sim.dynamics import zoh_step

logger = logging.getLogger("safeform.sim")

FloatArray = NDArray[np.float64]
LOCKSTEP_DEADLINE_FACTOR = 2.0
REPUBLISH_S = 0.25
LINGER_S = 2.0
EXIT_STOPPED = 3  # process exit status when stopped before the end
_T = TypeVar("_T")


class SimOutbox(Protocol):
    def tick(self, message: Tick) -> None: ...


@dataclass(slots=True)
class SimCounters:
    """``sent``: link transmissions of ticks (one per robot per publication); ``received``:
    controls delivered after fault injection; ``held``: (step, robot) pairs integrated with a
    held control; ``late``: controls that came after their step was integrated."""

    ticks_published: int = 0
    sent: int = 0
    received: int = 0
    dropped_injected: int = 0
    rejected: int = 0
    held: int = 0
    late: int = 0
    republished: int = 0


async def _wait(event: asyncio.Event, timeout_s: float) -> bool:
    """Whether ``event`` got set within ``timeout_s``."""
    if event.is_set():
        return True
    try:
        await asyncio.wait_for(event.wait(), max(timeout_s, 0.0))
    except TimeoutError:
        return False
    return True


class SimNode:
    """Clock, world state and control collection (no Zenoh in here)."""

    def __init__(self, scenario: Scenario, *, channel: ChannelModel, outbox: SimOutbox,
                 inbound: Inbound, loop: asyncio.AbstractEventLoop,
                 republish_s: float = REPUBLISH_S, linger_s: float = LINGER_S) -> None:
        self.scenario = scenario
        self.n = scenario.n_robots
        self.dim = scenario.dim
        self.mode = scenario.mode
        self.channel = channel
        self.outbox = outbox
        self.inbound = inbound
        self.loop = loop
        self.republish_s = republish_s
        self.linger_s = linger_s
        self.lockstep_deadline_s = LOCKSTEP_DEADLINE_FACTOR * scenario.admm.step_deadline_s
        self.counters = SimCounters()
        self.stopping = asyncio.Event()
        self.stop_reason = ""
        self._wake = asyncio.Event()  # a control arrived, or stop
        self._robots_changed = asyncio.Event()
        self._robots_alive: set[int] = set()
        self._seen_alive: set[str] = set()
        self._step = -1  # the step whose controls are being collected
        self._controls: dict[int, Control] = {}
        self._tick: Tick | None = None

    # ------------------------------------------------------------------ inputs

    def on_control_payload(self, payload: bytes) -> None:
        env = self.inbound.accept(payload, Control.KIND)
        if env is None:
            return
        ctl = env.body
        assert isinstance(ctl, Control)
        if ctl.robot >= self.n or env.sender != f"robot/{ctl.robot}":
            self._reject(RejectReason.unknown_sender,
                         f"control from {env.sender!r} for robot {ctl.robot}")
            return
        if len(ctl.u) != self.dim or not all(math.isfinite(x) for x in ctl.u):
            self._reject(RejectReason.invalid_body,
                         f"control of robot {ctl.robot} is not {self.dim} finite numbers")
            return
        if self.mode == "realtime":
            self._through_link(f"robot/{ctl.robot}", ctl, self._take_control)
        else:
            self._take_control(ctl)

    def on_command_payload(self, payload: bytes) -> None:
        env = self.inbound.accept(payload, Command.KIND)
        if env is not None and isinstance(env.body, Command) and env.body.name == "stop":
            self.stop(f"stop command from {env.sender}")

    def on_liveliness(self, key: str, alive: bool) -> None:
        parsed = keys.parse_alive(key)
        if parsed is None:
            return
        role, ident = parsed
        if alive:
            self._seen_alive.add(key)
        if role == "robot" and ident.isdigit() and int(ident) < self.n:
            robot = int(ident)
            if alive:
                self._robots_alive.add(robot)
            else:
                self._robots_alive.discard(robot)
                if key in self._seen_alive and self._tick is not None and not self._tick.final:
                    logger.warning("robot %d left the run at step %d", robot, self._step)
            self._robots_changed.set()
        elif role == "coordinator" and not alive and key in self._seen_alive:
            self.stop("coordinator left the run")

    def stop(self, reason: str) -> None:
        if not self.stopping.is_set():
            self.stop_reason = reason
            self.stopping.set()
            self._wake.set()
            self._robots_changed.set()

    # ------------------------------------------------------------------ plumbing

    def _reject(self, reason: RejectReason, detail: str) -> None:
        self.inbound.reject(Rejection(reason, detail))

    def _through_link(self, src: str, item: _T, deliver: Callable[[_T], None]) -> None:
        latency_s = self.channel.link(src, "sim").transmit()
        if latency_s is None:
            self.counters.dropped_injected += 1
        elif latency_s > 0.0:
            self.loop.call_later(latency_s, deliver, item)
        else:
            deliver(item)

    def _take_control(self, ctl: Control) -> None:
        if ctl.step != self._step:
            if ctl.step < self._step:
                self.counters.late += 1  # real time: missed its tick; lock-step: a repeat
            return
        if ctl.robot in self._controls:
            return  # a repeat answering a re-published tick
        self._controls[ctl.robot] = ctl
        self.counters.received += 1
        self._wake.set()

    def _publish(self, tick: Tick) -> None:
        self._tick = tick
        self.outbox.tick(tick)
        self.counters.ticks_published += 1
        self.counters.sent += self.n

    # ------------------------------------------------------------------ the clock

    async def wait_for_robots(self) -> bool:
        """Until every robot's token is present; False if stopped first."""
        while len(self._robots_alive) < self.n and not self.stopping.is_set():
            self._robots_changed.clear()
            await self._robots_changed.wait()
        return not self.stopping.is_set()

    async def run(self) -> str:
        """Run the whole scenario; returns why it ended (``completed`` or the stop reason)."""
        if not await self.wait_for_robots():
            return self.stop_reason
        logger.info("all %d robots present: starting (%s, %d steps)", self.n, self.mode,
                    self.scenario.steps)
        sc = self.scenario
        dt = sc.dt_s
        p, v = sc.initial_state()
        u_held = np.zeros((self.n, self.dim))
        u_applied: FloatArray | None = None
        t0 = self.loop.time()
        for k in range(sc.steps):
            self._step, self._controls = k, {}
            self._publish(self._make_tick(k, p, v, u_applied))
            if self.mode == "lockstep":
                await self._collect_lockstep(k)
            else:
                await _wait(self.stopping, t0 + (k + 1) * dt - self.loop.time())
            if self.stopping.is_set():
                return self.stop_reason
            u_applied = self._controls_for_step(k, u_held)
            u_held = u_applied
            p, v = zoh_step(p, v, u_applied, dt)
        self._step = sc.steps
        final = self._make_tick(sc.steps, p, v, u_applied, final=True)
        self._publish(final)
        await self._linger(final)
        return "completed"

    def _make_tick(self, step: int, p: FloatArray, v: FloatArray, u_applied: FloatArray | None,
                   final: bool = False) -> Tick:
        # t_s = k dt exactly as the in-memory runner (no accumulated sum).
        return Tick(step=step, t_s=step * self.scenario.dt_s, n_robots=self.n, dim=self.dim,
                    p=pack(p), v=pack(v), u_applied=() if u_applied is None else pack(u_applied),
                    final=final)

    async def _collect_lockstep(self, step: int) -> None:
        deadline = self.loop.time() + self.lockstep_deadline_s
        while len(self._controls) < self.n and not self.stopping.is_set():
            remaining = deadline - self.loop.time()
            if remaining <= 0.0:
                missing = sorted(set(range(self.n)) - set(self._controls))
                logger.warning("step %d: no control from robots %s by the deadline; holding "
                               "their last controls", step, missing)
                return
            self._wake.clear()
            if not await _wait(self._wake, min(remaining, self.republish_s)) \
                    and self._tick is not None and len(self._controls) < self.n:
                self.counters.republished += 1
                self._publish(self._tick)

    def _controls_for_step(self, step: int, u_held: FloatArray) -> FloatArray:
        """Step ``step``'s controls (N, dim): the arrived ones, the held ones elsewhere."""
        u = u_held.copy()
        for robot in range(self.n):
            ctl = self._controls.get(robot)
            if ctl is None:
                self.counters.held += 1
            else:
                u[robot] = np.asarray(ctl.u, dtype=np.float64)
        return u

    async def _linger(self, final: Tick) -> None:
        """After the final tick: give the robots time to see it and leave."""
        deadline = self.loop.time() + self.linger_s
        while self._robots_alive and not self.stopping.is_set():
            remaining = deadline - self.loop.time()
            if remaining <= 0.0:
                logger.warning("robots %s still present after the final tick",
                               sorted(self._robots_alive))
                return
            self._robots_changed.clear()
            if not await _wait(self._robots_changed, min(remaining, self.republish_s)):
                self._publish(final)

    def stats(self) -> dict[str, int]:
        out = asdict(self.counters)
        out["rejected"] = self.inbound.rejected
        return out


# --------------------------------------------------------------------------- Zenoh wiring


class ZenohSimOutbox:
    def __init__(self, endpoint: ZenohEndpoint, run: str, outbound: Outbound) -> None:
        self._out = outbound
        self._tick = endpoint.publisher(keys.sim_tick(run))

    def tick(self, message: Tick) -> None:
        self._tick.put(self._out.encode(message))


async def run_sim(scenario: Scenario, *, run: str, connect: str, key: bytes | None,
                  stats_path: Path | None = None) -> str:
    """Run the world until the scenario ends or a stop; returns why it ended. ``scenario``
    has the CLI overrides applied. With ``stats_path``, writes the counters there as JSON."""
    loop = asyncio.get_running_loop()
    signals = SignalLatch(loop)
    try:
        endpoint = ZenohEndpoint.open(client_config(connect), loop)
        try:
            senders = ["coordinator", *(f"robot/{i}" for i in range(scenario.n_robots))]
            node = SimNode(scenario, channel=ChannelModel(scenario.network, scenario.seed),
                           outbox=ZenohSimOutbox(endpoint, run, Outbound("sim", key=key)),
                           inbound=Inbound("sim", key=key, senders=senders), loop=loop)
            signals.forward_to(node.stop)
            endpoint.subscribe(keys.all_robots(run, "control"), node.on_control_payload)
            endpoint.subscribe(keys.command(run, "stop"), node.on_command_payload)
            endpoint.watch_liveliness(keys.all_alive(run), node.on_liveliness)
            endpoint.declare_token(keys.alive(run, "sim", 0))
            reason = await node.run()
            stats = node.stats()
            logger.info("sim ending: %s; %s", reason, stats)
            if stats_path is not None:
                stats_path.write_text(json.dumps({"exit": reason, **stats}, indent=2) + "\n")
            return reason
        finally:
            endpoint.close()
    finally:
        signals.restore()
