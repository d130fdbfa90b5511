"""Which pairs share rows this step: proximity with hysteresis, mutual nearest neighbours.

Pure and global: every robot computes the whole pair set from the same tick, so both ends of a
pair reach the same decision without asking each other. A pair couples when closer than
``radius``, stays coupled until farther than ``radius + hysteresis``, and only if each robot is
among the other's ``max_neighbours`` nearest candidates (nearest first, ties by id), which keeps
every robot's neighbour count, and so its work and traffic, bounded whatever N is.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from protocol.arrays import FloatArray
from protocol.scenario import Coupling

BoolMatrix = NDArray[np.bool_]


def coupled_pairs(p: FloatArray, coupling: Coupling, max_neighbours: int,
                  previous: BoolMatrix | None = None) -> BoolMatrix:
    """Symmetric (N, N) boolean matrix of coupled pairs for positions ``p`` (N, dim);
    ``previous`` is last tick's matrix (for the hysteresis)."""
    n = len(p)
    diff = p[:, None, :] - p[None, :, :]
    dist = np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))
    limit: FloatArray | float = coupling.radius_limit_m
    if previous is not None:
        limit = coupling.radius_limit_m + coupling.hysteresis_m * previous
    candidate = dist < limit
    np.fill_diagonal(candidate, False)
    if max_neighbours >= n - 1:
        # Every candidate of a row is among its n - 1 nearest (the robot itself, never a
        # candidate, ranks last): the ranking below could only keep them all.
        all_mutual: BoolMatrix = candidate & candidate.T
        return all_mutual
    ranked = np.where(candidate, dist, np.inf)
    # Stable sort: equal distances are ranked by robot id, the same at every robot.
    order = np.argsort(ranked, axis=1, kind="stable")[:, :max_neighbours]
    nearest = np.zeros((n, n), dtype=bool)
    rows = np.repeat(np.arange(n), order.shape[1])
    nearest[rows, order.ravel()] = True
    nearest &= candidate
    mutual: BoolMatrix = nearest & nearest.T
    return mutual


class CouplingTracker:
    """Carries the hysteresis state from one tick to the next."""

    def __init__(self, coupling: Coupling, max_neighbours: int) -> None:
        self.coupling = coupling
        self.max_neighbours = max_neighbours
        self.matrix: BoolMatrix | None = None

    def update(self, p: FloatArray) -> BoolMatrix:
        self.matrix = coupled_pairs(p, self.coupling, self.max_neighbours, self.matrix)
        return self.matrix

    def neighbours_of(self, robot: int) -> list[int]:
        if self.matrix is None:
            return []
        return [int(j) for j in np.flatnonzero(self.matrix[robot])]


def formation_neighbours(edges: list[tuple[int, int]], n_robots: int) -> list[list[int]]:
    """Adjacency lists of the formation graph."""
    adj: list[list[int]] = [[] for _ in range(n_robots)]
    for a, b in edges:
        adj[a].append(b)
        adj[b].append(a)
    return [sorted(x) for x in adj]
