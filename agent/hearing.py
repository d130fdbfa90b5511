"""Whom a robot hears: a spatial grid of cells fixed for the run, pure numbers.

A robot publishes its state on the key of the cell it is in (``keys.robot_state``), or, when
it moves faster than the run's speed bound ``V``, on the cell ``any`` that every robot hears;
it subscribes to ``any``, to its formation neighbours' state keys, and to every cell within
``subscribe_m`` of the cell it is in. What a robot receives per step then depends on how many
robots are near it, not on N, and nothing central decides it: every robot derives the same
grid from the scenario (``Hearing.for_scenario``) and its own state.

Which states a robot *uses* (``Hearing.uses``; ``agent.peers`` applies it to what it holds,
so a run of processes and the in-memory reference, which hands every state to every robot,
plan with the same states) is every formation neighbour, and every robot within
``use_m`` of it (a robot no faster than ``V``) or within ``need_m`` at their relative speed
bound (a faster one, heard on ``any``). ``need_m`` is the separation within which a pair
can need each other's state at all: twice the coupling reach (whether ``i`` and ``j``
couple depends on ``j``'s own nearest candidates, up to ``radius + hysteresis`` from ``j``)
and the separation below which an uncoupled pair's collision row can bind
(``protocol.reach.reach_m`` at that speed, for states up to ``age_s`` old).

Why nothing needed is ever missed. Subscriptions follow the robot one step behind: the cells
it wants on the sample of step ``k-1`` are in effect from step ``k`` (a lock-step robot
declares them before it sends its control of ``k-1``, which the sim needs before it ticks
``k``; in real time Zenoh has a step to propagate them). On a sample it declares the cells it
newly wants first, then undeclares the ones it wanted on neither this sample nor the one
before (``Subscriptions``), so every cell wanted at ``k-1`` is still there through step
``k``, whatever its states of step ``k`` race with. Over one step a
robot's own speed grows by at most ``a dt`` and its position moves by at most
``|v| dt + a dt^2 / 2``, so the cells wanted at ``k-1`` hold, at step ``k``:

- every robot it uses at ``k`` (within ``use_m`` of its position at ``k``);
- every robot it waits for at ``k`` (``expect_m``: heard at ``k-1`` close enough that it may
  be used at ``k``), wherever that one moved in the step;
- every robot within ``expect_m`` of it at ``k`` (so that whom it waits for at ``k+1`` is the
  same whatever else it heard).

``subscribe_m`` is the largest of the three distances from the cell. The proof is
``tests/property/test_hearing.py``: each of the three at its worst (a receiver that moves
its most in the step, a sender at the very radius), and random robots within the bounds
over many steps: any pair that could need each other at any step has the sender's key among
the receiver's subscriptions, across cell changes.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agent.coupling import formation_neighbours
from agent.hocbf import HocbfGains
from protocol.arrays import FloatArray
from protocol.reach import blind_interval_s, reach_m
from protocol.scenario import Scenario

Cell = tuple[int, ...]
BoolArray = NDArray[np.bool_]

# The speed bound ``V`` is this many times the scenario's reference speed: a robot follows its
# reference, and one that is faster (pushed aside, catching up) is heard on ``any``, so the
# factor only trades the cells' size against how often that happens, never safety.
SPEED_BOUND_FACTOR = 2.0
# The age of the states a real-time robot's rows may rest on: the sim's age bound (capped at
# 0.3 s, ``protocol.dynamics.AGE_CAP_S``) plus its own state's (``agent.step.OWN_STATE_MAX_AGE_S``).
REALTIME_AGE_S = 0.6
# A receiver's own speed is rounded up to a multiple of ``V / SPEED_STEPS`` before the radii
# are taken, so its cells change when it crosses a band, not at every step.
SPEED_STEPS = 2
# Relative slack on every radius, against rounding in the last bits.
_SLACK = 1e-6


@dataclass(frozen=True, slots=True)
class Hearing:
    """The grid of one run and the radii behind it (module docstring); the same at every
    robot, from the scenario alone."""

    dim: int
    dt_s: float
    speed_bound_mps: float  # V
    age_s: float  # the age of the states rows may rest on (0 in lock-step)
    accel_mps2: float  # the most any robot accelerates: its bound plus the disturbance
    coupling_m: float  # 2 (radius + hysteresis), inf without a coupling radius
    barrier_m: float  # the largest pair barrier distance plus the sampling allowance
    closing_mps2: float  # the largest pair closing acceleration
    row_margin_mps2: float  # what a row asks of each robot on top (``Scenario.row_margin_mps2``)
    a1_per_s: float
    a2_per_s2: float
    formation: tuple[tuple[int, ...], ...]  # each robot's formation neighbours
    cell_m: float

    @staticmethod
    def for_scenario(scenario: Scenario) -> Hearing:
        fleet = scenario.fleet()
        gains = HocbfGains.from_safety(scenario.safety)
        u_max = float(np.max(fleet.u_max_mps2))
        radius = float(np.max(fleet.radius_m))
        coupling = scenario.coupling
        reach = 2.0 * (coupling.radius_limit_m + coupling.hysteresis_m)
        formation = tuple(tuple(x) for x in formation_neighbours(scenario.formation_edges(),
                                                                 scenario.n_robots))
        grid = Hearing(
            dim=scenario.dim, dt_s=scenario.dt_s,
            speed_bound_mps=SPEED_BOUND_FACTOR * scenario.reference_speed_mps(),
            age_s=REALTIME_AGE_S if scenario.mode == "realtime" else 0.0,
            accel_mps2=u_max + scenario.disturbance.max_mps2,
            coupling_m=reach,
            barrier_m=2.0 * radius + scenario.safety.clearance_m
            + scenario.safety.sampling_margin_m,
            closing_mps2=2.0 * u_max, row_margin_mps2=scenario.row_margin_mps2(),
            a1_per_s=gains.a1, a2_per_s2=gains.a2, formation=formation, cell_m=math.inf)
        # One cell is as wide as a robot at the speed bound subscribes around its own cell:
        # it then hears its own cell's neighbours and a few more (3 to 5 cells an axis).
        return grid.with_cell(grid.subscribe_m(grid.speed_bound_mps))

    def with_cell(self, cell_m: float) -> Hearing:
        """This grid with cells ``cell_m`` wide (inf: one cell); every radius stays, and so
        does the argument of the module docstring, which holds for any cell size."""
        return dataclasses.replace(
            self, cell_m=cell_m if math.isfinite(cell_m) and cell_m > 0 else math.inf)

    # ------------------------------------------------------------------ radii (m)

    def need_m(self, speed_mps: float, age_s: float) -> float:
        """The separation within which two robots closing at most at ``speed_mps``, with
        states up to ``age_s`` old, can need each other's state (module docstring)."""
        blind = blind_interval_s(age_s, self.dt_s)
        kept = self.barrier_m + speed_mps * blind + 0.5 * self.closing_mps2 * blind * blind
        binds = float(reach_m(np.asarray([speed_mps]), np.asarray([kept]), self.a1_per_s,
                              self.a2_per_s2, np.asarray([self.closing_mps2]),
                              self.row_margin_mps2)[0])
        return max(self.coupling_m, binds) * (1.0 + _SLACK) + _SLACK

    def banded(self, speed_mps: float) -> float:
        """``speed_mps`` rounded up to its band (``SPEED_STEPS`` per ``V``)."""
        band = self.speed_bound_mps / SPEED_STEPS
        return band * math.ceil(speed_mps / band - _SLACK) if band > 0 else speed_mps

    def use_m(self, own_speed_mps: float) -> float:
        """Every robot no faster than ``V`` within this of a robot moving at
        ``own_speed_mps`` is used (and so must be heard)."""
        return self.need_m(own_speed_mps + self.speed_bound_mps, self.age_s)

    def own_motion_m(self, own_speed_mps: float) -> float:
        """The most a robot at ``own_speed_mps`` moves in a step."""
        return own_speed_mps * self.dt_s + 0.5 * self.accel_mps2 * self.dt_s ** 2

    def other_motion_m(self) -> float:
        """The most a robot no faster than ``V`` at the end of a step moved in it."""
        return self.own_motion_m(self.speed_bound_mps + self.accel_mps2 * self.dt_s)

    def next_speed_mps(self, speed_mps: float) -> float:
        """The fastest a robot at ``speed_mps`` can be a step later."""
        return speed_mps + self.accel_mps2 * self.dt_s

    def expect_m(self, own_speed_mps: float) -> float:
        """At step ``k-1``, a robot moving at ``own_speed_mps`` waits at step ``k`` for every
        robot it heard within this (any it may use at ``k`` was there)."""
        return (self.use_m(self.next_speed_mps(own_speed_mps)) + self.own_motion_m(own_speed_mps)
                + self.other_motion_m())

    def subscribe_m(self, own_speed_mps: float) -> float:
        """How far from its own cell a robot moving at ``own_speed_mps`` subscribes."""
        s = self.banded(own_speed_mps)
        s_next = self.next_speed_mps(s)
        mine = self.own_motion_m(s)
        return max(self.use_m(s_next) + mine,  # used at k
                   self.expect_m(s) + self.other_motion_m(),  # waited for at k
                   self.expect_m(s_next) + mine)  # within expect_m at k

    # ------------------------------------------------------------------ the grid

    def fast(self, v: Iterable[float]) -> bool:
        """Faster than ``V``: publishes on ``any`` (sender and receivers test the same
        numbers, the state's own velocity)."""
        return math.sqrt(sum(float(x) * float(x) for x in v)) > self.speed_bound_mps

    def cell_of(self, p: Iterable[float]) -> Cell:
        if math.isinf(self.cell_m):
            return (0,) * self.dim
        return tuple(math.floor(float(x) / self.cell_m) for x in p)

    def publish_cell(self, p: Iterable[float], v: Iterable[float]) -> Cell | None:
        """The cell a state of ``p``, ``v`` is published on (None: ``any``)."""
        return None if self.fast(v) else self.cell_of(p)

    def wanted(self, p: Iterable[float], v: Iterable[float]) -> frozenset[Cell]:
        """The cells a robot at ``p``, ``v`` wants from the next step on."""
        speed = math.sqrt(sum(float(x) * float(x) for x in v))
        return cells_near(self.cell_of(p), self.subscribe_m(speed), self.cell_m)

    def hears(self, p: Iterable[float], v: Iterable[float], cell: Cell) -> bool:
        """Whether ``cell`` is among ``wanted(p, v)`` (without building them all): whether a
        robot there would be heard. A robot whose presence token (``PresenceToken``) is in
        such a cell and that does not come cannot be heard (``agent.step``); one in a cell
        farther off is not expected to be, the grid's argument (module docstring) covers it.
        Of two robots, the faster subscribes farther and so counts the other near first."""
        return self.hearer(p, v)(cell)

    def hearer(self, p: Iterable[float], v: Iterable[float]) -> Callable[[Cell], bool]:
        """``hears(p, v, cell)`` as a function of ``cell``: what depends on ``p`` and ``v``
        alone (the subscription radius) is worked out once, for a robot testing many tokens."""
        speed = math.sqrt(sum(float(x) * float(x) for x in v))
        if math.isinf(self.cell_m):
            return lambda cell: True
        own, limit = self.cell_of(p), self.subscribe_m(speed) / self.cell_m
        return lambda cell: cell_gap_cells(own, cell) <= limit

    def uses(self, own: int, p: FloatArray, v: FloatArray, held: BoolArray) -> BoolArray:
        """Which robots robot ``own`` plans with, of the states it holds (``held``, (N,);
        ``p``, ``v`` (N, dim) as it holds them): itself, its formation neighbours, every
        robot within ``use_m`` (no faster than ``V``) or ``need_m`` (faster)."""
        speed, dist = _speeds_and_distances(own, p, v)
        own_speed = float(speed[own])
        radius = np.full(len(p), self.use_m(own_speed))
        for j in np.flatnonzero(held & (speed > self.speed_bound_mps)):
            radius[j] = self.need_m(own_speed + float(speed[j]), self.age_s)
        out: BoolArray = held & (dist <= radius)
        out[list(self.formation[own])] = held[list(self.formation[own])]
        out[own] = held[own]
        return out

    def expected(self, own: int, p: FloatArray, v: FloatArray, heard: BoolArray) -> BoolArray:
        """Of the robots heard at step ``k-1`` (``heard``; ``p``, ``v`` their states then),
        the ones robot ``own`` waits for at step ``k``: its formation neighbours and every
        robot within ``expect_m`` (within ``need_m`` plus a step's motion, faster ones)."""
        speed, dist = _speeds_and_distances(own, p, v)
        own_speed = float(speed[own])
        radius = np.full(len(p), self.expect_m(own_speed))
        for j in np.flatnonzero(heard & (speed > self.speed_bound_mps)):
            both = self.next_speed_mps(own_speed) + self.next_speed_mps(float(speed[j]))
            radius[j] = self.need_m(both, self.age_s) + self.own_motion_m(own_speed) \
                + self.own_motion_m(float(speed[j]))
        out: BoolArray = heard & (dist <= radius)
        out[list(self.formation[own])] = heard[list(self.formation[own])]
        out[own] = False
        return out


