"""One robot: the asyncio + Zenoh shell around ``agent.step.RobotStep``.

Everything a robot decides (sensor samples, the others' states, rounds, timeouts, deadlines,
missed samples, lost neighbours, the sim's silence, the rest brake, fault injection on its
receiving links) is in the sans-IO machine ``agent.step.RobotStep``; the in-memory runner
drives the same machine. This shell only

- decodes and authenticates payloads: sensor samples (this robot's own state) are taken from
  ``sim`` only and only when they fit (``sensor_problem``), another robot's state only from
  that robot on its own key, commands from the coordinator or the operator only, and an ADMM
  bundle only when it came on its sender's own key, its ``src`` is that sender and the key
  names exactly its destinations, this robot among them; anything else is rejected and
  counted
  (``protocol.transport.Inbound``), never passed on. These checks run before the replay
  window records the envelope (``Inbound.accept(check=)``), so a message that fails one never
  moves the window;
- hands each accepted message to the machine with the loop's clock as ``now``;
- publishes what the machine wants sent (``AgentOutbox``);
- holds exactly one timer, re-armed after every input at ``RobotStep.get_timer()``.

``run_agent`` wires it to a Zenoh session (``run_agents``: several robots on one session, in
one process). Stops on a final tick, a ``cmd/stop`` command, SIGINT/SIGTERM, or the machine's
orphan watch (the coordinator's token gone for longer than its grace).
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import zenoh

from agent.admm import RobotAdmm
from agent.hearing import Cell, Hearing, PresenceToken, Subscriptions
from agent.step import ORPHAN_GRACE_S, RobotStep
from protocol import keys, zconfig
from protocol.arrays import FloatArray
from protocol.channel import ChannelModel
from protocol.codec import Envelope, Rejection, RejectReason
from protocol.messages import Command, Control, RobotState, ShareBundle, Telemetry, Tick
from protocol.scenario import Scenario
from protocol.transport import (
    Declared,
    Inbound,
    Outbound,
    SignalLatch,
    ZenohEndpoint,
    client_config,
)

logger = logging.getLogger("safeform.agent")


class AgentOutbox(Protocol):
    """Where a robot's messages go (Zenoh in a run, a list in a test)."""

    def admm(self, message: ShareBundle) -> None: ...
    def state(self, message: RobotState) -> None: ...
    def control(self, message: Control) -> None: ...
    def telemetry(self, message: Telemetry) -> None: ...
    def presence(self, token: PresenceToken) -> None: ...


_ADMM_PUBLISHERS_MAX = 256  # declared publishers kept per robot, one per destination set


def sensor_problem(tick: Tick, robot: int, scenario: Scenario) -> str | None:
    """Why ``tick`` cannot be robot ``robot``'s sensor sample (None: it can). It must be this
    robot's own sample (a full tick, or another robot's sample, is authentic sim content on
    the wrong key: a replay moved there) and hold one state of the run's dimension."""
    n, dim = scenario.n_robots, scenario.dim
    if tick.n_robots != n or tick.dim != dim:
        return f"does not fit {n} robots in {dim}D"
    if not tick.is_view:
        return f"is a full tick, not robot {robot}'s sensor sample"
    if tick.view_of != robot or tick.robots != (robot,):
        return f"is not robot {robot}'s own sample (robots {list(tick.robots)})"
    if len(tick.p) != dim or len(tick.v) != dim:
        return f"holds a state of the wrong size for {dim}D"
    return None


def state_problem(state: RobotState, sender: str, key_robot: int | None,
                  scenario: Scenario) -> Rejection | None:
    """Why a ``RobotState`` must be refused: it must come from the robot it describes, on that
    robot's key, with one state of the run's dimension (finite: the codec checked)."""
    if sender != f"robot/{state.robot}" or state.robot >= scenario.n_robots \
            or (key_robot is not None and key_robot != state.robot):
        return Rejection(RejectReason.unknown_sender, f"state of robot {state.robot} from "
                         f"{sender!r} on the key of robot {key_robot}")
    if len(state.p) != scenario.dim or len(state.v) != scenario.dim:
        return Rejection(RejectReason.invalid_body, f"state of robot {state.robot} is not "
                         f"{scenario.dim}D", sender, state.step)
    return None


def _check_command_sender(env: Envelope) -> Rejection | None:
    if env.sender not in keys.COMMAND_SENDERS:
        return Rejection(RejectReason.unknown_sender, f"command from {env.sender!r}")
    return None


