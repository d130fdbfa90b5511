"""A robot without a fresh tick (``agent.fallback``): missed-tick state propagation, the
withdrawal that closes its pairs, brake-to-rest after a lost sim."""

from __future__ import annotations

import numpy as np
import pytest

from agent import fallback
from agent.admm import RobotAdmm
from agent.hocbf import HocbfGains, noncooperative_row, pair_rows
from sim.dynamics import braking_mps2, zoh_step
from sim.reach import pair_distance_m
from tests.support import make_scenario

DT = 0.05


def test_missed_state_propagates_itself_exactly_and_others_at_their_last_velocity() -> None:
    rng = np.random.default_rng(4)
    p, v = rng.normal(size=(4, 2)), rng.normal(size=(4, 2))
    own = [rng.normal(size=2) for _ in range(3)]
    p_hat, v_hat = fallback.propagate_missed(p, v, 2, own, DT)
    p2, v2 = p[2:3].copy(), v[2:3].copy()
    for u in own:
        p2, v2 = zoh_step(p2, v2, u[None], DT)
    np.testing.assert_allclose(p_hat[2], p2[0], rtol=0, atol=1e-15)
    np.testing.assert_allclose(v_hat[2], v2[0], rtol=0, atol=1e-15)
    others = [0, 1, 3]
    np.testing.assert_allclose(p_hat[others], p[others] + 3 * DT * v[others], atol=1e-15)
    np.testing.assert_array_equal(v_hat[others], v[others])
    assert not np.shares_memory(p_hat, p)  # the tick's arrays are left alone


def test_the_applied_control_is_the_newest_of_an_earlier_step() -> None:
    own = {3: np.array([1.0, 0.0]), 5: np.array([0.0, 1.0])}
    np.testing.assert_array_equal(fallback.applied_over(own, 3, 2), [0.0, 0.0])
    np.testing.assert_array_equal(fallback.applied_over(own, 4, 2), [1.0, 0.0])
    np.testing.assert_array_equal(fallback.applied_over(own, 5, 2), [1.0, 0.0])
    np.testing.assert_array_equal(fallback.applied_over(own, 9, 2), [0.0, 1.0])


def test_missed_age_is_the_time_since_the_tick_plus_its_latch_delay() -> None:
    assert fallback.missed_age_s(1, DT, 0.10) == pytest.approx(0.15)
    assert fallback.missed_age_s(3, DT, 0.0) == pytest.approx(0.20)  # at least one step latch
    with pytest.raises(ValueError):
        fallback.missed_age_s(0, DT, 0.1)


def test_a_withdrawn_neighbour_leaves_the_pair_at_the_half_split_and_the_row_holds() -> None:
    """Robot 1 missed the tick: it takes every row whole and withdraws. Robot 0 closes its
    pair at once, with its half of the split; together the row holds."""
    positions = np.array([[0.0, 0.0], [1.5, 0.0], [5.0, 5.0]])
    sc = make_scenario(3, 2, positions)
    v = np.array([[0.2, 0.0], [-0.2, 0.0], [0.0, 0.0]])
    robot0 = RobotAdmm(0, sc)
    for msg in fallback.withdrawal(1, 0, [0, 2]):
        assert msg.done and msg.history == () and msg.src == 1
        robot0.on_message(msg)  # arrives before robot 0 starts the step: kept for it
    robot0.begin_step(0, 0.0, positions, v)
    assert robot0.pairs[1].peer_done
    robot0.abort()
    res0 = robot0.commit()
    gains = HocbfGains.from_safety(sc.safety)
    row = pair_rows(0, 1, positions, v, sc.safety, gains, None, dt_s=sc.dt_s)[0]
    np.testing.assert_allclose(res0.shares[1][0], row.b / 2.0)  # the half split (collision)
    robot1 = RobotAdmm(1, sc)
    robot1.begin_step(0, 0.0, positions, v, uncooperative=[0, 2],
                      u_des=fallback.braking_nominal(v[1], sc.nominal.kd_per_s), age_s=0.1)
    assert robot1.finished and not robot1.pairs  # no rounds: it plans alone
    res1 = robot1.commit()
    assert res1.status == "ok"
    # Robot 1's whole row (against any control of robot 0) holds, so the pair row holds
    # whatever robot 0 applied; and robot 0 keeps its half.
    g1, b1, _ = noncooperative_row(1, 0, positions, v, pair_distance_m(sc.safety, v[1] - v[0],
                                   0.1, sc.dt_s), gains, sc.safety.u_max_mps2)
    assert b1 > 0.0  # the row binds: robot 1 must act
    assert float(g1 @ res1.u) >= b1 - 1e-6
    assert float(row.g @ (res0.u - res1.u)) >= row.b - 1e-6


def test_rest_brake_stops_at_rest_or_after_its_steps() -> None:
    brake = fallback.RestBrake.for_dt(DT)
    assert brake.max_steps == 60 and not brake.active
    assert not brake.step(np.array([1.0, 0.0]))  # not started
    brake.start()
    v = np.array([1.0, 0.0])
    steps = 0
    while brake.step(v):
        steps += 1
        v = v + braking_mps2(v, 2.8, 2.0) * DT
    assert 0 < steps < brake.max_steps and np.linalg.norm(v) <= fallback.REST_SPEED_MPS
    brake.start()
    assert sum(brake.step(np.array([5.0, 0.0])) for _ in range(100)) == brake.max_steps


def test_braking_control_is_minus_kd_v_within_u_max() -> None:
    v = np.array([[0.1, 0.0], [3.0, 4.0]])
    u = braking_mps2(v, 2.0, 2.0)
    np.testing.assert_allclose(u[0], [-0.2, 0.0])
    np.testing.assert_allclose(np.linalg.norm(u[1]), 2.0)
    np.testing.assert_allclose(u[1] / 2.0, -v[1] / 5.0)
