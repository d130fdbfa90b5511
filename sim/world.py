"""The world's rules as a sans-IO machine: what to integrate, what each tick carries, which
controls act, which are held, dropped as late or refused, braking for the missing ones, the
lock-step deadline and what a checkpoint holds.

Modelled on ``agent.step`` (and aioquic): every entry takes ``now`` (seconds on any monotonic
clock: the event loop's in the sim process, a virtual one in
``coordinator.reference.inmemory``), the machine says when it next needs to run
(``get_timer``) and collects what it wants done (``take_outputs``: a tick to publish with the
checkpoint to write before it, a step integrated). It opens no socket, reads no clock and
starts no task, so the sim process (``sim.node``, the asyncio + Zenoh shell around it) and the
in-memory reference run one copy of these rules.

Inputs: ``start`` (every robot is present, or the reference begins), ``receive_control`` (a
control that passed its authenticity checks, at the time it reached the sim), ``refuse`` (a
signed control of the current step that failed its checks), ``robot_alive`` (a robot's token
came or went) and ``handle_timer``.

- Lock-step (default, deterministic): step k is integrated (``zoh_step``) once the controls of
  step k of every robot that was present at tick k (and still is) are in or refused, then tick
  k+1 goes out; ``age_bound_s`` is 0. A robot whose token goes away is not waited for. If a
  control is still missing ``LOCKSTEP_DEADLINE_FACTOR * step_deadline_s`` after its tick
  (robots abort their rounds at ``step_deadline_s`` and then commit, the rest covers commit and
  transport) the world goes on. Over a perfect channel both deadlines are at least
  ``DETERMINISTIC_STEP_DEADLINE_S``: there the run must equal the in-memory runner, and a busy
  machine must slow it down, not change it. A missing control (robot lost, late or refused) is
  replaced by that robot's **braking control** ``-kd v`` clipped to its own ``u_max``
  (``protocol.dynamics.braking_mps2``), not by its last one: a lost robot is an obstacle every
  other robot takes whole against any control within ``u_max``, and braking brings it to rest
  instead of sending it on along a plan nobody shares any more. Controls are the reliable
  control plane: no fault is injected on them.
- Real time: tick k goes out at ``t0 + k dt`` (when the world is asked to run more than a step
  after a boundary, e.g. an overloaded machine, it moves ``t0`` instead of publishing a burst
  of ticks to catch up: sim time is the world's time, and the world waits). A control reaches
  the world over the robot's actuator link ``robot/i -> sim`` (reliable unless
  ``network.actuator`` asks for faults, ``protocol.channel``: then dropped, or held in the
  machine's own queue for its latency) and is applied only at tick
  boundaries (``sim.latch``: the newest control since the last boundary, if its state is no
  older than its tick's bound, else dropped as late; none new: the last one held up to the
  age cap, then braked, as is a robot whose token is gone or that has no control of its own
  in effect: braked from its velocity at each boundary; ``sim.age`` derives every tick's
  ``age_bound_s``). Every step integrates one constant acceleration per robot, and the next
  tick names the robots braked over it (``Tick.braked``).

Refused controls (lock-step): a refused control will not come right by waiting, so the robot
gets its braking control for the step and the world steps on. A robot whose controls are
refused ``REFUSED_STEPS_LIMIT`` steps running is broken, not unlucky; a present robot that
sends no control by the deadline ``MISSED_STEPS_LIMIT`` steps running is too: either ends the
run (``end_reason`` starts with ``FAILED_PREFIX``), so no lock-step run waits without bound.

Disturbance: with ``scenario.disturbance.max_mps2`` set, every step adds the seeded
disturbance (``protocol.dynamics.disturbance_mps2``) to the controls it integrates; the next
tick's ``u_applied`` includes it.

Resume: a world built with ``resume=`` (a checkpoint, ``sim.checkpoint``) goes on from that
tick with its state, latched controls and counters; ``Publish.checkpoint`` is what to write
before each tick goes out, so the newest checkpoint is never older than a tick a robot saw.

After ``scenario.steps`` steps it publishes the final tick (``final=True``, the last state) and
is ``finished``; a real-time world still takes controls then (they count as late or
superseded, as in the sim process's linger).
"""

