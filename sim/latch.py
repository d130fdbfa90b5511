"""The real-time sim's control latch, pure: which control acts on each robot over each step,
and the sim's counters (``SimCounters``).

``sim.world`` runs it, and the sim process (wall clock) and ``coordinator.reference.inmemory``
(virtual clock) both drive that world, so a simulated real-time run applies controls exactly
as the sim process does. The rule (see
``sim.age`` for the bound): at boundary ``t_k`` each robot's newest control that arrived since
the last boundary takes effect, if the state it was computed from is no older than the bound
its tick announced, else it is dropped as ``late``. A robot with no new control keeps its last
one (``held``) while that is no older than the age cap, then gets its braking control
(``braked`` and ``stale``), as does a robot whose token is gone or that has no control of its
own in effect (none yet, or none since it was braked): the braking control of its velocity at
each boundary, until a fresh control of its own is latched. A held control older than its
tick's bound is counted ``stale``: the part of the run the margin did not cover. A control for
a tick not published yet (a robot took a stalled sim for a missed tick) waits for that tick.
"""

from __future__ import annotations

from collections.abc import Callable, Collection
from dataclasses import dataclass

import numpy as np

from protocol.arrays import FloatArray
from protocol.messages import Control
from sim.age import AgeBound

MAX_EARLY_STEPS = 3  # a control for a tick not out yet is kept if it is at most this far ahead
_KEEP_PUBLISHED_STEPS = 64  # far beyond any age bound: older ticks are never latched


@dataclass(slots=True)
class SimCounters:
    """``sent``: link transmissions of ticks (one per robot per publication); ``received``:
    controls delivered after fault injection; ``held``: (step, robot) pairs integrated with a
    held control (real time, no new one); ``braked``: (step, robot) pairs integrated with the
    braking control (robot lost, its lock-step control missing, or in real time none of its
    own in effect or the one in effect older than the age cap); ``late``: controls that
    came after their step was integrated (lock-step) or beyond their age bound or superseded
    before they took effect (real time); ``stale``: (step, robot) pairs whose control in
    effect (held) was older than its tick's bound (real time: what the margin did not cover);
    ``overruns``: real-time steps the sim itself finished more than a step late (it then
    re-bases its clock: the world pauses with it).
    ``refused``: lock-step (step, robot) pairs whose control came but failed its checks
    (braked, also counted in ``braked``).
    """

    ticks_published: int = 0
    sent: int = 0
    received: int = 0
    dropped_injected: int = 0
    rejected: int = 0
    held: int = 0
    braked: int = 0
    late: int = 0
    stale: int = 0
    overruns: int = 0
    republished: int = 0
    resumed: int = 0
    refused: int = 0  # lock-step (step, robot) pairs braked because their control was refused



class RealtimeLatch:
    """Publication times and bounds of recent ticks, pending controls, and the latch."""

    def __init__(self, n_robots: int, dt_s: float, age: AgeBound,
                 braking: Callable[[int, FloatArray], FloatArray]) -> None:
        """``braking(robot, v_robot)``: the braking control of one robot (m/s^2)."""
        self.n = n_robots
        self.dt_s = dt_s
        self.age = age
        self.braking = braking
        self.published_at: dict[int, float] = {}
        self.bounds: dict[int, float] = {}
        self.pending: dict[int, Control] = {}

    def publish(self, step: int, now_s: float) -> float:
        """Tick ``step`` goes out at ``now_s``: returns the age bound it announces."""
        bound = self.age.bound_s(now_s)
        self.published_at[step], self.bounds[step] = now_s, bound
        for old in [s for s in self.published_at if s < step - _KEEP_PUBLISHED_STEPS]:
            del self.published_at[old]
            self.bounds.pop(old, None)
        return bound

    def take(self, ctl: Control, now_s: float, current_step: int, counts: SimCounters) -> None:
        """A control arrived at ``now_s`` while tick ``current_step`` is the newest."""
        published = self.published_at.get(ctl.step)
        if published is not None:
            self.age.observe(now_s, now_s - published)
        elif not current_step <= ctl.step <= current_step + MAX_EARLY_STEPS:
            counts.late += 1  # not a tick of this sim's recent past
            return
        # else: a robot planned a step whose tick is not out yet (it took a slow sim for a
        # missed tick, ``agent.fallback``); the control waits for that tick and its bound.
        counts.received += 1
        pending = self.pending.get(ctl.robot)
        if pending is None or ctl.step > pending.step:
            if pending is not None:
                counts.late += 1  # superseded before it could take effect
            self.pending[ctl.robot] = ctl
        else:
            counts.late += 1  # a newer one is already waiting

    def latch(self, k: int, now_s: float, v: FloatArray, u_latched: FloatArray,
              source: list[int], alive: Collection[int], counts: SimCounters) -> FloatArray:
        """At boundary ``t_k``: the accelerations (N, dim) of step k. ``source`` (each robot's
        step of its latched control, -1 for none) is updated in place."""
        dt = self.dt_s
        u = u_latched.copy()
        for robot in range(self.n):
            ctl = self.pending.pop(robot, None)
            if ctl is not None and ctl.step >= k:
                self.pending[robot] = ctl  # its tick is not out yet: a later boundary
                ctl = None
            if ctl is not None and ctl.step <= source[robot]:
                counts.late += 1  # older than the one in effect
                ctl = None
            if ctl is not None:
                age = (k - ctl.step) * dt
                bound = self.bounds.get(ctl.step)
                if bound is not None and self.age.admits(age, bound):
                    u[robot] = np.asarray(ctl.u, dtype=np.float64)
                    source[robot] = ctl.step
                    self.age.observe_acting(now_s, age)
                    continue
                counts.late += 1
            if robot not in alive:
                source[robot] = -1  # lost: nothing of its own is in effect any more
            if self._brakes(k, source[robot]):
                # No control of its own in effect (none yet, or none since it was lost): its
                # braking control from its velocity now, at every boundary. One kept from an
                # earlier velocity would, once the robot stops, drive it back the way it
                # came, with nothing to end it. Or nothing fresh for longer than any bound:
                # an acceleration that old is a plan nobody shares any more.
                u[robot] = self.braking(robot, v[robot])
                counts.braked += 1
                if source[robot] >= 0:
                    counts.stale += 1
                continue
            age = (k - source[robot]) * dt
            counts.held += 1
            self.age.observe_acting(now_s, age)
            bound = self.bounds.get(source[robot])
            if bound is None or not self.age.admits(age, bound):
                counts.stale += 1
        return u

    def _brakes(self, k: int, source_step: int) -> bool:
        """Whether boundary ``t_k`` brakes a robot whose control in effect is of
        ``source_step``: none of its own (-1), or one older than the age cap."""
        return source_step < 0 or (k - source_step) * self.dt_s > self.age.cap_s + 1e-9

    def braked(self, k: int, source: list[int]) -> tuple[int, ...]:
        """The robots boundary ``t_k``'s latch gave the braking control, from ``source`` as
        it left it (the latch's own rule, ``_brakes``)."""
        return tuple(r for r in range(self.n) if self._brakes(k, source[r]))
