"""One robot's step lifecycle as a sans-IO state machine: ticks, ADMM rounds, timeouts,
deadlines, missed ticks, lost neighbours, the sim's silence and the rest brake.

Modelled on aioquic's split: every entry point takes ``now`` (seconds on any monotonic clock:
the event loop's in a process, a virtual one in ``coordinator.reference.inmemory``), the
machine keeps its own timers and says when it next needs to run (``get_timer``), and the caller
calls ``handle_timer(now)`` then. Whatever it wants to send is collected in order and taken
with ``take_outputs``. It opens no socket, starts no task and reads no clock, so the in-memory
runner and the tests drive exactly the code a robot process runs (``agent.node`` is the thin
asyncio + Zenoh shell around it, holding one timer).

Phases (``Phase``): ``IDLE`` (no step in progress: before the first tick, or committed and
waiting for the next one), ``ROUNDS`` (a step's ADMM rounds, until commit), ``WAITING`` (the
sim is lost: no step until ticks come back), ``STOPPED``.

What a robot knows. Its own state is its sensor: the sim's sample of step k
(``Tick.sensor_sample``, the link ``sim -> robot/i``, reliable unless ``network.sensor`` asks
for faults). On it the robot sends its own state to the others (``RobotState``) and waits for
theirs (``agent.peers``): for its formation neighbours and every robot it heard last step near
enough to be used this step (``agent.hearing``: it hears the robots near it only; at step 0
the ones the scenario starts near it), until they are in or ``state_wait_s`` has passed; then
it plans with the freshest state it holds of each it uses, each at its age. A state that did
not come costs the rows built from it margin and sharing (``agent.admm``), not the step. A
robot it waited for at step 0 of which no state ever came could be anywhere, and neither end
has a row for that pair: until it is heard, the robot brakes (status ``brake``). A robot whose
first step is a later one (restarted, or back from a lost sim) has not heard its
neighbourhood yet (its subscriptions followed it from that step on): it brakes that step and
the next (``HEARING_STEPS``).

Faults. The receiving end of every link applies the seeded channel model (``protocol.channel``):
states and ADMM messages (link ``robot/j -> robot/i``) always, sensor samples
(``sim -> robot/i``) in real time only. A delayed message is held in the machine's own queue
and delivered by ``handle_timer``; messages queued before the robot entered ``WAITING`` are
discarded (they belong to rounds the robot gave up). The final tick and commands are control
plane and never faulted.

Timing (``StepTiming``). The round timeout is ``admm.round_timeout_s`` and the step deadline
``admm.step_deadline_s`` from the tick's arrival; in real time the deadline is capped at
``REALTIME_DEADLINE_FRACTION * dt_s`` (the control must still make the next tick boundary) and
the round timeout at half of that, so one lost message costs a round, not the step. In lock-step
over a perfect channel every message arrives, so a timeout could only be an OS hiccup that
would make the run differ from the in-memory reference: both are at least
``DETERMINISTIC_STEP_DEADLINE_S`` there.

Dynamic safety margin. Every step passes the tick's ``age_bound_s`` (0 in lock-step; in real
time the bound ``sim.age`` derives from the measured control delays) to the ADMM machine, which
inflates every barrier distance by ``protocol.reach.dynamic_margin_m`` for that age; all robots
read it from the same tick, so both ends of every row agree.

Missed sensor samples (real time). When the next sample has not come ``MISSED_TICK_FACTOR *
dt`` after the last one, the robot plans that step without it: its own state propagated from
its last sample with the controls it applied (exact for a double integrator when the sim
applied them; the age margin covers a control the sim held instead), the others' freshest
states, its formation nominal as usual. Its own state is then older than the step, so every
pair takes its rows whole (``agent.admm``), with the margin of that age: a lost sample costs
margin, not motion. A sample that comes after its step was planned that way is not used for
that step, but the robot keeps time from it: the next one is due ``dt`` after it arrived (a
sim that moved its clock once must not have every later sample come after the timer). It
plans so while its own state is at most ``OWN_STATE_MAX_AGE_S`` old; a longer silence is a
slow or lost sim, and it waits.

Lost neighbours. A robot whose token goes away is uncooperative (its rows taken whole, against
its worst case) from the next step on, until its token is back; if it goes during a step, its
pair in that step is closed at once, as if it had withdrawn.

Unheard robots. On every sample the robot holds a presence token for the grid cell it is in
(``agent.hearing.PresenceToken``, an output the shell declares as a Zenoh liveliness token,
the old one undeclared after it), and it watches everyone's (``presence``). A robot it cannot
hear makes it brake (status ``brake``): a silent one (``agent.peers``) near enough for a row to
bind, or one whose token is in a cell it subscribes to (``Hearing.hears``) and of which no
state came for longer than ``SILENT_AFTER_S``, counted from the later of its newest state and
the step its token came near (the step its robot moved there, or this robot's own move; not
the step the token happened to arrive: zenoh-python calls each subscriber, the liveliness
watch too, on a thread of its own, so nothing orders a token with the ticks; a token that goes
away is gone when its going arrives, so a late one makes this robot brake longer, never less).
Those robots are named in its next state (``RobotState.unheard``); a robot named so by the
newest state it holds of another, at most ``SILENT_AFTER_S`` old, brakes too (a one-way cut: it
hears them, they do not hear it).

Lost sim. When the sim's token goes away, or no tick came for ``sim_silence_s``, the robot
enters ``WAITING``: it drops the step in progress, starts a fresh ADMM machine (nothing of the
old rounds may mix with the new ones), reports it (telemetry with ``waiting`` set) and waits.
When ticks come back (a restarted sim resumes from its checkpoint) it brakes to rest first
(``agent.fallback.RestBrake``), then follows the formation again. A step it may already have
taken part in before it lost the sim (the resumed sim replays it) is planned with every other
robot uncooperative: the fresh machine's rounds would not be the ones its neighbours acked.

Orphans. When the coordinator's token goes away after it was seen and stays away for
``orphan_grace_s`` plus the run's remaining time (a robot cut off from everyone waits, and
must still be there to rejoin when its links come back), the robot stops: the run is over, and
nobody would stop it otherwise.

Counters (cumulative): ``sent`` publications (ADMM bundles, controls, telemetry), counted
when taken, ``received`` ticks and ADMM bundles delivered after fault injection, ``dropped``
the ones the channel model dropped, ``missed_ticks``, ``round_timeouts``,
``deadline_aborts``.
"""