from __future__ import annotations

import heapq
import itertools
import logging
from dataclasses import asdict, dataclass

import numpy as np

from protocol.arrays import FloatArray
from protocol.channel import DETERMINISTIC_STEP_DEADLINE_S, ChannelModel, is_deterministic
from protocol.dynamics import braking_mps2, disturbance_mps2, zoh_step
from protocol.messages import Control, Tick, pack
from protocol.scenario import Scenario
from sim import checkpoint as ckpt
from sim.age import AgeBound
from sim.latch import RealtimeLatch, SimCounters

logger = logging.getLogger("safeform.sim")

LOCKSTEP_DEADLINE_FACTOR = 2.0
REFUSED_STEPS_LIMIT = 20  # lock-step: a robot's controls refused this many steps running
MISSED_STEPS_LIMIT = 3  # lock-step: a present robot without a control by the deadline
FAILED_PREFIX = "failed: "  # the end reason of a run the world ended on an error of its own


@dataclass(frozen=True, slots=True)
class Publish:
    """Publish ``tick`` now (the full tick, and each robot's sensor sample of it); before it,
    write ``checkpoint`` (None for the final tick, which nothing resumes from)."""

    tick: Tick
    checkpoint: ckpt.Checkpoint | None


@dataclass(frozen=True, slots=True)
class Stepped:
    """Step ``step`` was integrated: the state at its tick and the accelerations (disturbance
    included) held over ``[t_k, t_k + dt)``; ``braked``: the robots whose acceleration is the
    world's braking control, for want of one of their own."""

    step: int
    p_m: FloatArray
    v_mps: FloatArray
    u_applied_mps2: FloatArray
    braked: tuple[int, ...] = ()


WorldOutput = Publish | Stepped


def lockstep_deadline_s(scenario: Scenario, channel: ChannelModel) -> float:
    """How long a lock-step world waits for a step's controls after its tick (s)."""
    step_deadline_s = scenario.admm.step_deadline_s
    if is_deterministic(scenario.mode, channel):
        step_deadline_s = max(step_deadline_s, DETERMINISTIC_STEP_DEADLINE_S)
    return LOCKSTEP_DEADLINE_FACTOR * step_deadline_s


