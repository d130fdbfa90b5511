"""The silence rule's bound (``protocol.reach.silent_deviation_m``) against the motions it
claims to cover: a robot that moves with any control within its bound for at most
``SILENT_AFTER_S`` and then brakes (``protocol.dynamics.braking_mps2``), integrated step by
step as the sim does, never strays from ``agent.peers``'s prediction of it by more than the
bound; and the bound stops growing, so a silence costs a bounded margin."""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agent.peers import Assembled, PeerStates, brake_propagate
from protocol.arrays import FloatArray
from protocol.dynamics import AGE_CAP_S, braking_mps2, zoh_step
from protocol.reach import SILENT_AFTER_S, silent_age_s, silent_deviation_m, silent_onset_steps

DT = 0.05
SILENT_STEPS = round(SILENT_AFTER_S / DT)
ONSET_STEPS = silent_onset_steps(DT, realtime=False)  # the latest a silent robot brakes
HORIZON_STEPS = 100  # 5 s: past the saturated phase of most draws
_SETTINGS = settings(max_examples=120, deadline=None,
                     suppress_health_check=[HealthCheck.too_slow])

_speed = st.floats(0.0, 3.0)
_unit = st.floats(-1.0, 1.0)


def _worst_cases(v0: FloatArray, u_max: float, kd: float, onset: int,
                 controls: list[tuple[float, float]], bang: bool,
                 lost: dict[int, int] | None = None, realtime: bool = False,
                 hang: tuple[int, int] = (0, 0)) -> Iterator[tuple[int, float, Assembled]]:
    """Robot 1 from the origin at velocity ``v0``: ``controls`` (scaled into
    ``u_max``, to full magnitude when ``bang``, the worst for the straight line) until
    ``onset``, the braking law after it, integrated step by step as the sim does; per step
    ``k``, how far it is from where ``PeerStates`` (told it is ``lost``, if so; of a real-time
    run if ``realtime``) predicts it, and that prediction. ``hang``: ``(after, held)``, the
    robot hangs ``after`` steps into its braking and the world holds its last control for
    ``held`` steps before the braking law again."""
    peers = PeerStates(2, 2, DT, kd_per_s=kd, u_max_mps2=u_max, realtime=realtime)
    peers.store(1, 0, np.zeros(2), v0)
    p, v = np.zeros((1, 2)), v0[None]
    hangs_at, held_steps = onset + hang[0], hang[1]
    held: FloatArray | None = None
    for k in range(1, HORIZON_STEPS + 1):
        if k - 1 < onset:
            u = np.asarray(controls[k - 1], dtype=np.float64)
            norm = float(np.linalg.norm(u))
            if norm > 1.0 or (bang and norm > 0.0):
                u = u / norm
            u = u * u_max
        elif hangs_at <= k - 1 < hangs_at + held_steps:
            held = braking_mps2(v[0], kd, u_max) if held is None else held
            u = held
        else:
            u = braking_mps2(v[0], kd, u_max)
        p, v = zoh_step(p, v, u[None], DT)
        predicted = peers.assemble(k, lost)
        yield k, float(np.linalg.norm(p[0] - predicted.p[1])), predicted


@_SETTINGS
@given(vx=_speed, vy=_unit, u_max=st.floats(0.5, 4.0), kd=st.floats(0.5, 6.0),
       onset=st.integers(0, ONSET_STEPS),
       controls=st.lists(st.tuples(_unit, _unit), min_size=ONSET_STEPS,
                         max_size=ONSET_STEPS),
       bang=st.booleans())
def test_a_silent_robot_stays_within_the_bound_of_its_prediction(
        vx: float, vy: float, u_max: float, kd: float, onset: int,
        controls: list[tuple[float, float]], bang: bool) -> None:
    """Any controls within ``u_max`` until an onset no later than the protocol has a silent
    robot braking by (``protocol.reach.silent_onset_steps``), the braking law after it: at
    every step the robot is within ``silent_deviation_m`` for that onset of where
    ``PeerStates`` predicts it."""
    v0 = np.array([vx, vy])
    speed0 = float(np.linalg.norm(v0))
    for k, deviation, predicted in _worst_cases(v0, u_max, kd, onset, controls, bang):
        bound = silent_deviation_m(speed0, k * DT, u_max, kd, ONSET_STEPS * DT)
        assert deviation <= bound + 1e-9, (k, deviation, bound)
        if k > SILENT_STEPS:
            assert predicted.silent == (1,)
            # The row's margin covers the deviation: its u tau^2 / 2 term alone does.
            tau = predicted.staleness_s[1]
            assert 0.5 * u_max * tau * tau >= bound - 1e-9


REALTIME_ONSET_STEPS = silent_onset_steps(DT, realtime=True)
AGE_CAP_STEPS = math.ceil(AGE_CAP_S / DT - 1e-9)


@_SETTINGS
@given(vx=_speed, vy=_unit, u_max=st.floats(0.5, 4.0), kd=st.floats(0.5, 6.0),
       onset=st.integers(0, REALTIME_ONSET_STEPS), hangs_after=st.integers(0, 60),
       held_steps=st.integers(0, AGE_CAP_STEPS),
       controls=st.lists(st.tuples(_unit, _unit), min_size=REALTIME_ONSET_STEPS,
                         max_size=REALTIME_ONSET_STEPS),
       bang=st.booleans())
