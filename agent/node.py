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
is capped at ``REALTIME_DEADLINE_FRACTION * dt_s`` so the control can still make the next tick
boundary, and the round timeout at half of that, so one lost message costs a round, not the
step.

Faults. The receiver applies the seeded channel model, after decoding, to every ADMM message
(link ``robot/j -> robot/i``): dropped, or delivered after its latency. Ticks (link
``sim -> robot/i``) are faulted in real time only; lock-step keeps ticks and controls
reliable, as ``coordinator.inmemory`` does. The final tick and commands are control plane and
never faulted.

Dynamic safety margin. Every step passes the tick's ``age_bound_s`` (0 in lock-step; in real
time the bound ``sim.age`` derives from the measured control delays) to ``begin_step``, which
inflates every barrier distance by ``agent.hocbf.dynamic_margin_m`` for that age; all robots
read it from the same tick, so both ends of every row still agree.

Missed ticks (real time). When the next tick has not come ``MISSED_TICK_FACTOR * dt`` after
the last one, the robot plans that step without it (``agent.fallback``): propagated state,
age = time since its last tick plus that tick's bound, every other robot uncooperative, a
braking nominal, status ``brake``; it tells its neighbours it is out of the step's rounds. A
tick that comes after its step was planned that way is ignored. At most
``MAX_MISSED_STEPS`` steps in a row are planned so: a longer silence is a slow or lost sim,
and the robot waits for the next tick (the sim brakes a robot whose control is older than
its age cap).

Lost neighbours. A robot whose token goes away is passed to the machine as uncooperative (its
rows taken whole, against its worst case) from the next step on, until its token is back; if
it goes during a step, its pairs in that step are closed at once (as if it had withdrawn), so
no round waits for it.

Lost sim. When the sim's token goes away, or no tick came for ``sim_silence_s``, the robot
enters a waiting state: it drops the step in progress (and starts a fresh ADMM machine, so
nothing of the old rounds can mix with the new ones), reports it (a log line and a telemetry
message with ``waiting`` set) and waits. When ticks come back (a restarted sim resuming from
its checkpoint) it brakes to rest first (``agent.fallback.RestBrake``: nominal ``-kd v`` until
slower than 0.05 m/s or for 3 s, status ``brake``), then follows the formation again.

Authenticity. Ticks are taken from ``sim`` only, commands from the coordinator or the operator
only, and an ADMM message only when it came on its sender's own key and its ``src`` is that
sender.

Counters in ``Telemetry`` are cumulative over the run: ``messages_sent`` ADMM messages and
controls published, ``messages_received`` ticks and ADMM messages delivered (after fault
injection), ``messages_dropped_injected`` the ones the channel model dropped,
``messages_rejected`` payloads that failed decoding or a check.

Stops on a final tick, a ``cmd/stop`` command, SIGINT/SIGTERM, or when the coordinator's
liveliness token goes away after it was seen and stays away for ``ORPHAN_GRACE_S`` (no
orphaned robots; the grace keeps a lease that lapsed on an overloaded machine, and came back,
from ending the run).
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, Protocol, TypeVar

import numpy as np
from numpy.typing import NDArray

from agent import fallback
from agent.admm import RobotAdmm, StepResult
from protocol import keys, zconfig
from protocol.codec import Rejection, RejectReason
from protocol.messages import Command, Control, ShareRound, Telemetry, Tick, pack
from protocol.scenario import Scenario
from protocol.transport import (
    Inbound,
    Outbound,
    SignalLatch,
    ZenohEndpoint,
    client_config,
)
from sim.channel import DETERMINISTIC_STEP_DEADLINE_S, ChannelModel, is_deterministic

logger = logging.getLogger("safeform.agent")

