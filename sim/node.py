"""The sim process: the asyncio + Zenoh shell around the world's rules (``sim.world``).

``SimNode`` knows nothing about Zenoh: controls come in as payload bytes, ticks go out through
a ``SimOutbox``. ``run_sim`` wires it to a Zenoh session. What the world does with the
controls (lock-step collection and its deadline, the real-time latch and age bound, braking,
refused controls, the disturbance, checkpoints) is ``sim.world.SimWorld``, the same machine
the in-memory reference drives; this module decodes and authenticates, keeps the one timer,
publishes and writes files.

It waits until every robot's liveliness token is present (at most ``startup_timeout_s``), then
starts the world: tick 0 (all states; ``u_applied`` is the control applied over the previous
step, empty at step 0). Every tick goes out in full on ``keys.sim_tick`` (the coordinator
records it) and as one sensor sample per robot on ``keys.sim_sensor``
(``Tick.sensor_sample``: that robot's own state, what its own sensors measure). The sim hands
no robot another robot's state and decides nothing for the robots: they exchange their states
themselves (``agent.peers``). Lock-step: while controls are missing and none arrived for
``republish_s``, the current tick is re-published: a robot whose subscription was not routed
yet when it was first sent (start-up race, or a restarted robot) gets it again, and a robot
that already committed answers with its cached control. Real time: the world's timer is the
next tick boundary on the event loop's clock.

Authenticity: a control is taken only from the robot whose key it came on, with the matching
``robot`` field (``protocol.keys.owners_of``); anything else is rejected and counted. These
checks run before the replay window records the message (``Inbound.accept(check=)``), so a
rejected control never moves it. A control of the current step that its robot did send (a
signed run: its mac checks out) but that fails its checks (non-finite numbers, wrong shape) is
*refused*: the world brakes that robot for the step instead of waiting (``SimWorld.refuse``).
Without a run key a refused control proves nothing (anyone can claim to be robot 3), and a
message that fails a check must not change the run, so it is only counted; the world then waits
for a valid control up to the deadline.

Checkpoints: with ``checkpoint_path`` the sim writes ``sim.checkpoint`` before publishing each
tick, so a restarted sim (``resume=``) goes on from the last tick the robots may have seen,
with the same state, latched controls and counters. Robots that lost the sim brake to rest
when its ticks come back (``agent.node``).

After the final tick it waits up to ``linger_s`` for the robots' tokens to go (re-publishing
the final tick meanwhile), then exits. It stops early on SIGINT/SIGTERM, a ``cmd/stop``
command from the coordinator, or when the coordinator's token goes away after it was seen and
stays away for ``ORPHAN_GRACE_S`` (a lease that lapsed on an overloaded machine comes back).
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
from dataclasses import asdict, replace
from pathlib import Path
from typing import Protocol

from protocol import keys, zconfig
from protocol.channel import ChannelModel
from protocol.codec import Envelope, Rejection, RejectReason
from protocol.messages import Command, Control, Tick
from protocol.scenario import Scenario
from protocol.sensing import Sensors
from protocol.transport import Inbound, Outbound, SignalLatch, ZenohEndpoint, client_config
from sim import checkpoint as ckpt
from sim.age import AgeBound
from sim.latch import SimCounters
from sim.world import (
    FAILED_PREFIX,
    LOCKSTEP_DEADLINE_FACTOR,
    MISSED_STEPS_LIMIT,
    REFUSED_STEPS_LIMIT,
    Publish,
    SimWorld,
)

__all__ = ["EXIT_FAILED", "EXIT_STOPPED", "FAILED_PREFIX", "LOCKSTEP_DEADLINE_FACTOR",
           "MISSED_STEPS_LIMIT", "REFUSED_STEPS_LIMIT", "SimNode", "SimOutbox", "run_sim"]

logger = logging.getLogger("safeform.sim")

REPUBLISH_S = 0.25
LINGER_S = 2.0
ORPHAN_GRACE_S = 5.0
# Every robot's token within this long, or the sim gives up: 50 robot processes spawned on a
# loaded 2-core machine took about a minute to come up.
STARTUP_TIMEOUT_S = 300.0
EXIT_STOPPED = 3  # process exit status when stopped before the end
EXIT_FAILED = 1  # process exit status when the sim ended the run on an error of its own
_REFUSED_REASONS = (RejectReason.non_finite, RejectReason.invalid_body)


class SimOutbox(Protocol):
    def tick(self, message: Tick) -> None:
        """Publish the full tick (for the coordinator) and each robot's sensor sample of it."""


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
    """The world's IO: decoding, liveliness, the timer, publication, files (no Zenoh here)."""

    def __init__(self, scenario: Scenario, *, channel: ChannelModel, outbox: SimOutbox,
                 inbound: Inbound, loop: asyncio.AbstractEventLoop, run: str = "",
                 republish_s: float = REPUBLISH_S, linger_s: float = LINGER_S,
                 checkpoint_path: Path | None = None,
                 resume: ckpt.Checkpoint | None = None,
                 orphan_grace_s: float = ORPHAN_GRACE_S,
                 startup_timeout_s: float = STARTUP_TIMEOUT_S) -> None:
        self.scenario = scenario
        self.run_id = run
        self.n = scenario.n_robots
        self.dim = scenario.dim
        self.mode = scenario.mode
        self.world = SimWorld(scenario, channel=channel, run=run, resume=resume)
        self.outbox = outbox
        self.inbound = inbound
        self.loop = loop
        self.republish_s = republish_s
        self.linger_s = linger_s
        self.checkpoint_path = checkpoint_path
        self.stopping = asyncio.Event()
        self.stop_reason = ""
        self._wake = asyncio.Event()  # an input reached the world, or stop
        self._robots_changed = asyncio.Event()
        self._seen_alive: set[str] = set()
        self._orphan_timer: asyncio.TimerHandle | None = None
        self.orphan_grace_s = orphan_grace_s
        self.startup_timeout_s = startup_timeout_s

    @property
    def counters(self) -> SimCounters:
        return self.world.counters

    @property
    def age(self) -> AgeBound:
        return self.world.age

    @property
    def lockstep_deadline_s(self) -> float:
        """How long a lock-step step waits for its controls (s; settable, as the world's)."""
        return self.world.lockstep_deadline_s

    @lockstep_deadline_s.setter
    def lockstep_deadline_s(self, value_s: float) -> None:
        self.world.lockstep_deadline_s = value_s

    # ------------------------------------------------------------------ inputs

    def on_control_payload(self, payload: bytes, key: str | None = None) -> None:
        """A payload from a robot's control key (``key``: the key it came on, when known)."""
        owners = keys.owners_of(self.run_id, key) if key is not None else None

        def check(env: Envelope) -> Rejection | None:
            ctl = env.body
            if not isinstance(ctl, Control):
                return Rejection(RejectReason.wrong_kind, f"{env.kind} on a control key")
            if ctl.robot >= self.n or env.sender != f"robot/{ctl.robot}" \
                    or (owners is not None and env.sender not in owners):
                return Rejection(RejectReason.unknown_sender,
                                 f"control from {env.sender!r} for robot {ctl.robot} on {key!r}")
            if len(ctl.u) != self.dim:  # finite numbers: the codec checked them
                return Rejection(RejectReason.invalid_body, f"control of robot {ctl.robot} is "
                                 f"not {self.dim} numbers", env.sender, ctl.step)
            return None

        env = self.inbound.accept(payload, Control.KIND, check=check)
        if env is None:
            self._maybe_refused(self.inbound.last_rejection, owners)
            return
        ctl = env.body
        assert isinstance(ctl, Control)
        taken = self.counters.received
        self.world.receive_control(ctl, self.loop.time())
        # Real time: the world's timer may be sooner now. Lock-step: only a control the world
        # took is progress; a repeat answering a re-published tick does not put off the next.
        if self.mode == "realtime" or self.counters.received != taken:
            self._wake.set()

    def _maybe_refused(self, rejection: Rejection | None,
                       owners: tuple[str, ...] | None) -> None:
        """A control its robot sent (signed) that failed its checks: the world's refusal."""
        if self.inbound.key is None:
            return  # unsigned: the sender is only what the payload claims
        if rejection is None or rejection.reason not in _REFUSED_REASONS \
                or rejection.step is None or rejection.sender is None \
                or not rejection.sender.startswith("robot/"):
            return
        if owners is not None and rejection.sender not in owners:
            return  # claims to be another robot's: no reason to stop waiting for that one
        ident = rejection.sender.removeprefix("robot/")
        if not ident.isdigit():
            return
        self.world.refuse(int(ident), rejection.step, rejection.reason, rejection.detail,
                          self.loop.time())
        self._wake.set()

    def on_control_sample(self, key: str, payload: bytes, _t_recv_ns: int) -> None:
        self.on_control_payload(payload, key)

    def on_command_payload(self, payload: bytes) -> None:
        env = self.inbound.accept(payload, Command.KIND)
        if env is None or not isinstance(env.body, Command):
            return
        if env.sender not in keys.COMMAND_SENDERS:
            self.inbound.reject(Rejection(RejectReason.unknown_sender,
                                          f"command from {env.sender!r}"))
            return
        if env.body.name == "stop":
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
            tick = self.world.tick
            if alive:
                if robot not in self.world.alive and tick is not None:
                    logger.info("robot %d (re)joined at step %d; its controls are taken "
                                "from the next tick on", robot, self.world.step)
            elif key in self._seen_alive and tick is not None and not tick.final:
                logger.warning("robot %d left the run at step %d: braking it until it "
                               "is back", robot, max(self.world.step, 0))
            self.world.robot_alive(robot, alive, self.loop.time())
            self._robots_changed.set()
            self._wake.set()
        elif role == "coordinator" and alive and self._orphan_timer is not None:
            self._orphan_timer.cancel()
            self._orphan_timer = None
        elif role == "coordinator" and not alive and key in self._seen_alive \
                and self._orphan_timer is None:
            self._orphan_timer = self.loop.call_later(self.orphan_grace_s, self.stop,
                                                      "coordinator left the run")

    def stop(self, reason: str) -> None:
        if not self.stopping.is_set():
            self.stop_reason = reason
            self.stopping.set()
            self._wake.set()
            self._robots_changed.set()

    # ------------------------------------------------------------------ outputs

    def _flush(self) -> None:
        """Carry out what the world asked for: a checkpoint, then its tick."""
        for out in self.world.take_outputs():
            if isinstance(out, Publish):
                if out.checkpoint is not None:
                    self._checkpoint(out.checkpoint)
                self.outbox.tick(out.tick)

    def _resend(self, *, republished: bool) -> None:
        tick = self.world.resend(republished=republished)
        if tick is not None:
            self.outbox.tick(tick)

    def _checkpoint(self, cp: ckpt.Checkpoint) -> None:
        if self.checkpoint_path is None:
            return
        counters = {**cp.counters, "rejected": cp.counters["rejected"] + self.inbound.rejected}
        try:
            ckpt.write_atomic(self.checkpoint_path, ckpt.to_json(replace(cp, counters=counters)))
        except OSError as err:  # a full disk must not stop the world; say so once a step
            logger.warning("step %d: cannot write the checkpoint: %s", cp.step, err)

    # ------------------------------------------------------------------ the clock

    async def wait_for_robots(self) -> bool:
        """Until every robot's token is present; False if stopped first, or if they are not
        all there within ``startup_timeout_s`` (the sim then stops, naming the missing ones:
        no process waits without a bound)."""
        deadline = self.loop.time() + self.startup_timeout_s
        while len(self.world.alive) < self.n and not self.stopping.is_set():
            self._robots_changed.clear()
            if not await _wait(self._robots_changed, deadline - self.loop.time()):
                missing = sorted(set(range(self.n)) - self.world.alive)
                self.stop(f"robots {missing} did not join within {self.startup_timeout_s:g} s")
        return not self.stopping.is_set()

    async def run(self) -> str:
        """Run the whole scenario; returns why it ended (``completed`` or the stop reason)."""
        if not await self.wait_for_robots():
            return self.stop_reason
        world = self.world
        world.start(self.loop.time())
        self._flush()
        lockstep = self.mode == "lockstep"
        while not world.finished and not self.stopping.is_set():
            timer = world.get_timer()
            wait_s = math.inf if timer is None else timer - self.loop.time()
            if lockstep:
                wait_s = min(wait_s, self.republish_s)
            self._wake.clear()
            woke = await _wait(self._wake, wait_s)
            timer = world.get_timer()
            if timer is not None and self.loop.time() >= timer:
                world.handle_timer(self.loop.time())
            elif lockstep and not woke and world.missing():
                self._resend(republished=True)
            self._flush()
        if self.stopping.is_set():
            return self.stop_reason
        if world.end_reason.startswith(FAILED_PREFIX):
            self.stop(world.end_reason)
            return self.stop_reason
        await self._linger()
        return "completed"

    async def _linger(self) -> None:
        """After the final tick: give the robots time to see it and leave (real time: the
        world still takes, and counts, the controls that come meanwhile)."""
        deadline = self.loop.time() + self.linger_s
        while self.world.alive and not self.stopping.is_set():
            remaining = deadline - self.loop.time()
            if remaining <= 0.0:
                logger.warning("robots %s still present after the final tick",
                               sorted(self.world.alive))
                return
            self._robots_changed.clear()
            if not await _wait(self._robots_changed, min(remaining, self.republish_s)):
                self._resend(republished=False)
            self.world.handle_timer(self.loop.time())

    def stats(self) -> dict[str, int]:
        out = asdict(self.counters)
        out["rejected"] = self.counters.rejected + self.inbound.rejected
        return out


