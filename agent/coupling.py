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

from protocol.scenario import Coupling

FloatArray = NDArray[np.float64]
Pair = tuple[int, int]


def coupled_pairs(p: FloatArray, coupling: Coupling, max_neighbours: int,
                  previous: frozenset[Pair]) -> frozenset[Pair]:
    """The set of coupled pairs ``(i, j)``, ``i < j``, for positions ``p`` (N, dim)."""
    n = len(p)
    if n < 2:
        return frozenset()
    diff = p[:, None, :] - p[None, :, :]
    dist = np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))
    candidates: list[list[tuple[float, int]]] = [[] for _ in range(n)]
    for i in range(n):
        for j in range(i + 1, n):
            limit = coupling.radius_m + (coupling.hysteresis_m if (i, j) in previous else 0.0)
            if dist[i, j] < limit:
                candidates[i].append((float(dist[i, j]), j))
                candidates[j].append((float(dist[i, j]), i))
    nearest = [{j for _, j in sorted(c)[:max_neighbours]} for c in candidates]
    return frozenset((i, j) for i in range(n) for j in nearest[i] if i < j and i in nearest[j])


class CouplingTracker:
    """Carries the hysteresis state from one tick to the next."""

    def __init__(self, coupling: Coupling, max_neighbours: int) -> None:
        self.coupling = coupling
        self.max_neighbours = max_neighbours
        self.pairs: frozenset[Pair] = frozenset()

    def update(self, p: FloatArray) -> frozenset[Pair]:
        self.pairs = coupled_pairs(p, self.coupling, self.max_neighbours, self.pairs)
        return self.pairs

    def neighbours_of(self, robot: int) -> list[int]:
        return sorted({j if i == robot else i for i, j in self.pairs if robot in (i, j)})
