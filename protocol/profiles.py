"""Time profiles of a scenario's schedules: ramps, logistic steps, scale and rotation, morph, and
the centre's trajectory, each value with its first two time derivatives.

They live in ``protocol`` (below ``agent``) because the scenario's own meaning is written in
them: ``Scenario`` rejects a scale schedule that reaches 0, and a formation scenario's goals are
the final formation slots (``formation_goal_positions_m``). ``agent.schedules`` builds the
formation reference ``c(t) + Gamma(t) q_i(t)`` on top of them. Scenario models are imported for
types only, so ``protocol.scenario`` can import this module (docs/ARCHITECTURE.md, "Layers").
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from protocol.arrays import FloatArray

if TYPE_CHECKING:
    from protocol.scenario import (
        DiscObstacle,
        LinearTransition,
        MorphSchedule,
        ReferenceTrajectory,
        ScaleRotateSchedule,
        Scenario,
        SigmoidTransition,
    )


@dataclass(frozen=True, slots=True)
class Scalar3:
    """A scalar signal and its first two time derivatives."""

    value: float
    d1: float
    d2: float


def _sigmoid(x: float) -> float:
    # Split by sign so exp never overflows.
    if x >= 0:
        return 1.0 / (1.0 + math.exp(-x))
    e = math.exp(x)
    return e / (1.0 + e)


def _ramp(t: float, start: float, duration: float) -> Scalar3:
    """Linear ramp 0 -> 1 over [start, start + duration], clamped outside."""
    x = (t - start) / duration
    if x <= 0.0:
        return Scalar3(0.0, 0.0, 0.0)
    if x >= 1.0:
        return Scalar3(1.0, 0.0, 0.0)
    return Scalar3(x, 1.0 / duration, 0.0)


def _logistic(t: float, centre: float, rate: float) -> Scalar3:
    s = _sigmoid(rate * (t - centre))
    return Scalar3(s, rate * s * (1 - s), rate * rate * s * (1 - s) * (1 - 2 * s))


class ScaleRotate:
    """``s(t)`` and ``theta(t)`` from a sum of linear / sigmoid transitions."""

    def __init__(self, schedule: ScaleRotateSchedule) -> None:
        self._s0 = schedule.initial_scale
        self._theta0 = schedule.initial_rotation_rad
        # Each transition moves the scale from where the previous one ended.
        self._parts: list[tuple[LinearTransition | SigmoidTransition, float]] = []
        level = self._s0
        for tr in schedule.transitions:
            target = level if tr.scale_to is None else tr.scale_to
            self._parts.append((tr, target - level))
            level = target

    @staticmethod
    def _phase(tr: LinearTransition | SigmoidTransition, t: float) -> Scalar3:
        if tr.kind == "linear":
            return _ramp(t, tr.start_s, tr.duration_s)
        return _logistic(t, tr.centre_s, tr.rate_per_s)

    def scale(self, t: float) -> Scalar3:
        v, d1, d2 = self._s0, 0.0, 0.0
        for tr, ds in self._parts:
            ph = self._phase(tr, t)
            v += ds * ph.value
            d1 += ds * ph.d1
            d2 += ds * ph.d2
        return Scalar3(v, d1, d2)

    def angle(self, t: float) -> Scalar3:
        v, d1, d2 = self._theta0, 0.0, 0.0
        for tr, _ in self._parts:
            ph = self._phase(tr, t)
            v += tr.rotate_by_rad * ph.value
            d1 += tr.rotate_by_rad * ph.d1
            d2 += tr.rotate_by_rad * ph.d2
        return Scalar3(v, d1, d2)

    def scale_many(self, ts: FloatArray) -> FloatArray:
        return np.array([self.scale(float(t)).value for t in ts])


class Morph:
    """``beta(t)`` of a shape morph, or constant 0 without one."""

    def __init__(self, morph: MorphSchedule | None) -> None:
        self._m = morph
        if morph is not None and morph.kind == "logistic":
            k = morph.steepness
            self._lo = _sigmoid(-k / 2)
            self._hi = _sigmoid(k / 2)

    def beta(self, t: float) -> Scalar3:
        m = self._m
        if m is None:
            return Scalar3(0.0, 0.0, 0.0)
        if m.kind == "linear":
            return _ramp(t, m.start_s, m.duration_s)
        x = (t - m.start_s) / m.duration_s
        if x <= 0.0:
            return Scalar3(0.0, 0.0, 0.0)
        if x >= 1.0:
            return Scalar3(1.0, 0.0, 0.0)
        k, span = m.steepness, self._hi - self._lo
        sig = _logistic(x, 0.5, k)
        dx = 1.0 / m.duration_s
        return Scalar3((sig.value - self._lo) / span, sig.d1 * dx / span, sig.d2 * dx * dx / span)


class CentreTrajectory:
    """Straight line start -> goal with a trapezoidal (or triangular) speed profile."""

    def __init__(self, traj: ReferenceTrajectory) -> None:
        self.start = np.asarray(traj.start_m, dtype=np.float64)
        self.goal = np.asarray(traj.goal_m, dtype=np.float64)
        self.t0 = traj.start_time_s
        delta = self.goal - self.start
        self.length_m = float(np.linalg.norm(delta))
        self.direction = delta / self.length_m if self.length_m > 0 else np.zeros_like(delta)
        v, a = traj.max_speed_mps, traj.max_accel_mps2
        if self.length_m >= v * v / a:
            self.t_acc, self.v_peak = v / a, v
        else:  # never reaches max speed: triangular profile
            self.t_acc = math.sqrt(self.length_m / a)
            self.v_peak = a * self.t_acc
        self.accel = a
        cruise_m = self.length_m - self.v_peak * self.t_acc
        self.t_cruise = cruise_m / self.v_peak if self.v_peak else 0.0
        self.t_total = 2 * self.t_acc + self.t_cruise

    def arc(self, t: float) -> Scalar3:
        """Distance along the line (m) and its derivatives."""
        tau = t - self.t0
        a, ta, tc = self.accel, self.t_acc, self.t_cruise
        if tau <= 0:
            return Scalar3(0.0, 0.0, 0.0)
        if tau < ta:
            return Scalar3(0.5 * a * tau * tau, a * tau, a)
        if tau < ta + tc:
            return Scalar3(0.5 * a * ta * ta + self.v_peak * (tau - ta), self.v_peak, 0.0)
        if tau < self.t_total:
            rem = self.t_total - tau
            return Scalar3(self.length_m - 0.5 * a * rem * rem, a * rem, -a)
        return Scalar3(self.length_m, 0.0, 0.0)

    def at(self, t: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        s = self.arc(t)
        d = self.direction
        return self.start + s.value * d, s.d1 * d, s.d2 * d


def rotation_and_generator(theta: float, dim: int) -> tuple[FloatArray, FloatArray]:
    """R(theta) about the z axis and J with R' = theta' R J (J^2 = -I in the plane)."""
    c, s = math.cos(theta), math.sin(theta)
    if dim == 2:
        return np.array([[c, -s], [s, c]]), np.array([[0.0, -1.0], [1.0, 0.0]])
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    gen = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    return rot, gen


# Long after every schedule of a scenario has ended: where ``agent.schedules`` evaluates "the
# end" too, so the final slots below are bit for bit its reference at that time.
SETTLED_S = 1e9


def formation_goal_positions_m(scenario: Scenario) -> FloatArray:
    """The final formation slots (N, dim) with no runtime command: ``c + Gamma q_i`` once the
    centre's trajectory, the scale and rotation transitions and the morph have all ended.

    The same arithmetic, in the same order, as ``agent.schedules.FormationSchedule.at`` at
    ``SETTLED_S`` (tests/unit/protocol/test_profiles.py checks that they agree exactly)."""
    f = scenario.formation
    if f is None:
        raise ValueError("a goals scenario has no formation slots")
    sr = ScaleRotate(f.scale_rotate)
    s, th = sr.scale(SETTLED_S), sr.angle(SETTLED_S)
    rot, _ = rotation_and_generator(th.value, scenario.dim)
    shape_from = scenario.shape_offsets(f.initial_shape)
    shape_to = scenario.shape_offsets(f.morph.to_shape) if f.morph is not None else shape_from
    beta = Morph(f.morph).beta(SETTLED_S)
    q0 = shape_from + beta.value * (shape_to - shape_from)
    offsets = q0 @ (s.value * rot).T
    centre, _, _ = CentreTrajectory(f.trajectory).at(SETTLED_S)
    out: FloatArray = centre + offsets
    return out


def disc_centre_m(obstacle: DiscObstacle, t_s: float) -> FloatArray:
    """Centre of a disc obstacle at ``t_s``: constant velocity from its centre at t = 0. The
    summary's clearances, the figures and Foxglove's scene all place a moving obstacle here."""
    centre = np.asarray(obstacle.centre_m, dtype=np.float64)
    if obstacle.velocity_mps is not None:
        centre = centre + np.asarray(obstacle.velocity_mps, dtype=np.float64) * t_s
    out: FloatArray = centre
    return out
