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
    any machine.

    ``cores``: how many robots compute at once (None: each on a core of its own). With fewer
    cores than robots, an entry whose robot finds every core busy waits for the first one
    free, as processes sharing a machine's cores do (a robot process on a busy 2-core machine
    waits for the scheduler, not for its own previous work). The robot's machine has taken the
    entry at its arrival; only what it sends waits, so its own timers stay those it set then.
    The sim and the coordinator are not charged."""

    per_round_s: float = 0.0
    measured: bool = False
    cores: int | None = None

    @staticmethod
    def parse(text: str) -> ComputeCost:
        """``none``, ``measured``, or a cost per round in milliseconds (``2.5``); either of
        the last two may end in ``@CORES`` (``2.5@2``: on two cores shared by every robot)."""
        word, _, cores_text = text.strip().lower().partition("@")
        cores = None
        if cores_text:
            if not cores_text.isdigit() or int(cores_text) < 1:
                raise ValueError(f"compute cost {text!r}: the number of cores after '@' must "
                                 "be a whole number >= 1")
            cores = int(cores_text)
        if word == "none":
            if cores is not None:
                raise ValueError(f"compute cost {text!r}: free computing takes no cores")
            return ComputeCost()
        if word == "measured":
            return ComputeCost(measured=True, cores=cores)
        try:
            ms = float(word)
        except ValueError:
            raise ValueError(f"compute cost {text!r}: use none, measured or milliseconds "
                             "per round, optionally @CORES") from None
        if not (math.isfinite(ms) and ms >= 0.0):
            raise ValueError(f"compute cost {text!r}: milliseconds per round must be >= 0")
        return ComputeCost(per_round_s=ms / 1000.0, cores=cores)

    def __bool__(self) -> bool:
        return self.measured or self.per_round_s > 0.0

    def charge_s(self, cpu_s: float, solves: int) -> float:
        """The virtual time (s) one entry costs: its CPU time, or its QP solves' cost."""
        return cpu_s if self.measured else solves * self.per_round_s


FREE = ComputeCost()  # the default: computing costs no virtual time
METAVAR = "none|measured|MS[@CORES]"  # what ``ComputeCost.parse`` takes, for the CLI's help