class SimWorld:
    """The world's state and rules (no IO, no clock: see the module docstring)."""

    def __init__(self, scenario: Scenario, *, channel: ChannelModel, run: str = "",
                 resume: ckpt.Checkpoint | None = None, steps: int | None = None) -> None:
        """``steps``: how many steps to run (default: the scenario's)."""
        self.scenario = scenario
        self.steps = scenario.steps if steps is None else steps
        self.run_id = run
        self.n = scenario.n_robots
        self.dim = scenario.dim
        self.dt_s = scenario.dt_s
        self.mode = scenario.mode
        self.channel = channel
        self._u_max_mps2 = scenario.fleet().u_max_mps2  # each robot's own, for braking
        self.lockstep_deadline_s = lockstep_deadline_s(scenario, channel)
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
        self.latch = RealtimeLatch(self.n, scenario.dt_s, self.age, self.braking)
        self.alive: set[int] = set()
        self.step = -1  # the step in progress (its tick is the newest published)
        self.expected: set[int] = set()  # lock-step: robots whose step controls are awaited
        self.tick: Tick | None = None  # the newest tick published
        self.end_reason = ""  # "completed", or FAILED_PREFIX and why
        self._started = False
        self._controls: dict[int, Control] = {}  # lock-step: this step's controls
        self._refused: dict[int, tuple[str, str]] = {}  # lock-step: reason, detail
        self._refused_run: dict[int, int] = {}  # steps running each robot was refused
        self._missed_run: dict[int, int] = {}  # steps running each present robot missed
        self._deadline_s = 0.0  # lock-step: when the current step stops waiting
        self._t0_s = 0.0  # real time: boundary k is at t0 + k dt
        self._arrivals: list[tuple[float, int, Control]] = []  # real time: on their link
        self._order = itertools.count()
        self._outputs: list[WorldOutput] = []
        self._p = np.zeros((self.n, self.dim))
        self._v = np.zeros((self.n, self.dim))
        self._u_latched = np.zeros((self.n, self.dim))
        self._u_applied: FloatArray | None = None
        self._braked: tuple[int, ...] = ()  # braked over the step that led to the newest tick
        self._source = [-1] * self.n

    # ------------------------------------------------------------------ outputs and timers

    @property
    def started(self) -> bool:
        return self._started

    @property
    def finished(self) -> bool:
        """The final tick is out, or the world ended the run on an error."""
        return bool(self.end_reason)

    def take_outputs(self) -> list[WorldOutput]:
        """Everything to do since the last call, in order."""
        out, self._outputs = self._outputs, []
        return out

    def next_arrival_s(self) -> float | None:
        """Real time: when the next control in flight reaches the world."""
        return self._arrivals[0][0] if self._arrivals else None

    def step_timer_s(self) -> float | None:
        """When the step in progress ends by time: its lock-step deadline, or the next
        real-time boundary. A caller with other events due at the same instant runs them
        first (what arrives at a boundary is latched there)."""
        if not self._started or self.finished:
            return None
        if self.mode == "lockstep":
            return self._deadline_s
        return self._t0_s + (self.step + 1) * self.dt_s

    def get_timer(self) -> float | None:
        """When the machine next needs ``handle_timer`` (None: not before another input)."""
        times = [t for t in (self.next_arrival_s(), self.step_timer_s()) if t is not None]
        return min(times) if times else None

    def handle_timer(self, now: float) -> None:
        """Deliver the controls due by ``now``, then end the step if its time is up."""
        self.deliver_arrivals(now)
        due = self.step_timer_s()
        if due is None or now < due:
            return
        if self.mode == "lockstep":
            missing = self.missing()
            if missing:
                logger.warning("step %d: no control from robots %s by the deadline; braking "
                               "them", self.step, missing)
                self._finish_lockstep(missing, now)
            return
        self._boundary(now)

    def deliver_arrivals(self, now: float) -> None:
        """Real time: every control whose link delay has passed by ``now`` reaches the latch."""
        while self._arrivals and self._arrivals[0][0] <= now:
            _, _, ctl = heapq.heappop(self._arrivals)
            self.latch.take(ctl, now, self.step, self.counters)

    def resend(self, *, republished: bool) -> Tick | None:
        """The newest tick, to publish again (a robot whose subscription was not routed yet
        gets it, one that already committed answers with its cached control); counted."""
        if self.tick is None:
            return None
        self.counters.republished += republished
        self._count_publication()
        return self.tick

    # ------------------------------------------------------------------ inputs

    def start(self, now: float) -> None:
        """Every robot is present: tick 0 (or the checkpoint's tick) goes out at ``now``."""
        if self._started:
            return
        self._started = True
        sc = self.scenario
        if self.resume is not None:
            cp = self.resume
            first = cp.step
            self._p, self._v = cp.p_m.copy(), cp.v_mps.copy()
            self._u_latched = cp.u_latched_mps2.copy()
            self._u_applied = cp.u_applied_mps2
            self._source = list(cp.source_step)
            self._braked = cp.braked  # the resumed tick names them again
            self.counters.resumed += 1
            logger.info("resuming at step %d (t = %.3f s) from the checkpoint", first, cp.t_s)
        else:
            first = 0
            self._p, self._v = sc.initial_state()
        logger.info("all %d robots present: starting (%s, %d steps)", self.n, self.mode,
                    self.steps)
        if first >= self.steps:
            self._final()
            return
        if self.mode == "lockstep":
            self._begin_lockstep(first, now)
            self._advance_lockstep(now)
        else:
            self._t0_s = now - first * self.dt_s
            self.step = first
            self._publish_realtime(first, now)

    def receive_control(self, ctl: Control, now: float) -> None:
        """A control that passed its checks reached the sim at ``now`` (real time: it still
        crosses the robot's actuator link ``robot/i -> sim``)."""
        if self.mode == "realtime":
            latency_s = self.channel.link(f"robot/{ctl.robot}", "sim").transmit()
            if latency_s is None:
                self.counters.dropped_injected += 1
            elif latency_s > 0.0:
                heapq.heappush(self._arrivals, (now + latency_s, next(self._order), ctl))
            else:
                self.latch.take(ctl, now, self.step, self.counters)
            return
        if ctl.step != self.step:
            if ctl.step < self.step:
                self.counters.late += 1  # a repeat answering a re-published tick
            return
        if ctl.robot in self._controls:
            return  # a repeat answering a re-published tick
        self._controls[ctl.robot] = ctl
        self.counters.received += 1
        self._advance_lockstep(now)

    def refuse(self, robot: int, step: int, reason: str, detail: str, now: float) -> None:
        """Lock-step: a control of ``robot`` that it did send (a signed run) failed its checks;
        if it is of the step in progress, stop waiting for that robot (it is braked)."""
        if self.mode != "lockstep" or step != self.step:
            return
        if robot in self.expected and robot not in self._controls \
                and robot not in self._refused:
            self._refused[robot] = (reason, detail)
            self._advance_lockstep(now)

    def robot_alive(self, robot: int, alive: bool, now: float) -> None:
        """``robot``'s token came or went (a robot gone is braked, and not waited for)."""
        if alive:
            self.alive.add(robot)
        else:
            self.alive.discard(robot)
            self._advance_lockstep(now)

    def missing(self) -> list[int]:
        """Lock-step: robots whose control of the current step is still awaited."""
        return sorted((self.expected & self.alive) - set(self._controls) - set(self._refused))

    # ------------------------------------------------------------------ the rules

    def braking(self, robot: int, v_robot: FloatArray) -> FloatArray:
        """The world's braking control of ``robot``, within that robot's own bound."""
        return braking_mps2(v_robot, self.scenario.nominal.kd_per_s,
                            float(self._u_max_mps2[robot]))

    def _disturbance(self, step: int) -> FloatArray:
        sc = self.scenario
        return disturbance_mps2(sc.seed, step, self.n, self.dim, sc.disturbance.max_mps2)

    def _integrate(self, k: int, u_mps2: FloatArray, braked: tuple[int, ...]) -> None:
        """Step ``k`` with the controls ``u_mps2``, the disturbance added; ``braked``: the
        robots whose control is the world's braking one."""
        u_applied = u_mps2 + self._disturbance(k)
        self._outputs.append(Stepped(k, self._p, self._v, u_applied, braked))
        self._p, self._v = zoh_step(self._p, self._v, u_applied, self.dt_s)
        self._u_applied = u_applied
        self._braked = braked

    def _begin_lockstep(self, k: int, now: float) -> None:
        self.step, self._controls, self._refused = k, {}, {}
        self.expected = set(self.alive)
        self._deadline_s = now + self.lockstep_deadline_s
        self._publish(self._make_tick(k), np.zeros((self.n, self.dim)), [-1] * self.n)

    def _advance_lockstep(self, now: float) -> None:
        """Integrate every step whose controls are all in (none awaited: at once)."""
        while self.mode == "lockstep" and self._started and not self.finished \
                and not self.missing():
            self._finish_lockstep([], now)

    def _finish_lockstep(self, missed: list[int], now: float) -> None:
        k = self.step
        if self._count_refused(k) or self._count_missed(k, missed):
            return
        self._integrate(k, *self._lockstep_controls())
        if k + 1 >= self.steps:
            self._final()
        else:
            self._begin_lockstep(k + 1, now)

    def _lockstep_controls(self) -> tuple[FloatArray, tuple[int, ...]]:
        """Step controls (N, dim): the arrived ones, the braking control elsewhere; and the
        robots braked."""
        u = np.zeros((self.n, self.dim))
        braked = []
        for robot in range(self.n):
            ctl = self._controls.get(robot)
            if ctl is None:
                self.counters.braked += 1
                self.counters.refused += robot in self._refused
                u[robot] = self.braking(robot, self._v[robot])
                braked.append(robot)
            else:
                u[robot] = np.asarray(ctl.u, dtype=np.float64)
        return u, tuple(braked)

    def _count_refused(self, step: int) -> bool:
        """Track refused controls over steps; True (and end) once a robot's were refused
        ``REFUSED_STEPS_LIMIT`` steps running."""
        for robot in range(self.n):
            if robot in self._controls or robot not in self._refused:
                self._refused_run.pop(robot, None)
                continue
            run = self._refused_run.get(robot, 0) + 1
            self._refused_run[robot] = run
            reason, detail = self._refused[robot]
            if run == 1:
                logger.warning("step %d: robot %d sent a control that failed its checks "
                               "(%s: %s); braking it", step, robot, reason, detail)
            if run >= REFUSED_STEPS_LIMIT:
                logger.error("step %d: robot %d's controls failed their checks %d steps "
                             "running (%s); ending the run", step, robot, run, reason)
                self.end_reason = (f"{FAILED_PREFIX}robot {robot}'s controls failed their "
                                   f"checks {run} steps running ({reason})")
                return True
        return False

    def _count_missed(self, step: int, missed: list[int]) -> bool:
        """Track present robots that sent no valid control by the deadline; True (and end)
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
                self.end_reason = (f"{FAILED_PREFIX}robot {robot} sent no valid control by "
                                   f"the deadline ({self.lockstep_deadline_s:g} s) {run} "
                                   f"steps running")
                return True
        return False

    def _boundary(self, now: float) -> None:
        """Real time, at boundary ``t_{k+1}``: integrate step k, latch and publish k+1."""
        k = self.step
        dt = self.dt_s
        behind_s = now - (self._t0_s + (k + 1) * dt)
        if behind_s > dt:
            # The sim itself stalled (an overloaded machine): the world pauses with it.
            # Catching up would publish a burst of ticks no robot could answer in time.
            self._t0_s += behind_s
            self.counters.overruns += 1
            if self.counters.overruns == 1 or self.counters.overruns % 100 == 0:
                logger.warning("step %d: the sim fell %.3f s behind the wall clock; the "
                               "world waits for it (%d times so far)", k, behind_s,
                               self.counters.overruns)
        # The robots the latch braked at boundary k (none at step 0: nothing could have come
        # yet, every robot starts on the zero control).
        self._integrate(k, self._u_latched, self.latch.braked(k, self._source) if k else ())
        if k + 1 >= self.steps:
            self._final()
            return
        self.step = k + 1
        self._u_latched = self.latch.latch(k + 1, now, self._v, self._u_latched, self._source,
                                           self.alive, self.counters)
        self._publish_realtime(k + 1, now)

    def _publish_realtime(self, k: int, now: float) -> None:
        bound = self.latch.publish(k, now)
        self._publish(self._make_tick(k, age_bound_s=bound), self._u_latched, self._source)

    def _final(self) -> None:
        self.step = self.steps
        self.end_reason = "completed"
        tick = self._make_tick(self.steps, final=True)
        self._outputs.append(Publish(tick, None))
        self.tick = tick
        self._count_publication()

    def _make_tick(self, step: int, *, final: bool = False, age_bound_s: float = 0.0) -> Tick:
        # t_s = k dt exactly (no accumulated sum): every runner's tick times are equal.
        u_applied = self._u_applied
        return Tick(step=step, t_s=step * self.dt_s, n_robots=self.n, dim=self.dim,
                    p=pack(self._p), v=pack(self._v),
                    u_applied=() if u_applied is None else pack(u_applied),
                    age_bound_s=age_bound_s, final=final, braked=self._braked)

    def _publish(self, tick: Tick, u_latched: FloatArray, source: list[int]) -> None:
        cp = ckpt.Checkpoint(
            run=self.run_id, scenario=self.scenario.name, mode=self.mode, step=tick.step,
            t_s=tick.step * self.dt_s, p_m=self._p, v_mps=self._v, u_latched_mps2=u_latched,
            u_applied_mps2=self._u_applied, source_step=tuple(source),
            counters=asdict(self.counters), braked=self._braked)
        self._outputs.append(Publish(tick, cp))
        self.tick = tick
        self._count_publication()

    def _count_publication(self) -> None:
        self.counters.ticks_published += 1
        self.counters.sent += self.n
