"""HOCBF rows of the safety filter (README: how the safety argument works), pure numpy.

Every coupling row between robots ``i < j`` has the form ``g . (u_i - u_j) >= b`` and is
normalised by ``|2 d|`` (or ``|2 e|``), so all coupling rows are in acceleration units (m/s^2)
and one ADMM penalty fits all of them.

Class-K gains. With ``psi0 = h``, ``psi1 = psi0' + alpha1 psi0``, ``psi2 = psi1' + alpha2 psi1``
the condition ``psi2 >= 0`` reads ``h'' + a1 h' + a2 h >= 0`` with ``a1 = alpha1 + alpha2`` and
``a2 = alpha1 alpha2``. ``alpha1 = alpha2 = alpha`` puts both roots of ``s^2 + a1 s + a2`` at
``-alpha``: the barrier is critically damped, it approaches 0 without overshoot. The scenarios
use alpha = 1.5 1/s, slow enough that a robot moving at 1 m/s towards another can still meet
the row with u_max = 2 m/s^2.

Both ends of a pair compute its rows with this module from the same tick's states and the same
reference, in the same order, so the rows agree bit for bit.

Robots that differ (``protocol.fleet``): a pair's rows keep its own barrier distance (the two
radii plus the clearance) with margins sized by the two robots' own input bounds, an obstacle
row keeps the robot's own radius and bound, and a row taken alone assumes the other robot's
own bound; ``initial_split`` splits a shared row by the two robots' authority.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

import numpy as np

from protocol.arrays import FloatArray
from protocol.fleet import Fleet, PairBounds
from protocol.profiles import disc_centre_m
from protocol.reach import blind_interval_s, dynamic_margin_m, pair_distance_m
from protocol.scenario import DiscObstacle, Safety, Scenario
from protocol.sensing import nearest_on_polygon

# Below this distance (m) a row's direction is numerically meaningless; the floor keeps g finite.
_DIRECTION_FLOOR_M = 1e-9
_FORMATION_FLOOR_FRACTION = 0.05


@dataclass(frozen=True, slots=True)
class HocbfGains:
    """``a1``, ``a2`` of ``h'' + a1 h' + a2 h >= 0`` (1/s and 1/s^2)."""

    a1: float
    a2: float

    @staticmethod
    def from_safety(safety: Safety) -> HocbfGains:
        a1, a2 = safety.alpha1_per_s, safety.alpha2_per_s
        return HocbfGains(a1 + a2, a1 * a2)


@dataclass(frozen=True, slots=True)
class CouplingRow:
    """``g . (u_i - u_j) >= b`` between robots ``i < j``; ``h`` is the barrier value."""

    i: int
    j: int
    kind: Literal["collision", "formation"]
    g: FloatArray
    b: float
    h: float

    @property
    def soft(self) -> bool:
        return self.kind == "formation"


def collision_row(d: FloatArray, w: FloatArray, distance_m: float,
                  gains: HocbfGains) -> tuple[FloatArray, float, float]:
    """Pair collision row for ``d = p_i - p_j``, ``w = v_i - v_j``; returns ``(g, b, h)``.

    ``h = |d|^2 - D^2``, ``h' = 2 d.w``, ``h'' = 2|w|^2 + 2 d.(u_i - u_j)``; so
    ``2 d.(u_i - u_j) >= -2|w|^2 - a1 h' - a2 h``, divided by ``|2 d|``.
    """
    dist = max(math.sqrt(float(d @ d)), _DIRECTION_FLOOR_M)
    h = float(d @ d) - distance_m * distance_m
    h1 = 2.0 * float(d @ w)
    rhs = -2.0 * float(w @ w) - gains.a1 * h1 - gains.a2 * h
    return d / dist, rhs / (2.0 * dist), h


def formation_row(d: FloatArray, w: FloatArray, delta: FloatArray, delta_d1: FloatArray,
                  delta_d2: FloatArray, tolerance_m: float,
                  gains: HocbfGains) -> tuple[FloatArray, float, float]:
    """Formation tolerance row (the paper's eq. 6) for ``e = d - delta``; returns ``(g, b, h)``.

    ``h_f = eps^2 - |e|^2``, ``h_f' = -2 e.e'``, ``h_f'' = -2|e'|^2 - 2 e.(u_i - u_j - delta'')``
    so ``-2 e.(u_i - u_j) >= 2|e'|^2 - 2 e.delta'' - a1 h_f' - a2 h_f``, divided by ``|2 e|``.
    """
    e = d - delta
    e_dot = w - delta_d1
    # Any positive scale of the row is the same constraint; flooring |e| keeps b finite when
    # the formation is exact (|e| = 0), where the row is slack by about a2 eps^2 anyway.
    norm_e = max(math.sqrt(float(e @ e)), _FORMATION_FLOOR_FRACTION * tolerance_m)
    h = tolerance_m * tolerance_m - float(e @ e)
    h1 = -2.0 * float(e @ e_dot)
    rhs = 2.0 * float(e_dot @ e_dot) - 2.0 * float(e @ delta_d2) - gains.a1 * h1 - gains.a2 * h
    return -e / norm_e, rhs / (2.0 * norm_e), h


