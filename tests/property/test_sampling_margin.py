"""The sampling margin follows dt: two robots closing head-on (or at an angle), the safety
filter solved once per step (the robots' own ADMM machines and commit QPs), the control held
over the step and the dynamics integrated exactly. The continuous-time distance,
minimised exactly over every step (``|d(tau)|^2`` is a quartic in tau), never goes below
``d_min``, for any dt from 0.01 to 0.2 s. A constant 0.02 m margin went 0.015 m below at
dt = 0.1 s and 0.107 m below at dt = 0.2 s."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from agent.admm import RobotAdmm
from protocol.dynamics import zoh_step
from protocol.fleet import PairBounds
from protocol.reach import pair_distance_m
from protocol.scenario import Safety
from tests.support import admm_step_at, make_scenario

FloatArray = NDArray[np.float64]
D_MIN_M = 0.5
U_MAX_MPS2 = 2.0


def segment_min_distance_m(d: FloatArray, w: FloatArray, a: FloatArray, dt_s: float) -> float:
    """Exact minimum of ``|d + w tau + a tau^2 / 2|`` over ``tau`` in ``[0, dt]``."""
    # |x(tau)|^2 = sum of (d + w tau + a/2 tau^2)^2: a quartic; its minimum is at an end or
    # at a real root of the derivative (a cubic).
    c2, c1, c0 = 0.5 * a, w, d
    quartic = np.array([c2 @ c2, 2 * c2 @ c1, c1 @ c1 + 2 * c2 @ c0, 2 * c1 @ c0, c0 @ c0])
    taus = [0.0, dt_s]
    slope = np.polyder(quartic)
    # Leading coefficients at round-off level would put roots at infinity: drop them.
    slope[np.abs(slope) < 1e-12 * max(float(np.max(np.abs(slope))), 1e-300)] = 0.0
    slope = np.trim_zeros(slope, "f")
    for root in np.roots(slope) if len(slope) > 1 else []:
        if abs(root.imag) < 1e-9 and 0.0 < root.real < dt_s:
            taus.append(float(root.real))
    return math.sqrt(max(min(float(np.polyval(quartic, t)) for t in taus), 0.0))


@settings(max_examples=300, deadline=None)
@given(dt_s=st.floats(0.01, 0.2), tau_fraction=st.floats(0.0, 1.0),
       d=st.lists(st.floats(-3, 3), min_size=2, max_size=2),
       w=st.lists(st.floats(-4, 4), min_size=2, max_size=2),
       a=st.lists(st.floats(-1, 1), min_size=2, max_size=2))
def test_within_a_step_a_held_control_closes_at_most_the_margin(
        dt_s: float, tau_fraction: float, d: list[float], w: list[float], a: list[float]) -> None:
    """The lemma the margin rests on: over one held step, whatever the relative acceleration
    within ``2 u_max``, the distance is at least the sampled one minus the margin's blind-step
    term (``pair_distance_m`` at age 0 minus ``d_min`` and the constant allowance)."""
    sc = make_scenario(2, 2, None, dt_s=dt_s, **{"safety.u_max_mps2": U_MAX_MPS2})
    d0, w0 = np.array(d), np.array(w)
    acc = np.array(a)
    norm = float(np.linalg.norm(acc))
    acc = acc / norm * 2 * U_MAX_MPS2 if norm > 1e-9 else acc  # at the bound
    margin = pair_distance_m(sc.safety, w0, 0.0, dt_s, sc.fleet().pair(0, 1)) \
        - sc.safety.d_min_m \
        - sc.safety.sampling_margin_m
    tau = tau_fraction * dt_s
    moved = d0 + w0 * tau + 0.5 * acc * tau * tau
    assert float(np.linalg.norm(moved)) >= float(np.linalg.norm(d0)) - margin - 1e-12


def fastest_safe_closing_mps(safety: Safety, d: FloatArray, heading: FloatArray,
                              dt_s: float) -> float:
    """The largest relative speed along ``heading`` at which the pair still starts inside the
    barrier's safe set (``h >= 0`` and ``h' + alpha1 h >= 0``, with the margins of step 0)."""
    def inside(speed: float) -> bool:
        w = -speed * heading
        dist = pair_distance_m(safety, w, 0.0, dt_s,
                               PairBounds(safety.d_min_m, safety.u_max_mps2, safety.u_max_mps2))
        h = float(d @ d) - dist * dist
        return h >= 0 and 2 * float(d @ w) + safety.alpha1_per_s * h >= 0

    lo, hi = 0.0, 20.0
    if not inside(lo):
        return -1.0
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if inside(mid) else (lo, mid)
    return lo


@settings(max_examples=15, deadline=None)
@given(dt_s=st.floats(0.01, 0.2), fraction=st.floats(0.5, 1.0), angle_rad=st.floats(0, 0.8),
       gap_m=st.floats(0.3, 3.0), push_mps2=st.floats(0.0, 2.0))
def test_the_continuous_distance_never_goes_below_d_min(dt_s: float, fraction: float,
                                                       angle_rad: float, gap_m: float,
                                                       push_mps2: float) -> None:
    """Starts from just inside the safe set (up to the fastest closing speed it admits)."""
    p = np.array([[0.0, 0.0], [D_MIN_M + gap_m, 0.0]])
    # No formation edge: nothing but the collision row holds the pair apart.
    sc = make_scenario(2, 2, p, dt_s=dt_s, duration_s=2.0,
                       **{"formation.edges": [], "safety.d_min_m": D_MIN_M,
                          "safety.u_max_mps2": U_MAX_MPS2})
    # Robot 0 moves towards robot 1 at an angle, robot 1 towards robot 0: w = v0 - v1.
    heading = np.array([-math.cos(angle_rad), -math.sin(angle_rad)])  # of -w
    fastest = fastest_safe_closing_mps(sc.safety, p[0] - p[1], heading, dt_s)
    assume(fastest > 0)
    w = -fraction * fastest * heading
    v = np.stack([0.5 * w, -0.5 * w])
    u_des = np.array([[push_mps2, 0.0], [-push_mps2, 0.0]])  # both drive at each other
    worst = math.inf
    # The two robots' machines live through the run, as in a robot process.
    robots = [RobotAdmm(i, sc, max_rounds=30) for i in range(sc.n_robots)]
    for k in range(sc.steps):
        results = admm_step_at(sc, p, v, u_des, max_rounds=30, step=k, robots=robots)
        u = np.stack([r.u for r in results])
        worst = min(worst, segment_min_distance_m(p[0] - p[1], v[0] - v[1], u[0] - u[1], dt_s))
        p, v = zoh_step(p, v, u, dt_s)
        w = v[0] - v[1]
        if float(w @ w) < 0.02**2:
            break  # the filter has stopped the pair: nothing closes any more
    assert worst >= D_MIN_M - 1e-9, (
        f"dt {dt_s:.3f} s: the distance went {D_MIN_M - worst:.4f} m below d_min")


@settings(max_examples=300, deadline=None)
@given(stale_steps=st.integers(1, 20), blind_steps=st.integers(1, 8),
       u=st.tuples(st.floats(0.5, 4.0), st.floats(0.5, 4.0)),
       d=st.lists(st.floats(-3, 3), min_size=2, max_size=2),
       w=st.lists(st.floats(-4, 4), min_size=2, max_size=2),
       controls=st.lists(st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1),
                                   st.floats(-1, 1)), min_size=28, max_size=28),
       bang=st.booleans(), head_on=st.booleans())
def test_a_stale_state_costs_its_own_robot_s_bound_over_its_extra_age(
        stale_steps: int, blind_steps: int, u: tuple[float, float], d: list[float],
        w: list[float], controls: list[tuple[float, float, float, float]],
        bang: bool, head_on: bool) -> None:
    """``pair_distance_m``'s ``stale_s``: robot j's state is ``tau`` older than robot i's and
    was moved on at constant velocity. Whatever j did over ``tau`` within its own bound, and
    both over the blind interval ``T`` within theirs, the pair's separation never falls below
    the predicted one by more than the margin beyond the barrier and the allowance (head on,
    at both bounds, it falls by all of it: a smaller stale term fails here)."""
    dt = 0.05
    tau, blind = stale_steps * dt, blind_steps * dt
    pair = PairBounds(barrier_m=D_MIN_M, u_max_i_mps2=u[0], u_max_j_mps2=u[1])
    safety = Safety(d_min_m=D_MIN_M, u_max_mps2=max(u), sampling_margin_m=0.0)
    d_pred, w_pred = np.array(d), np.array(w)  # i - j, j's state moved on over tau
    margin = pair_distance_m(safety, w_pred, blind - dt, dt, pair, (0.0, tau)) - D_MIN_M

    toward_j = -d_pred / max(float(np.linalg.norm(d_pred)), 1e-9)

    def accel(k: int, who: int) -> FloatArray:
        if head_on:  # the worst case: both at their bounds, closing along the line
            return (toward_j if who == 0 else -toward_j) * u[who]
        a = np.array(controls[k][2 * who:2 * who + 2])
        n = float(np.linalg.norm(a))
        if n > 1.0 or (bang and n > 0.0):
            a = a / n
        return a * u[who]

    # j's truth over tau: d_true = d_pred minus j's deviation from its straight line.
    p_j, v_j = np.zeros((1, 2)), np.zeros((1, 2))  # deviation of j from its prediction
    for k in range(stale_steps):
        p_j, v_j = zoh_step(p_j, v_j, accel(k, 1)[None], dt)
    d_true, w_true = d_pred - p_j[0], w_pred - v_j[0]
    floor = float(np.linalg.norm(d_pred)) - margin
    for k in range(blind_steps):
        a_rel = accel(stale_steps + k, 0) - accel(stale_steps + k, 1)
        assert segment_min_distance_m(d_true, w_true, a_rel, dt) >= floor - 1e-9
        d_true = d_true + w_true * dt + 0.5 * a_rel * dt * dt
        w_true = w_true + a_rel * dt
