"""What a robot does without a fresh sensor sample, or without its partners, as pure
functions (``agent.step`` calls them and owns the timing).

Missed sample (real time: the sample of step m did not come when expected). The robot builds
its own state of step m from its last sample (step k), propagated exactly
(``protocol.dynamics.zoh_step``, ``propagate_own``) with the controls the sim applied to it
meanwhile as far as it knows them, and plans on with its formation nominal; that state is
``(m - k) dt`` older than the step, and the rows built from it carry the margin of that age
(``agent.peers``, ``agent.admm``).

Which of its own controls the sim applied over step j: the sim latches a control at the first
tick boundary after it arrives (``sim.age``), so over step j it normally applies the robot's
control of step j - 1 (``applied_over``). When that control was lost or late the sim held an
older one; the age margin covers the difference.

A robot out of a step's rounds with some partners (they left the run, or a resumed sim
replays a step) tells them (``withdrawal``: a ``done`` message with no values), so they close
their pair with it at once and take its rows whole.

After the sim was lost (``agent.step``, phase WAITING) the robot brakes to rest when ticks come
back: ``RestBrake`` keeps the nominal at ``-kd v`` until the robot is slower than
``rest_speed_mps`` or ``max_steps`` have passed, then hands back to the formation controller.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from protocol.arrays import FloatArray
from protocol.dynamics import zoh_step
from protocol.messages import ShareRound

REST_SPEED_MPS = 0.05
# A committed control this far (m/s^2, any component) from the braking nominal is the rows'
# doing, not the QP's tolerance.
REST_OVERRIDE_MPS2 = 1e-3
REST_DRAG_FACTOR = 2.0  # of the rest speed: how slow a robot its rows may end the brake of
REST_BRAKE_MAX_S = 3.0  # long enough to stop from 2 m/s at kd = 2.8 1/s (e^-8.4 of it left)


def applied_over(own_controls: Mapping[int, FloatArray], step: int, dim: int) -> FloatArray:
    """The robot's control the sim applied over ``step`` as far as the robot knows: its newest
    control of a step before ``step`` (zero before its first one)."""
    earlier = [s for s in own_controls if s < step]
    if not earlier:
        return np.zeros(dim)
    return np.asarray(own_controls[max(earlier)], dtype=np.float64)


def propagate_own(p: FloatArray, v: FloatArray, own_u: Sequence[FloatArray],
                  dt_s: float) -> tuple[FloatArray, FloatArray]:
    """A robot's own state (dim,) ``len(own_u)`` steps after a sample with ``p``, ``v``,
    integrated exactly with ``own_u[s]`` over step s (the controls it knows it applied)."""
    p_self = np.asarray(p, dtype=np.float64)[None, :]
    v_self = np.asarray(v, dtype=np.float64)[None, :]
    for u in own_u:
        p_self, v_self = zoh_step(p_self, v_self, np.asarray(u, dtype=np.float64)[None, :],
                                  dt_s)
    return p_self[0], v_self[0]


def latch_delay_steps(age_bound_s: float, dt_s: float) -> int:
    """How many steps after its sample a control takes effect, from the bound the sample
    carries (``sim.age``: a control is latched at the first boundary after it arrives; 0 in
    lock-step, where the sim integrates once the controls are in)."""
    return max(0, round(age_bound_s / dt_s))


def predict_own(p: FloatArray, v: FloatArray, own_controls: Mapping[int, FloatArray],
                step: int, delay_steps: int, dt_s: float) -> tuple[FloatArray, FloatArray]:
    """A robot's own state when its control of ``step`` takes effect, ``delay_steps`` after
    its state ``p``, ``v`` of ``step``: over step ``step + m`` the sim applies its control
    of ``step + m - delay_steps`` (``applied_over`` the one before it when that one is not
    known), integrated exactly."""
    own_u = [applied_over(own_controls, step + m - delay_steps + 1, len(p))
             for m in range(delay_steps)]
    return propagate_own(p, v, own_u, dt_s)


def braking_nominal(v_self: FloatArray, kd_per_s: float) -> FloatArray:
    """The nominal control of a braking robot (the safety filter still bounds it)."""
    out: FloatArray = -kd_per_s * np.asarray(v_self, dtype=np.float64)
    return out


def withdrawal(robot: int, step: int, others: Sequence[int]) -> list[ShareRound]:
    """``done`` messages with no values: this robot takes no part in step ``step``'s rounds.
    A receiver freezes its pair with this robot before any round is computed and enforces its
    share of the initial split (``agent.admm``: no computed round, so the initial split is
    the only candidate)."""
    return [ShareRound(step=step, src=robot, dst=j, history=(), ack=-1, converged=(),
                       done=True) for j in others if j != robot]


@dataclass
class RestBrake:
    """Brake-to-rest after the sim came back: active for at most ``max_steps`` steps, only
    while the robot is faster than ``rest_speed_mps``, and until its rows move it off the
    braking nominal when it is all but at rest (``overridden``)."""

    max_steps: int
    rest_speed_mps: float = REST_SPEED_MPS
    steps_left: int = 0
    speed_mps: float = math.inf  # at the step in progress

    @staticmethod
    def for_dt(dt_s: float) -> RestBrake:
        return RestBrake(max_steps=max(1, math.ceil(REST_BRAKE_MAX_S / dt_s)))

    def start(self) -> None:
        self.steps_left = self.max_steps

    def overridden(self) -> None:
        """Its committed control was not the braking nominal. Within ``REST_DRAG_FACTOR`` of
        the rest speed that is its rows moving it (a formation row dragging it after
        neighbours already at rest and on their way again): braking on would only fight them,
        and it held two of five robots of example 3 off their formation to the end of a run
        whose sim was resumed. Faster, the rows are avoiding something while it brakes (the
        resumed step itself takes every row whole): the brake goes on."""
        if self.speed_mps <= REST_DRAG_FACTOR * self.rest_speed_mps:
            self.steps_left = 0

    @property
    def active(self) -> bool:
        return self.steps_left > 0

    def step(self, v_self: FloatArray) -> bool:
        """Whether this step brakes (call once per step); stops at rest or after the limit."""
        if self.steps_left <= 0:
            return False
        self.speed_mps = float(np.linalg.norm(v_self))
        if self.speed_mps <= self.rest_speed_mps:
            self.steps_left = 0
            return False
        self.steps_left -= 1
        return True
