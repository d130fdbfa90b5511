"""A robot without a fresh sample or without its partners (``agent.fallback``): its own state
propagated, the state its control takes effect at, the withdrawal that closes its pairs,
brake-to-rest after a lost sim."""

from __future__ import annotations

import numpy as np

from agent import fallback
from agent.admm import RobotAdmm
from agent.hocbf import HocbfGains, noncooperative_row, pair_rows
from protocol.dynamics import braking_mps2, zoh_step
from protocol.reach import pair_distance_m
from tests.support import make_scenario

DT = 0.05


def test_a_missed_sample_propagates_the_robot_itself_exactly() -> None:
    rng = np.random.default_rng(4)
    p, v = rng.normal(size=2), rng.normal(size=2)
    own = [rng.normal(size=2) for _ in range(3)]
    p_hat, v_hat = fallback.propagate_own(p, v, own, DT)
    p2, v2 = p[None].copy(), v[None].copy()
    for u in own:
        p2, v2 = zoh_step(p2, v2, u[None], DT)
    np.testing.assert_allclose(p_hat, p2[0], rtol=0, atol=1e-15)
    np.testing.assert_allclose(v_hat, v2[0], rtol=0, atol=1e-15)
    assert not np.shares_memory(p_hat, p)  # the sample's arrays are left alone


def test_the_state_a_control_takes_effect_at_follows_the_controls_before_it() -> None:
    """With a latch delay of 2 steps, over steps 10 and 11 the sim applies the controls of
    steps 8 and 9; the control of step 10 takes effect at step 12."""
    assert fallback.latch_delay_steps(0.0, DT) == 0  # lock-step
    assert fallback.latch_delay_steps(0.1, DT) == 2
    own = {8: np.array([1.0, 0.0]), 9: np.array([0.0, -1.0])}
    p, v = np.array([0.0, 0.0]), np.array([0.5, 0.5])
    p_at, v_at = fallback.predict_own(p, v, own, 10, 2, DT)
    p2, v2 = fallback.propagate_own(p, v, [own[8], own[9]], DT)
    np.testing.assert_array_equal(p_at, p2)
    np.testing.assert_array_equal(v_at, v2)


def test_the_applied_control_is_the_newest_of_an_earlier_step() -> None:
    own = {3: np.array([1.0, 0.0]), 5: np.array([0.0, 1.0])}
    np.testing.assert_array_equal(fallback.applied_over(own, 3, 2), [0.0, 0.0])
    np.testing.assert_array_equal(fallback.applied_over(own, 4, 2), [1.0, 0.0])
    np.testing.assert_array_equal(fallback.applied_over(own, 5, 2), [1.0, 0.0])
    np.testing.assert_array_equal(fallback.applied_over(own, 9, 2), [0.0, 1.0])


def test_a_withdrawn_neighbour_leaves_the_pair_whole_at_both_ends_and_the_row_holds() -> None:
    """Robot 1 takes every row whole and withdraws. Robot 0 closes its pair at once and,
    with no rows traded, takes its rows whole too; each end's row holds alone."""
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
    fleet = sc.fleet()
    row = pair_rows(0, 1, positions, v, sc.safety, gains, None, dt_s=sc.dt_s,
                    pair=fleet.pair(0, 1))[0]
    # Not traded: robot 0's whole share, which keeps the row against any control of robot 1.
    np.testing.assert_allclose(res0.shares[1][0], row.b + sc.safety.u_max_mps2)
    robot1 = RobotAdmm(1, sc)
    robot1.begin_step(0, 0.0, positions, v, uncooperative=[0, 2],
                      u_des=fallback.braking_nominal(v[1], sc.nominal.kd_per_s), age_s=0.1)
    assert robot1.finished and not robot1.pairs  # no rounds: it plans alone
    res1 = robot1.commit()
    assert res1.status == "ok"
    # Robot 1's whole row (against any control of robot 0) holds, so the pair row holds
    # whatever robot 0 applied; and robot 0's whole share holds it too.
    g1, b1, _ = noncooperative_row(1, 0, positions, v, pair_distance_m(sc.safety, v[1] - v[0],
                                   0.1, sc.dt_s, fleet.pair(1, 0)), gains, sc.safety.u_max_mps2)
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



def test_rest_brake_ends_when_the_robots_rows_move_it_near_rest() -> None:
    brake = fallback.RestBrake.for_dt(DT)
    brake.start()
    assert brake.step(np.array([0.3, 0.0]))
    brake.overridden()  # moving on: its rows avoid something, the brake goes on
    assert brake.active and brake.step(np.array([0.06, 0.0]))
    brake.overridden()  # all but at rest: dragged by its rows
    assert not brake.active and not brake.step(np.array([0.06, 0.0]))
