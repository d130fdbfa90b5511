"""The state-age bound the sim announces in every real-time tick (``Tick.age_bound_s``), and
the latching rule that makes it true. Pure: numbers in, numbers out, no clock.

Real time (``sim.world``): tick k carries the state at ``t_k = k dt``. A robot's control for
step k reaches the sim after its *control delay* ``delta``: the tick's own delivery, the
robot's ADMM rounds and commit, and the control's delivery. The sim applies (latches) a control
only at a tick boundary, the first one at or after its arrival, so over every step each robot's
acceleration is one constant and the recorded trajectory is exact. A control for step k is
therefore first applied at ``t_k + latch_age_s(delta)``, where the state it was computed from is
that old.

A control also goes on acting until a newer one is latched: when the next one is lost or
late, the robot's last control is *held*, and at boundary ``t_k`` the state it was computed
from is ``k - source`` steps old. The sim measures both over the last ``window_s``: the
delays (arrival minus the publication of the control's tick, for every control that arrived,
in time or not) and these acting ages (per robot and boundary, held controls included). The
bound for the next tick is the larger of the latch age of the worst delay, with ``headroom``
(a fraction of dt) for delays growing meanwhile, and the oldest acting control, clamped to
``[dt, cap_s]``:

    bound = clamp(max(ceil((max(delta) + headroom dt) / dt) dt, max(acting age)), dt, cap_s)

(``prior_s`` before anything was measured). The sim enforces it at the latch: a control whose
latch age would exceed the bound its tick announced is not applied (counted ``late``). A held
control that grows older than its tick's bound cannot be replaced by a fresher one (there is
none); those (step, robot) pairs are counted ``stale``: the part of the run the margin did not
cover, reported rather than hidden. The robots inflate their barrier distances by the dynamic
margin of the bound (``protocol.reach.dynamic_margin_m``). The cap keeps the margin bounded: with
``u_max = 2 m/s^2`` a 0.3 s age inflates the pair distance by ``0.3 |w| + 0.18 m``; a control
later than that is worth less than holding the last one.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Final

from protocol.dynamics import AGE_CAP_S

WINDOW_S: Final = 2.0
HEADROOM: Final = 0.1  # of dt: a few ms of scheduling jitter at dt = 50 ms
_EPS: Final = 1e-9  # float slack when comparing multiples of dt


def latch_age_s(delay_s: float, dt_s: float) -> float:
    """How old a tick's state is when a control computed from it takes effect: the control
    arrived ``delay_s`` after the tick and is latched at the next tick boundary."""
    if delay_s <= 0.0:
        return dt_s  # never before the next boundary: the current step's controls are fixed
    return dt_s * max(1, math.ceil(delay_s / dt_s - _EPS))


def steps_old(age_s: float, dt_s: float) -> int:
    """A latch age as a whole number of steps."""
    return round(age_s / dt_s)


@dataclass
class AgeBound:
    """Sliding window of measured control delays and the bound derived from it."""

    dt_s: float
    cap_s: float = AGE_CAP_S
    window_s: float = WINDOW_S
    headroom: float = HEADROOM
    prior_s: float | None = None  # None: 2 dt
    _delays: deque[tuple[float, float]] = field(default_factory=deque)
    _acting: deque[tuple[float, float]] = field(default_factory=deque)

    def __post_init__(self) -> None:
        if self.dt_s <= 0.0 or self.cap_s < self.dt_s:
            raise ValueError(f"need 0 < dt_s <= cap_s, got dt {self.dt_s}, cap {self.cap_s}")

    def observe(self, now_s: float, delay_s: float) -> None:
        """One control arrived at time ``now_s`` (any monotonic clock), ``delay_s`` after its
        tick was published."""
        if math.isfinite(delay_s) and delay_s >= 0.0:
            self._delays.append((now_s, delay_s))

    def observe_acting(self, now_s: float, age_s: float) -> None:
        """At a boundary ``now_s``, a robot's control in effect was computed from a state
        ``age_s`` old (a whole number of steps; held controls included)."""
        if math.isfinite(age_s) and age_s >= 0.0:
            self._acting.append((now_s, age_s))

    def _forget(self, now_s: float) -> None:
        for window in (self._delays, self._acting):
            while window and window[0][0] < now_s - self.window_s:
                window.popleft()

    def max_delay_s(self, now_s: float) -> float | None:
        self._forget(now_s)
        return max((d for _, d in self._delays), default=None)

    def max_acting_s(self, now_s: float) -> float | None:
        self._forget(now_s)
        return max((a for _, a in self._acting), default=None)

    def bound_s(self, now_s: float) -> float:
        """The bound to announce in a tick published at ``now_s``."""
        worst = self.max_delay_s(now_s)
        acting = self.max_acting_s(now_s)
        if worst is None and acting is None:
            raw = 2.0 * self.dt_s if self.prior_s is None else self.prior_s
        else:
            raw = 0.0
            if worst is not None:
                raw = latch_age_s(worst + self.headroom * self.dt_s, self.dt_s)
            if acting is not None:
                raw = max(raw, acting)
        return min(self.cap_s, max(self.dt_s, raw))

    def admits(self, age_s: float, bound_s: float) -> bool:
        """Whether a control may take effect at latch age ``age_s`` under ``bound_s``."""
        return age_s <= bound_s + _EPS