class RobotNode:
    """One robot's payloads and clock around its step machine (no Zenoh in here)."""

    def __init__(self, robot_id: int, scenario: Scenario, *, channel: ChannelModel,
                 outbox: AgentOutbox, inbound: Inbound,
                 loop: asyncio.AbstractEventLoop, orphan_grace_s: float | None = None) -> None:
        self.robot = robot_id
        self.scenario = scenario
        self.outbox = outbox
        self.inbound = inbound
        self.loop = loop
        self.step = RobotStep(robot_id, scenario, channel=channel,
                              orphan_grace_s=ORPHAN_GRACE_S if orphan_grace_s is None
                              else orphan_grace_s,
                              rejected=lambda: self.inbound.rejected)
        self.stopped = asyncio.Event()
        # Called with this robot's own state of every sensor sample (its hearing follows it).
        self.on_own_sample: Callable[[int, FloatArray, FloatArray], None] | None = None
        self._timer: asyncio.TimerHandle | None = None
        self._timer_at: float | None = None

    @property
    def machine(self) -> RobotAdmm:
        """The ADMM machine of the step machine (tests and logs read it)."""
        return self.step.machine

    # ------------------------------------------------------------------ inputs

    def on_tick_payload(self, payload: bytes) -> None:
        if self.stopped.is_set():
            return
        env = self.inbound.accept(payload, Tick.KIND, check=self._check_tick)
        if env is None:
            return
        assert isinstance(env.body, Tick)  # decode checked the kind
        self.step.receive_tick(env.body, self.loop.time())
        if self.on_own_sample is not None and not env.body.final:
            # Its subscriptions follow it before it sends this step's control (lock-step: the
            # sim ticks the next step only after that control).
            self.on_own_sample(env.body.step, env.body.positions()[self.robot],
                               env.body.velocities()[self.robot])
        self._service()

    def _check_tick(self, env: Envelope) -> Rejection | None:
        tick = env.body
        assert isinstance(tick, Tick)
        if env.sender != "sim":
            return Rejection(RejectReason.unknown_sender, f"tick from {env.sender!r}")
        problem = sensor_problem(tick, self.robot, self.scenario)
        if problem is not None:  # finite numbers: the codec checked them
            return Rejection(RejectReason.invalid_body, f"tick {tick.step}: {problem}")
        return None

    def on_admm_payload(self, payload: bytes, key_robot: int | None = None,
                        key_dsts: tuple[int, ...] | None = None) -> None:
        """A bundle from robot ``key_robot``'s ADMM key naming ``key_dsts`` (None: the key is
        not known)."""
        if self.stopped.is_set():
            return

        def check(env: Envelope) -> Rejection | None:
            msg = env.body
            assert isinstance(msg, ShareBundle)
            if env.sender != f"robot/{msg.src}" or msg.src == self.robot \
                    or msg.src >= self.scenario.n_robots \
                    or (key_robot is not None and key_robot != msg.src):
                return Rejection(RejectReason.unknown_sender,
                                 f"ADMM bundle from {env.sender!r} claims src {msg.src} on "
                                 f"the key of robot {key_robot}")
            dsts = msg.destinations()
            if self.robot not in dsts or (key_dsts is not None and key_dsts != dsts):
                # Every key this robot reads names it (``keys.admm_inbox``), and the key names
                # exactly the bundle's destinations.
                return Rejection(RejectReason.unknown_sender, f"ADMM bundle to {list(dsts)} "
                                 f"on a key to {key_dsts} at robot {self.robot}")
            if any(d >= self.scenario.n_robots or d == msg.src for d in dsts):
                return Rejection(RejectReason.invalid_body,
                                 f"ADMM bundle from robot {msg.src} to robots {list(dsts)}")
            dim = self.scenario.dim
            if msg.state_step >= 0 and (len(msg.p) != dim or len(msg.v) != dim):
                return Rejection(RejectReason.invalid_body, f"ADMM bundle from robot "
                                 f"{msg.src} carries a state that is not {dim}D")
            return None

        env = self.inbound.accept(payload, ShareBundle.KIND, check=check)
        if env is None:
            return
        assert isinstance(env.body, ShareBundle)
        self.step.receive_share(env.body, self.loop.time())
        self._service()

    def on_state_payload(self, payload: bytes, key_robot: int | None = None) -> None:
        """Robot ``key_robot``'s own state, from its state key (None: the key is not known)."""
        if self.stopped.is_set():
            return

        def check(env: Envelope) -> Rejection | None:
            assert isinstance(env.body, RobotState)
            return state_problem(env.body, env.sender, key_robot, self.scenario)

        env = self.inbound.accept(payload, RobotState.KIND, check=check)
        if env is None:
            return
        assert isinstance(env.body, RobotState)
        self.step.receive_state(env.body, self.loop.time())
        self._service()

    def on_command_payload(self, payload: bytes) -> None:
        env = self.inbound.accept(payload, Command.KIND, check=_check_command_sender)
        if env is None:
            return
        assert isinstance(env.body, Command)
        self.step.receive_command(env.body, env.sender)
        self._service()

    def on_presence(self, robot: int, cell: Cell, since_step: int, present: bool) -> None:
        """A presence token (``keys.presence``) appeared or went; one with a cell of another
        dimension is ignored."""
        if len(cell) != self.scenario.dim:
            return
        self.step.presence(robot, cell, since_step, present)
        self._service()

    def on_liveliness(self, key: str, alive: bool) -> None:
        parsed = keys.parse_alive(key)
        if parsed is None:
            return
        self.step.liveliness(parsed[0], parsed[1], alive, self.loop.time())
        self._service()

    def stop(self, reason: str) -> None:
        self.step.stop(reason)
        self._service()

    # ------------------------------------------------------------------ plumbing

    def _on_timer(self) -> None:
        self._timer = self._timer_at = None
        self.step.handle_timer(self.loop.time())
        self._service()

    def _service(self) -> None:
        """Publish what the machine produced, then re-arm the one timer."""
        for out in self.step.take_outputs():
            if isinstance(out, ShareBundle):
                self.outbox.admm(out)
            elif isinstance(out, Control):
                self.outbox.control(out)
            elif isinstance(out, RobotState):
                self.outbox.state(out)
            elif isinstance(out, PresenceToken):
                self.outbox.presence(out)
            else:
                self.outbox.telemetry(out)
        if self.step.stopped:
            if self._timer is not None:
                self._timer.cancel()
            self._timer = self._timer_at = None
            self.stopped.set()
            return
        at = self.step.get_timer()
        if at == self._timer_at:
            return
        if self._timer is not None:
            self._timer.cancel()
        self._timer_at = at
        self._timer = None if at is None else self.loop.call_at(at, self._on_timer)


