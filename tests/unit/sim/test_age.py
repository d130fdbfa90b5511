"""The real-time state-age bound (``sim.age``) and what it does to the barrier distance."""

from __future__ import annotations

import math

import numpy as np
import pytest

from protocol.dynamics import AGE_CAP_S
from protocol.fleet import PairBounds
from protocol.reach import dynamic_margin_m, pair_distance_m
from protocol.scenario import Safety
from sim.age import AgeBound, latch_age_s, steps_old

DT = 0.05


@pytest.mark.parametrize(("delay_s", "steps"), [
    (0.0, 1), (0.001, 1), (0.049, 1), (0.05, 1), (0.0501, 2), (0.099, 2), (0.1, 2),
    (0.149, 3), (1.0, 20)])
def test_a_control_takes_effect_at_the_first_boundary_after_it_arrives(
        delay_s: float, steps: int) -> None:
    assert steps_old(latch_age_s(delay_s, DT), DT) == steps


def test_the_bound_is_the_prior_until_a_control_arrives_then_follows_the_window() -> None:
    age = AgeBound(DT)
    assert age.bound_s(0.0) == pytest.approx(2 * DT)  # prior: two steps
    age.observe(0.0, 0.030)  # 30 ms + 10 % of dt headroom: within the first step
    assert age.bound_s(0.01) == pytest.approx(DT)
    age.observe(1.0, 0.048)  # 48 + 5 ms: past the first boundary
    assert age.bound_s(1.0) == pytest.approx(2 * DT)
    age.observe(1.5, 0.140)  # 50 ms latency each way plus a 40 ms step
    assert age.bound_s(1.5) == pytest.approx(3 * DT)
    # Two seconds later the slow controls have left the window; a fast one remains.
    age.observe(3.4, 0.020)
    assert age.max_delay_s(3.6) == pytest.approx(0.020)
    assert age.bound_s(3.6) == pytest.approx(DT)
    assert age.max_delay_s(6.0) is None and age.bound_s(6.0) == pytest.approx(2 * DT)


def test_the_bound_is_capped_and_never_below_one_step() -> None:
    age = AgeBound(DT)
    age.observe(0.0, 5.0)  # a control from a hung robot
    assert age.bound_s(0.0) == AGE_CAP_S
    small = AgeBound(DT, prior_s=0.0)
    assert small.bound_s(0.0) == DT
    for bad in (-1.0, math.nan, math.inf):
        small.observe(0.0, bad)  # not measurements
    assert small.max_delay_s(0.0) is None
    with pytest.raises(ValueError):
        AgeBound(0.1, cap_s=0.05)


def test_the_bound_covers_the_oldest_control_in_effect_held_ones_included() -> None:
    age = AgeBound(DT)
    age.observe(0.0, 0.030)  # fresh controls: one step
    age.observe_acting(0.0, 1 * DT)
    assert age.bound_s(0.0) == pytest.approx(DT)
    age.observe_acting(0.5, 3 * DT)  # a robot's next two controls were lost: held
    assert age.bound_s(0.5) == pytest.approx(3 * DT)  # exact multiples get no headroom
    assert age.max_acting_s(3.0) is None  # out of the window again
    assert age.bound_s(3.0) == pytest.approx(2 * DT)


def test_admits_exactly_the_announced_bound_despite_float_sums() -> None:
    age = AgeBound(DT)
    bound = 3 * DT
    assert age.admits((7 - 4) * DT, bound)  # (k - step) * dt need not equal 3 * dt exactly
    assert not age.admits(4 * DT, bound)


def test_the_age_inflates_the_pair_distance_by_the_dynamic_margin() -> None:
    safety = Safety(d_min_m=0.5, u_max_mps2=2.0)
    w = np.array([0.6, -0.8])  # 1 m/s relative speed
    dt_s = 0.05
    pair = PairBounds(safety.d_min_m, safety.u_max_mps2, safety.u_max_mps2)
    base = pair_distance_m(safety, w, 0.0, dt_s, pair)
    # d_min + the constant allowance + one held step: |w| dt + (2 u_max) dt^2 / 2.
    assert base == pytest.approx(0.52 + 1.0 * dt_s + 2.0 * dt_s**2)
    for age_s in (0.05, 0.15, AGE_CAP_S):
        inflated = pair_distance_m(safety, w, age_s, dt_s, pair)
        # |w| tau + (2 u_max) tau^2 / 2 over the blind interval tau = age + dt: what the pair
        # can close with any controls before and while its control acts.
        tau = age_s + dt_s
        assert inflated == pytest.approx(0.52 + 1.0 * tau + 2.0 * tau**2)
        assert inflated - 0.52 == pytest.approx(dynamic_margin_m(1.0, tau, 4.0))
