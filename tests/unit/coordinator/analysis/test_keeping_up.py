"""Whether a real-time run kept up (``coordinator.analysis.keeping_up``), and what
``safeform run`` says of it."""

from __future__ import annotations

import io

from rich.console import Console

from coordinator.analysis.keeping_up import keeps_up, missed_shares
from coordinator.cli import _print_missed


def test_real_time_keeps_up_only_when_few_controls_were_held_or_braked() -> None:
    """Both ways a control misses its tick count: the sim held the previous one, or braked
    the robot for want of one of its own within the age cap."""
    held, braked = missed_shares({"held": 2, "braked": 30, "late": 7}, 1000)
    assert (held, braked) == (0.002, 0.03)
    assert not keeps_up("realtime", held, braked)
    assert keeps_up("realtime", held, 0.0)
    assert keeps_up("lockstep", held, braked)  # lock-step waits: nothing misses a tick
    assert missed_shares({"held": True, "braked": "x"}, 1000) == (0.0, 0.0)


def _printed(summary: dict[str, object], perfect_network: bool) -> str:
    out = io.StringIO()
    _print_missed(Console(file=out, width=400), summary, perfect_network)
    return out.getvalue()


def test_a_real_time_run_says_what_missed_its_tick_and_why_when_no_fault_was_injected() -> None:
    summary: dict[str, object] = {"mode": "realtime", "steps": 200, "n_robots": 20,
                                  "sim_controls": {"held": 370, "braked": 3279, "late": 194}}
    text = _printed(summary, perfect_network=True)
    assert "controls that missed their tick 91.2 % of the robot-steps (the sim held the " \
           "previous one 9.2 %, braked the robot 82.0 %)" in text
    assert "short of CPU" in text and "safeform bench --mode lockstep" in text
    # With faults injected, the misses may be the network's: the numbers, not a diagnosis.
    faulty = _printed(summary, perfect_network=False)
    assert "91.2 %" in faulty and "short of CPU" not in faulty
    # A run that kept up gets its numbers only.
    kept = _printed(dict(summary, sim_controls={"held": 10, "braked": 0}), True)
    assert "0.2 %" in kept and "short of CPU" not in kept
    # Lock-step, or no counters: nothing to say.
    assert _printed(dict(summary, mode="lockstep"), True) == ""
    assert _printed({"mode": "realtime", "steps": 200, "n_robots": 20}, True) == ""
