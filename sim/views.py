"""What each robot gets of a tick: the states it needs, not all N, and whom it is coupled with.

A robot reads the states of (1) its formation neighbours (its nominal control and formation
rows), (2) the robots it is coupled with (their shared collision rows) and (3) every robot
whose collision row it might take whole: any robot ``sim.reach.could_bind`` cannot rule out,
for the tick's own state and for every state it may plan with after missed ticks (up to
``MISSED_STEPS_COVERED`` steps on, its own motion within ``u_max``, with the older state's
margin). Every other robot is too far away for any of its rows to bind, so leaving it out
changes no row. So a robot's tick and its loop over other robots stay flat in N at a fixed
density.

Who is coupled. The coupling rule (``sim.coupling``: proximity with hysteresis, mutual
nearest neighbours) is global: whether ``i`` and ``j`` couple depends on the robots near
``j``, and through the hysteresis on the history of pairs ``i`` never sees. A robot that held
only its view could not decide it, so the sim, which has every state, decides it once per step
for everyone and tells each robot its coupled robots in its view. Both ends of a pair read the
same decision, also after one of them missed a tick (before, each robot ran the rule on its
own and a missed tick left its hysteresis state behind the others'). A disagreement would
still be safe (an uncoupled end takes the row whole), only slower.

A real fleet has no sim: whatever distributes the states (a localisation service) computes
the same views.
"""

from __future__ import annotations

import numpy as np

from protocol.messages import Tick, pack
from protocol.scenario import Scenario
from sim.coupling import CouplingTracker, formation_neighbours
from sim.reach import could_bind

# The most steps a robot plans on after its last tick before it waits (``agent.step``'s
# MAX_MISSED_STEPS; a view must cover them).
MISSED_STEPS_COVERED = 2


class ViewBuilder:
    """Turns full ticks into one view per robot; keeps the coupling's hysteresis state, so it
    must see every step's tick once, in order (a re-published tick reuses its views)."""

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self.n = scenario.n_robots
        safety = scenario.safety
        self._a1 = safety.alpha1_per_s + safety.alpha2_per_s
        self._a2 = safety.alpha1_per_s * safety.alpha2_per_s
        self.coupling = CouplingTracker(scenario.coupling, scenario.max_neighbours())
        self.formation = [set(adj) for adj in
                          formation_neighbours(scenario.formation_edges(), self.n)]
        self._last: tuple[int, list[Tick]] | None = None

    def views(self, tick: Tick) -> list[Tick]:
        """The view of ``tick`` for every robot, robot ``i``'s at index ``i``."""
        if self._last is not None and self._last[0] == tick.step:
            return self._last[1]
        p, v = tick.positions(), tick.velocities()
        n = self.n
        coupled = np.zeros((n, n), dtype=bool) if tick.final else self.coupling.update(p)
        sc = self.scenario
        horizon_s = MISSED_STEPS_COVERED * sc.dt_s
        # The age a robot plans with after missed ticks (``agent.fallback.missed_age_s``):
        # steps since the tick plus max(bound, dt); the horizon adds the steps.
        age_s = max(tick.age_bound_s, sc.dt_s) if sc.mode == "realtime" else tick.age_bound_s
        horizon = horizon_s if sc.mode == "realtime" else 0.0
        d = (p[:, None, :] - p[None, :, :]).reshape(n * n, sc.dim)
        w = (v[:, None, :] - v[None, :, :]).reshape(n * n, sc.dim)
        near = could_bind(d, w, sc.safety, self._a1, self._a2, sc.disturbance.max_mps2,
                          age_s, sc.dt_s, horizon_s=horizon,
                          drift_accel_mps2=sc.safety.u_max_mps2).reshape(n, n)
        near |= coupled
        views = []
        for i in range(n):
            held = set(np.flatnonzero(near[i]).tolist()) | self.formation[i] | {i}
            robots = tuple(sorted(int(j) for j in held))
            views.append(Tick.model_construct(
                step=tick.step, t_s=tick.t_s, n_robots=n, dim=tick.dim,
                p=pack(p[list(robots)]), v=pack(v[list(robots)]), u_applied=(),
                age_bound_s=tick.age_bound_s, final=tick.final, view_of=i, robots=robots,
                coupled=tuple(int(j) for j in np.flatnonzero(coupled[i]))))
        self._last = (tick.step, views)
        return views
