"""The world: the asyncio + Zenoh shell that owns the clock and the robots' states.

``SimNode`` knows nothing about Zenoh: controls come in as payload bytes, ticks go out through
a ``SimOutbox``. ``run_sim`` wires it to a Zenoh session.

It waits until every robot's liveliness token is present, then publishes tick 0 (all states;
``u_applied`` is the control applied over the previous step, empty at step 0). Every tick goes
out in full on ``keys.sim_tick`` (the coordinator records it) and as one sensor sample per
robot on ``keys.sim_sensor`` (``Tick.sensor_sample``: that robot's own state, what its own
sensors measure). The sim hands no robot another robot's state and decides nothing for the
robots: they exchange their states themselves (``agent.peers``).

- Lock-step (default, deterministic): the sim integrates step k (``zoh_step``) once the controls
  of step k of every robot that was present at tick k (and still is) arrived, then publishes
  tick k+1; ``age_bound_s`` is 0. A robot whose token goes away is not waited for. If a control
  is still missing after ``LOCKSTEP_DEADLINE_FACTOR * step_deadline_s`` (robots abort their
  rounds at ``step_deadline_s`` and then commit, the rest covers commit and transport) the sim
  goes on. Over a perfect channel both deadlines are at least ``DETERMINISTIC_STEP_DEADLINE_S``:
  there the run must equal the in-memory runner, and a busy machine must slow it down, not
  change it. A missing control (robot lost or late) is replaced by that robot's **braking
  control** ``-kd v`` clipped to ``u_max`` (``protocol.dynamics.braking_mps2``), not by its
  last one: a lost robot is an obstacle every other robot takes whole against any control within
  ``u_max``, and braking brings it to rest instead of sending it on along a plan nobody shares
  any more. While controls are missing and none arrived for ``republish_s``, the current tick is
  re-published: a robot whose subscription was not routed yet when it was first sent (start-up
  race, or a restarted robot) gets it again, and a robot that already committed answers with its
  cached control.
- Real time: tick k goes out at wall-clock ``t0 + k dt`` (when the sim itself falls more than
  a step behind, e.g. on an overloaded machine, it moves ``t0`` instead of publishing a burst
  of ticks to catch up: sim time is the world's time, and the world waits). Controls are
  applied (latched) at tick boundaries only: at ``t_k`` each robot's newest control that
  arrived since the last boundary takes effect, if the state it was computed from is no
  older than the bound its tick announced (``sim.age``), else it is dropped as late. So
  every step integrates one constant acceleration per robot and the record is exact. A robot
  with no new control keeps its last one (held: a lost message, a slow step) as long as the
  state it was computed from is no older than the 0.3 s cap, then gets its braking control, as
  does a robot whose token is gone. A control for a tick the sim has not published yet (a
  robot took a stalled sim for a missed tick) waits for that tick. Every tick carries
  ``age_bound_s`` from the measured control delays and the ages of the controls in effect
  (see ``sim.age``); the robots inflate their barrier distances by the matching dynamic
  margin.

Disturbance: with ``scenario.disturbance.max_mps2`` set, every step adds the seeded
disturbance (``protocol.dynamics.disturbance_mps2``, the same draw as the in-memory reference) to
the controls it integrates; ``u_applied`` in the next tick includes it.

Faults: the channel model is applied to controls (link ``robot/i -> sim``) in real time only;
lock-step keeps ticks and controls reliable, as ``coordinator.reference.inmemory`` does.

Authenticity: a control is taken only from the robot whose key it came on, with the matching
``robot`` field (``protocol.keys.owners_of``); anything else is rejected and counted. These
checks run before the replay window records the message (``Inbound.accept(check=)``), so a
rejected control never moves it.

Refused controls (lock-step, signed runs): a control of the current step that its robot did
send (its mac checks out) but that fails its checks (non-finite numbers, wrong shape:
``refused``) will not come right by waiting, so the sim does not wait for it: that robot gets
its braking control for the step, as a missing one would, and the run steps on. A robot whose
controls are refused ``REFUSED_STEPS_LIMIT`` steps running is broken, not unlucky: the sim
ends the run with an error naming it. Without a run key a refused control proves nothing
(anyone can claim to be robot 3), and a message that fails a check must not change the run,
so it is only counted; the sim then waits for a valid control up to the deadline, and a
robot that is present but sends no valid control by the deadline ``MISSED_STEPS_LIMIT`` steps
running ends the run with an error naming it. Either way no lock-step run waits without
bound for a robot that will never answer.

Checkpoints: with ``checkpoint_path`` the sim writes ``sim.checkpoint`` before publishing each
tick, so a restarted sim (``resume=``) goes on from the last tick the robots may have seen,
with the same state, latched controls and counters. Robots that lost the sim brake to rest
when its ticks come back (``agent.node``).

After ``scenario.steps`` steps it publishes the final tick (``final=True``, step = steps,
the last state) and waits up to ``linger_s`` for the robots' tokens to go (re-publishing the
final tick meanwhile), then exits. It stops early on SIGINT/SIGTERM, a ``cmd/stop`` command
from the coordinator, or when the coordinator's token goes away after it was seen and stays
away for ``ORPHAN_GRACE_S`` (a lease that lapsed on an overloaded machine comes back).
"""