# --------------------------------------------------------------------------- Zenoh wiring


class ZenohAgentOutbox:
    """Publishes a robot's messages on its own keys (ADMM: one key per set of destinations,
    ``keys.robot_admm_to``, its publisher declared on first use; its state on the key of the
    grid cell it is in, ``agent.hearing``, the publisher of the cell it was last in kept)."""

    def __init__(self, endpoint: ZenohEndpoint, run: str, robot_id: int,
                 outbound: Outbound, hearing: Hearing) -> None:
        self._endpoint = endpoint
        self._run = run
        self._robot = robot_id
        self._out = outbound
        self._hearing = hearing
        self._admm: dict[tuple[int, ...], zenoh.Publisher] = {}
        self._control = endpoint.publisher(keys.robot_control(run, robot_id))
        self._state: tuple[Cell | None, zenoh.Publisher] | None = None
        self._telemetry = endpoint.publisher(keys.robot_telemetry(run, robot_id))
        self._presence: Declared | None = None

    def admm(self, message: ShareBundle) -> None:
        dsts = message.destinations()
        pub = self._admm.get(dsts)
        if pub is None:
            if len(self._admm) >= _ADMM_PUBLISHERS_MAX:
                # Partner sets change slowly; a run that saw this many is churning, and an
                # undeclared put costs about the same as a declared one.
                self._endpoint.session.put(
                    keys.robot_admm_to(self._run, self._robot, dsts), self._out.encode(message),
                    congestion_control=zenoh.CongestionControl.BLOCK)
                return
            pub = self._admm[dsts] = self._endpoint.publisher(
                keys.robot_admm_to(self._run, self._robot, dsts))
        pub.put(self._out.encode(message))

    def state(self, message: RobotState) -> None:
        cell = self._hearing.publish_cell(message.p, message.v)
        if self._state is None or self._state[0] != cell:
            if self._state is not None:
                self._endpoint.undeclare(self._state[1])
            self._state = (cell, self._endpoint.publisher(
                keys.robot_state(self._run, self._robot, cell)))
        self._state[1].put(self._out.encode(message))

    def control(self, message: Control) -> None:
        self._control.put(self._out.encode(message))

    def presence(self, token: PresenceToken) -> None:
        """Hold ``token`` instead of the last one: the new one declared first, so no moment
        has the robot nowhere."""
        held = self._endpoint.declare_token(
            keys.presence(self._run, self._robot, token.cell, token.since_step))
        if self._presence is not None:
            self._endpoint.undeclare(self._presence)
        self._presence = held

    def telemetry(self, message: Telemetry) -> None:
        self._telemetry.put(self._out.encode(message))

    def withdraw(self) -> None:
        """Undeclare the presence token (a robot that stopped is nowhere)."""
        if self._presence is not None:
            self._endpoint.undeclare(self._presence)
            self._presence = None


