"""What a robot knows of the other robots: the freshest state each one sent, and its age.
Pure: numbers in, numbers out, no clock.

Every robot sends its own state (``RobotState``, the sensor sample of a step) to the others;
a receiver keeps the freshest one of every robot (``PeerStates.store``). To plan step ``k`` it
assembles (``PeerStates.assemble``) one state per robot it has heard of, each with its
*stamp* (the step it was measured at):

- a state of step ``k`` is used as is;
- an older one (step ``s < k``: a lost or late message) is moved on to ``t_k`` at constant
  velocity, and its age ``(k - s) dt`` is added to the margins of the rows built from it
  (``protocol.reach.dynamic_margin_m``: whatever the robot did meanwhile within ``u_max``, the
  distance falls short of the straight-line prediction by at most that);
- a robot that left the run (its liveliness token went away) gets no controls any more, and
  a robot without controls is braked by the world (``-kd v`` within its own ``u_max``: the
  sim's rule, a real robot's low-level watchdog) from the step after the world saw its token
  go. The receiver names a step by which that braking has begun at the latest (``agent.step``
  derives it from when it saw the token go); until then the robot may have done anything
  within its bound, unheard, so its state is moved on at constant velocity up to that step
  and with the braking law after it, with the margin of ``protocol.reach.silent_age_s`` for
  that onset: the bound holds whatever the robot did before it was braked (a robot lost
  after a long silence gets the wide margin of that silence, not the narrow one of a
  braking it was not yet in);
- a robot whose newest state is older than ``protocol.reach.SILENT_AFTER_S`` (not known to have
  left: a cut link, not a lost process) is *silent*. The protocol has it braking by
  ``protocol.reach.silent_onset_steps`` after that state at the latest (``agent.step``: the
  holder cannot hear it, brakes and names it; it brakes when named, or when it cannot hear the
  holder either), so it is planned as moving on at constant velocity until then and braking
  after it, with the margin of ``protocol.reach.silent_age_s``: bounded, where the straight
  line's margin grows as ``u_max tau^2 / 2`` and the robots that hold the old state would
  flee it at full acceleration for as long as the silence lasts.

The states of silent robots are *modelled* (``Assembled.silent``): their staleness is
charged to their own bound alone (``protocol.reach.pair_distance_m``'s ``stale_s``), not to
the pair's as an age, which would count the other robot's bound over it too; with that, the
onset the protocol can guarantee is affordable (docs/ARCHITECTURE.md, "One step").

Whom it plans with at all is ``agent.hearing``'s rule (``Hearing.uses``): a robot of the run
receives the states of the robots near it only (a spatial grid of Zenoh keys), and plans with
those near enough that it is sure to hear them, whatever else came; so a run of processes and
the in-memory reference, which hands every state to every robot, plan with the same states.
A state beyond that is dropped from the plan, not from the store: a robot that left this
robot's hearing sends nothing more, and its last state must not age into a row.

A pair's rows are built from both robots' states of one step (``PeerStates.common``, a few
steps of each robot are kept), and the two ends trade them only when they built them from the
same states (``agent.admm``); anything else is taken whole, so a stale state costs margin and
optimality, not safety.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agent.hearing import Hearing
from protocol.arrays import FloatArray
from protocol.dynamics import braking_mps2, zoh_step
from protocol.reach import silent_age_s, silent_onset_steps, silent_steps

IntArray = NDArray[np.int64]
# Steps of states kept per robot beyond the agreement lag, for the rows of a pair built from
# a common older step: a state of ``k - lag`` must outlive a fresher one of ``k + 1`` (a robot
# a step ahead) and still be there when step ``k`` is planned.
HISTORY_MARGIN_STEPS = 3


@dataclass(frozen=True, slots=True)
class Assembled:
    """One step's states as a robot plans with them: (N, dim) arrays, NaN for a robot it has
    not heard of; ``stamps`` the step each state was measured at (-1: none);
    ``staleness_s`` how much older than the step each state is (s, 0 for a fresh one)."""

    p: FloatArray
    v: FloatArray
    stamps: IntArray
    staleness_s: FloatArray
    # Robots unheard for longer than SILENT_AFTER_S, whose states the silence model moved on:
    # their staleness is charged to their own bound alone (``agent.admm``).
    silent: tuple[int, ...] = ()

    def held(self) -> tuple[int, ...]:
        return tuple(int(j) for j in np.flatnonzero(self.stamps >= 0))


def brake_propagate(p: FloatArray, v: FloatArray, steps: int, dt_s: float, kd_per_s: float,
                    u_max_mps2: float) -> tuple[FloatArray, FloatArray]:
    """One robot's state (dim,) after ``steps`` steps of the world's braking law
    (``protocol.dynamics.braking_mps2``, held per step, integrated exactly)."""
    p_out, v_out = p[None, :], v[None, :]
    for _ in range(steps):
        p_out, v_out = zoh_step(p_out, v_out, braking_mps2(v_out, kd_per_s, u_max_mps2), dt_s)
    return p_out[0], v_out[0]


class PeerStates:
    """The freshest state of every other robot (see the module docstring)."""

    def __init__(self, n_robots: int, dim: int, dt_s: float, kd_per_s: float,
                 u_max_mps2: float | FloatArray, lag_steps: int = 1,
                 hearing: tuple[Hearing, int] | None = None, realtime: bool = False) -> None:
        """``u_max_mps2``: every robot's input bound (N,), or one for all. ``hearing``: the
        run's grid and the robot that holds these states (None: it plans with every state
        it holds). ``realtime``: the run's mode (a silent robot's braking acts later)."""
        self.n = n_robots
        self.silent_steps = silent_steps(dt_s)  # SILENT_AFTER_S in steps
        self.silent_onset_steps = silent_onset_steps(dt_s, realtime)
        self.hearing = hearing
        self.history_steps = lag_steps + HISTORY_MARGIN_STEPS
        self.dim = dim
        self.dt_s = dt_s
        self.kd_per_s = kd_per_s
        self.u_max_mps2 = np.broadcast_to(np.asarray(u_max_mps2, dtype=np.float64),
                                          (n_robots,))
        self._step = np.full(n_robots, -1, dtype=np.int64)
        self._latest = [-1] * n_robots  # ``_step`` as Python ints, for the per-message checks
        self._p = np.full((n_robots, dim), np.nan)
        self._v = np.full((n_robots, dim), np.nan)
        self._history: list[dict[int, tuple[FloatArray, FloatArray]]] = [
            {} for _ in range(n_robots)]
        # ``held_steps`` of each robot until its history changes (every message names it).
        self._held: dict[int, tuple[int, ...]] = {}
        # Per robot: (its newest state's step, the step braking starts at), steps braked,
        # state then.
        self._braking: dict[int, tuple[tuple[int, int], int, FloatArray, FloatArray]] = {}

    def store(self, robot: int, step: int, p: FloatArray, v: FloatArray) -> bool:
        """Keep ``robot``'s state of ``step`` if it is fresher than the one held (True)."""
        if not self.is_newer(robot, step):
            return False
        self._step[robot] = step
        self._latest[robot] = int(step)
        self._p[robot] = p
        self._v[robot] = v
        kept = self._history[robot]
        self._held.pop(robot, None)
        kept[step] = (np.array(p, dtype=np.float64), np.array(v, dtype=np.float64))
        for old in [s for s in kept if s <= step - self.history_steps]:
            del kept[old]
        return True

    def latest_step(self, robot: int) -> int:
        return self._latest[robot]

    def is_newer(self, robot: int, step: int) -> bool:
        """Whether a state of ``step`` of ``robot`` (any id) is fresher than the one held."""
        return 0 <= robot < self.n and step > self._latest[robot]

    def held_steps(self, robot: int) -> tuple[int, ...]:
        """The steps of ``robot``'s states kept, ascending (what an ack of them names)."""
        held = self._held.get(robot)
        if held is None:
            held = self._held[robot] = tuple(sorted(self._history[robot]))
        return held

    def forget(self) -> None:
        """Drop everything (the robot lost the sim: the run it knew is gone)."""
        self._step[:] = -1
        self._latest = [-1] * self.n
        self._p[:] = np.nan
        self._v[:] = np.nan
        for kept in self._history:
            kept.clear()
        self._held.clear()
        self._braking.clear()

    def heard_since(self, step: int) -> set[int]:
        """The robots whose freshest state is of ``step`` or later."""
        return {int(j) for j in np.flatnonzero(self._step >= step)}

    def assemble(self, step: int, lost: Mapping[int, int] | None = None) -> Assembled:
        """States for planning ``step`` (see the module docstring); ``lost``: robots whose
        token went away, each with the step from which the world brakes it at the latest."""
        lost = {} if lost is None else lost
        p, v = self._p.copy(), self._v.copy()
        stamps = self._step.copy()
        steps_old = np.where(stamps >= 0, np.maximum(step - stamps, 0), 0)
        staleness = steps_old * self.dt_s
        silent: list[int] = []
        for j in np.flatnonzero(steps_old > 0):
            k = int(steps_old[j])
            u_max = float(self.u_max_mps2[j])
            unheard_steps = None  # how long it may have moved unheard before braking
            if int(j) in lost:
                unheard_steps = max(int(lost[int(j)]) - int(stamps[j]), 0)
            elif k > self.silent_steps:
                silent.append(int(j))
                unheard_steps = self.silent_onset_steps
            if unheard_steps is None or k <= unheard_steps:
                p[j] = p[j] + v[j] * (k * self.dt_s)
                continue
            speed = float(np.linalg.norm(v[j]))
            p[j], v[j] = self._braked(int(j), unheard_steps,
                                      p[j] + v[j] * (unheard_steps * self.dt_s), v[j],
                                      k - unheard_steps)
            staleness[j] = silent_age_s(speed, k * self.dt_s, u_max, self.kd_per_s,
                                        unheard_steps * self.dt_s)
        if self.hearing is not None:
            grid, own = self.hearing
            unused = ~grid.uses(own, p, v, stamps >= 0)
            p[unused], v[unused], stamps[unused], staleness[unused] = np.nan, np.nan, -1, 0.0
            silent = [j for j in silent if not unused[j]]
        return Assembled(p, v, stamps, staleness, tuple(silent))

    def _braked(self, robot: int, unheard_steps: int, p: FloatArray, v: FloatArray,
                steps: int) -> tuple[FloatArray, FloatArray]:
        """``brake_propagate`` of ``robot``'s newest state moved to where braking starts
        (``p``, ``v``, ``unheard_steps`` after it) by ``steps``, carried on from the last call
        for the same state and onset: a robot silent or lost for the rest of a run costs a
        step per step, not its whole age."""
        key = (int(self._step[robot]), unheard_steps)
        kept = self._braking.get(robot)
        if kept is None or kept[0] != key or kept[1] > steps:
            kept = (key, 0, p, v)
        _, done, p_at, v_at = kept
        p_at, v_at = brake_propagate(p_at, v_at, steps - done, self.dt_s, self.kd_per_s,
                                     float(self.u_max_mps2[robot]))
        self._braking[robot] = (key, steps, p_at, v_at)
        return p_at.copy(), v_at.copy()

    def expected(self, step: int) -> set[int] | None:
        """The robots whose states of ``step`` the holder waits for: of the ones it heard at
        ``step - 1``, those it may use at ``step`` (``Hearing.expected``; without a grid,
        every one it heard then). None: it holds no state of its own before ``step`` (its
        first step since the start or ``forget``)."""
        if self.hearing is None:
            return self.heard_since(step - 1)
        grid, own = self.hearing
        before = [s for s in self._history[own] if s < step]
        if not before:
            return None
        heard = self._step >= step - 1
        if np.count_nonzero(heard) <= int(heard[own]):
            # Nobody's state of the step before came (a slow step, a burst of losses): wait
            # for every robot held, near enough by its latest state, as if each were heard.
            heard = self._step >= 0
        heard[own] = True
        p, v = self._p.copy(), self._v.copy()
        p[own], v[own] = self._history[own][max(before)]  # step - 1 unless a tick was missed
        for j in np.flatnonzero(heard):
            then = self._history[int(j)].get(step - 1)
            if then is not None and int(j) != own:  # else a state of ``step``: it is in
                p[j], v[j] = then
        return {int(j) for j in np.flatnonzero(grid.expected(own, p, v, heard))}

    def common(self, lo: int, hi: int, step: int, common_step: int
               ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray] | None:
        """Robots ``lo`` and ``hi``'s states of ``common_step`` as this robot holds them,
        moved on to ``t_step`` at constant velocity: ``(p_lo, v_lo, p_hi, v_hi)`` (None: not
        both held). Both ends of a pair that use the same step get the very same numbers:
        each state is bit for bit the one its robot sent."""
        if common_step not in self._history[lo] or common_step not in self._history[hi]:
            return None
        dt = (step - common_step) * self.dt_s
        p_lo, v_lo = self._history[lo][common_step]
        p_hi, v_hi = self._history[hi][common_step]
        return p_lo + v_lo * dt, v_lo, p_hi + v_hi * dt, v_hi