from __future__ import annotations

import collections
import enum
import heapq
import itertools
import logging
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Literal, TypeVar

import numpy as np
from numpy.typing import NDArray

from agent import fallback
from agent.admm import RobotAdmm, StepResult
from agent.hearing import Cell, Hearing, PresenceToken
from agent.peers import Assembled, PeerStates
from protocol.arrays import FloatArray
from protocol.channel import (
    DETERMINISTIC_STEP_DEADLINE_S,
    ChannelModel,
    Link,
    is_deterministic,
)
from protocol.messages import (
    CONTROL_STATUSES,
    Command,
    Control,
    ControlStatus,
    RobotState,
    ShareBundle,
    ShareRound,
    Telemetry,
    Tick,
    pack,
)
from protocol.scenario import Scenario

logger = logging.getLogger("safeform.agent")

REALTIME_DEADLINE_FRACTION = 0.8
REALTIME_ROUND_FRACTION = 0.5  # of the real-time step deadline
MISSED_TICK_FACTOR = 1.5  # a tick is missed when it is half a step late
# How old a robot's own state may get while it plans on without samples (s): with u_max =
# 2 m/s^2 the margin of that age is 0.3 |w| + 0.18 m; beyond it the sim is slow or gone, not
# dropping samples, and planning further ahead of it would only replace samples by guesses.
OWN_STATE_MAX_AGE_S = 0.3
# Steps a robot that starts after step 0 brakes while its subscriptions catch up with where it
# is (``agent.hearing``: the cells it wants on a sample are heard from the next step, and whom
# it waits for at a step is whom it heard the step before).
HEARING_STEPS = 2
# Real time: how long a robot waits for the others' states of a step after its own sample,
# as a fraction of the step deadline (the rest is for the rounds).
REALTIME_STATE_WAIT_FRACTION = 0.2
SIM_SILENCE_STEPS = 20
SIM_SILENCE_MIN_S = 1.0
ORPHAN_GRACE_S = 5.0  # the coordinator's token gone this long: nobody will stop us, stop
_OWN_CONTROLS_KEPT = 16
# Steps after the latest one this robot knows of (moved on by the time since its tick came)
# by which the world brakes a robot whose token this robot just saw go: the world brakes it
# from the step after it saw the token go, and may see it a step later than this robot.
LOST_ONSET_SLACK_STEPS = 2
Output = ShareBundle | Control | Telemetry | RobotState | PresenceToken
_Received = TypeVar("_Received", Tick, ShareBundle, RobotState)


class Phase(enum.Enum):
    IDLE = "idle"
    ROUNDS = "rounds"
    WAITING = "waiting"
    STOPPED = "stopped"


@dataclass(frozen=True, slots=True)
class StepTiming:
    round_timeout_s: float
    step_deadline_s: float
    sim_silence_s: float  # no tick for this long: the sim is lost
    state_wait_s: float  # the most a step waits for the others' states

    @staticmethod
    def for_run(scenario: Scenario, channel: ChannelModel) -> StepTiming:
        admm = scenario.admm
        deadline_s = admm.step_deadline_s
        round_s = admm.round_timeout_s
        if scenario.mode == "realtime":
            deadline_s = min(deadline_s, REALTIME_DEADLINE_FRACTION * scenario.dt_s)
            round_s = min(round_s, REALTIME_ROUND_FRACTION * deadline_s)
            # Missed ticks are handled step by step; only a long silence means the sim is gone
            # (20 consecutive drops at 50 % loss: 1e-6 per step).
            silence_s = max(SIM_SILENCE_STEPS * scenario.dt_s, SIM_SILENCE_MIN_S)
        else:
            # The lock-step sim re-publishes a tick every 0.25 s while controls are missing, so
            # ticks keep coming while it waits: a silence of a few republish periods (or the
            # sim's token going away) is a lost sim.
            silence_s = 2.0 * admm.step_deadline_s + SIM_SILENCE_MIN_S
        state_wait_s = REALTIME_STATE_WAIT_FRACTION * deadline_s \
            if scenario.mode == "realtime" else round_s
        if is_deterministic(scenario.mode, channel):
            deadline_s = max(deadline_s, DETERMINISTIC_STEP_DEADLINE_S)
            round_s = state_wait_s = deadline_s
        return StepTiming(round_timeout_s=round_s, step_deadline_s=deadline_s,
                          sim_silence_s=silence_s, state_wait_s=state_wait_s)


def control_status(status: str) -> ControlStatus:
    """The ADMM machine's status as a Control status (anything unknown counts as a fallback)."""
    for known in CONTROL_STATUSES:
        if status == known:
            return known
    return "fallback"