def pair_rows(i: int, j: int, p: FloatArray, v: FloatArray, safety: Safety, gains: HocbfGains,
              offsets: tuple[FloatArray, FloatArray, FloatArray] | None,
              collision: bool = True, disturbance_mps2: float = 0.0,
              age_s: float = 0.0, *, dt_s: float, pair: PairBounds,
              stale_s: tuple[float, float] = (0.0, 0.0),
              commit_slack_mps2: float = 0.0) -> list[CouplingRow]:
    """The rows of pair ``(i, j)``, ``i < j``, in canonical order: collision (when the pair is
    coupled), then formation.

    ``offsets`` is ``(r, r', r'')`` of all robots (N, dim) when the pair is a formation edge.
    ``disturbance_mps2`` bounds each robot's additive acceleration disturbance; the collision
    row then asks for ``2 * disturbance`` more, so it holds for any disturbance in the bound.
    ``commit_slack_mps2`` (``Scenario.commit_slack_mps2``) is how far each end's committed
    control may miss its share: the row asks ``2 * slack`` more, so it holds when both miss by
    that much (a miss is a disturbance the robot allows itself).
    ``age_s`` bounds the age of the states (real-time mode): see ``dynamic_margin_m``. Both
    ends must pass the same value (it comes with the tick), or their rows would differ.
    ``dt_s``: the control period, for the sampling margin (``blind_interval_s``). ``pair``:
    the pair's barrier distance and input bounds (``Fleet.pair(i, j)``). ``stale_s``: how much
    older than that each robot's state is (``protocol.reach.pair_distance_m``).
    """
    if not i < j:
        raise ValueError(f"pair rows are built lower id first, got ({i}, {j})")
    d = p[i] - p[j]
    w = v[i] - v[j]
    rows = []
    if collision:
        g, b, h = collision_row(d, w, pair_distance_m(safety, w, age_s, dt_s, pair, stale_s),
                                gains)
        rows.append(CouplingRow(i, j, "collision", g,
                                b + 2.0 * (disturbance_mps2 + commit_slack_mps2), h))
    if offsets is not None:
        r0, r1, r2 = offsets
        gf, bf, hf = formation_row(d, w, r0[i] - r0[j], r1[i] - r1[j], r2[i] - r2[j],
                                   safety.formation_tolerance_m, gains)
        rows.append(CouplingRow(i, j, "formation", gf, bf, hf))
    return rows


@dataclass(frozen=True, slots=True)
class LocalRow:
    """``g . u_i >= b`` that robot ``robot`` enforces alone: an obstacle, or another robot it is
    not coupled with this step, taken at its worst (``source`` is the obstacle index or robot)."""

    robot: int
    kind: Literal["obstacle", "noncooperative", "speed"]
    source: int
    g: FloatArray
    b: float
    h: float


def disc_obstacle_row(p: FloatArray, v: FloatArray, centre: FloatArray, velocity: FloatArray,
                      clearance_m: float, gains: HocbfGains) -> tuple[FloatArray, float, float]:
    """Disc/sphere obstacle moving at constant ``velocity``: the pair row with the obstacle as
    the other end (its acceleration is 0). ``clearance_m`` = obstacle radius + robot radius."""
    return collision_row(p - centre, v - velocity, clearance_m, gains)


def polygon_obstacle_row(p: FloatArray, v: FloatArray, vertices: FloatArray, clearance_m: float,
                         gains: HocbfGains) -> tuple[FloatArray, float, float]:
    """Static convex polygon: the supporting half-plane through the point of the polygon nearest
    to the robot, ``h = n.(p - q) - clearance`` (linear, relative degree two:
    ``h'' = n.u``). For a convex polygon the distance is at least ``n.(p - q)``, so keeping
    this ``h >= 0`` keeps the robot clear; the plane is chosen afresh every step."""
    q, n = nearest_on_polygon(p, vertices)
    h = float(n @ (p - q)) - clearance_m
    b = -gains.a1 * float(n @ v) - gains.a2 * h
    return n, b, h


def noncooperative_row(i: int, j: int, p: FloatArray, v: FloatArray, distance_m: float,
                       gains: HocbfGains, u_max_other_mps2: float) -> tuple[FloatArray, float,
                                                                            float]:
    """Robot ``i`` enforcing the pair row with ``j`` alone: ``j`` may do anything within its
    own input bound, so ``i`` takes the whole row plus ``max g.u_j = u_max_other_mps2``
    (``|g| = 1``; ``j``'s own bound, plus its disturbance when there is one)."""
    lo, hi = min(i, j), max(i, j)
    g, b, h = collision_row(p[lo] - p[hi], v[lo] - v[hi], distance_m, gains)
    sign = 1.0 if i == lo else -1.0
    return sign * g, b + u_max_other_mps2, h


