"""What a robot's computing costs in the in-memory reference's virtual time
(``safeform run --in-memory --compute-cost``, ``RunRequest.compute_cost``). Pure, and light
enough for the command line to check the option before anything starts."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class ComputeCost:
    """What a robot's computing costs in virtual time (real time is where it matters: what a
    robot sends after k rounds leaves k rounds of computing after what woke it).

    Each entry of a robot's machine (a tick, a message, a timer) is charged either its
    ``measured`` cost (this thread's CPU time for the entry: its QPs, rows and Python; the run
    then depends on the machine and its load, as a run of processes does) or ``per_round_s``
    for every QP it solved (one per ADMM round, one for the commit). While it computes the
    robot is busy: what reaches it meanwhile waits, its outputs leave at the end. None of
    either (``ComputeCost()``, the default): computing costs nothing, the run is the same on
    any machine."""

    per_round_s: float = 0.0
    measured: bool = False

    @staticmethod
    def parse(text: str) -> ComputeCost:
        """``none``, ``measured``, or a cost per round in milliseconds (``2.5``)."""
        word = text.strip().lower()
        if word == "none":
            return ComputeCost()
        if word == "measured":
            return ComputeCost(measured=True)
        try:
            ms = float(word)
        except ValueError:
            raise ValueError(f"compute cost {text!r}: use none, measured or milliseconds "
                             "per round") from None
        if not (math.isfinite(ms) and ms >= 0.0):
            raise ValueError(f"compute cost {text!r}: milliseconds per round must be >= 0")
        return ComputeCost(per_round_s=ms / 1000.0)

    def __bool__(self) -> bool:
        return self.measured or self.per_round_s > 0.0

    def charge_s(self, cpu_s: float, solves: int) -> float:
        """The virtual time (s) one entry costs: its CPU time, or its QP solves' cost."""
        return cpu_s if self.measured else solves * self.per_round_s


FREE = ComputeCost()  # the default: computing costs no virtual time
