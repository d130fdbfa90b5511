"""What a robot's own sensor detects of the obstacles, and how fast it may go for that to be
enough. Pure numpy: the sim decides what each robot detects with ``sightings``, the robots
and the scenario's validation size the speed cap with ``protocol.fleet.speed_cap_mps``.

A robot with a sensing range (``Robots.sensing_range_m``; none: it knows every obstacle, as
a robot with the map) detects an obstacle when the obstacle's surface is within that range
of its centre (``surface_distance_m``), and the sim hands it each detection on its sensor
link: which obstacle, its centre now and its velocity. The robot builds rows only for what
it has detected, each moved on from where it was last seen with its last known velocity.

Why an obstacle that appears at the edge of the range is never hit. A robot no faster than
``v_cap`` and an obstacle no faster than ``v_obs`` close at ``c <= v_cap + v_obs``, so the
obstacle's surface is first detected no nearer than ``R - c dt`` (it was beyond ``R`` one
sample before). The obstacle row (``agent.hocbf.obstacle_rows``) keeps ``h = |d|^2 - D^2``
with ``D = r_obs + E``, ``E = r_i + allowance + c dt + u_max_i dt^2 / 2``, and the filter
keeps ``h`` non-negative from any start inside the safe set ``h >= 0``,
``psi1 = h' + alpha1 h >= 0``. With the surface at gap ``s`` (``|d| = r_obs + s``) and
``h' >= -2 |d| c``, ``psi1 >= |d| (alpha1 (s - E) - 2 c)``, because
``|d|^2 - D^2 >= |d| (|d| - D)``. So a detection at ``s >= E + 2 c / alpha1`` starts inside
the safe set whatever the obstacle's size, and ``R >= E + c dt + 2 c / alpha1`` guarantees
it: that is ``protocol.fleet.range_closing_mps`` solved for ``c``. (A polygon's row is
linear, ``psi1 >= alpha1 (s - E) - c``: weaker.)

Within reach. Inside the safe set (``h >= 0``) an obstacle row ``g.u >= b`` has
``b <= (alpha1 + alpha2) c`` (plus the disturbance margin), so a closing speed
``c <= inner / (alpha1 + alpha2)``, ``inner`` the acceleration the input polygon allows in
every direction, keeps every obstacle row within the robot's reach
(``protocol.fleet.authority_closing_mps``); the cap is the smaller of the two, less the
fastest obstacle's speed. And a robot an obstacle comes at must be able to get away: the
scenario's check asks the cap to exceed the fastest obstacle by what one held step adds.
``agent.hocbf.speed_cap_row`` keeps each robot at most that fast between samples too, and
``tests/property/test_sensing.py`` drives robots at obstacles that appear at the edge of
their range. This is an argument for one obstacle at a time; several at once, or other
robots' rows with it, may leave no control within ``u_max`` (the robot then says
``infeasible``, as everywhere).

Why not in real time. There a control takes effect up to the sim's age bound ``a`` after the
state it was built from (``sim.age``, capped at ``protocol.dynamics.AGE_CAP_S`` = 0.3 s), and
until then the robot's earlier controls act: its speed can change by ``u_max a`` before the
new control lands. The argument above, made to hold whatever was still acting, needs the cap
to leave about ``u_max (2 a + 1.5 dt)`` of headroom (speed may grow by ``u_max (a + dt)``
under controls built below the cap, and braking built from a state ``u_max a`` off must still
slow the robot down): 1.35 m/s at ``u_max`` = 2 m/s^2, a = 0.3 s, dt = 0.05 s. An obstacle
row stays within the robot's reach only while it closes slower than
``inner / (alpha1 + alpha2)``: 0.65 m/s at the shipped gains. No range gives both, so the
scenario check refuses a sensing range in real time rather than claim what it cannot show.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from protocol.arrays import FloatArray
from protocol.messages import Tick
from protocol.profiles import disc_centre_m
from protocol.scenario import DiscObstacle, PolygonObstacle

DIRECTION_FLOOR_M = 1e-9


def nearest_on_polygon(p: FloatArray, vertices: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Nearest boundary point ``q`` of a convex polygon and the unit normal ``n`` pointing from
    the polygon to ``p`` (the outward edge normal when ``p`` is inside)."""
    centroid = vertices.mean(axis=0)
    best: tuple[float, FloatArray, FloatArray] | None = None
    inside = True
    for k in range(len(vertices)):
        a, b = vertices[k], vertices[(k + 1) % len(vertices)]
        ab = b - a
        normal = np.array([ab[1], -ab[0]]) / float(np.linalg.norm(ab))
        if normal @ (a - centroid) < 0:
            normal = -normal
        if normal @ (p - a) > 0:
            inside = False
        s = float(np.clip((p - a) @ ab / (ab @ ab), 0.0, 1.0))
        q = a + s * ab
        dist = float(np.linalg.norm(p - q))
        if best is None or dist < best[0]:
            best = (dist, q, normal)
    assert best is not None
    dist, q, normal = best
    if inside or dist < DIRECTION_FLOOR_M:
        return q, normal
    return q, (p - q) / dist