class ZenohHearing:
    """A robot's state subscriptions (``agent.hearing``): its formation neighbours' states
    and ``any`` for the whole run, and the grid cells near it, moved on every sensor sample
    (``Subscriptions``: new cells declared first, old ones undeclared a sample later)."""

    def __init__(self, endpoint: ZenohEndpoint, run: str, robot_id: int, hearing: Hearing,
                 handler: Callable[[str, bytes, int], None], p: FloatArray,
                 v: FloatArray) -> None:
        self._endpoint = endpoint
        self._run = run
        self._hearing = hearing
        self._formation = frozenset(hearing.formation[robot_id])

        def from_cell(key: str, payload: bytes, t_recv_ns: int) -> None:
            # A formation neighbour's states come on its own subscription: once is enough.
            robot = keys.parse_robot_key(run, key)
            if robot is None or robot[0] not in self._formation:
                handler(key, payload, t_recv_ns)

        self._from_cell = from_cell
        for j in sorted(self._formation):
            endpoint.subscribe_keyed(keys.states_of(run, j), handler)
        endpoint.subscribe_keyed(keys.states_in(run, None), from_cell)
        wanted = hearing.wanted(p, v)
        self._cells = {cell: endpoint.subscribe_keyed(keys.states_in(run, cell), from_cell)
                       for cell in sorted(wanted)}
        self._subscriptions = Subscriptions(wanted)
        self._step = -1

    @property
    def cells(self) -> frozenset[Cell]:
        return frozenset(self._cells)

    def follow(self, step: int, p: FloatArray, v: FloatArray) -> None:
        """This robot's own state of ``step``: the cells it wants from the next step on (a
        step's tick again changes nothing; an older one is a resumed sim's, and counts)."""
        if step == self._step:
            return
        self._step = step
        add, drop = self._subscriptions.update(self._hearing.wanted(p, v))
        for cell in sorted(add):  # new cells first, so no moment hears less than both
            self._cells[cell] = self._endpoint.subscribe_keyed(
                keys.states_in(self._run, cell), self._from_cell)
        for cell in sorted(drop):
            self._endpoint.undeclare(self._cells.pop(cell))


async def run_agent(robot_id: int, scenario: Scenario, *, run: str, connect: str,
                    key: bytes | None, zenoh_user: zconfig.JsonDict | None = None) -> str:
    """Run one robot until it stops; returns why it stopped. ``scenario`` has the CLI
    overrides applied (``protocol.run_options.effective_scenario``)."""
    reasons = await run_agents((robot_id,), scenario, run=run, connect=connect, key=key,
                               zenoh_user=zenoh_user)
    return reasons[0]


async def run_agents(robot_ids: Sequence[int], scenario: Scenario, *, run: str, connect: str,
                     key: bytes | None, zenoh_user: zconfig.JsonDict | None = None
                     ) -> list[str]:
    """Run robots ``robot_ids`` in this process until every one stops; returns why each
    stopped. They share the event loop and one Zenoh session, and nothing else: each has its
    own step machine, keys, subscriptions, publishers, liveliness token and seeded link
    model, as in a process of its own (one robot is the default process; hosting several
    saves each one's session, threads and wake-ups). A signal stops them all; a robot that
    stops alone withdraws its token at once, so the others take it as gone."""
    loop = asyncio.get_running_loop()
    signals = SignalLatch(loop)
    try:
        endpoint = ZenohEndpoint.open(client_config(connect, zenoh_user), loop)
        try:
            started = [_start(i, scenario, run, key, endpoint) for i in robot_ids]

            def stop_all(reason: str) -> None:
                for robot in started:
                    robot.node.stop(reason)

            signals.forward_to(stop_all)
            return list(await asyncio.gather(
                *(_until_stopped(robot, endpoint, shared=len(started) > 1)
                  for robot in started)))
        finally:
            endpoint.close()
    finally:
        signals.restore()