def forced_collision_rows(machine: RobotAdmm, result: StepResult) -> int:
    """Collision rows whose committed share moved this robot off its nominal control.

    The first end of a row promises ``g.u_i >= t``, the second ``g.u_j <= t - b``; the row is
    counted when ``u_des`` breaks that promise.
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


class _Timer(enum.Enum):
    STATES = "states"
    ROUND = "round"
    DEADLINE = "deadline"
    MISSED_TICK = "missed_tick"
    SIM_SILENCE = "sim_silence"
    ORPHAN = "orphan"


@dataclass(frozen=True, slots=True)
class _Arm:
    at: float
    step: int = -1
    round_index: int = -1


class RobotStep:
    """One robot's step lifecycle (no IO, no clock: see the module docstring)."""

    def __init__(self, robot_id: int, scenario: Scenario, *, channel: ChannelModel,
                 orphan_grace_s: float = ORPHAN_GRACE_S,
                 rejected: Callable[[], int] = lambda: 0,
                 on_commit: Callable[[RobotAdmm, StepResult], None] | None = None,
                 max_rounds: int | None = None) -> None:
        """``rejected``: the count of payloads the shell refused (for telemetry).
        ``max_rounds``: the ADMM round budget (default: the scenario's).
        ``on_commit``: called with the machine and its result at every commit, before the
        next step replaces the machine's pairs (the in-memory runner checks shares there)."""
        if not 0 <= robot_id < scenario.n_robots:
            raise ValueError(f"robot id {robot_id} is not in 0..{scenario.n_robots - 1}")
        self.robot = robot_id
        self.name = f"robot/{robot_id}"
        self.scenario = scenario
        self.realtime = scenario.mode == "realtime"
        self.channel = channel
        self.timing = StepTiming.for_run(scenario, channel)
        # The links into this robot, by sender (-1: the sim), taken from ``channel`` on first
        # use: one lookup per sender, not one per message.
        self._links: dict[int, Link] = {}
        self.orphan_grace_s = orphan_grace_s
        self._max_rounds = max_rounds
        self.machine = RobotAdmm(robot_id, scenario, max_rounds=max_rounds)
        self.hearing = Hearing.for_scenario(scenario)
        self.peers = PeerStates(scenario.n_robots, scenario.dim, scenario.dt_s,
                                scenario.nominal.kd_per_s, scenario.fleet().u_max_mps2,
                                lag_steps=scenario.admm.agreement_lag_steps,
                                hearing=(self.hearing, robot_id), realtime=self.realtime)
        # Per robot: the step of its newest message to this robot, and the steps of this
        # robot's own states it said it holds then (``agent.admm``: rows agreed ahead).
        self._held_by: dict[int, tuple[int, tuple[int, ...]]] = {}
        self.phase = Phase.IDLE
        self.stop_reason = ""
        self.sent = self.received = self.dropped = 0
        self.missed_ticks = self.round_timeouts = self.deadline_aborts = 0
        self.rest_brake = fallback.RestBrake.for_dt(scenario.dt_s)
        self.lost_robots: set[int] = set()
        # Per lost robot: the step from which the world brakes it at the latest
        # (``agent.peers``: until then it may have moved unheard).
        self._lost_braked_from: dict[int, int] = {}
        self._rejected = rejected
        self._on_commit = on_commit
        self._outputs: list[ShareRound | Control | Telemetry | RobotState | PresenceToken] = []
        self._timers: dict[_Timer, _Arm] = {}
        # Delayed deliveries: (at, order, epoch, item); order keeps equal times FIFO.
        self._queue: list[tuple[float, int, int, Tick | ShareBundle | RobotState]] = []
        self._pending: Tick | None = None  # a sample whose step waits for the others' states
        self._own_state: RobotState | None = None  # the last own state sent
        self._expected: set[int] = set()  # the robots whose states that step waits for
        self._awaited: set[int] = set()  # whom the first step waited for (``_never_heard``)
        self._hearing_from = 0  # the first step since the start or a lost sim
        self._order = itertools.count()
        self._epoch = 0  # bumped on entering WAITING: older deliveries are discarded
        self._step_status: ControlStatus | None = None  # overrides "ok" for the step
        self._step_t0 = 0.0
        self._last_control: Control | None = None
        self._last_tick: Tick | None = None
        self._last_tick_at = 0.0  # when ``_last_tick`` came
        self._own_controls: dict[int, FloatArray] = {}
        self._replayed_through = -1  # steps up to this one may be replays of a resumed sim
        self._seen_alive: set[tuple[str, str]] = set()
        # Presence (``presence``): the tokens each other robot holds, (cell, since step); the
        # step from which each one's token has been near this robot; this robot's own cell;
        # its own samples (step, p, v) of the last steps it planned, newest last, enough to
        # date a token that reached it late (``_came_near``).
        self._presence: dict[int, set[tuple[Cell, int]]] = {}
        self._near_from: dict[int, int] = {}
        self._own_cell: Cell | None = None
        self._own_samples: collections.deque[tuple[int, FloatArray, FloatArray]] = \
            collections.deque(maxlen=self.peers.silent_steps + 2)
        # The robots this robot braked for at its last step because it could not hear them
        # (named in its next state), and per robot the step of its newest state and whether
        # that state named this robot.
        self._unheard: tuple[int, ...] = ()
        self._named_by: dict[int, tuple[int, bool]] = {}

    # ------------------------------------------------------------------ outputs and timers

    def take_outputs(self) -> list[Output]:
        """Everything the machine wants sent since the last call, in order: the ADMM
        messages produced in a row (of one step) as one ``ShareBundle`` each, so a robot
        publishes once per round, not once per partner."""
        if not self._outputs:
            return []  # the common case: a message that asked for no answer
        out: list[Output] = []
        run: list[ShareRound] = []
        own = self._own_state
        for item in self._outputs:
            if isinstance(item, ShareRound):
                if run and run[0].step != item.step:
                    out.append(ShareBundle.of(run, own))
                    run = []
                run.append(item)
                continue
            if run:
                out.append(ShareBundle.of(run, own))
                run = []
            out.append(item)
        if run:
            out.append(ShareBundle.of(run, own))
        self._outputs = []
        self.sent += sum(not isinstance(o, PresenceToken) for o in out)  # publications only
        return out

    def get_timer(self) -> float | None:
        """When the machine next needs ``handle_timer`` (None: not before another input)."""
        times = [arm.at for arm in self._timers.values()]
        if self._queue:
            times.append(self._queue[0][0])
        return min(times) if times else None

    def handle_timer(self, now: float) -> None:
        """Run every timer and delayed delivery due by ``now``, earliest first."""
        while self.phase is not Phase.STOPPED:
            due = self._next_due(now)
            if due is None:
                return
            if isinstance(due, _Timer):
                self._fire(due, self._timers.pop(due), now)
            else:
                _, _, epoch, item = heapq.heappop(self._queue)
                if epoch == self._epoch:
                    self._deliver(item, now)

    def _next_due(self, now: float) -> _Timer | Literal["queue"] | None:
        best: tuple[float, int] | None = None
        choice: _Timer | Literal["queue"] | None = None
        for name, arm in self._timers.items():
            # Deliveries before timers at the same instant: a message that arrives exactly at
            # its round's timeout still counts (as the event loop would run it first).
            if arm.at <= now and (best is None or (arm.at, 1) < best):
                best, choice = (arm.at, 1), name
        if self._queue and self._queue[0][0] <= now \
                and (best is None or (self._queue[0][0], 0) < best):
            choice = "queue"
        return choice

    def _arm(self, timer: _Timer, at: float, step: int = -1, round_index: int = -1) -> None:
        self._timers[timer] = _Arm(at, step, round_index)

    def _disarm(self, *timers: _Timer) -> None:
        for timer in timers:
            self._timers.pop(timer, None)

    def _fire(self, timer: _Timer, arm: _Arm, now: float) -> None:
        if timer is _Timer.STATES:
            pending = self._pending
            if pending is not None and pending.step == arm.step:
                self._start_pending(now)
        elif timer is _Timer.ROUND:
            self._on_round_timeout(arm.step, arm.round_index, now)
        elif timer is _Timer.DEADLINE:
            if self.phase is Phase.ROUNDS and self.machine.step == arm.step:
                self.deadline_aborts += 1
                self._log_timeout("step %d: step deadline %.3f s reached in round %d; "
                                  "committing", arm.step, self.timing.step_deadline_s,
                                  self.machine.round)
                self._finish_step(now)
        elif timer is _Timer.MISSED_TICK:
            self._on_missed_tick(arm.step, arm.at, now)
        elif timer is _Timer.SIM_SILENCE:
            self._enter_waiting(f"no tick for {self.timing.sim_silence_s:.2f} s", now)
        else:
            self.stop("coordinator left the run and the run's time is over")

    # ------------------------------------------------------------------ inputs

    def receive_tick(self, tick: Tick, now: float) -> None:
        """A tick from the sim (authenticated and checked for shape by the shell)."""
        if self.phase is Phase.STOPPED:
            return
        if self.realtime and not tick.final:
            self._through_link(self._link(-1), tick, now, self._on_tick)
        else:
            self._on_tick(tick, now)

    def receive_state(self, state: RobotState, now: float) -> None:
        """Another robot's own state (authenticated and checked for shape by the shell)."""
        if self.phase is not Phase.STOPPED and state.robot != self.robot:
            self._through_link(self._link(state.robot), state, now, self._on_state)

    def receive_share(self, msg: ShareBundle | ShareRound, now: float) -> None:
        """ADMM messages from robot ``msg.src``: a bundle (this robot takes the entries
        addressed to it) or a single round (tests drive the machine with those)."""
        if self.phase is not Phase.STOPPED:
            bundle = ShareBundle.of([msg]) if isinstance(msg, ShareRound) else msg
            self._through_link(self._link(msg.src), bundle, now, self._on_bundle)

    def presence(self, robot: int, cell: Cell, since_step: int, present: bool) -> None:
        """Robot ``robot``'s presence token (``agent.hearing.PresenceToken``: in ``cell``
        since its step ``since_step``) appeared or went away."""
        if self.phase is Phase.STOPPED or robot == self.robot \
                or not 0 <= robot < self.scenario.n_robots:
            return
        tokens = self._presence.setdefault(robot, set())
        if present:
            tokens.add((cell, since_step))
        else:
            tokens.discard((cell, since_step))
            if not tokens:
                del self._presence[robot]

    def receive_command(self, command: Command, sender: str) -> None:
        """A command from the coordinator or the operator (the shell checked the sender)."""
        if self.phase is Phase.STOPPED:
            return
        if command.name == "stop":
            self.stop(f"stop command from {sender}")
            return
        # formation / goal: a schedule change from a common future step (the command says
        # which); collision rows never depend on it, so a robot that gets it late stays safe.
        refused = self.machine.apply_command(command)
        if refused:
            logger.warning("command %s from %s refused: %s", command.name, sender, refused)
        else:
            logger.info("command %s %s from %s", command.name, dict(command.args), sender)

    def liveliness(self, role: str, ident: str, alive: bool, now: float) -> None:
        """A liveliness token of ``role/ident`` appeared or went away."""
        if self.phase is Phase.STOPPED:
            return
        token = (role, ident)
        if role == "robot" and ident.isdigit() and int(ident) < self.scenario.n_robots \
                and int(ident) != self.robot:
            other = int(ident)
            if alive:
                self.lost_robots.discard(other)
                self._lost_braked_from.pop(other, None)
            elif token in self._seen_alive and other not in self.lost_robots:
                self.lost_robots.add(other)
                self._lost_braked_from[other] = self._world_step_bound(now) \
                    + LOST_ONSET_SLACK_STEPS
                self._held_by.pop(other, None)  # it may come back having forgotten us
                self.machine.forget(other)  # and with a fresh machine: its rounds are void
                logger.warning("robot %d left the run: its rows are taken whole from now on",
                               other)
                self._close_pair_with(other, now)
                self._expected.discard(other)  # no state will come from it: do not wait
                self._maybe_start(now)
        if alive:
            self._seen_alive.add(token)
            if role == "coordinator":
                self._disarm(_Timer.ORPHAN)
        elif token in self._seen_alive:
            if role == "coordinator" and _Timer.ORPHAN not in self._timers:
                remaining_s = max(self.scenario.steps - max(self.machine.step, 0), 0) \
                    * self.scenario.dt_s
                self._arm(_Timer.ORPHAN, now + self.orphan_grace_s + remaining_s)
            elif role == "sim":
                self._enter_waiting("the sim's token went away", now)

    @property
    def lost_braked_from(self) -> Mapping[int, int]:
        """Per robot whose token went away: the step from which the world brakes it at the
        latest (``agent.peers`` moves its last state on until then)."""
        return self._lost_braked_from

    def _world_step_bound(self, now: float) -> int:
        """The latest step the world may be in by ``now``, as far as this robot knows: its
        latest tick's step, moved on by the steps since that tick came (real time), or the
        step it is in."""
        known = max(self.machine.step, -1 if self._last_tick is None else self._last_tick.step)
        if self.realtime and self._last_tick is not None:
            known = max(known, self._last_tick.step
                        + int((now - self._last_tick_at) // self.scenario.dt_s))
        return known

    def stop(self, reason: str) -> None:
        if self.phase is Phase.STOPPED:
            return
        self.stop_reason = reason
        self.phase = Phase.STOPPED
        self._timers.clear()
        self._queue.clear()

    @property
    def stopped(self) -> bool:
        return self.phase is Phase.STOPPED

    @property
    def waiting(self) -> bool:
        return self.phase is Phase.WAITING

    # ------------------------------------------------------------------ plumbing

    def _link(self, src: int) -> Link:
        """The link ``robot/src -> self`` (``src`` -1: ``sim -> self``)."""
        link = self._links.get(src)
        if link is None:
            link = self.channel.link("sim" if src < 0 else f"robot/{src}", self.name)
            self._links[src] = link
        return link

    def _through_link(self, link: Link, item: _Received, now: float,
                      deliver: Callable[[_Received, float], None]) -> None:
        """Apply ``link``'s channel model to one decoded message; ``deliver``: its handler
        (``_deliver``'s choice for ``item``'s type)."""
        latency_s = link.transmit()
        if latency_s is None:
            self.dropped += 1
        elif latency_s > 0.0:
            heapq.heappush(self._queue, (now + latency_s, next(self._order), self._epoch, item))
        else:
            deliver(item, now)  # at once: keeps the arrival order, as a delayed one

    def _deliver(self, item: Tick | ShareBundle | RobotState, now: float) -> None:
        if isinstance(item, Tick):
            self._on_tick(item, now)
        elif isinstance(item, RobotState):
            self._on_state(item, now)
        else:
            self._on_bundle(item, now)

    def _send(self, messages: list[ShareRound]) -> None:
        self._outputs.extend(messages)  # counted when taken, as bundles

    def _log_timeout(self, fmt: str, *args: object) -> None:
        # In lock-step a timeout makes the run differ from the in-memory runner: say so.
        # In real time they are part of the plan (one per late message) and only counted.
        level = logging.DEBUG if self.realtime else logging.WARNING
        logger.log(level, fmt, *args)

    # ------------------------------------------------------------------ the step

    def _on_tick(self, tick: Tick, now: float) -> None:
        if self.phase is Phase.STOPPED:
            return
        if tick.final:
            self.stop(f"final tick {tick.step}")
            return
        self.received += 1
        self._arm(_Timer.SIM_SILENCE, now + self.timing.sim_silence_s)
        if self.phase is Phase.WAITING:
            self.phase = Phase.IDLE
            self.rest_brake.start()
            logger.warning("ticks are back at step %d: braking to rest, then following the "
                           "formation again", tick.step)
        step = tick.step
        if self.realtime:
            self._keep_time(step, now)
        pending = self._pending
        if (pending is not None and step == pending.step) \
                or (self.phase is Phase.ROUNDS and step == self.machine.step):
            self._resend_state(step)  # the sim re-published the tick of the step in progress
            return
        if pending is not None and step > pending.step:
            self._pending = None  # real time: its states never came, and its step is over
        last = self._last_control
        if last is not None and step <= last.step:
            if self._last_tick is None or step > self._last_tick.step:
                self._last_tick = tick  # planned without it, but the best base from now on
                self._last_tick_at = now
            if step == last.step and not self.realtime:
                # The sim re-publishes a tick while controls are missing (start-up races):
                # whoever missed our state or control gets it again.
                self._resend_state(step)
                self._outputs.append(last)
            return  # real time: a tick whose step was planned without it, or a delayed one
        if self.phase is Phase.ROUNDS:
            if step < self.machine.step:
                return  # a delayed old tick
            self._finish_step(now)  # real time: the next tick came first; this control is late
        self._last_tick = tick
        self._last_tick_at = now
        self._pending = tick
        self.machine.sense(tick)
        own_p, own_v = tick.positions()[self.robot], tick.velocities()[self.robot]
        self.peers.store(self.robot, step, own_p, own_v)
        cell = self.hearing.cell_of(own_p)
        if cell != self._own_cell:  # the token of the cell it is in, declared before its state
            self._own_cell = cell
            self._outputs.append(PresenceToken(self.robot, cell, step))
        self._own_state = RobotState(step=step, t_s=tick.t_s, robot=self.robot,
                                     p=pack(own_p), v=pack(own_v), unheard=self._unheard)
        self._outputs.append(self._own_state)
        expected = self.peers.expected(step)
        if expected is None:  # the first step, or back from waiting
            expected = self._first_expected(step)
        self._expected = expected - self.lost_robots - {self.robot}
        if self.realtime:
            at = now + MISSED_TICK_FACTOR * self.scenario.dt_s
            self._arm(_Timer.MISSED_TICK, at, step=step + 1)
        self._arm(_Timer.STATES, now + self.timing.state_wait_s, step=step)
        self._maybe_start(now)

    def _resend_state(self, step: int) -> None:
        if self._own_state is not None and self._own_state.step == step:
            self._outputs.append(self._own_state)

    def _on_state(self, state: RobotState, now: float) -> None:
        if self.phase is Phase.STOPPED:
            return
        self.received += 1
        said = self._named_by.get(state.robot)
        if said is None or state.step >= said[0]:
            self._named_by[state.robot] = (state.step, self.robot in state.unheard)
        self._store_state(state.robot, state.step, state.p, state.v, now)

    def _store_state(self, robot: int, step: int, p: tuple[float, ...], v: tuple[float, ...],
                     now: float) -> None:
        """Robot ``robot``'s own state of ``step`` (from its state message, or repeated in
        one of its ADMM bundles, which repeat it all step)."""
        peers = self.peers
        if peers.is_newer(robot, step):
            peers.store(robot, step, np.asarray(p, dtype=np.float64),
                        np.asarray(v, dtype=np.float64))
            # Only a new state can let the pending step start: every other change to what
            # it waits for (a new tick, a robot lost) looks itself.
            self._maybe_start(now)

    def _maybe_start(self, now: float) -> None:
        """Start the pending step once every state it waits for is in."""
        pending = self._pending
        if pending is None or any(self.peers.latest_step(j) < pending.step
                                  for j in self._expected):
            return
        self._start_pending(now)

    def _start_pending(self, now: float) -> None:
        tick = self._pending
        assert tick is not None
        self._pending = None
        self._disarm(_Timer.STATES)
        step = tick.step
        v_self = tick.velocities()[self.robot]
        # A robot of the run it has never heard of could be anywhere, and no row of either
        # end keeps that pair: brake until it is heard (at the start, after a lost sim).
        states = self.peers.assemble(step, self._lost_braked_from)
        unheard = self._cannot_hear(step, states, tick.positions()[self.robot], v_self,
                                    tick.age_bound_s)
        braking = self.rest_brake.step(v_self) | bool(self._never_heard(step)) \
            | bool(unheard) | bool(self._named(step))
        u_des = fallback.braking_nominal(v_self, self.scenario.nominal.kd_per_s) \
            if braking else None
        held = states.held()
        if step <= self._replayed_through:
            # A resumed sim replays a step this robot may have taken part in before: the fresh
            # machine's rounds are not the ones its neighbours acked then. Take every row whole.
            uncooperative = [j for j in held if j != self.robot]
        else:
            uncooperative = sorted(self.lost_robots)
        if uncooperative:
            # A neighbour may not know yet that we take its rows whole: tell it we are out of
            # our pair's rounds, so it does not wait for them.
            self._send(fallback.withdrawal(self.robot, step, uncooperative))
        self._begin(step, tick.t_s, states.p, states.v, now,
                    uncooperative=uncooperative, u_des=u_des, age_s=tick.age_bound_s,
                    status="brake" if braking else None, visible=held,
                    stamps=states.stamps, staleness_s=states.staleness_s,
                    modelled=states.silent,
                    held_by=self._held_by_since(step - self.scenario.admm.agreement_lag_steps))

    def _held_by_since(self, step: int) -> dict[int, tuple[int, ...]]:
        """What each robot said it holds of this robot's states, in a message of ``step``
        or later."""
        return {j: holds for j, (said_step, holds) in self._held_by.items() if said_step >= step}

    def _first_expected(self, step: int) -> set[int]:
        """Whom the first step since the start (or a lost sim) waits for: at step 0 the robots
        the scenario starts near this one (its subscriptions were made from there), later
        its formation neighbours (whom it hears wherever it is); remembered for
        ``_never_heard``."""
        self._hearing_from = step
        if step == 0:
            p0, v0 = self.scenario.initial_state()
            near = self.hearing.expected(
                self.robot, p0, v0, np.ones(self.scenario.n_robots, dtype=bool))
            self._awaited = {int(j) for j in np.flatnonzero(near)}
        else:
            self._awaited = set(self.machine.f_neighbours)
        return set(self._awaited)

    def _never_heard(self, step: int) -> list[int]:
        """The robots it waited for at its first step, not known to have left the run, of
        which no state ever came; or, while its hearing catches up after a start later than
        step 0 (``HEARING_STEPS``), itself: it cannot know who is near."""
        if self._hearing_from > 0 and step < self._hearing_from + HEARING_STEPS:
            return [self.robot]
        return [j for j in sorted(self._awaited) if j != self.robot
                and j not in self.lost_robots and self.peers.latest_step(j) < 0]

    def _silent_near(self, p: FloatArray, v: FloatArray, states: Assembled,
                     age_bound_s: float) -> list[int]:
        """The silent robots (``agent.peers``: unheard for longer than
        ``protocol.reach.SILENT_AFTER_S``) a row with this robot could bind for. While there
        is one, this robot brakes: the protocol's half of the silence rule, so that whoever
        holds this robot's old state may plan with it braking."""
        if not states.silent:
            return []
        ages_s = age_bound_s + states.staleness_s
        ages_s[self.robot] = age_bound_s
        return self.machine.within_reach(p, v, ages_s, list(states.silent))

    def _cannot_hear(self, step: int, states: Assembled, p_own: FloatArray,
                     v_own: FloatArray, age_bound_s: float, p: FloatArray | None = None,
                     v: FloatArray | None = None) -> tuple[int, ...]:
        """The robots this robot brakes for because it cannot hear them: the silent ones a
        row could bind for and the ones present near it unheard; remembered, and named in
        its next state. ``p``, ``v``: the states planned with (default ``states``')."""
        silent = self._silent_near(states.p if p is None else p, states.v if v is None else v,
                                   states, age_bound_s)
        self._unheard = tuple(sorted(set(silent) | set(self._unheard_near(step, p_own, v_own))))
        return self._unheard

    def _named(self, step: int) -> list[int]:
        """The robots whose newest state, at most ``SILENT_AFTER_S`` old, named this robot
        among those they cannot hear (``RobotState.unheard``): it brakes while there is one
        (a one-way cut: it hears them, they do not hear it)."""
        return [j for j, (said_step, named) in sorted(self._named_by.items())
                if named and step - said_step <= self.peers.silent_steps
                and j not in self.lost_robots]

    def _unheard_near(self, step: int, p_own: FloatArray, v_own: FloatArray) -> list[int]:
        """The robots whose presence token is in a cell this robot subscribes to
        (``Hearing.hears`` at its sample's ``p_own``, ``v_own``) of which no state came for
        longer than ``protocol.reach.SILENT_AFTER_S``, counted from the later of their newest
        state and the step their token came near (``_came_near``). While there is one, this
        robot brakes (module docstring, "Unheard robots")."""
        samples = self._own_samples
        while samples and samples[-1][0] >= step:
            samples.pop()  # planned again, or a resumed sim replays it: this sample replaces
        samples.append((step, p_own, v_own))
        unheard: list[int] = []
        if not self._presence:
            return unheard
        hears = self.hearing.hearer(p_own, v_own)  # one subscription radius for every token
        for j in sorted(self._presence):
            near = [(cell, since) for cell, since in self._presence[j] if hears(cell)]
            if not near or j in self.lost_robots:
                self._near_from.pop(j, None)
                continue
            start = self._near_from.get(j)
            if start is None:
                start = self._near_from[j] = min(self._came_near(cell, since, step)
                                                 for cell, since in near)
            if step - max(start, self.peers.latest_step(j)) > self.peers.silent_steps:
                unheard.append(j)
        return unheard

    def _came_near(self, cell: Cell, since: int, step: int) -> int:
        """The step a token in ``cell`` of step ``since``, first found near at ``step``, came
        near this robot: the later of ``since`` (its robot moved there) and the first step
        from which this robot heard ``cell`` at every step it planned up to this one (its own
        move). Worked out from the token's step and this robot's own samples, never from when
        the token arrived: a token declared before a tick can reach this robot after it
        (zenoh-python calls each subscriber on a thread of its own), and a lock-step run must
        not depend on that."""
        first = step
        for past_step, p, v in reversed(self._own_samples):
            if past_step >= step:
                continue
            if past_step != first - 1 or past_step < since or not self.hearing.hears(p, v, cell):
                break
            first = past_step
        return max(first, since)

    def _nominal_at(self, step: int, p_own: FloatArray, v_own: FloatArray,
                    age_bound_s: float) -> tuple[float, FloatArray, FloatArray] | None:
        """Real time: when this step's control takes effect, and this robot's state then."""
        dt = self.scenario.dt_s
        delay = fallback.latch_delay_steps(age_bound_s, dt)
        if not self.realtime or delay == 0:
            return None
        p_at, v_at = fallback.predict_own(p_own, v_own, self._own_controls, step, delay, dt)
        return (step + delay) * dt, p_at, v_at

    def _begin(self, step: int, t_s: float, p: FloatArray, v: FloatArray, now: float, *,
               uncooperative: list[int], u_des: FloatArray | None, age_s: float,
               status: ControlStatus | None, visible: tuple[int, ...],
               stamps: NDArray[np.int64], staleness_s: FloatArray,
               modelled: tuple[int, ...] = (),
               held_by: dict[int, tuple[int, ...]] | None = None) -> None:
        self.phase = Phase.ROUNDS
        self._step_status = status
        self._step_t0 = now
        nominal_at = self._nominal_at(step, p[self.robot], v[self.robot], age_s)
        out = self.machine.begin_step(step, t_s, p, v, uncooperative=uncooperative,
                                      u_des=u_des, age_s=age_s, visible=visible,
                                      stamps=stamps, staleness_s=staleness_s,
                                      modelled=modelled, common=self.peers.common,
                                      nominal_at=nominal_at,
                                      holds=self.peers.held_steps, held_by=held_by)
        self._arm(_Timer.DEADLINE, now + self.timing.step_deadline_s, step=step)
        self._send(out)
        self._progress(None, now)

    def _keep_time(self, step: int, now: float) -> None:
        """Real time: tick ``s`` is due ``(s - step) dt`` after tick ``step`` *arrived*, and
        missed half a step after that. A tick of a step already planned without it (late)
        moves the missed-tick timer too, however many steps ahead it is: kept on the old
        phase, a sim that moved its clock (it fell behind: the world waits) would have every
        later tick come after its timer, planned without, and ignored, and a robot that got
        two steps ahead during a stall would stay ahead, planning every step from its own
        propagated state while the sim applies its controls late."""
        arm = self._timers.get(_Timer.MISSED_TICK)
        if arm is not None and arm.step > step:
            ahead = arm.step - step
            due = now + (ahead - 1 + MISSED_TICK_FACTOR) * self.scenario.dt_s
            self._arm(_Timer.MISSED_TICK, max(arm.at, due), step=arm.step)

    def _on_missed_tick(self, step: int, at: float, now: float) -> None:
        """Real time: sample ``step`` did not come; plan the step without it."""
        last = self._last_tick
        if self.phase in (Phase.STOPPED, Phase.WAITING) or last is None \
                or last.step >= step or step >= self.scenario.steps:
            return  # the final tick is late: no step to plan
        sc = self.scenario
        since = step - last.step
        if since * sc.dt_s > OWN_STATE_MAX_AGE_S + 1e-9:
            return  # wait for the next sample (or the silence watchdog)
        if self._pending is not None:
            self._start_pending(now)  # the last sample's step, with what came
        if self.phase is Phase.ROUNDS:
            self._finish_step(now)  # our previous step ran late; its control goes out now
        own_u = [fallback.applied_over(self._own_controls, last.step + s, sc.dim)
                 for s in range(since)]
        p_own, v_own = fallback.propagate_own(last.positions()[self.robot],
                                              last.velocities()[self.robot], own_u, sc.dt_s)
        self.missed_ticks += 1
        states = self.peers.assemble(step, self._lost_braked_from)
        p, v = states.p.copy(), states.v.copy()
        p[self.robot], v[self.robot] = p_own, v_own
        stamps = states.stamps.copy()
        stamps[self.robot] = last.step
        staleness = states.staleness_s.copy()
        staleness[self.robot] = since * sc.dt_s
        uncooperative = sorted(self.lost_robots)
        if uncooperative:
            self._send(fallback.withdrawal(self.robot, step, uncooperative))
        unheard = bool(self._cannot_hear(step, states, p_own, v_own, last.age_bound_s, p, v)) \
            | bool(self._never_heard(step)) | bool(self._named(step))
        self._begin(step, step * sc.dt_s, p, v, now, uncooperative=uncooperative,
                    u_des=fallback.braking_nominal(v_own, sc.nominal.kd_per_s) if unheard
                    else None, age_s=last.age_bound_s, status="brake" if unheard else None,
                    visible=states.held(), stamps=stamps, staleness_s=staleness,
                    modelled=states.silent)
        self._arm(_Timer.MISSED_TICK, at + sc.dt_s, step=step + 1)

    def _close_pair_with(self, lost: int, now: float) -> None:
        """A neighbour left during a step: close its pair as if it had withdrawn."""
        machine = self.machine
        if self.phase is not Phase.ROUNDS or machine.finished or lost not in machine.pairs:
            return
        before = machine.round
        for msg in fallback.withdrawal(lost, machine.step, [self.robot]):
            self._send(machine.on_message(msg))
        self._progress(before, now)

    def _enter_waiting(self, reason: str, now: float) -> None:
        if self.phase in (Phase.WAITING, Phase.STOPPED):
            return
        last_step = self.machine.step
        self.phase = Phase.WAITING
        self._epoch += 1
        self._timers.clear()  # the orphan watch goes on in WAITING
        self._queue.clear()
        self._replayed_through = max(self._replayed_through, last_step)
        self._last_control = None
        self._last_tick = None
        self._pending = None
        self.peers.forget()
        self._held_by.clear()
        self._own_controls.clear()
        # A fresh machine: rounds of the dropped step must not mix with the resumed run's.
        # The formation schedule (with any runtime commands applied to it) carries over.
        schedule = self.machine.schedule
        self.machine = RobotAdmm(self.robot, self.scenario, max_rounds=self._max_rounds)
        self.machine.schedule = schedule
        logger.warning("robot %d waiting for the sim (%s); it brakes to rest when ticks come "
                       "back", self.robot, reason)
        self._outputs.append(Telemetry(
            step=max(last_step, 0), robot=self.robot, rounds=0, primal_residual_mps2=0.0,
            dual_residual_mps2=0.0, solve_time_s=0.0, step_time_s=0.0,
            active_collision_rows=0, fallback=True, waiting=True, **self._message_counts()))

    def _on_bundle(self, bundle: ShareBundle, now: float) -> None:
        if self.phase is Phase.STOPPED:
            return
        self.received += 1
        src, step, robot = bundle.src, bundle.step, self.robot
        if bundle.state_step >= 0 and len(bundle.p) == len(bundle.v) == self.scenario.dim:
            self._store_state(src, bundle.state_step, bundle.p, bundle.v, now)
        for entry in bundle.entries:
            if entry.dst != robot:
                continue
            said = self._held_by.get(src)
            if said is None or step >= said[0]:
                self._held_by[src] = (step, entry.holds)
            machine = self.machine
            before = machine.round
            # After commit this may still answer "done".
            self._outputs.extend(machine.on_entry(step, src, entry))  # ``_send``
            if self.phase is Phase.ROUNDS:
                self._progress(before, now)

    def _progress(self, before: int | None, now: float) -> None:
        """After the machine moved: commit when its rounds are over, else re-arm the round
        timeout when a new round started (``before``: the round before; None at the start)."""
        machine = self.machine
        if machine.finished:
            self._finish_step(now)
        elif before is None or machine.round != before:
            self._arm(_Timer.ROUND, now + self.timing.round_timeout_s, step=machine.step,
                      round_index=machine.round)

    def _on_round_timeout(self, step: int, round_index: int, now: float) -> None:
        machine = self.machine
        if self.phase is not Phase.ROUNDS or machine.step != step or machine.finished:
            return
        before = machine.round
        self.round_timeouts += 1
        self._log_timeout("step %d: round %d timed out after %.3f s", step, round_index,
                          self.timing.round_timeout_s)
        self._send(machine.on_round_timeout(round_index))
        self._progress(before, now)

    def _finish_step(self, now: float) -> None:
        self._disarm(_Timer.ROUND, _Timer.DEADLINE)
        machine = self.machine
        if not machine.finished:
            machine.abort()
        result = machine.commit()
        self.phase = Phase.IDLE
        if self.rest_brake.active and float(np.max(np.abs(result.u - result.u_des))) \
                > fallback.REST_OVERRIDE_MPS2:
            self.rest_brake.overridden()
        if self._on_commit is not None:
            self._on_commit(machine, result)
        status = control_status(result.status)
        if self._step_status is not None and status == "ok":
            status = self._step_status
        control = Control(step=result.step, robot=self.robot, u=pack(result.u),
                          u_des=pack(result.u_des), status=status)
        self._last_control = control
        self._own_controls[result.step] = np.asarray(result.u, dtype=np.float64)
        for old in [s for s in self._own_controls if s <= result.step - _OWN_CONTROLS_KEPT]:
            del self._own_controls[old]
        self._outputs.append(control)
        self._outputs.append(Telemetry(
            step=result.step, robot=self.robot, rounds=max(result.rounds, 0),
            primal_residual_mps2=result.primal_residual_mps2,
            dual_residual_mps2=result.dual_residual_mps2,
            solve_time_s=result.solve_time_s,
            step_time_s=max(now - self._step_t0, 0.0),
            active_collision_rows=forced_collision_rows(machine, result),
            infeasible=result.status == "infeasible",
            fallback=status in ("fallback", "brake"), **self._message_counts()))

    def _message_counts(self) -> dict[str, int]:
        """The cumulative message counters every telemetry message carries."""
        return {"messages_sent": self.sent, "messages_received": self.received,
                "messages_dropped_injected": self.dropped,
                "messages_rejected": self._rejected()}
