"""What the real-time latch (``sim.latch.RealtimeLatch``) applies, whatever comes when:
hypothesis draws, for every step and robot, whether its token goes or comes back, and which
controls arrive (of which earlier step, how far into the step, in any order, duplicated).
At every boundary each robot's acceleration is one of two things: a control of its own, no
older than the age cap, held only while its token is there (a robot whose token went gets a
control only if it reached the sim since the last boundary); or the braking control of its
velocity at that boundary, and then the latch names the robot among those it braked (what
the next tick tells the record). Nothing else: no braking of another step's velocity, no
plan older than the cap, no held plan of a robot that is gone."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.dynamics import AGE_CAP_S, braking_mps2
from protocol.messages import Control
from sim.age import AgeBound
from sim.latch import RealtimeLatch, SimCounters

DT = 0.05
N_ROBOTS = 3
KD_PER_S = 2.8
U_MAX_MPS2 = (2.0, 1.0, 0.5)

# One robot's part of a step: its token goes (False) or comes back (True) or neither (None),
# and the controls that arrive in it: (how many steps before this one it is for, when in the
# step it arrives as a fraction of dt, its acceleration).
_control = st.tuples(st.integers(0, 9), st.floats(0.0, 0.99),
                     st.tuples(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0)))
_robot_step = st.tuples(st.sampled_from([None, None, None, None, False, True]),
                        st.lists(_control, max_size=3))
_run = st.lists(st.lists(_robot_step, min_size=N_ROBOTS, max_size=N_ROBOTS),
                min_size=1, max_size=40)


def _braking(robot: int, v_robot: np.ndarray) -> np.ndarray:
    return braking_mps2(v_robot, KD_PER_S, U_MAX_MPS2[robot])


@settings(max_examples=200, deadline=None)
@given(run=_run, v0=st.lists(st.floats(-2.0, 2.0), min_size=2 * N_ROBOTS,
                             max_size=2 * N_ROBOTS))
def test_every_boundary_applies_a_fresh_own_control_or_the_braking_of_the_velocity_now(
        run: list[list[tuple[bool | None, list[tuple[int, float, tuple[float, float]]]]]],
        v0: list[float]) -> None:
    latch = RealtimeLatch(N_ROBOTS, DT, AgeBound(DT), _braking)
    counts = SimCounters()
    v = np.asarray(v0, dtype=np.float64).reshape(N_ROBOTS, 2)
    u = np.zeros((N_ROBOTS, 2))
    source = [-1] * N_ROBOTS
    alive = set(range(N_ROBOTS))
    sent: dict[tuple[int, int], tuple[float, float]] = {}
    latch.publish(0, 0.0)
    for k, robots in enumerate(run):
        arrivals = []
        for robot, (token, controls) in enumerate(robots):
            if token is not None:
                (alive.add if token else alive.discard)(robot)
            for lag, at, accel in controls:
                step = k - lag
                if step < 0:
                    continue
                # A robot sends one control a step: a repeat of the step is the same one.
                accel = sent.setdefault((robot, step), accel)
                arrivals.append(((k + at) * DT, Control(step=step, robot=robot, u=accel,
                                                         u_des=accel)))
        for now, ctl in sorted(arrivals, key=lambda a: a[0]):
            latch.take(ctl, now, k, counts)
        boundary = k + 1
        before = list(source)
        u = latch.latch(boundary, boundary * DT, v, u, source, alive, counts)
        braked = latch.braked(boundary, source)  # what the tick tells the record
        for robot in range(N_ROBOTS):
            own = source[robot] >= 0 and (boundary - source[robot]) * DT <= AGE_CAP_S + 1e-9
            if own:  # (the latch keeps the step of a plan it stopped for its age: braked)
                assert robot in alive or source[robot] != before[robot]
                assert robot not in braked
                np.testing.assert_array_equal(u[robot], sent[(robot, source[robot])])
            else:
                assert robot in braked
                np.testing.assert_array_equal(u[robot], _braking(robot, v[robot]))
        v = v + u * DT
        latch.publish(boundary, boundary * DT)