FloatArray = NDArray[np.float64]
REALTIME_DEADLINE_FRACTION = 0.8
REALTIME_ROUND_FRACTION = 0.5  # of the real-time step deadline
MISSED_TICK_FACTOR = 1.5  # a tick is missed when it is half a step late
# Planned steps in a row without a tick: beyond that the sim is slow or gone, not dropping
# ticks, and planning further ahead of it would only replace real ticks by guesses.
MAX_MISSED_STEPS = 2
SIM_SILENCE_STEPS = 20
SIM_SILENCE_MIN_S = 1.0
ORPHAN_GRACE_S = 5.0  # the coordinator's token gone this long: nobody will stop us, stop
_OWN_CONTROLS_KEPT = 16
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
    sim_silence_s: float  # no tick for this long: the sim is lost

    @staticmethod
    def for_run(scenario: Scenario, channel: ChannelModel) -> AgentTiming:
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
        if is_deterministic(scenario.mode, channel):
            deadline_s = max(deadline_s, DETERMINISTIC_STEP_DEADLINE_S)
            round_s = deadline_s
        return AgentTiming(round_timeout_s=round_s, step_deadline_s=deadline_s,
                           sim_silence_s=silence_s)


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
                 loop: asyncio.AbstractEventLoop,
                 orphan_grace_s: float = ORPHAN_GRACE_S) -> None:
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
        self.missed_ticks = 0
        self.round_timeouts = 0
        self.deadline_aborts = 0
        self.waiting = False
        self.rest_brake = fallback.RestBrake.for_dt(scenario.dt_s)
        self._active_step: int | None = None
        self._active_status: ControlStatus | None = None  # overrides the machine's status
        self._last_control: Control | None = None
        self._last_tick: Tick | None = None
        self._own_controls: dict[int, FloatArray] = {}
        self._epoch = 0  # bumped when the sim is lost: deliveries of an older epoch are dropped
        self._step_t0 = 0.0
        self._round_timer: asyncio.TimerHandle | None = None
        self._deadline_timer: asyncio.TimerHandle | None = None
        self._miss_timer: asyncio.TimerHandle | None = None
        self._silence_timer: asyncio.TimerHandle | None = None
        self._seen_alive: set[str] = set()
        self._orphan_timer: asyncio.TimerHandle | None = None
        self.orphan_grace_s = orphan_grace_s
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
                or len(tick.v) != n * dim or not np.all(np.isfinite(tick.p + tick.v)):
            self._reject(RejectReason.invalid_body,
                         f"tick {tick.step} does not fit {n} robots in {dim}D")
            return
        if self.mode == "realtime" and not tick.final:
            self._through_link("sim", tick, self._on_tick)
        else:
            self._on_tick(tick)

    def on_admm_payload(self, payload: bytes, key_robot: int | None = None) -> None:
        """A payload from robot ``key_robot``'s ADMM key (None: the key is not known)."""
        env = self.inbound.accept(payload, ShareRound.KIND)
        if env is None or self.stopped.is_set():
            return
        msg = env.body
        assert isinstance(msg, ShareRound)
        if msg.dst != self.robot:
            # Every key this robot reads is addressed to it (``keys.admm_inbox``).
            self._reject(RejectReason.unknown_sender,
                         f"ADMM message to robot {msg.dst} on robot {self.robot}'s inbox")
            return
        if env.sender != f"robot/{msg.src}" or msg.src == self.robot \
                or msg.src >= self.scenario.n_robots \
                or (key_robot is not None and key_robot != msg.src):
            self._reject(RejectReason.unknown_sender,
                         f"ADMM message from {env.sender!r} claims src {msg.src} on the key "
                         f"of robot {key_robot}")
            return
        self._through_link(f"robot/{msg.src}", msg, self._deliver)

    def on_command_payload(self, payload: bytes) -> None:
        env = self.inbound.accept(payload, Command.KIND)
        if env is None:
            return
        assert isinstance(env.body, Command)
        if env.sender not in keys.COMMAND_SENDERS:
            self._reject(RejectReason.unknown_sender, f"command from {env.sender!r}")
            return
        if env.body.name == "stop":
            self.stop(f"stop command from {env.sender}")
            return
        # formation / goal: a schedule change from a common future step (the command says
        # which); collision rows never depend on it, so a robot that gets it late stays safe.
        refused = self.machine.apply_command(env.body)
        if refused:
            logger.warning("command %s from %s refused: %s", env.body.name, env.sender, refused)
        else:
            logger.info("command %s %s from %s", env.body.name, dict(env.body.args), env.sender)

    def on_liveliness(self, key: str, alive: bool) -> None:
        parsed = keys.parse_alive(key)
        if parsed is None:
            return
        role, ident = parsed
        if role == "robot" and ident.isdigit() and int(ident) < self.scenario.n_robots \
                and int(ident) != self.robot:
            # A robot whose token went away is treated as a non-cooperative obstacle from the
            # next step on (the machine takes its rows whole), until its token is back.
            if alive:
                self.lost_robots.discard(int(ident))
            elif key in self._seen_alive and int(ident) not in self.lost_robots:
                self.lost_robots.add(int(ident))
                logger.warning("robot %s left the run: its rows are taken whole from now on",
                               ident)
                self._close_pair_with(int(ident))
        if alive:
            self._seen_alive.add(key)
            if role == "coordinator" and self._orphan_timer is not None:
                self._orphan_timer.cancel()
                self._orphan_timer = None
        elif key in self._seen_alive:
            if role == "coordinator":
                if self._orphan_timer is None:
                    self._orphan_timer = self.loop.call_later(
                        self.orphan_grace_s, self.stop, "coordinator left the run")
            elif role == "sim":
                self._enter_waiting("the sim's token went away")

    def stop(self, reason: str) -> None:
        if self.stopped.is_set():
            return
        self.stop_reason = reason
        self._cancel_timers()
        for timer in (self._miss_timer, self._silence_timer, self._orphan_timer):
            if timer is not None:
                timer.cancel()
        self._miss_timer = self._silence_timer = self._orphan_timer = None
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
            self.loop.call_later(latency_s, self._if_epoch, self._epoch, deliver, item)
        else:
            deliver(item)  # not call_soon: keeps Zenoh's arrival order, as the in-memory bus

    def _if_epoch(self, epoch: int, deliver: Callable[[_T], None], item: _T) -> None:
        if epoch == self._epoch:
            deliver(item)

    def _send(self, messages: list[ShareRound]) -> None:
        for msg in messages:
            self.outbox.admm(msg)
        self.sent += len(messages)

    def _cancel_timers(self) -> None:
        for timer in (self._round_timer, self._deadline_timer):
            if timer is not None:
                timer.cancel()
        self._round_timer = self._deadline_timer = None

    def _arm_silence(self) -> None:
        if self._silence_timer is not None:
            self._silence_timer.cancel()
        self._silence_timer = self.loop.call_later(self.timing.sim_silence_s, self._on_silence)

    def _on_silence(self) -> None:
        self._silence_timer = None
        if not self.stopped.is_set():
            self._enter_waiting(f"no tick for {self.timing.sim_silence_s:.2f} s")

    # ------------------------------------------------------------------ the step

    def _on_tick(self, tick: Tick) -> None:
        if self.stopped.is_set():
            return
        if tick.final:
            self.stop(f"final tick {tick.step}")
            return
        self.received += 1
        self._arm_silence()
        if self.waiting:
            self.waiting = False
            self.rest_brake.start()
            logger.warning("ticks are back at step %d: braking to rest, then following the "
                           "formation again", tick.step)
        step = tick.step
        if step == self._active_step:
            return  # the sim re-published the tick of the step in progress
        last = self._last_control
        if last is not None and step <= last.step:
            if self._last_tick is None or step > self._last_tick.step:
                self._last_tick = tick  # planned without it, but the best base from now on
            if step == last.step and self.mode == "lockstep":
                # The sim re-publishes a tick while controls are missing (start-up races).
                self.outbox.control(last)
                self.sent += 1
            return  # real time: a tick whose step was planned without it, or a delayed one
        if self._active_step is not None:
            if step < self._active_step:
                return  # a delayed old tick
            self._finish_step()  # real time: the next tick came first; this control is late
        self._last_tick = tick
        v_self = tick.velocities()[self.robot]
        braking = self.rest_brake.step(v_self)
        u_des = fallback.braking_nominal(v_self, self.scenario.nominal.kd_per_s) \
            if braking else None
        lost = sorted(self.lost_robots)
        if lost:
            # A restarted neighbour may not know yet that we take its rows whole: tell it we
            # are out of our pair's rounds, so it does not wait for them.
            self._send(fallback.withdrawal(self.robot, step, lost))
        self._begin(step, tick.t_s, tick.positions(), tick.velocities(), uncooperative=lost,
                    u_des=u_des, age_s=tick.age_bound_s, status="brake" if braking else None)
        if self.mode == "realtime":
            self._arm_miss(step + 1, self.loop.time() + MISSED_TICK_FACTOR * self.scenario.dt_s)

    def _begin(self, step: int, t_s: float, p: FloatArray, v: FloatArray, *,
               uncooperative: list[int], u_des: FloatArray | None, age_s: float,
               status: ControlStatus | None) -> None:
        self._active_step = step
        self._active_status = status
        self._step_t0 = time.perf_counter()
        out = self.machine.begin_step(step, t_s, p, v, uncooperative=uncooperative,
                                      u_des=u_des, age_s=age_s)
        self._deadline_timer = self.loop.call_later(self.timing.step_deadline_s,
                                                    self._on_deadline, step)
        self._send(out)
        self._progress(before=-2)

    def _arm_miss(self, step: int, at: float) -> None:
        if self._miss_timer is not None:
            self._miss_timer.cancel()
        self._miss_timer = self.loop.call_at(at, self._on_missed_tick, step, at)

    def _on_missed_tick(self, step: int, at: float) -> None:
        """Real time: tick ``step`` did not come; plan the step without it."""
        self._miss_timer = None
        last = self._last_tick
        if self.stopped.is_set() or self.waiting or last is None or last.step >= step \
                or step >= self.scenario.steps:  # the final tick is late: no step to plan
            return
        if step - last.step > MAX_MISSED_STEPS:
            return  # wait for the next tick (or the silence watchdog)
        if self._active_step is not None:
            self._finish_step()  # our previous step ran late; its control goes out now
        sc = self.scenario
        since = step - last.step
        own_u = [fallback.applied_over(self._own_controls, last.step + s, sc.dim)
                 for s in range(since)]
        p_hat, v_hat = fallback.propagate_missed(last.positions(), last.velocities(),
                                                 self.robot, own_u, sc.dt_s)
        self.missed_ticks += 1
        others = [j for j in range(sc.n_robots) if j != self.robot]
        self._send(fallback.withdrawal(self.robot, step, others))
        self._begin(step, step * sc.dt_s, p_hat, v_hat, uncooperative=others,
                    u_des=fallback.braking_nominal(v_hat[self.robot], sc.nominal.kd_per_s),
                    age_s=fallback.missed_age_s(since, sc.dt_s, last.age_bound_s),
                    status="brake")
        self._arm_miss(step + 1, at + sc.dt_s)

    def _close_pair_with(self, lost: int) -> None:
        """A neighbour left during a step: close its pair as if it had withdrawn."""
        machine = self.machine
        if self._active_step is None or machine.finished or lost not in machine.pairs:
            return
        before = machine.round
        for msg in fallback.withdrawal(lost, machine.step, [self.robot]):
            self._send(machine.on_message(msg))
        self._progress(before)

    def _enter_waiting(self, reason: str) -> None:
        if self.waiting or self.stopped.is_set():
            return
        self.waiting = True
        self._epoch += 1
        self._cancel_timers()
        for timer in (self._miss_timer, self._silence_timer):
            if timer is not None:
                timer.cancel()
        self._miss_timer = self._silence_timer = None
        last_step = self.machine.step
        self._active_step = None
        self._last_control = None
        self._last_tick = None
        self._own_controls.clear()
        # A fresh machine: rounds of the dropped step must not mix with the resumed run's.
        # The formation schedule (with any runtime commands applied to it) carries over.
        schedule = self.machine.schedule
        self.machine = RobotAdmm(self.robot, self.scenario)
        self.machine.schedule = schedule
        logger.warning("robot %d waiting for the sim (%s); it brakes to rest when ticks come "
                       "back", self.robot, reason)
        self.outbox.telemetry(Telemetry(
            step=max(last_step, 0), robot=self.robot, rounds=0, primal_residual_mps2=0.0,
            dual_residual_mps2=0.0, solve_time_s=0.0, step_time_s=0.0,
            active_collision_rows=0, fallback=True, messages_sent=self.sent,
            messages_received=self.received, messages_dropped_injected=self.dropped,
            messages_rejected=self.inbound.rejected, waiting=True))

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
        self.round_timeouts += 1
        self._log_timeout("step %d: round %d timed out after %.3f s", step, round_index,
                          self.timing.round_timeout_s)
        self._send(machine.on_round_timeout(round_index))
        self._progress(before)

    def _on_deadline(self, step: int) -> None:
        self._deadline_timer = None
        if self._active_step == step and not self.stopped.is_set():
            self.deadline_aborts += 1
            self._log_timeout("step %d: step deadline %.3f s reached in round %d; committing",
                              step, self.timing.step_deadline_s, self.machine.round)
            self._finish_step()

    def _log_timeout(self, fmt: str, *args: object) -> None:
        # In lock-step a timeout makes the run differ from the in-memory runner: say so.
        # In real time they are part of the plan (one per late message) and only counted.
        level = logging.WARNING if self.mode == "lockstep" else logging.DEBUG
        logger.log(level, fmt, *args)

    def _finish_step(self) -> None:
        self._cancel_timers()
        machine = self.machine
        if not machine.finished:
            machine.abort()
        result = machine.commit()
        self._active_step = None
        status = _status(result.status)
        if self._active_status is not None and status == "ok":
            status = self._active_status
        control = Control(step=result.step, robot=self.robot, u=pack(result.u),
                          u_des=pack(result.u_des), status=status)
        self._last_control = control
        self._own_controls[result.step] = np.asarray(result.u, dtype=np.float64)
        for old in [s for s in self._own_controls if s <= result.step - _OWN_CONTROLS_KEPT]:
            del self._own_controls[old]
        self.outbox.control(control)
        self.sent += 1
        self.outbox.telemetry(self._telemetry(result, status))

    def _telemetry(self, result: StepResult, status: ControlStatus) -> Telemetry:
        finite = bool(np.all(np.isfinite(result.u)))
        return Telemetry(
            step=result.step, robot=self.robot, rounds=max(result.rounds, 0),
            primal_residual_mps2=result.primal_residual_mps2,
            dual_residual_mps2=result.dual_residual_mps2,
            solve_time_s=result.solve_time_s,
            step_time_s=time.perf_counter() - self._step_t0,
            active_collision_rows=forced_collision_rows(self.machine, result),
            infeasible=result.status == "infeasible" or not finite,
            fallback=status in ("fallback", "brake"),
            messages_sent=self.sent, messages_received=self.received,
            messages_dropped_injected=self.dropped,
            messages_rejected=self.inbound.rejected,
        )


