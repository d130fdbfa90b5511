"""The rows a robot held at its commit, as one model a central comparison can read.

A robot's problem at a step is its nominal control, its input bound and its rows. The rows of
a pair the two ends traded (it *agreed*, ``agent.admm``) couple the two controls,
``g . (u_i - u_j) >= b``; every other row is on the robot's own control alone,
``a . u >= lower``: a pair's row taken whole (against the other's worst case), a formation row
kept at its split, an obstacle, a robot handled alone, the speed cap. The central QP built from
every robot's held rows (``coordinator.reference.central.solve_held``) is then the problem the
robots solved together, with their margins, their coupling and their rows taken whole, so the
gap of their joint control to it measures the ADMM, not the difference of two problems.
"""

from __future__ import annotations

from dataclasses import dataclass

from agent.hocbf import CouplingRow, LocalRow
from protocol.arrays import FloatArray


@dataclass(frozen=True, slots=True)
class OwnRow:
    """``a . u_robot (+ sigma) >= lower`` on one robot's control (m/s^2); a soft row yields
    through its slack ``sigma >= 0`` at the formation slack weight."""

    a: FloatArray
    lower: float
    soft: bool
    kind: str  # collision (a pair taken whole), formation, obstacle, noncooperative, speed


@dataclass(frozen=True, slots=True)
class HeldRows:
    """What robot ``robot`` enforced at one step: its nominal control ``u_des`` (m/s^2), its
    input bound, the rows of the pairs it traded (``shared``) and the rows on its own control
    (``own``)."""

    robot: int
    u_des: FloatArray
    u_max_mps2: float
    shared: tuple[CouplingRow, ...]
    own: tuple[OwnRow, ...]


def share_row(row: CouplingRow, first: bool, share: float) -> OwnRow:
    """Pair row ``row`` as this end holds it with its share ``t`` fixed: the first (lower id)
    end ``g . u_i >= t``, the second ``g . u_j <= t - b``, i.e. ``-g . u_j >= b - t``."""
    if first:
        return OwnRow(row.g, share, row.soft, row.kind)
    return OwnRow(-row.g, row.b - share, row.soft, row.kind)


def local_row(row: LocalRow) -> OwnRow:
    """An obstacle, speed-cap or alone row (``g . u >= b``, always hard)."""
    return OwnRow(row.g, row.b, False, row.kind)
