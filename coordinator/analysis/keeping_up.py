"""Whether a real-time run kept up: the share of its (step, robot) pairs that went without a
fresh control of the robot's own, from the sim's counters (``sim.latch.SimCounters``). A
control misses its tick in one of two ways: the sim *held* the robot's previous one (within
the age cap), or it *braked* the robot for want of any of its own within the cap. Pure and
light (no numpy): ``safeform run`` prints it, ``safeform bench`` judges by it."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Final, TypeGuard

# Real time keeps up when at most this share of (step, robot) pairs missed its tick.
KEEP_UP_MISSED_FRACTION: Final = 0.01


def is_count(value: object) -> TypeGuard[int]:
    """Whether ``value`` is a counter's value: an int, not a bool."""
    return isinstance(value, int) and not isinstance(value, bool)


def sim_count(sim_controls: Mapping[str, object], name: str) -> int:
    """One of the sim's counters (0 when it did not count it)."""
    count = sim_controls.get(name)
    return count if is_count(count) else 0


def missed_shares(sim_controls: Mapping[str, object], robot_steps: int) -> tuple[float, float]:
    """The shares of ``robot_steps`` (step, robot) pairs the sim held and braked, from its
    counters (0 for one it did not count)."""
    if robot_steps <= 0:
        return 0.0, 0.0
    return (sim_count(sim_controls, "held") / robot_steps,
            sim_count(sim_controls, "braked") / robot_steps)


def keeps_up(mode: str, held_fraction: float, braked_fraction: float) -> bool:
    """Lock-step always keeps up (it waits); real time when few enough controls missed
    their tick."""
    return mode != "realtime" or held_fraction + braked_fraction <= KEEP_UP_MISSED_FRACTION
