"""Which steps the central comparison re-solves (the optimality gap and the half split).

Re-solving the centralized QP and the half split costs a QP per step and one per robot per
step: at 20 robots about 0.1 s a step on a quiet machine, so every step of an 800-step run is
minutes. A summary therefore compares a deterministic sample by default: at most
``DEFAULT_CENTRAL_STEPS`` steps, evenly spaced over the steps that can be compared (state and
committed control known), always including the first and the last of them. Evenly spaced, not
"where something happened", so the median and p99 estimate the same quantity an all-steps
comparison reports (most steps have no active row and a gap of ~0; choosing the busy steps
would move the median); the sample's max is a lower bound of the true max.

Light on purpose (numpy only): the launcher and the CLI parse the option without pulling in
the QP solvers.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Final, Literal

import numpy as np
from numpy.typing import NDArray

from protocol.arrays import BoolArray

ALL_STEPS: Final = "all"
# At most this many evenly spaced steps, or every comparable step; 0 compares none.
CentralSteps = int | Literal["all"]
DEFAULT_CENTRAL_STEPS: Final[CentralSteps] = 50


def parse_central_steps(text: str | int) -> CentralSteps:
    """``"all"`` or a count >= 0 (``"50"``); ValueError otherwise."""
    if isinstance(text, int) and not isinstance(text, bool):
        value = text
    elif isinstance(text, str) and text.strip().lower() == ALL_STEPS:
        return ALL_STEPS
    else:
        try:
            value = int(str(text).strip())
        except ValueError:
            raise ValueError(f"central steps: expected 'all' or a count >= 0, got {text!r}"
                             ) from None
    if value < 0:
        raise ValueError(f"central steps: expected 'all' or a count >= 0, got {value}")
    return value


def central_sample_steps(comparable: BoolArray, limit: CentralSteps) -> NDArray[np.int64]:
    """The steps (indices into ``comparable``, ascending) whose central QP is re-solved: every
    comparable step for ``"all"`` or when there are at most ``limit``, else ``limit`` of them
    evenly spaced by rank, the first and the last included. The same inputs give the same
    steps, so a report or an export later picks exactly the steps the summary compared."""
    candidates = np.flatnonzero(np.asarray(comparable, dtype=bool)).astype(np.int64)
    if limit == ALL_STEPS or candidates.size <= limit:
        return candidates
    if limit == 0:
        return np.zeros(0, dtype=np.int64)
    if limit == 1:
        return candidates[:1]
    # Ranks spaced by (m - 1) / (limit - 1) >= 1 round to distinct integers.
    ranks = np.rint(np.linspace(0.0, candidates.size - 1.0, limit)).astype(np.int64)
    picked: NDArray[np.int64] = candidates[ranks]
    return picked


def describe_selection(comparable: int, compared: int) -> str:
    """How the compared steps were chosen, in words, for the summary."""
    if compared == 0:
        return "none"
    if compared == comparable:
        return "all"
    return f"{compared} evenly spaced of {comparable}"


def requested_in(summary: Mapping[str, object] | None) -> CentralSteps:
    """The central-step selection a run's summary asked for: its ``central_comparison``'s
    ``requested``; ``"all"`` for a summary from before sampling that compared steps (those
    compared every step), else the default."""
    if summary is None:
        return DEFAULT_CENTRAL_STEPS
    comparison = summary.get("central_comparison")
    if isinstance(comparison, Mapping):
        requested = comparison.get("requested")
        if isinstance(requested, int | str):
            try:
                return parse_central_steps(requested)
            except ValueError:
                return DEFAULT_CENTRAL_STEPS
        return DEFAULT_CENTRAL_STEPS
    gap_steps = summary.get("gap_steps")
    return ALL_STEPS if isinstance(gap_steps, int) and gap_steps > 0 else DEFAULT_CENTRAL_STEPS


def compared_count(summary: Mapping[str, object] | None) -> int:
    """How many steps a summary's central comparison covered (its ``compared_steps``; for a
    summary from before sampling, its ``gap_steps``); 0 when unknown."""
    if summary is None:
        return 0
    comparison = summary.get("central_comparison")
    count = (comparison.get("compared_steps") if isinstance(comparison, Mapping)
             else summary.get("gap_steps"))
    return count if isinstance(count, int) and not isinstance(count, bool) else 0