def polygon_signed_distance_m(p: FloatArray, vertices: FloatArray) -> float:
    """Distance from ``p`` to a convex polygon, negative inside."""
    q, n = nearest_on_polygon(p, vertices)
    return float(n @ (p - q))


def surface_distance_m(p: FloatArray, obstacle: DiscObstacle | PolygonObstacle,
                       t_s: float) -> float:
    """Distance (m) from a robot's centre ``p`` to the obstacle's surface at ``t_s``."""
    if isinstance(obstacle, DiscObstacle):
        return float(np.linalg.norm(p - disc_centre_m(obstacle, t_s))) - obstacle.radius_m
    return polygon_signed_distance_m(p, np.asarray(obstacle.vertices_m, dtype=np.float64))


def obstacle_velocity_mps(obstacle: DiscObstacle | PolygonObstacle, dim: int) -> FloatArray:
    """The obstacle's velocity (zero for a static one)."""
    if isinstance(obstacle, DiscObstacle) and obstacle.velocity_mps is not None:
        return np.asarray(obstacle.velocity_mps, dtype=np.float64)
    return np.zeros(dim)


def obstacle_centre_m(obstacle: DiscObstacle | PolygonObstacle, t_s: float) -> FloatArray:
    """Where an obstacle is at ``t_s``: a disc's centre, a polygon's vertex mean."""
    if isinstance(obstacle, DiscObstacle):
        return disc_centre_m(obstacle, t_s)
    out: FloatArray = np.asarray(obstacle.vertices_m, dtype=np.float64).mean(axis=0)
    return out


def sightings(p: FloatArray, t_s: float, obstacles: Sequence[DiscObstacle | PolygonObstacle],
              range_m: float) -> tuple[tuple[int, ...], FloatArray, FloatArray]:
    """What a robot at ``p`` detects at ``t_s``: the obstacles whose surface is within
    ``range_m``, with each one's centre and velocity then ((M, dim) each)."""
    dim = len(p)
    seen = tuple(k for k, obs in enumerate(obstacles)
                 if surface_distance_m(p, obs, t_s) <= range_m)
    centres = np.array([obstacle_centre_m(obstacles[k], t_s) for k in seen]).reshape(-1, dim)
    velocities = np.array([obstacle_velocity_mps(obstacles[k], dim)
                           for k in seen]).reshape(-1, dim)
    return seen, centres, velocities


def fastest_obstacle_mps(obstacles: Sequence[DiscObstacle | PolygonObstacle]) -> float:
    """The largest obstacle speed of a scenario (0 without moving ones)."""
    speeds = [math.hypot(*obs.velocity_mps) for obs in obstacles
              if isinstance(obs, DiscObstacle) and obs.velocity_mps is not None]
    return max(speeds, default=0.0)


class Sensors:
    """Every robot's sensor on the world: its sample of a full tick is its own state and,
    when it has a sensing range, the obstacles it detects (``sightings``)."""

    def __init__(self, obstacles: Sequence[DiscObstacle | PolygonObstacle],
                 ranges_m: FloatArray) -> None:
        self.obstacles = list(obstacles)
        self.ranges_m = np.asarray(ranges_m, dtype=np.float64)

    def sample(self, tick: Tick, robot: int) -> Tick:
        range_m = float(self.ranges_m[robot])
        if math.isinf(range_m):
            return tick.sensor_sample(robot)
        p = tick.positions()[robot]
        return tick.sensor_sample(robot, sightings(p, tick.t_s, self.obstacles, range_m))