def obstacle_rows(robot: int, t_s: float, p: FloatArray, v: FloatArray, scenario: Scenario,
                  gains: HocbfGains, fleet: Fleet, age_s: float = 0.0,
                  known: Mapping[int, tuple[FloatArray, FloatArray]] | None = None
                  ) -> list[LocalRow]:
    """One row per obstacle of the scenario, for robot ``robot`` at ``p, v`` (its own state).
    ``known``: the obstacles the robot has sensed (``protocol.sensing``), each with where it
    is at ``t_s`` and its velocity as last seen; only those get a row (None: every obstacle
    of the scenario, where the scenario's motion puts it).

    Robots are discs of their own radius (``fleet``; ``d_min / 2`` by default): the clearance
    to an obstacle's surface is that radius plus the constant allowance plus what the robot
    can close over its blind interval (``blind_interval_s``: the state's age and one step)
    within its own bound. Moving discs are at ``centre + velocity t``. The disturbance bound
    and the robot's commit slack (``Scenario.commit_slack_mps2``) add their margin (the
    obstacle itself is neither disturbed nor commits).
    """
    safety = scenario.safety
    extra_mps2 = scenario.row_margin_mps2()
    robot_radius = float(fleet.radius_m[robot]) + safety.sampling_margin_m
    u_max = float(fleet.u_max_mps2[robot])
    blind_s = blind_interval_s(age_s, scenario.dt_s)
    rows = []
    for k, obs in enumerate(scenario.obstacles):
        if known is not None and k not in known:
            continue  # not sensed: no row (the speed cap covers its appearance)
        if isinstance(obs, DiscObstacle):
            if known is not None:
                centre, vel = known[k]
            else:
                vel = np.zeros(scenario.dim) if obs.velocity_mps is None else np.asarray(
                    obs.velocity_mps, dtype=np.float64)
                centre = disc_centre_m(obs, t_s)
            margin = dynamic_margin_m(float(np.linalg.norm(v - vel)), blind_s, u_max)
            g, b, h = disc_obstacle_row(p, v, centre, vel,
                                        obs.radius_m + robot_radius + margin, gains)
        else:
            margin = dynamic_margin_m(float(np.linalg.norm(v)), blind_s, u_max)
            g, b, h = polygon_obstacle_row(p, v, np.asarray(obs.vertices_m, dtype=np.float64),
                                           robot_radius + margin, gains)
        rows.append(LocalRow(robot, "obstacle", k, g, b + extra_mps2, h))
    return rows


def speed_cap_row(v: FloatArray, cap_mps: float, u_max_mps2: float,
                  dt_s: float) -> tuple[FloatArray, float, float] | None:
    """Robot speed at most ``cap_mps`` at every instant (the cap a sensing range allows,
    ``protocol.fleet.speed_cap_mps``): ``2 dt v.u <= v_lim^2 - |v|^2`` with
    ``v_lim = cap - u_max dt``, as ``g.u >= b`` with ``g = -v / |v|``; returns ``(g, b, h)``,
    ``h = v_lim^2 - |v|^2``, or None when no control within ``u_max`` can exceed the cap over
    the step. Held over the step, ``|v + u tau|`` is largest at an end, and
    ``|v + u dt|^2 = |v|^2 + 2 dt v.u + dt^2 |u|^2 <= v_lim^2 + (u_max dt)^2``, so the speed
    never exceeds ``v_lim + u_max dt = cap``."""
    speed = math.sqrt(float(v @ v))
    if speed + u_max_mps2 * dt_s <= cap_mps:
        return None
    v_lim = cap_mps - u_max_mps2 * dt_s
    h = v_lim * v_lim - speed * speed
    return -v / speed, -h / (2.0 * dt_s * speed), h


def row_could_bind(b: float, closing_accel_mps2: float) -> bool:
    """A pair row ``g.(u_i - u_j) >= b`` holds for *any* controls within the two robots' bounds
    when ``b <= -(u_max_i + u_max_j)`` (``closing_accel_mps2``); otherwise some controls
    could break it."""
    return b > -closing_accel_mps2


def initial_split(b: FloatArray, pair: PairBounds) -> FloatArray:
    """The share ``t`` of rows ``g.(u_i - u_j) >= b`` (``i < j``, ``pair = Fleet.pair(i, j)``)
    before any round: by authority, ``t = b u_max_i / (u_max_i + u_max_j)``, so ``i`` takes
    ``t`` and ``j`` takes ``b - t`` in proportion to what each can do (``b / 2``, the half
    split, between robots of one bound: ``u / (u + u) == 0.5`` exactly). Both ends compute
    it from the same row and the same bounds, so it is the same number at both."""
    out: FloatArray = np.asarray(b, dtype=np.float64) * pair.authority_i
    return out


def row_slack(row: CouplingRow, u_i: FloatArray, u_j: FloatArray) -> float:
    """``g.(u_i - u_j) - b``: >= 0 when the row holds."""
    return float(row.g @ (u_i - u_j)) - row.b