def cell_gap_cells(a: Cell, b: Cell) -> float:
    """The distance between the boxes of two cells, in cell widths: per axis the gap
    between boxes ``|a - b| - 1`` cells apart."""
    return math.sqrt(sum(max(0, abs(x - y) - 1) ** 2 for x, y in zip(a, b, strict=True)))


@functools.lru_cache(maxsize=256)
def _offsets(dim: int, radius_cells: float) -> tuple[Cell, ...]:
    """Integer offsets of the cells whose box is within ``radius_cells`` (in cell widths) of
    the box of cell 0 (``cell_gap_cells``)."""
    k = math.ceil(radius_cells) + 1
    origin = (0,) * dim
    return tuple(off for off in itertools.product(range(-k, k + 1), repeat=dim)
                 if cell_gap_cells(origin, off) <= radius_cells)


def cells_near(cell: Cell, radius_m: float, cell_m: float) -> frozenset[Cell]:
    """Every cell with a point within ``radius_m`` of a point of ``cell`` (all of them: one,
    on a grid of infinite cells)."""
    if math.isinf(cell_m):
        return frozenset({cell})
    return frozenset(tuple(c + o for c, o in zip(cell, off, strict=True))
                     for off in _offsets(len(cell), radius_m / cell_m))


@dataclass(frozen=True, slots=True)
class PresenceToken:
    """What a robot holds to say where it is without a message: a liveliness token naming the
    grid cell its sensor sample of ``since_step`` put it in (``keys.presence``; held until it
    is in another cell, and gone with its process). Tokens are the control plane: no fault of
    the channel model touches them, so a robot whose messages do not come is still known to
    be near (``agent.step``: a robot near it that it cannot hear makes it brake)."""

    robot: int
    cell: Cell
    since_step: int


class Subscriptions:
    """The cells a robot is subscribed to (module docstring): ``update`` with what it wants
    on a sample returns the cells to declare now, then the ones to undeclare (wanted on
    neither this sample nor the one before)."""

    def __init__(self, wanted: frozenset[Cell]) -> None:
        self.current: frozenset[Cell] = wanted
        self._last: frozenset[Cell] = wanted

    def update(self, wanted: frozenset[Cell]) -> tuple[frozenset[Cell], frozenset[Cell]]:
        keep = wanted | self._last
        add, drop = wanted - self.current, self.current - keep
        self.current, self._last = keep, wanted
        return add, drop


def _speeds_and_distances(own: int, p: FloatArray, v: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Every robot's speed (a state not held, NaN, counts as at rest) and its distance to
    robot ``own``."""
    # NaN as 0 is all ``np.nan_to_num`` changes here (an infinite component squares to inf
    # either way), at a fifth of its cost.
    rest = np.where(np.isnan(v), 0.0, v)
    speed: FloatArray = np.sqrt(np.einsum("ij,ij->i", rest, rest))
    d = p - p[own]
    dist: FloatArray = np.sqrt(np.einsum("ij,ij->i", d, d))
    return speed, dist