def _admm_handler(node: RobotNode, run: str) -> Callable[[str, bytes, int], None]:
    """ADMM samples addressed to this robot, with the sender and the destinations taken from
    the key."""
    def handle(key: str, payload: bytes, _t_recv_ns: int) -> None:
        robot = keys.parse_robot_key(run, key)
        if robot is None or robot[1] != "admm":
            node.on_admm_payload(payload, -1)  # decoded, counted, rejected for its key
        else:
            node.on_admm_payload(payload, robot[0], keys.admm_destinations(key))

    return handle


def _state_handler(node: RobotNode, run: str) -> Callable[[str, bytes, int], None]:
    """State samples, with the robot whose key they came on."""
    def handle(key: str, payload: bytes, _t_recv_ns: int) -> None:
        robot = keys.parse_robot_key(run, key)
        node.on_state_payload(payload, -1 if robot is None or robot[1] != "state"
                              else robot[0])

    return handle


def _presence_handler(node: RobotNode, run: str) -> Callable[[str, bool], None]:
    def handle(key: str, present: bool) -> None:
        parsed = keys.parse_presence(run, key)
        if parsed is not None:
            node.on_presence(*parsed, present)

    return handle


@dataclass(frozen=True, slots=True)
class _Started:
    node: RobotNode
    outbox: ZenohAgentOutbox
    token: Declared  # its liveliness token


def _start(robot_id: int, scenario: Scenario, run: str, key: bytes | None,
           endpoint: ZenohEndpoint) -> _Started:
    """Robot ``robot_id`` on ``endpoint``: its node, subscriptions and publishers, and last its
    liveliness token."""
    n = scenario.n_robots
    senders = ["sim", *keys.COMMAND_SENDERS, *(f"robot/{j}" for j in range(n))]
    hearing = Hearing.for_scenario(scenario)
    outbox = ZenohAgentOutbox(endpoint, run, robot_id, Outbound(f"robot/{robot_id}", key=key),
                              hearing)
    node = RobotNode(robot_id, scenario, channel=ChannelModel(scenario.network, scenario.seed),
                     outbox=outbox,
                     inbound=Inbound(f"robot/{robot_id}", key=key, senders=senders),
                     loop=asyncio.get_running_loop())
    # Subscribers first, token last: whoever sees the token can reach this robot. The states
    # of the robots near it (``agent.hearing``): at first near where the scenario starts it
    # (step 0's), then near its every sensor sample.
    p0, v0 = scenario.initial_state()
    listening = ZenohHearing(endpoint, run, robot_id, hearing, _state_handler(node, run),
                             p0[robot_id], v0[robot_id])
    node.on_own_sample = listening.follow
    endpoint.subscribe(keys.sim_sensor(run, robot_id), node.on_tick_payload)
    endpoint.subscribe_keyed(keys.admm_inbox(run, robot_id), _admm_handler(node, run))
    endpoint.subscribe(keys.all_commands(run), node.on_command_payload)
    endpoint.watch_liveliness(keys.all_alive(run), node.on_liveliness)
    endpoint.watch_liveliness(keys.all_presence(run), _presence_handler(node, run))
    token = endpoint.declare_token(keys.alive(run, "robot", robot_id))
    logger.info("robot %d up (round timeout %.3f s, step deadline %.3f s, sim silence %.2f s)",
                robot_id, node.step.timing.round_timeout_s, node.step.timing.step_deadline_s,
                node.step.timing.sim_silence_s)
    return _Started(node, outbox, token)


async def _until_stopped(robot: _Started, endpoint: ZenohEndpoint, *, shared: bool) -> str:
    """Wait for the robot to stop; ``shared`` (others go on on its session): withdraw its
    tokens then, as a process of its own does by closing its session."""
    node = robot.node
    await node.stopped.wait()
    if shared:
        robot.outbox.withdraw()
        endpoint.undeclare(robot.token)
    logger.info("robot %d stopping: %s (sent %d, received %d, dropped %d, rejected %d, missed "
                "ticks %d, round timeouts %d, deadline aborts %d)", node.robot,
                node.step.stop_reason, node.step.sent, node.step.received, node.step.dropped,
                node.inbound.rejected, node.step.missed_ticks, node.step.round_timeouts,
                node.step.deadline_aborts)
    return node.step.stop_reason