def test_a_silent_robot_that_hangs_while_braking_stays_within_the_bound(
        vx: float, vy: float, u_max: float, kd: float, onset: int, hangs_after: int,
        held_steps: int, controls: list[tuple[float, float]], bang: bool) -> None:
    """Real time: any controls until the real-time onset, then the braking law, except that
    the robot hangs ``hangs_after`` steps into its braking and the world holds its last
    braking control for up to the age cap before it brakes the robot itself (a constant
    deceleration, not the law). It stays within ``silent_deviation_m`` of the prediction.
    With the hold lifted to 30 steps the bound fails (a held deceleration turns a robot
    round): the age cap is what makes it hold."""
    v0 = np.array([vx, vy])
    speed0 = float(np.linalg.norm(v0))
    for k, deviation, _ in _worst_cases(v0, u_max, kd, onset, controls, bang, realtime=True,
                                        hang=(hangs_after, held_steps)):
        bound = silent_deviation_m(speed0, k * DT, u_max, kd, REALTIME_ONSET_STEPS * DT)
        assert deviation <= bound + 1e-9, (k, deviation, bound)


@_SETTINGS
@given(vx=_speed, vy=_unit, u_max=st.floats(0.5, 4.0), kd=st.floats(0.5, 6.0),
       braked_from=st.integers(0, 2 * SILENT_STEPS), data=st.data(), bang=st.booleans())
def test_a_lost_robot_stays_within_the_bound_of_its_prediction(
        vx: float, vy: float, u_max: float, kd: float, braked_from: int,
        data: st.DataObject, bang: bool) -> None:
    """A robot whose token went away, which the world brakes from ``braked_from`` at the
    latest: any controls within ``u_max`` until an onset no later than that (earlier ones
    too: the world may brake it as soon as it sees the token go), the braking law after it.
    At every step it is within ``silent_deviation_m`` for that onset of where ``PeerStates``
    predicts it, and the row's margin covers the bound."""
    onset = data.draw(st.integers(0, braked_from))
    controls = data.draw(st.lists(st.tuples(_unit, _unit), min_size=onset, max_size=onset))
    v0 = np.array([vx, vy])
    speed0 = float(np.linalg.norm(v0))
    for k, deviation, predicted in _worst_cases(v0, u_max, kd, onset, controls, bang,
                                                lost={1: braked_from}):
        bound = silent_deviation_m(speed0, k * DT, u_max, kd, braked_from * DT)
        assert deviation <= bound + 1e-9, (k, deviation, bound)
        tau = predicted.staleness_s[1]
        assert 0.5 * u_max * tau * tau >= bound - 1e-9


@settings(max_examples=100, deadline=None)
@given(speed=_speed, u_max=st.floats(0.5, 4.0), kd=st.floats(0.5, 6.0))
def test_the_margin_of_a_silence_is_continuous_and_bounded(speed: float, u_max: float,
                                                          kd: float) -> None:
    at_cap = silent_age_s(speed, SILENT_AFTER_S, u_max, kd)
    just_after = silent_age_s(speed, SILENT_AFTER_S + 1e-9, u_max, kd)
    assert at_cap == SILENT_AFTER_S and abs(just_after - at_cap) < 1e-6
    ages = [silent_age_s(speed, t, u_max, kd) for t in np.linspace(0.0, 60.0, 241)]
    assert all(b >= a - 1e-12 for a, b in itertools.pairwise(ages))  # monotone
    assert silent_age_s(speed, 1e4, u_max, kd) == ages[-1]  # stopped growing


def test_the_prediction_of_a_silent_robot_brakes_after_the_silence() -> None:
    """Moved on at constant velocity until the protocol has it braking at the latest, then by
    the braking law: it comes to rest, where the straight line would carry it away for as long
    as the silence lasts."""
    p0, v0 = np.array([1.0, -2.0]), np.array([1.5, 0.5])
    peers = PeerStates(2, 2, DT, kd_per_s=2.8, u_max_mps2=2.0)
    peers.store(1, 0, p0, v0)
    late = peers.assemble(400)
    expected = brake_propagate(p0 + v0 * ONSET_STEPS * DT, v0, 400 - ONSET_STEPS, DT, 2.8, 2.0)
    np.testing.assert_allclose(late.p[1], expected[0])
    np.testing.assert_allclose(late.v[1], expected[1])
    assert float(np.linalg.norm(late.v[1])) < 1e-6
    assert late.silent == (1,)
    assert peers.assemble(SILENT_STEPS).silent == ()  # not yet: the straight line


def test_the_architecture_states_the_silence_the_code_has() -> None:
    text = (Path(__file__).parents[2] / "docs" / "ARCHITECTURE.md").read_text()
    assert f"`protocol.reach.SILENT_AFTER_S` ({SILENT_AFTER_S:g} s)" in text


def test_the_architecture_states_the_onset_the_code_has() -> None:
    text = (Path(__file__).parents[2] / "docs" / "ARCHITECTURE.md").read_text()
    assert silent_onset_steps(DT, realtime=False) == 2 * SILENT_STEPS + 2
    assert "`2 S + 2` steps after" in text
    assert silent_onset_steps(DT, realtime=True) > ONSET_STEPS  # the age cap on top