# --------------------------------------------------------------------------- Zenoh wiring


class ZenohAgentOutbox:
    """Publishes a robot's messages on its own keys (ADMM: one key per destination)."""

    def __init__(self, endpoint: ZenohEndpoint, run: str, robot_id: int, n_robots: int,
                 outbound: Outbound) -> None:
        self._out = outbound
        self._admm = {j: endpoint.publisher(keys.robot_admm_to(run, robot_id, j))
                      for j in range(n_robots) if j != robot_id}
        self._control = endpoint.publisher(keys.robot_control(run, robot_id))
        self._telemetry = endpoint.publisher(keys.robot_telemetry(run, robot_id))

    def admm(self, message: ShareRound) -> None:
        pub = self._admm.get(message.dst)
        if pub is not None:
            pub.put(self._out.encode(message))

    def control(self, message: Control) -> None:
        self._control.put(self._out.encode(message))

    def telemetry(self, message: Telemetry) -> None:
        self._telemetry.put(self._out.encode(message))


async def run_agent(robot_id: int, scenario: Scenario, *, run: str, connect: str,
                    key: bytes | None, zenoh_user: zconfig.JsonDict | None = None) -> str:
    """Run one robot until it stops; returns why it stopped. ``scenario`` has the CLI
    overrides applied (``sim.options.effective_scenario``)."""
    loop = asyncio.get_running_loop()
    signals = SignalLatch(loop)
    try:
        endpoint = ZenohEndpoint.open(client_config(connect, zenoh_user), loop)
        try:
            return await _serve(robot_id, scenario, run, key, endpoint, signals)
        finally:
            endpoint.close()
    finally:
        signals.restore()


