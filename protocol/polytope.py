"""A robot's input bound as the linear constraints its QPs hold (``C u <= h``), pure numpy:
what the robots' QPs, the central QP and the scenario's sensing check (the acceleration the
bound allows in every direction) all read from one place."""

from __future__ import annotations

import functools
import itertools
import math

import numpy as np

from protocol.arrays import FloatArray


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
    normals = _fibonacci_normals(facets)
    return normals, np.full(facets, u_max_mps2 / _unit_vertex_radius(facets))


def _fibonacci_normals(facets: int) -> FloatArray:
    k = np.arange(facets) + 0.5
    polar = np.arccos(1 - 2 * k / facets)
    azimuth = math.pi * (1 + math.sqrt(5.0)) * k
    return np.stack([np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar),
                     np.cos(polar)], axis=1)


@functools.cache
def _unit_vertex_radius(facets: int) -> float:
    """``_max_vertex_norm`` of the ``facets`` Fibonacci normals: it depends on the facet count
    alone, and its enumeration over every facet triple (about 8 ms at 14 facets) ran for every
    robot machine made, so it is computed once per count."""
    return _max_vertex_norm(_fibonacci_normals(facets))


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


def inner_accel_mps2(dim: int, facets: int, u_max_mps2: float) -> float:
    """The acceleration (m/s^2) ``input_polytope`` allows in every direction: the radius of
    the ball inscribed in it, its facets' common distance from the origin (unit normals)."""
    return float(np.min(input_polytope(dim, facets, u_max_mps2)[1]))
