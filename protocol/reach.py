"""How far two robots can close while nobody acts, and beyond which separation a collision
row between them cannot bind: the kinematics behind the barrier margins, pure numpy.

The robots' barrier rows (``agent.hocbf``) keep every pair at ``pair_distance_m``: the pair's
barrier distance (``protocol.fleet``: the two radii plus the clearance, ``d_min`` for two
robots of the default size) plus a constant allowance plus what the pair can close over its
blind interval with each robot within its own input bound. A robot uses ``could_bind`` to
skip, before computing a single row, every robot that is too far away to matter (its one O(N)
loop); it only ever skips robots whose rows cannot bind, so it changes no row that is built.

Why a row cannot bind beyond ``reach_m``. A robot ``i`` that takes the collision row with
``j`` alone enforces ``g.u_i >= b + u_max_j + delta`` with (``agent.hocbf.collision_row``)
``b = (-2|w|^2 - a1 2 d.w - a2 (|d|^2 - D^2)) / (2 |d|) + 2 delta``; the row can bind only if
``b > -(u_max_i + u_max_j)`` (below that any two controls within their bounds satisfy it).
Since ``-2|w|^2 <= 0`` and ``-2 d.w <= 2 |d| |w|``, binding needs
``a2 |d|^2 - (2 a1 |w| + 2 (u_max_i + u_max_j) + 4 delta) |d| - a2 D^2 < 0``, i.e. ``|d|``
below the positive root of that quadratic: ``reach_m``. Both the root and ``D`` grow with
``|w|`` and with the state's age, so bounds on those give a conservative test.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from protocol.arrays import FloatArray
from protocol.dynamics import AGE_CAP_S
from protocol.fleet import PairBounds
from protocol.scenario import Safety

BoolArray = NDArray[np.bool_]

# Relative slack on the reach test: the vectorised test and a row's own arithmetic may round
# differently in the last bits; skipping a robot must never depend on that.
_REACH_SLACK = 1e-9
_REACH_SLACK_M = 1e-9


# How long a robot's newest state may go unheard by a robot that could reach it (s) before
# both ends treat the link as cut: the one that hears nothing brakes (``agent.step``) and
# names the other, which brakes too, and the one that holds the old state plans with the
# robot braking by ``silent_onset_steps`` (``agent.peers``). Ten steps at dt = 50 ms: at 50 %
# independent loss, once in a thousand pair-steps; long enough that a lost message costs
# margin, short enough that the margin of a silence stays bounded (unbounded, it grows as
# u_max tau^2 / 2 and the robots that hold the old state flee it at full acceleration for as
# long as it lasts).
SILENT_AFTER_S = 0.5


def silent_steps(dt_s: float) -> int:
    """``SILENT_AFTER_S`` in control steps of ``dt_s``: a robot unheard for more steps than
    this is silent."""
    return round(SILENT_AFTER_S / dt_s)


def silent_onset_steps(dt_s: float, realtime: bool) -> int:
    """How many steps after its newest state a robot held here may still move unbraked while
    it stays silent (``agent.step``; ``S = SILENT_AFTER_S / dt``). The holder finds it silent
    at step ``s + S + 1`` and names it in its state of the step after; the silent robot brakes
    on that state (a one-way cut) or, hearing the holder no more either, once the holder has
    been silent to it as long: by step ``s + 2 S + 2`` at the latest, whenever each direction
    was cut. In real time a control acts up to the age cap after its step, and the world
    brakes a robot that hung before then within the age cap (``protocol.dynamics.AGE_CAP_S``)."""
    held_steps = math.ceil(AGE_CAP_S / dt_s - 1e-9) if realtime else 0
    return 2 * silent_steps(dt_s) + 2 + held_steps


def silent_deviation_m(speed_mps: float, age_s: float, u_max_mps2: float, kd_per_s: float,
                       silent_after_s: float = SILENT_AFTER_S) -> float:
    """How far a robot can be, ``age_s`` after a state of speed ``speed_mps``, from where
    that state predicts it (m: on at constant velocity for ``silent_after_s``, then braking,
    ``agent.peers``), when it moved with any control within ``u_max`` for at
    most ``silent_after_s`` and then with the braking law (``protocol.dynamics.braking_mps2``).

    Up to ``silent_after_s`` the prediction is the straight line: ``u tau^2 / 2``. After it
    both the robot and the prediction brake, from velocities at most ``u C`` apart and speeds
    at most ``s + u C``. The braking law is the gradient of a convex function, so the velocity
    gap never grows; it may stay whole while either is saturated (``kd |v| > u``: at most
    ``(s + u C - u / kd) / u``) and then decays as ``exp(-kd t)`` (at most ``gap / kd`` more
    distance)."""
    c_s = silent_after_s
    if age_s <= c_s:
        return 0.5 * u_max_mps2 * age_s * age_s
    gap_mps = u_max_mps2 * c_s
    fastest_mps = speed_mps + gap_mps
    saturated_s = max(0.0, fastest_mps - u_max_mps2 / kd_per_s) / u_max_mps2 \
        if kd_per_s > 0 else math.inf
    drift_s = min(age_s - c_s, saturated_s + (1.0 / kd_per_s if kd_per_s > 0 else math.inf))
    return 0.5 * u_max_mps2 * c_s * c_s + gap_mps * drift_s


def silent_age_s(speed_mps: float, age_s: float, u_max_mps2: float, kd_per_s: float,
                 silent_after_s: float = SILENT_AFTER_S) -> float:
    """The age a row's margin is given for a state ``age_s`` old under the silence rule
    (``silent_deviation_m``): ``age_s`` itself up to ``silent_after_s``, then the age whose
    ``u tau^2 / 2`` covers the deviation (the pair's margin has at least that term), so it is
    continuous at ``silent_after_s`` and bounded."""
    if age_s <= silent_after_s or u_max_mps2 <= 0:
        return min(age_s, silent_after_s)  # no input: the prediction is exact
    deviation_m = silent_deviation_m(speed_mps, age_s, u_max_mps2, kd_per_s, silent_after_s)
    return max(silent_after_s, math.sqrt(2.0 * deviation_m / u_max_mps2))


def blind_interval_s(age_s: float, dt_s: float) -> float:
    """How long a row's state goes unobserved by the control built from it: the state's age
    when the control takes effect (0 in lock-step) plus the step the control is then held.

    Sampling margin. The barrier condition is imposed at the sample only; over the step the
    control is held (zero-order hold) while the distance follows ``d + w tau + a tau^2 / 2``.
    Whatever ``a`` within the bound, the distance falls short of its straight-line prediction
    by at most ``|w| tau + a_max tau^2 / 2`` (``dynamic_margin_m``) over ``tau <= dt``. Keeping
    the barrier at ``d_min`` plus that margin for ``tau = dt`` (plus the state's age in real
    time) therefore keeps the continuous distance above ``d_min`` between samples, where a
    constant margin would not: 0.02 m went 0.015 m below ``d_min`` at dt = 0.1 s and 0.107 m
    at dt = 0.2 s. ``tests/property/test_sampling_margin.py`` checks the claim with exact
    intra-step minima for dt from 0.01 to 0.2 s. ``Safety.sampling_margin_m`` is added on top
    as a constant allowance (robot size tolerance, solver round-off)."""
    return age_s + dt_s


def dynamic_margin_m(relative_speed_mps: float, age_s: float, accel_bound_mps2: float) -> float:
    """How far a distance can shrink while nobody acts on a state ``age_s`` old:
    ``|w| tau + a tau^2 / 2``, with ``a`` the bound on the relative acceleration (``u_max_i +
    u_max_j`` between two robots, ``u_max_i`` against an obstacle). Inflating the barrier
    distance by this keeps the true distance above it when the state a row was built from is
    stale by up to ``age_s`` and the controls applied meanwhile are any within their bound. It
    is a bound on the blind interval's displacement, not a barrier proof with a time-varying
    radius."""
    return relative_speed_mps * age_s + 0.5 * accel_bound_mps2 * age_s * age_s


def pair_distance_m(safety: Safety, w: FloatArray, age_s: float, dt_s: float,
                    pair: PairBounds, stale_s: tuple[float, float] = (0.0, 0.0)) -> float:
    """The distance a pair row keeps (m): the pair's barrier distance + the constant allowance
    + what the pair can close over its blind interval (``blind_interval_s`` of ``age_s``, the
    age both states share) at relative speed ``|w|``, each robot within its own bound, + what
    each state older than that (``stale_s``: robot ``i``'s and ``j``'s extra age) may be off.

    A state ``tau`` older than the other's was moved on at constant velocity
    (``agent.peers``), so only that robot's own acceleration, within its own bound ``u``, makes
    it wrong: its position by up to ``u tau^2 / 2`` and its velocity by up to ``u tau``, which
    the blind interval ``T`` turns into ``u tau T`` more. Charging the extra age to both robots'
    bounds and to the whole blind interval instead (the age in ``dynamic_margin_m``) counts
    ``|w| tau + u_other (tau T + tau^2 / 2)`` too much."""
    blind_s = blind_interval_s(age_s, dt_s)
    margin = dynamic_margin_m(math.sqrt(float(w @ w)), blind_s, pair.closing_accel_mps2)
    for tau_s, u_mps2 in zip(stale_s, (pair.u_max_i_mps2, pair.u_max_j_mps2), strict=True):
        if tau_s > 0.0:
            margin += u_mps2 * tau_s * (0.5 * tau_s + blind_s)
    return pair.barrier_m + safety.sampling_margin_m + margin


def reach_m(speed_mps: FloatArray, distance_m: FloatArray, a1_per_s: float, a2_per_s2: float,
            closing_accel_mps2: FloatArray, disturbance_mps2: float) -> FloatArray:
    """The separation (m) below which a collision row kept at ``distance_m`` between robots
    closing at most at ``speed_mps``, with input bounds summing to ``closing_accel_mps2``, can
    bind (module docstring); elementwise. ``disturbance_mps2``: what the row asks of each robot
    on top of its barrier condition (``Scenario.row_margin_mps2``: the disturbance bound and
    the commit slack). Infinite when ``a2`` is not positive (no bound:
    everything may bind)."""
    if a2_per_s2 <= 0.0:
        return np.full(np.shape(speed_mps), np.inf)
    beta = 2.0 * a1_per_s * np.asarray(speed_mps) + 2.0 * (np.asarray(closing_accel_mps2)
                                                          + 2.0 * disturbance_mps2)
    root: FloatArray = (beta + np.sqrt(beta * beta + 4.0 * a2_per_s2 * a2_per_s2
                                       * np.asarray(distance_m) ** 2)) / (2.0 * a2_per_s2)
    return root


def could_bind(d_m: FloatArray, w_mps: FloatArray, safety: Safety, a1_per_s: float,
               a2_per_s2: float, disturbance_mps2: float, age_s: float, dt_s: float,
               horizon_s: float = 0.0, drift_accel_mps2: float = 0.0, *,
               barrier_m: FloatArray, closing_accel_mps2: FloatArray) -> BoolArray:
    """Which pairs (rows of ``d_m = p_i - p_j`` and ``w_mps = v_i - v_j``, (M, dim)) may have
    a binding collision row: a conservative test, never False for a row that binds.
    ``barrier_m`` and ``closing_accel_mps2`` (M,): each pair's barrier distance and the sum
    of its two input bounds (``protocol.fleet``).

    ``horizon_s``: also for any state up to that long after this one in which the pair moves on
    at constant relative velocity plus a relative acceleration of at most
    ``drift_accel_mps2``, with states up to ``horizon_s`` older (what a robot plans with after
    missed ticks: ``agent.fallback``).
    """
    speed = np.sqrt(np.einsum("ij,ij->i", w_mps, w_mps)) + drift_accel_mps2 * horizon_s
    separation = np.sqrt(np.einsum("ij,ij->i", d_m, d_m))
    closest = separation - speed * horizon_s - 0.5 * drift_accel_mps2 * horizon_s * horizon_s
    blind_s = blind_interval_s(age_s + horizon_s, dt_s)
    closing = np.asarray(closing_accel_mps2, dtype=np.float64)
    kept_m = (np.asarray(barrier_m, dtype=np.float64) + safety.sampling_margin_m
              + speed * blind_s + 0.5 * closing * blind_s * blind_s)
    reach = reach_m(speed, kept_m, a1_per_s, a2_per_s2, closing, disturbance_mps2)
    mask: BoolArray = closest < reach * (1.0 + _REACH_SLACK) + _REACH_SLACK_M
    return mask
