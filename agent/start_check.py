"""Is the start state of a scenario inside the safe set of every barrier? Pure numpy.

The HOCBF guarantee is forward invariance: it keeps ``h >= 0`` only for a start with
``h >= 0`` and ``psi1 = h' + alpha1 h >= 0`` (the first stage of ``psi2 = psi1' + alpha2 psi1``).
A start outside that set is not made safe by any control within ``u_max``: two robots closing
fast enough collide while every row reports feasible. So the launcher refuses such a start at
load time (``safeform run --allow-unsafe-start`` runs it anyway, for recovery studies).

The rows are those of ``agent.hocbf`` at step 0: the pair distance with its margins
(``protocol.reach.pair_distance_m``, age 0: nothing is stale before the first tick, plus one
held step; each pair's own barrier distance and bounds, ``protocol.fleet``) and the obstacle
rows with their clearance (``hocbf.obstacle_rows``, each robot's own radius). This module lives in
``agent`` because it needs that math; ``protocol`` may not import it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agent import hocbf
from protocol import reach
from protocol.arrays import FloatArray
from protocol.fleet import Fleet, PairBounds
from protocol.scenario import DiscObstacle, Scenario
from protocol.sensing import polygon_signed_distance_m


@dataclass(frozen=True, slots=True)
class StartViolation:
    """One barrier whose start is outside its safe set; ``text`` says which, by how much and
    what would be needed, in one line."""

    kind: str  # "pair" or "obstacle"
    robots: tuple[int, ...]
    h: float
    psi1: float
    text: str


def _closing(d: FloatArray, w: FloatArray) -> float:
    """Closing speed (m/s) along ``d``: positive when the distance shrinks."""
    norm = math.sqrt(float(d @ d))
    return -float(d @ w) / norm if norm > 0 else 0.0


def _fastest_safe_closing_mps(d: FloatArray, w: FloatArray, sc: Scenario,
                              pair: PairBounds) -> float:
    """The largest closing speed, with ``w``'s other components kept, at which the pair still
    starts inside the safe set (the margins grow with ``|w|``, so it is found by bisection:
    ``psi1`` only falls as the closing speed grows)."""
    unit = d / math.sqrt(float(d @ d))
    across = w - float(unit @ w) * unit

    def psi1(closing: float) -> float:
        w_c = across - closing * unit
        dist = reach.pair_distance_m(sc.safety, w_c, 0.0, sc.dt_s, pair)
        h = float(d @ d) - dist * dist
        return 2.0 * float(d @ w_c) + sc.safety.alpha1_per_s * h

    lo, hi = 0.0, max(_closing(d, w), 0.0)
    if psi1(lo) < 0.0:
        return 0.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if psi1(mid) >= 0.0 else (lo, mid)
    return lo


def _pair(i: int, j: int, p: FloatArray, v: FloatArray, sc: Scenario,
          fleet: Fleet) -> StartViolation | None:
    safety = sc.safety
    alpha1 = safety.alpha1_per_s
    d, w = p[i] - p[j], v[i] - v[j]
    bounds = fleet.pair(i, j)
    distance_m = reach.pair_distance_m(safety, w, 0.0, sc.dt_s, bounds)
    h = float(d @ d) - distance_m * distance_m
    psi1 = 2.0 * float(d @ w) + alpha1 * h
    if h >= 0.0 and psi1 >= 0.0:
        return None
    dist = math.sqrt(float(d @ d))
    margin_m = distance_m - bounds.barrier_m
    if h < 0.0:
        need_d_min = dist - margin_m
        if fleet.homogeneous and safety.clearance_m == 0.0 \
                and bounds.barrier_m == safety.d_min_m:
            need = (f"they need to start at least {distance_m:.3f} m apart (d_min_m "
                    f"{safety.d_min_m:g} + {margin_m:.3f} m of margins)")
            need += (f", or safety.d_min_m <= {need_d_min:.3f}" if need_d_min > 0 else "")
        else:
            need = (f"they need to start at least {distance_m:.3f} m apart (barrier distance "
                    f"{bounds.barrier_m:g} m: radii {float(fleet.radius_m[i]):g} + "
                    f"{float(fleet.radius_m[j]):g} + clearance {safety.clearance_m:g}, + "
                    f"{margin_m:.3f} m of margins)")
        text = (f"robots {i} and {j} start {dist:.3f} m apart, inside the barrier "
                f"(h = {h:.3g} m^2 < 0): {need}")
    else:
        closing = _closing(d, w)
        max_closing = _fastest_safe_closing_mps(d, w, sc, bounds)
        text = (f"robots {i} and {j} start {dist:.3f} m apart closing at {closing:.3f} m/s, "
                f"outside the barrier's safe set (h' + alpha1 h = {psi1:.3g} m^2/s < 0 with "
                f"h = {h:.3g} m^2, h' = {2.0 * float(d @ w):.3g} m^2/s): their closing speed "
                f"must be at most {max_closing:.3f} m/s, or safety.alpha1_per_s at least "
                f"{-2.0 * float(d @ w) / h:.3f}")
    return StartViolation("pair", (i, j), h, psi1, text)


def _obstacles(i: int, p: FloatArray, v: FloatArray, sc: Scenario,
               fleet: Fleet) -> list[StartViolation]:
    gains = hocbf.HocbfGains.from_safety(sc.safety)
    alpha1 = sc.safety.alpha1_per_s
    out = []
    for row in hocbf.obstacle_rows(i, 0.0, p[i], v[i], sc, gains, fleet, age_s=0.0):
        obs = sc.obstacles[row.source]
        if isinstance(obs, DiscObstacle):
            centre = np.asarray(obs.centre_m, dtype=np.float64)
            vel = np.zeros(sc.dim) if obs.velocity_mps is None else np.asarray(
                obs.velocity_mps, dtype=np.float64)
            d, w = p[i] - centre, v[i] - vel
            h1 = 2.0 * float(d @ w)
            what = f"disc obstacle {row.source} (centre {list(obs.centre_m)}, radius " \
                   f"{obs.radius_m:g} m)"
            gap_m = math.sqrt(float(d @ d)) - obs.radius_m
        else:
            # Polygon rows are the half-plane n.(p - q) >= clearance: h' = n.v, n = g.
            h1 = float(row.g @ v[i])
            what = f"polygon obstacle {row.source}"
            gap_m = polygon_signed_distance_m(
                p[i], np.asarray(obs.vertices_m, dtype=np.float64))
        psi1 = h1 + alpha1 * row.h
        if row.h >= 0.0 and psi1 >= 0.0:
            continue
        if gap_m < 0.0:
            where = f"starts inside {what}, {-gap_m:.3f} m from its surface"
        elif row.h < 0.0:
            where = (f"starts {gap_m:.3f} m from {what}, inside its barrier (h = "
                     f"{row.h:.3g} < 0): it needs a clearance of at least "
                     f"{float(fleet.radius_m[i]) + sc.safety.sampling_margin_m:.3f} m "
                     f"(its radius + sampling margin)")
        else:
            where = (f"starts {gap_m:.3f} m from {what} moving towards it too fast (h' + "
                     f"alpha1 h = {psi1:.3g} < 0 with h = {row.h:.3g}): it must approach "
                     f"slower, or safety.alpha1_per_s at least {-h1 / row.h:.3f}")
        out.append(StartViolation("obstacle", (i,), row.h, psi1, f"robot {i} {where}"))
    return out


def start_violations(sc: Scenario) -> list[StartViolation]:
    """Every pair and robot-obstacle barrier whose step-0 state is outside its safe set
    (``h >= 0`` and ``h' + alpha1 h >= 0``), pairs first, worst first within each kind."""
    p, v = sc.initial_state()
    n = sc.n_robots
    if p.shape != (n, sc.dim) or v.shape != (n, sc.dim):  # the scenario validators ensure it
        raise ValueError(f"initial state has shape {p.shape} / {v.shape}, expected "
                         f"({n}, {sc.dim})")
    fleet = sc.fleet()
    pairs = [x for i in range(n) for j in range(i + 1, n)
             if (x := _pair(i, j, p, v, sc, fleet)) is not None]
    obstacles = [x for i in range(n) for x in _obstacles(i, p, v, sc, fleet)]
    pairs.sort(key=lambda x: min(x.h, x.psi1))
    obstacles.sort(key=lambda x: min(x.h, x.psi1))
    return pairs + obstacles


def describe(violations: list[StartViolation]) -> str:
    """One line: the worst violation, and how many more there are."""
    if not violations:
        return "the start is inside every barrier's safe set"
    more = len(violations) - 1
    tail = f" (and {more} more barrier{'s' if more > 1 else ''} outside the safe set)" \
        if more else ""
    return violations[0].text + tail
