"""HOCBF rows of the safety filter (DESIGN.md §2), pure numpy.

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
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from protocol.scenario import Safety

FloatArray = NDArray[np.float64]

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
              offsets: tuple[FloatArray, FloatArray, FloatArray] | None) -> list[CouplingRow]:
    """The rows of pair ``(i, j)``, ``i < j``, in canonical order: collision, then formation.

    ``offsets`` is ``(r, r', r'')`` of all robots (N, dim) when the pair is a formation edge.
    """
    if not i < j:
        raise ValueError(f"pair rows are built lower id first, got ({i}, {j})")
    d = p[i] - p[j]
    w = v[i] - v[j]
    g, b, h = collision_row(d, w, safety.d_min_m + safety.sampling_margin_m, gains)
    rows = [CouplingRow(i, j, "collision", g, b, h)]
    if offsets is not None:
        r0, r1, r2 = offsets
        gf, bf, hf = formation_row(d, w, r0[i] - r0[j], r1[i] - r1[j], r2[i] - r2[j],
                                   safety.formation_tolerance_m, gains)
        rows.append(CouplingRow(i, j, "formation", gf, bf, hf))
    return rows


def row_slack(row: CouplingRow, u_i: FloatArray, u_j: FloatArray) -> float:
    """``g.(u_i - u_j) - b``: >= 0 when the row holds."""
    return float(row.g @ (u_i - u_j)) - row.b


# --------------------------------------------------------------------------- input bound


def input_polytope(dim: int, facets: int, u_max_mps2: float) -> tuple[FloatArray, FloatArray]:
    """``C u <= h``: a polygon (2D) or polytope (3D) with ``facets`` facets inscribed in the
    ball ``|u| <= u_max`` (every vertex on or inside the ball), so it never allows more than
    ``u_max``.

    2D: the regular polygon, facet distance ``u_max cos(pi/F)``. 3D: facet normals spread on
    the sphere (Fibonacci lattice), offsets scaled so the farthest vertex lies on the ball.
    """
    if dim == 2:
        ang = 2 * math.pi * np.arange(facets) / facets
        normals = np.stack([np.cos(ang), np.sin(ang)], axis=1)
        return normals, np.full(facets, u_max_mps2 * math.cos(math.pi / facets))
    if facets < 6:
        raise ValueError(f"a 3D input polytope needs at least 6 facets, got {facets}")
    k = np.arange(facets) + 0.5
    polar = np.arccos(1 - 2 * k / facets)
    azimuth = math.pi * (1 + math.sqrt(5.0)) * k
    normals = np.stack([np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar),
                        np.cos(polar)], axis=1)
    radius = _max_vertex_norm(normals)
    return normals, np.full(facets, u_max_mps2 / radius)


def _max_vertex_norm(normals: FloatArray) -> float:
    """Largest vertex norm of ``{x : normals x <= 1}`` (vertex enumeration over facet triples)."""
    best = 0.0
    ones = np.ones(3)
    for a, b, c in itertools.combinations(range(len(normals)), 3):
        m = normals[[a, b, c]]
        if abs(np.linalg.det(m)) < 1e-9:
            continue
        x = np.linalg.solve(m, ones)
        if np.all(normals @ x <= 1 + 1e-9):
            best = max(best, float(np.linalg.norm(x)))
    if not math.isfinite(best) or best <= 0:
        raise ValueError("input polytope is unbounded")
    return best
