"""Formation reference: centre trajectory, scale/rotation schedule, shape morph, and the
runtime commands that retarget them.

Pure functions of time (the profiles themselves are ``protocol.profiles``). Every quantity
comes with its first and second time derivative, because the nominal controller feeds
``delta''`` forward and the formation HOCBF row needs ``delta'`` and ``delta''``.

The desired offset of robot i from the formation centre is
``r_i(t) = Gamma(t) q_i(t)``, ``Gamma = s R(theta)``,
``q_i = (1 - beta) S1_i + beta S2_i``, and its desired position is ``c(t) + r_i(t)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from protocol.arrays import FloatArray
from protocol.profiles import (
    CentreTrajectory,
    Morph,
    Scalar3,
    ScaleRotate,
    rotation_and_generator,
)
from protocol.scenario import (
    MorphSchedule,
    ReferenceTrajectory,
    ScaleRotateSchedule,
    Scenario,
)

# The time profiles (ramps, logistic steps, scale/rotation, morph, the centre's trajectory)
# live in protocol.profiles: the scenario's validation and goals are written in them too.
__all__ = [
    "CentreTrajectory",
    "FormationReference",
    "FormationSchedule",
    "Morph",
    "Scalar3",
    "ScaleRotate",
]



@dataclass(frozen=True, slots=True)
class FormationReference:
    """Reference at one instant: centre and per-robot offsets (N, dim) with derivatives."""

    centre: FloatArray
    centre_d1: FloatArray
    centre_d2: FloatArray
    offsets: FloatArray
    offsets_d1: FloatArray
    offsets_d2: FloatArray

    @property
    def positions(self) -> FloatArray:
        return self.centre + self.offsets

    @property
    def velocities(self) -> FloatArray:
        return self.centre_d1 + self.offsets_d1

    @property
    def accelerations(self) -> FloatArray:
        return self.centre_d2 + self.offsets_d2


class FormationSchedule:
    """Everything a robot needs to know about where the formation wants it at time t.

    In a goals scenario (no formation) the "formation" is the robots' own straight lines to
    their goals: the centre stays at the origin and the offsets are the robots' references, so
    the nominal controller and every consumer of ``at(t)`` work unchanged.
    """

    def __init__(self, scenario: Scenario) -> None:
        self.dim = scenario.dim
        self._goal_lines: list[CentreTrajectory] | None = None
        if scenario.goals is not None:
            g = scenario.goals
            starts, _ = scenario.initial_state()
            goals = scenario.goal_positions()
            self._goal_lines = [
                CentreTrajectory(ReferenceTrajectory(
                    start_m=list(map(float, a)), goal_m=list(map(float, b)),
                    max_speed_mps=g.max_speed_mps, max_accel_mps2=g.max_accel_mps2,
                    start_time_s=g.start_time_s))
                for a, b in zip(starts, goals, strict=True)
            ]
            self.scale_rotate = ScaleRotate(ScaleRotateSchedule())
            self.morph = Morph(None)
            return
        f = scenario.formation
        assert f is not None
        self._scenario = scenario
        self.centre = CentreTrajectory(f.trajectory)
        self.scale_rotate = ScaleRotate(f.scale_rotate)
        self.morph = Morph(f.morph)
        self.shape_from = scenario.shape_offsets(f.initial_shape)
        self.shape_to = (
            scenario.shape_offsets(f.morph.to_shape) if f.morph is not None else self.shape_from
        )
        # Runtime commands append phases; each holds from its start time on.
        self._shape_phases: list[tuple[float, FloatArray, FloatArray, Morph]] = [
            (-math.inf, self.shape_from, self.shape_to, self.morph)]
        self._centre_phases: list[tuple[float, CentreTrajectory]] = [(-math.inf, self.centre)]

    def _shape_phase(self, t: float) -> tuple[FloatArray, FloatArray, Morph]:
        for start, a, b, morph in reversed(self._shape_phases):
            if t >= start:
                return a, b, morph
        raise AssertionError("the first phase starts at -inf")

    def _centre_at(self, t: float) -> CentreTrajectory:
        for start, centre in reversed(self._centre_phases):
            if t >= start:
                return centre
        raise AssertionError("the first phase starts at -inf")

    def retarget_shape(self, shape: FloatArray, t0_s: float, duration_s: float) -> None:
        """From ``t0_s`` on, morph (linearly over ``duration_s``) from wherever the shape is at
        ``t0_s`` to ``shape`` (zero-mean offsets before scale and rotation)."""
        a, b, morph = self._shape_phase(t0_s)
        here = a + morph.beta(t0_s).value * (b - a)
        new = Morph(MorphSchedule(to_shape="runtime", start_s=max(0.0, t0_s),
                                  duration_s=duration_s, kind="linear"))
        self._shape_phases.append((t0_s, here, np.asarray(shape, dtype=np.float64), new))

    def retarget_goal(self, goal_m: FloatArray, t0_s: float) -> None:
        """From ``t0_s`` on, the centre travels from where its reference is to ``goal_m`` with
        the scenario's speed and acceleration limits (starting from rest)."""
        here, _, _ = self._centre_at(t0_s).at(t0_s)
        traj = self._scenario.formation.trajectory if self._scenario.formation else None
        assert traj is not None
        line = CentreTrajectory(ReferenceTrajectory(
            start_m=[float(x) for x in here], goal_m=[float(x) for x in goal_m],
            max_speed_mps=traj.max_speed_mps, max_accel_mps2=traj.max_accel_mps2,
            start_time_s=max(0.0, t0_s)))
        self._centre_phases.append((t0_s, line))

    def apply_command(self, name: str, args: dict[str, object], dt_s: float) -> str | None:
        """Apply a runtime ``formation`` or ``goal`` command; returns why it was refused, or
        None. ``args['at_step']`` is the tick it takes effect at, the same for every robot."""
        if self._goal_lines is not None:
            return "a goals scenario has no formation to command"
        sc = self._scenario
        assert sc.formation is not None
        try:
            at_step = int(args.get("at_step", 0))  # type: ignore[call-overload]
            t0 = at_step * dt_s
            if name == "formation":
                shape = str(args["shape"])
                if shape not in sc.formation.shapes:
                    return f"unknown shape {shape!r} (known: {sorted(sc.formation.shapes)})"
                over = float(args.get("over_s", 5.0))  # type: ignore[arg-type]
                if not over > 0:
                    return "over_s must be > 0"
                self.retarget_shape(sc.shape_offsets(shape), t0, over)
                return None
            if name == "goal":
                goal = np.asarray(args["goal_m"], dtype=np.float64)
                if goal.shape != (sc.dim,) or not np.all(np.isfinite(goal)):
                    return f"goal must have {sc.dim} finite coordinates"
                self.retarget_goal(goal, t0)
                return None
        except (KeyError, TypeError, ValueError) as err:
            return f"bad {name} command arguments: {err}"
        return f"unknown command {name!r}"

    def _goals_at(self, t: float) -> FormationReference:
        assert self._goal_lines is not None
        rows = [line.at(t) for line in self._goal_lines]
        zero = np.zeros(self.dim)
        return FormationReference(zero, zero, zero, np.stack([r[0] for r in rows]),
                                  np.stack([r[1] for r in rows]), np.stack([r[2] for r in rows]))

    def gamma(self, t: float) -> FloatArray:
        s, th = self.scale_rotate.scale(t), self.scale_rotate.angle(t)
        rot, _ = rotation_and_generator(th.value, self.dim)
        return s.value * rot

    def at(self, t: float) -> FormationReference:
        if self._goal_lines is not None:
            return self._goals_at(t)
        shape_from, shape_to, morph = self._shape_phase(t)
        s, th, b = self.scale_rotate.scale(t), self.scale_rotate.angle(t), morph.beta(t)
        rot, gen = rotation_and_generator(th.value, self.dim)
        rj = rot @ gen
        rjj = rj @ gen
        m0 = s.value * rot
        m1 = s.d1 * rot + s.value * th.d1 * rj
        m2 = s.d2 * rot + 2 * s.d1 * th.d1 * rj + s.value * (th.d2 * rj + th.d1**2 * rjj)
        diff = shape_to - shape_from
        q0 = shape_from + b.value * diff
        q1 = b.d1 * diff
        q2 = b.d2 * diff
        # Rows are robots: r_i = M q_i  ->  R = Q M^T.
        off0 = q0 @ m0.T
        off1 = q0 @ m1.T + q1 @ m0.T
        off2 = q0 @ m2.T + 2 * q1 @ m1.T + q2 @ m0.T
        c0, c1, c2 = self._centre_at(t).at(t)
        return FormationReference(c0, c1, c2, off0, off1, off2)