from __future__ import annotations

import asyncio
import json
import logging
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Protocol, TypeVar

import numpy as np

from protocol import keys, zconfig
from protocol.arrays import FloatArray
from protocol.channel import DETERMINISTIC_STEP_DEADLINE_S, ChannelModel, is_deterministic
from protocol.codec import Envelope, Rejection, RejectReason
from protocol.dynamics import braking_mps2, disturbance_mps2, zoh_step
from protocol.messages import Command, Control, Tick, pack
from protocol.scenario import Scenario
from protocol.sensing import Sensors
from protocol.transport import Inbound, Outbound, SignalLatch, ZenohEndpoint, client_config
from sim import checkpoint as ckpt
from sim.age import AgeBound
from sim.latch import RealtimeLatch, SimCounters

logger = logging.getLogger("safeform.sim")

LOCKSTEP_DEADLINE_FACTOR = 2.0
REPUBLISH_S = 0.25
LINGER_S = 2.0
ORPHAN_GRACE_S = 5.0
# Every robot's token within this long, or the sim gives up: 50 robot processes spawned on a
# loaded 2-core machine took about a minute to come up.
STARTUP_TIMEOUT_S = 300.0
EXIT_STOPPED = 3  # process exit status when stopped before the end
EXIT_FAILED = 1  # process exit status when the sim ended the run on an error of its own
FAILED_PREFIX = "failed: "  # the stop reason of such an end
REFUSED_STEPS_LIMIT = 20  # lock-step: a robot's controls refused this many steps running
MISSED_STEPS_LIMIT = 3  # lock-step: a present robot without a control by the deadline
_REFUSED_REASONS = (RejectReason.non_finite, RejectReason.invalid_body)
_T = TypeVar("_T")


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
    """Clock, world state and control collection (no Zenoh in here)."""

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
        self._u_max_mps2 = scenario.fleet().u_max_mps2  # each robot's own, for braking
        self.mode = scenario.mode
        self.channel = channel
        self.outbox = outbox
        self.inbound = inbound
        self.loop = loop
        self.republish_s = republish_s
        self.linger_s = linger_s
        step_deadline_s = scenario.admm.step_deadline_s
        if is_deterministic(scenario.mode, channel):
            step_deadline_s = max(step_deadline_s, DETERMINISTIC_STEP_DEADLINE_S)
        self.lockstep_deadline_s = LOCKSTEP_DEADLINE_FACTOR * step_deadline_s
        self.checkpoint_path = checkpoint_path
        if resume is not None and not resume.fits(self.n, self.dim):
            raise ckpt.CheckpointError(f"checkpoint does not fit {self.n} robots in "
                                       f"{self.dim}D")
        self.resume = resume
        self.counters = SimCounters()
        if resume is not None:
            for name, value in resume.counters.items():
                if hasattr(self.counters, name):
                    setattr(self.counters, name, value)
        self.age = AgeBound(scenario.dt_s)
        self.latch = RealtimeLatch(self.n, scenario.dt_s, self.age,
                                   lambda robot, v_robot: self._braking(robot, v_robot))
        self.stopping = asyncio.Event()
        self.stop_reason = ""
        self._wake = asyncio.Event()  # a control arrived, a robot left, or stop
        self._robots_changed = asyncio.Event()
        self._robots_alive: set[int] = set()
        self._seen_alive: set[str] = set()
        self._step = -1  # the step whose controls are being collected (lock-step)
        self._expected: set[int] = set()  # lock-step: robots whose step controls are awaited
        self._controls: dict[int, Control] = {}
        self._refused: dict[int, Rejection] = {}  # lock-step: this step's refused controls
        self._refused_run: dict[int, int] = {}  # steps running each robot was refused
        self._missed_run: dict[int, int] = {}  # steps running each present robot missed
        self._tick: Tick | None = None
        self._orphan_timer: asyncio.TimerHandle | None = None
        self.orphan_grace_s = orphan_grace_s
        self.startup_timeout_s = startup_timeout_s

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
        if self.mode == "realtime":
            self._through_link(f"robot/{ctl.robot}", ctl, self._take_realtime)
        else:
            self._take_lockstep(ctl)

    def _maybe_refused(self, rejection: Rejection | None,
                       owners: tuple[str, ...] | None) -> None:
        """Lock-step: a control of the current step that its robot sent and that failed its
        checks; stop waiting for that robot this step (it is braked)."""
        if self.inbound.key is None:
            return  # unsigned: the sender is only what the payload claims
        if rejection is None or rejection.reason not in _REFUSED_REASONS \
                or self.mode != "lockstep" or rejection.step != self._step \
                or rejection.sender is None or not rejection.sender.startswith("robot/"):
            return
        if owners is not None and rejection.sender not in owners:
            return  # claims to be another robot's: no reason to stop waiting for that one
        ident = rejection.sender.removeprefix("robot/")
        if not ident.isdigit():
            return
        robot = int(ident)
        if robot in self._expected and robot not in self._controls \
                and robot not in self._refused:
            self._refused[robot] = rejection
            self._wake.set()

    def on_control_sample(self, key: str, payload: bytes, _t_recv_ns: int) -> None:
        self.on_control_payload(payload, key)

    def on_command_payload(self, payload: bytes) -> None:
        env = self.inbound.accept(payload, Command.KIND)
        if env is None or not isinstance(env.body, Command):
            return
        if env.sender not in keys.COMMAND_SENDERS:
            self._reject(RejectReason.unknown_sender, f"command from {env.sender!r}")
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
            if alive:
                if robot not in self._robots_alive and self._tick is not None:
                    logger.info("robot %d (re)joined at step %d; its controls are taken "
                                "from the next tick on", robot, self._step)
                self._robots_alive.add(robot)
            else:
                self._robots_alive.discard(robot)
                if key in self._seen_alive and self._tick is not None and not self._tick.final:
                    logger.warning("robot %d left the run at step %d: braking it until it "
                                   "is back", robot, max(self._step, 0))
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

    def _take_lockstep(self, ctl: Control) -> None:
        if ctl.step != self._step:
            if ctl.step < self._step:
                self.counters.late += 1  # a repeat answering a re-published tick
            return
        if ctl.robot in self._controls:
            return  # a repeat answering a re-published tick
        self._controls[ctl.robot] = ctl
        self.counters.received += 1
        self._wake.set()

    def _take_realtime(self, ctl: Control) -> None:
        self.latch.take(ctl, self.loop.time(), self._step, self.counters)

    def _publish(self, tick: Tick) -> None:
        self._tick = tick
        self.outbox.tick(tick)
        self.counters.ticks_published += 1
        self.counters.sent += self.n

    def _checkpoint(self, step: int, p: FloatArray, v: FloatArray, u_latched: FloatArray,
                    u_applied: FloatArray | None, source: list[int]) -> None:
        if self.checkpoint_path is None:
            return
        cp = ckpt.Checkpoint(
            run=self.run_id, scenario=self.scenario.name, mode=self.mode, step=step,
            t_s=step * self.scenario.dt_s, p_m=p, v_mps=v, u_latched_mps2=u_latched,
            u_applied_mps2=u_applied, source_step=tuple(source),
            counters=self.stats())
        try:
            ckpt.write_atomic(self.checkpoint_path, ckpt.to_json(cp))
        except OSError as err:  # a full disk must not stop the world; say so once a step
            logger.warning("step %d: cannot write the checkpoint: %s", step, err)

    def _disturbance(self, step: int) -> FloatArray:
        """The world's additive acceleration disturbance over ``step`` (seeded, zero unless the
        scenario sets ``disturbance.max_mps2``): the same draw as the in-memory reference."""
        sc = self.scenario
        return disturbance_mps2(sc.seed, step, self.n, self.dim, sc.disturbance.max_mps2)

    def _braking(self, robot: int, v_robot: FloatArray) -> FloatArray:
        """The world's braking control of ``robot``, within that robot's own bound."""
        sc = self.scenario
        return braking_mps2(v_robot, sc.nominal.kd_per_s, float(self._u_max_mps2[robot]))

    # ------------------------------------------------------------------ the clock

    async def wait_for_robots(self) -> bool:
        """Until every robot's token is present; False if stopped first, or if they are not
        all there within ``startup_timeout_s`` (the sim then stops, naming the missing ones:
        no process waits without a bound)."""
        deadline = self.loop.time() + self.startup_timeout_s
        while len(self._robots_alive) < self.n and not self.stopping.is_set():
            self._robots_changed.clear()
            if not await _wait(self._robots_changed, deadline - self.loop.time()):
                missing = sorted(set(range(self.n)) - self._robots_alive)
                self.stop(f"robots {missing} did not join within {self.startup_timeout_s:g} s")
        return not self.stopping.is_set()

    async def run(self) -> str:
        """Run the whole scenario; returns why it ended (``completed`` or the stop reason)."""
        if not await self.wait_for_robots():
            return self.stop_reason
        sc = self.scenario
        if self.resume is not None:
            cp = self.resume
            first, p, v = cp.step, cp.p_m.copy(), cp.v_mps.copy()
            u_latched, u_applied = cp.u_latched_mps2.copy(), cp.u_applied_mps2
            source = list(cp.source_step)
            self.counters.resumed += 1
            logger.info("resuming at step %d (t = %.3f s) from the checkpoint", first, cp.t_s)
        else:
            first = 0
            p, v = sc.initial_state()
            u_latched, u_applied = np.zeros((self.n, self.dim)), None
            source = [-1] * self.n
        logger.info("all %d robots present: starting (%s, %d steps)", self.n, self.mode,
                    sc.steps)
        if self.mode == "lockstep":
            result = await self._run_lockstep(first, p, v, u_applied)
        else:
            result = await self._run_realtime(first, p, v, u_latched, u_applied, source)
        if result is None:
            return self.stop_reason
        p, v, u_applied = result
        self._step = sc.steps
        final = self._make_tick(sc.steps, p, v, u_applied, final=True)
        self._publish(final)
        await self._linger(final)
        return "completed"

    async def _run_lockstep(self, first: int, p: FloatArray, v: FloatArray,
                            u_applied: FloatArray | None
                            ) -> tuple[FloatArray, FloatArray, FloatArray | None] | None:
        sc = self.scenario
        for k in range(first, sc.steps):
            self._step, self._controls, self._refused = k, {}, {}
            self._expected = set(self._robots_alive)
            self._checkpoint(k, p, v, np.zeros((self.n, self.dim)), u_applied, [-1] * self.n)
            self._publish(self._make_tick(k, p, v, u_applied))
            missed = await self._collect_lockstep(k)
            if self.stopping.is_set():
                return None
            if self._count_refused(k) or self._count_missed(k, missed):
                return None
            u_applied = self._lockstep_controls(v) + self._disturbance(k)
            p, v = zoh_step(p, v, u_applied, sc.dt_s)
        return p, v, u_applied

    async def _run_realtime(self, first: int, p: FloatArray, v: FloatArray,
                            u_latched: FloatArray, u_applied: FloatArray | None,
                            source: list[int]
                            ) -> tuple[FloatArray, FloatArray, FloatArray | None] | None:
        sc = self.scenario
        dt = sc.dt_s
        t0 = self.loop.time() - first * dt
        for k in range(first, sc.steps):
            self._step = k
            if k > first:
                u_latched = self._latch(k, v, u_latched, source)
            bound = self.latch.publish(k, self.loop.time())
            self._checkpoint(k, p, v, u_latched, u_applied, source)
            self._publish(self._make_tick(k, p, v, u_applied, age_bound_s=bound))
            await _wait(self.stopping, t0 + (k + 1) * dt - self.loop.time())
            if self.stopping.is_set():
                return None
            behind_s = self.loop.time() - (t0 + (k + 1) * dt)
            if behind_s > dt:
                # The sim itself stalled (an overloaded machine): the world pauses with it.
                # Catching up would publish a burst of ticks no robot could answer in time.
                t0 += behind_s
                self.counters.overruns += 1
                if self.counters.overruns == 1 or self.counters.overruns % 100 == 0:
                    logger.warning("step %d: the sim fell %.3f s behind the wall clock; the "
                                   "world waits for it (%d times so far)", k, behind_s,
                                   self.counters.overruns)
            u_applied = u_latched + self._disturbance(k)
            p, v = zoh_step(p, v, u_applied, dt)
        return p, v, u_applied

    def _latch(self, k: int, v: FloatArray, u_latched: FloatArray,
               source: list[int]) -> FloatArray:
        """Real time, at boundary ``t_k``: the accelerations of step k (``sim.latch``)."""
        return self.latch.latch(k, self.loop.time(), v, u_latched, source, self._robots_alive,
                                self.counters)

    def _make_tick(self, step: int, p: FloatArray, v: FloatArray, u_applied: FloatArray | None,
                   final: bool = False, age_bound_s: float = 0.0) -> Tick:
        # t_s = k dt exactly as the in-memory runner (no accumulated sum).
        return Tick(step=step, t_s=step * self.scenario.dt_s, n_robots=self.n, dim=self.dim,
                    p=pack(p), v=pack(v), u_applied=() if u_applied is None else pack(u_applied),
                    age_bound_s=age_bound_s, final=final)

    def _missing(self) -> list[int]:
        """Lock-step: robots whose control of the current step is still awaited."""
        return sorted((self._expected & self._robots_alive) - set(self._controls)
                      - set(self._refused))

    def _count_refused(self, step: int) -> bool:
        """Track refused controls over steps; True (and stop) once a robot's were refused
        ``REFUSED_STEPS_LIMIT`` steps running."""
        for robot in range(self.n):
            if robot in self._controls or robot not in self._refused:
                self._refused_run.pop(robot, None)
                continue
            run = self._refused_run.get(robot, 0) + 1
            self._refused_run[robot] = run
            if run == 1:
                logger.warning("step %d: robot %d sent a control that failed its checks "
                               "(%s: %s); braking it", step, robot,
                               self._refused[robot].reason, self._refused[robot].detail)
            if run >= REFUSED_STEPS_LIMIT:
                logger.error("step %d: robot %d's controls failed their checks %d steps "
                             "running (%s); ending the run", step, robot, run,
                             self._refused[robot].reason)
                self.stop(f"{FAILED_PREFIX}robot {robot}'s controls failed their checks "
                          f"{run} steps running ({self._refused[robot].reason})")
                return True
        return False

    def _count_missed(self, step: int, missed: list[int]) -> bool:
        """Track present robots that sent no valid control by the deadline; True (and stop)
        once one did so ``MISSED_STEPS_LIMIT`` steps running."""
        for robot in range(self.n):
            if robot not in missed:
                self._missed_run.pop(robot, None)
                continue
            run = self._missed_run.get(robot, 0) + 1
            self._missed_run[robot] = run
            if run >= MISSED_STEPS_LIMIT:
                logger.error("step %d: robot %d is present but sent no valid control by the "
                             "deadline %d steps running; ending the run", step, robot, run)
                self.stop(f"{FAILED_PREFIX}robot {robot} sent no valid control by the "
                          f"deadline ({self.lockstep_deadline_s:g} s) {run} steps running")
                return True
        return False

    async def _collect_lockstep(self, step: int) -> list[int]:
        """Until every awaited control is in or the deadline; returns the robots still
        missing at the deadline."""
        deadline = self.loop.time() + self.lockstep_deadline_s
        while self._missing() and not self.stopping.is_set():
            remaining = deadline - self.loop.time()
            if remaining <= 0.0:
                missing = self._missing()
                logger.warning("step %d: no control from robots %s by the deadline; braking "
                               "them", step, missing)
                return missing
            self._wake.clear()
            if not await _wait(self._wake, min(remaining, self.republish_s)) \
                    and self._tick is not None and self._missing():
                self.counters.republished += 1
                self._publish(self._tick)
        return []

    def _lockstep_controls(self, v: FloatArray) -> FloatArray:
        """Step controls (N, dim): the arrived ones, the braking control elsewhere."""
        u = np.zeros((self.n, self.dim))
        for robot in range(self.n):
            ctl = self._controls.get(robot)
            if ctl is None:
                self.counters.braked += 1
                self.counters.refused += robot in self._refused
                u[robot] = self._braking(robot, v[robot])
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