# --------------------------------------------------------------------------- Zenoh wiring


class ZenohSimOutbox:
    def __init__(self, endpoint: ZenohEndpoint, run: str, outbound: Outbound,
                 sensors: Sensors) -> None:
        self._out = outbound
        self._tick = endpoint.publisher(keys.sim_tick(run))
        self._model = sensors
        self._sensors = [endpoint.publisher(keys.sim_sensor(run, i))
                         for i in range(len(sensors.ranges_m))]

    def tick(self, message: Tick) -> None:
        self._tick.put(self._out.encode(message))
        for robot, pub in enumerate(self._sensors):
            pub.put(self._out.encode(self._model.sample(message, robot)))


async def run_sim(scenario: Scenario, *, run: str, connect: str, key: bytes | None,
                  stats_path: Path | None = None, checkpoint_path: Path | None = None,
                  resume: ckpt.Checkpoint | None = None,
                  zenoh_user: zconfig.JsonDict | None = None) -> str:
    """Run the world until the scenario ends or a stop; returns why it ended. ``scenario``
    has the CLI overrides applied. With ``stats_path``, writes the counters there as JSON."""
    loop = asyncio.get_running_loop()
    signals = SignalLatch(loop)
    try:
        endpoint = ZenohEndpoint.open(client_config(connect, zenoh_user), loop)
        try:
            senders = [*keys.COMMAND_SENDERS,
                       *(f"robot/{i}" for i in range(scenario.n_robots))]
            node = SimNode(scenario, channel=ChannelModel(scenario.network, scenario.seed),
                           outbox=ZenohSimOutbox(endpoint, run, Outbound("sim", key=key),
                                                 Sensors(scenario.obstacles,
                                                         scenario.fleet().sensing_range_m)),
                           inbound=Inbound("sim", key=key, senders=senders), loop=loop,
                           run=run, checkpoint_path=checkpoint_path, resume=resume)
            signals.forward_to(node.stop)
            endpoint.subscribe_keyed(keys.all_robots(run, "control"), node.on_control_sample)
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
