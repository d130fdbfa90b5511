"""Robots that differ: each robot's body radius and input bound, and what a pair's barrier
rests on. Pure numpy; ``protocol.scenario`` builds it from a scenario (``Scenario.fleet``).

A pair's barrier distance is the sum of the two bodies' radii plus the scenario's clearance
(``Safety.clearance_m``). A robot without a radius of its own has radius ``d_min_m / 2`` and
one without a bound of its own ``Safety.u_max_mps2``; the clearance defaults to 0. So a
scenario that names no robot's size or strength (every homogeneous one) keeps ``d_min_m`` as
its barrier distance bit for bit (``d/2 + d/2 + 0.0 == d`` in floating point), and every
margin below reduces to the homogeneous one exactly: ``u + u == 2 u``, ``u / (u + u) == 0.5``.

Per pair ``(i, j)``:

- ``barrier_m = r_i + r_j + clearance``: what the two bodies need between their centres;
- ``closing_accel_mps2 = u_max_i + u_max_j``: the most their relative acceleration can be,
  which sizes the sampling and age margins (``protocol.reach.dynamic_margin_m``) and says when a
  row can bind at all (``agent.hocbf.row_could_bind``);
- ``authority_i = u_max_i / (u_max_i + u_max_j)``: the share of a shared row robot ``i``
  takes before any ADMM round (``agent.admm``'s initial split), so a strong robot starts with
  the larger part of the work and a weak one is not asked for more than it has.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from protocol.arrays import FloatArray


@dataclass(frozen=True, slots=True)
class PairBounds:
    """What the barrier of robots ``i`` and ``j`` rests on (module docstring)."""

    barrier_m: float
    u_max_i_mps2: float
    u_max_j_mps2: float

    @property
    def closing_accel_mps2(self) -> float:
        """The bound on ``|u_i - u_j|``: each robot within its own ``u_max``."""
        return self.u_max_i_mps2 + self.u_max_j_mps2

    @property
    def authority_i(self) -> float:
        """The fraction of a shared row that robot ``i`` takes in the initial split."""
        return self.u_max_i_mps2 / (self.u_max_i_mps2 + self.u_max_j_mps2)


@dataclass(frozen=True, slots=True)
class Fleet:
    """Every robot's body radius (m), input bound (m/s^2) and sensing range (m, inf: it
    knows every obstacle), (N,) each, and the clearance (m) every pair of bodies keeps on top
    of their radii."""

    radius_m: FloatArray
    u_max_mps2: FloatArray
    clearance_m: float
    sensing_range_m: FloatArray

    @property
    def senses_all(self) -> bool:
        """No robot has a sensing range: every robot knows every obstacle."""
        return bool(np.all(np.isinf(self.sensing_range_m)))

    @property
    def n(self) -> int:
        return len(self.radius_m)

    def pair(self, i: int, j: int) -> PairBounds:
        """The bounds of pair ``(i, j)``, in that order."""
        return PairBounds(float(self.radius_m[i]) + float(self.radius_m[j]) + self.clearance_m,
                          float(self.u_max_mps2[i]), float(self.u_max_mps2[j]))

    def barrier_to_m(self, i: int, others: FloatArray | list[int]) -> FloatArray:
        """``barrier_m`` of robot ``i`` with each robot of ``others`` (vectorised)."""
        ids = np.asarray(others, dtype=np.int64)
        out: FloatArray = self.radius_m[i] + self.radius_m[ids] + self.clearance_m
        return out

    def closing_to_mps2(self, i: int, others: FloatArray | list[int]) -> FloatArray:
        """``closing_accel_mps2`` of robot ``i`` with each robot of ``others``."""
        ids = np.asarray(others, dtype=np.int64)
        out: FloatArray = self.u_max_mps2[i] + self.u_max_mps2[ids]
        return out

    def barrier_matrix_m(self) -> FloatArray:
        """``barrier_m`` of every pair, (N, N) (the diagonal means nothing)."""
        out: FloatArray = self.radius_m[:, None] + self.radius_m[None, :] + self.clearance_m
        return out

    def keeps_d_min(self, d_min_m: float) -> bool:
        """Every robot of one bound, and every pair's barrier distance ``d_min_m``: what a
        scenario that names no robot's size or strength has, and reads as before."""
        return self.homogeneous and self.pair(0, 0).barrier_m == d_min_m

    @property
    def homogeneous(self) -> bool:
        """Every robot of one size and one bound."""
        return bool(np.all(self.radius_m == self.radius_m[0])
                    and np.all(self.u_max_mps2 == self.u_max_mps2[0]))


def speed_cap_mps(range_m: float, radius_m: float, u_max_mps2: float, dt_s: float,
                  alpha1_per_s: float, allowance_m: float, obstacle_speed_mps: float,
                  alpha2_per_s: float, inner_accel_mps2: float, disturbance_mps2: float) -> float:
    """The fastest a robot may go for an obstacle first detected at the edge of its range to
    start inside its barrier's safe set, and for the obstacle's row to stay within what the
    robot can do (``protocol.sensing``'s docstring has both); negative when no speed is.
    ``inner_accel_mps2``: the acceleration the robot's input polygon allows in every
    direction."""
    return min(range_closing_mps(range_m, radius_m, u_max_mps2, dt_s, alpha1_per_s,
                                 allowance_m),
               authority_closing_mps(alpha1_per_s, alpha2_per_s, inner_accel_mps2,
                                     disturbance_mps2)) - obstacle_speed_mps


def range_closing_mps(range_m: float, radius_m: float, u_max_mps2: float, dt_s: float,
                      alpha1_per_s: float, allowance_m: float) -> float:
    """The closing speed at which an obstacle first detected at ``range_m`` starts inside
    its barrier's safe set."""
    return (range_m - radius_m - allowance_m - 0.5 * u_max_mps2 * dt_s * dt_s) / (
        2.0 * dt_s + 2.0 / alpha1_per_s)


def authority_closing_mps(alpha1_per_s: float, alpha2_per_s: float, inner_accel_mps2: float,
                          disturbance_mps2: float) -> float:
    """The closing speed up to which an obstacle row ``g.u >= b`` is always within the
    robot's reach: ``b <= (alpha1 + alpha2) c + disturbance`` while ``h >= 0``."""
    return (inner_accel_mps2 - disturbance_mps2) / (alpha1_per_s + alpha2_per_s)


def range_for_speed_m(speed_mps: float, radius_m: float, u_max_mps2: float, dt_s: float,
                      alpha1_per_s: float, allowance_m: float,
                      obstacle_speed_mps: float) -> float:
    """The shortest range at which a robot may go at ``speed_mps`` (``speed_cap_mps``
    inverted)."""
    return (radius_m + allowance_m + 0.5 * u_max_mps2 * dt_s * dt_s
            + (speed_mps + obstacle_speed_mps) * (2.0 * dt_s + 2.0 / alpha1_per_s))