def _admm_handler(node: RobotNode, run: str) -> Callable[[str, bytes, int], None]:
    """ADMM samples addressed to this robot, with the sender robot taken from the key."""
    def handle(key: str, payload: bytes, _t_recv_ns: int) -> None:
        robot = keys.parse_robot_key(run, key)
        if robot is None or robot[1] != "admm":
            node.on_admm_payload(payload, -1)  # decoded, counted, rejected for its key
        else:
            node.on_admm_payload(payload, robot[0])

    return handle


async def _serve(robot_id: int, scenario: Scenario, run: str, key: bytes | None,
                 endpoint: ZenohEndpoint, signals: SignalLatch) -> str:
    n = scenario.n_robots
    senders = ["sim", *keys.COMMAND_SENDERS, *(f"robot/{j}" for j in range(n))]
    outbox = ZenohAgentOutbox(endpoint, run, robot_id, n,
                              Outbound(f"robot/{robot_id}", key=key))
    node = RobotNode(robot_id, scenario, channel=ChannelModel(scenario.network, scenario.seed),
                     outbox=outbox,
                     inbound=Inbound(f"robot/{robot_id}", key=key, senders=senders),
                     loop=asyncio.get_running_loop())
    signals.forward_to(node.stop)
    # Subscribers first, token last: whoever sees the token can reach this robot.
    endpoint.subscribe(keys.sim_tick(run), node.on_tick_payload)
    endpoint.subscribe_keyed(keys.admm_inbox(run, robot_id), _admm_handler(node, run))
    endpoint.subscribe(keys.all_commands(run), node.on_command_payload)
    endpoint.watch_liveliness(keys.all_alive(run), node.on_liveliness)
    endpoint.declare_token(keys.alive(run, "robot", robot_id))
    logger.info("robot %d up (round timeout %.3f s, step deadline %.3f s, sim silence %.2f s)",
                robot_id, node.timing.round_timeout_s, node.timing.step_deadline_s,
                node.timing.sim_silence_s)
    await node.stopped.wait()
    logger.info("robot %d stopping: %s (sent %d, received %d, dropped %d, rejected %d, missed "
                "ticks %d, round timeouts %d, deadline aborts %d)", robot_id, node.stop_reason,
                node.sent, node.received, node.dropped, node.inbound.rejected,
                node.missed_ticks, node.round_timeouts, node.deadline_aborts)
    return node.stop_reason
