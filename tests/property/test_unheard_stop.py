"""Two robots that cannot hear each other stop apart: the presence rule's timing against the
grid's radii and the braking law, for every shipped scenario on a grid of cells.

Neither robot has ever held a state of the other (a link cut both ways before they came
near), so no row keeps the pair; what keeps it is the rule of ``agent.step`` ("Unheard
robots"): a robot brakes once the other's presence token has been in a cell it subscribes to
(``Hearing.hears``) for longer than ``SILENT_AFTER_S`` with no state of it, counted afresh
whenever the token leaves those cells; in real time its braking control acts up to the age
cap later (``protocol.dynamics.AGE_CAP_S``). The model here takes the latest each robot can
notice the other: when their distance is within its own subscription radius at its own
speed (a cell it subscribes to is within that radius of its own cell, so the grid notices no
later), starting from a distance just beyond both radii (neither subscribed to the other's
cell a step before) at speeds up to the speed bound ``V`` (faster robots publish on every
cell's key). Until it brakes each robot may do anything within its input bound, head on at
full acceleration included; after, it follows the braking law (``braking_mps2``). Their
distance, minimised exactly over every step, never goes below the pair's barrier distance.

Assumed, not modelled: a token reaches every robot within a step (Zenoh liveliness, which no
fault of the channel model touches); no disturbance; a braking robot follows the braking law
(its filter may leave it where another of its rows binds: docs/ARCHITECTURE.md, "One step").
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agent.hearing import Hearing
from protocol.dynamics import AGE_CAP_S, braking_mps2
from protocol.reach import SILENT_AFTER_S
from protocol.scenario import Scenario, load_scenario
from protocol.scenario_catalog import shipped_names, shipped_path
from protocol.scenario_toml import revised

HORIZON_STEPS = 600  # 30 s at dt = 50 ms: both robots at rest long before
AT_REST_MPS = 1e-9
REST_STEPS = 600  # more, for a robot that began to brake near the horizon
SUBSTEPS = 8  # the recorder's samples of a step (``protocol.dynamics.segment_min_distance``)
# Head on at the speed bound, the shipped grids keep 5.6-6.1 m beyond the barrier in
# lock-step and 2.8-3.0 m in real time; a silence twice as long collides in every one.
SLOWER = 2.0


@dataclass(frozen=True)
class Pair:
    """What the rule and the motion of two robots of a scenario depend on."""

    name: str
    mode: str
    hearing: Hearing
    u_max_mps2: float
    kd_per_s: float
    barrier_m: float

    @property
    def delay_steps(self) -> int:
        """Steps from a braking decision to its control acting: the age cap in real time."""
        dt = self.hearing.dt_s
        return math.ceil(AGE_CAP_S / dt - 1e-9) if self.mode == "realtime" else 0

    @functools.cache  # noqa: B019 (a few instances, for the test session)
    def subscribe_m(self, banded_mps: float) -> float:
        return self.hearing.subscribe_m(banded_mps)

    def radius_m(self, speed_mps: float) -> float:
        """How far around it a robot at ``speed_mps`` subscribes (one value per speed band)."""
        return self.subscribe_m(self.hearing.banded(speed_mps))


def _pair(sc: Scenario, mode: str) -> Pair:
    if mode != sc.mode:
        sc = revised(sc, mode=mode)
    fleet = sc.fleet()
    barrier = max(fleet.pair(i, j).barrier_m for i in range(sc.n_robots)
                  for j in range(i + 1, sc.n_robots))
    return Pair(sc.name, mode, Hearing.for_scenario(sc), float(np.max(fleet.u_max_mps2)),
                sc.nominal.kd_per_s, barrier)


def _on_a_grid() -> list[Pair]:
    """The shipped scenarios whose robots hear each other on cells of finite size, without a
    disturbance (on one infinite cell every token is near from the start, and a robot the
    first step waited for that never came has it braking from there), in lock-step and in
    real time; one of each set of scenarios whose numbers here are the same."""
    out: dict[tuple[object, ...], Pair] = {}
    for name in shipped_names():
        sc = load_scenario(shipped_path(name))
        if math.isinf(Hearing.for_scenario(sc).cell_m) or sc.disturbance.max_mps2 != 0:
            continue
        for mode in ("lockstep", "realtime"):
            pair = _pair(sc, mode)
            key = (mode, dataclasses.replace(pair.hearing, formation=()), pair.u_max_mps2,
                   pair.kd_per_s, pair.barrier_m)
            out.setdefault(key, pair)
    return list(out.values())


PAIRS = _on_a_grid()
IDS = [f"{pair.name}-{pair.mode}" for pair in PAIRS]


def _closest_m(pair: Pair, v0: tuple[tuple[float, float], tuple[float, float]],
               controls: list[tuple[float, float, float, float]], head_on: bool,
               silent_after_s: float = SILENT_AFTER_S) -> float:
    """The two robots' closest distance, robot 0 at the origin and robot 1 on the +x axis
    just beyond both subscription radii, robot ``r`` starting at velocity ``v0[r]``."""
    dt = pair.hearing.dt_s
    silent_steps = round(silent_after_s / dt)
    u_max, kd = pair.u_max_mps2, pair.kd_per_s
    p = [[0.0, 0.0], [0.0, 0.0]]
    v = [list(v0[0]), list(v0[1])]
    p[1][0] = max(pair.radius_m(math.hypot(*v[r])) for r in (0, 1)) * (1 + 1e-9)
    near_from: list[int | None] = [None, None]
    brakes_from: list[int | None] = [None, None]
    closest = math.inf
    for k in range(HORIZON_STEPS + REST_STEPS):
        gap = math.dist(p[0], p[1])
        for r in (0, 1):
            if brakes_from[r] is not None:
                continue
            if gap <= pair.radius_m(math.hypot(*v[r])):
                start = near_from[r] = k if near_from[r] is None else near_from[r]
                if k - start > silent_steps:
                    brakes_from[r] = k + pair.delay_steps
            else:
                near_from[r] = None  # the token left its cells: the count starts afresh
        u = [[0.0, 0.0], [0.0, 0.0]]
        for r in (0, 1):
            b = brakes_from[r]
            if b is not None and k >= b:
                u[r] = [float(x) for x in braking_mps2(v[r], kd, u_max)]
            elif head_on:
                dx, dy = p[1 - r][0] - p[r][0], p[1 - r][1] - p[r][1]
                norm = max(math.hypot(dx, dy), 1e-12)
                u[r] = [dx / norm * u_max, dy / norm * u_max]
            else:
                ax, ay = controls[k % len(controls)][2 * r:2 * r + 2]
                scale = u_max / max(1.0, math.hypot(ax, ay))
                u[r] = [ax * scale, ay * scale]
        for m in range(SUBSTEPS + 1):
            tau = dt * m / SUBSTEPS
            closest = min(closest, math.dist(
                [p[0][x] + v[0][x] * tau + 0.5 * u[0][x] * tau * tau for x in (0, 1)],
                [p[1][x] + v[1][x] * tau + 0.5 * u[1][x] * tau * tau for x in (0, 1)]))
        for r in (0, 1):
            for x in (0, 1):
                p[r][x] += v[r][x] * dt + 0.5 * u[r][x] * dt * dt
                v[r][x] += u[r][x] * dt
        braking = [b is not None and k >= b for b in brakes_from]
        moving = [max(abs(c) for c in v[r]) >= AT_REST_MPS for r in (0, 1)]
        settled = not any(b is not None and not (braking[r] and not moving[r])
                          for r, b in enumerate(brakes_from))
        # Done once both rest under the braking law, or after the horizon once every robot
        # that brakes rests (one that never did never had the other near for long enough).
        if settled and (all(braking) or k >= HORIZON_STEPS):
            return closest
    raise AssertionError(f"a braking robot not at rest after {k + 1} steps: {v}")
    # A robot that never braked never had the other near for long enough in all that time;
    # one that brakes must have come to rest (else the horizon is too short to tell).
    for r in (0, 1):
        assert brakes_from[r] is None or max(abs(c) for c in v[r]) < 1e-6, \
            f"robot {r} not at rest after {HORIZON_STEPS} steps"
    return closest


_unit = st.floats(-1.0, 1.0)


@pytest.mark.parametrize("pair", PAIRS, ids=IDS)
@settings(max_examples=30, deadline=None, database=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(speed=st.tuples(st.floats(0.0, 1.0), st.floats(0.0, 1.0)),
       heading=st.tuples(st.floats(0.0, 2 * math.pi), st.floats(0.0, 2 * math.pi)),
       controls=st.lists(st.tuples(_unit, _unit, _unit, _unit), min_size=1, max_size=60),
       head_on=st.booleans())
def test_two_robots_that_cannot_hear_each_other_stop_apart(
        pair: Pair, speed: tuple[float, float], heading: tuple[float, float],
        controls: list[tuple[float, float, float, float]], head_on: bool) -> None:
    bound = pair.hearing.speed_bound_mps
    v0 = [(math.cos(a) * s * bound, math.sin(a) * s * bound)
          for s, a in zip(speed, heading, strict=True)]
    closest = _closest_m(pair, (v0[0], v0[1]), controls, head_on)
    assert closest >= pair.barrier_m, (pair.name, pair.mode, closest)


def _head_on(pair: Pair, silent_after_s: float = SILENT_AFTER_S) -> float:
    bound = pair.hearing.speed_bound_mps
    return _closest_m(pair, ((bound, 0.0), (-bound, 0.0)), [(0.0, 0.0, 0.0, 0.0)], True,
                      silent_after_s)


@pytest.mark.parametrize("pair", PAIRS, ids=IDS)
def test_the_worst_case_stops_apart_and_a_longer_silence_would_not(pair: Pair) -> None:
    """Head on, both at the speed bound, full acceleration until they brake: apart. With a
    silence ``SLOWER`` times as long before a robot brakes, the same pair collides, so the
    check above can fail."""
    assert _head_on(pair) >= pair.barrier_m
    assert _head_on(pair, SLOWER * SILENT_AFTER_S) < pair.barrier_m


def test_the_check_covers_the_shipped_grids_in_both_modes() -> None:
    assert {pair.mode for pair in PAIRS} == {"lockstep", "realtime"}
    assert len(PAIRS) >= 4  # two grids (of 15.1 m and 12.9 m cells), each in both modes


def test_the_architecture_states_the_margins_the_check_finds() -> None:
    text = " ".join((Path(__file__).parents[2] / "docs" / "ARCHITECTURE.md").read_text().split())
    spans = {}
    for mode in ("lockstep", "realtime"):
        margins = [_head_on(pair) - pair.barrier_m for pair in PAIRS if pair.mode == mode]
        spans[mode] = f"{min(margins):.1f}-{max(margins):.1f} m"
    assert (f"they stop {spans['lockstep']} beyond the barrier in lock-step and "
            f"{spans['realtime']} in real time, and a silence twice as long collides") in text
    assert SLOWER == 2.0  # "twice as long"
    readme = " ".join((Path(__file__).parents[2] / "README.md").read_text().split())
    least = min(_head_on(pair) - pair.barrier_m for pair in PAIRS)
    assert f"stop at least {math.floor(least * 10) / 10:.1f} m beyond `d_min`" in readme
    assert all(pair.barrier_m == load_scenario(shipped_path(pair.name)).safety.d_min_m
               for pair in PAIRS)
