"""Numbers as the reports show them: one statistics type and one formatter for every table
(``safeform report``, ``safeform bench``, ``safeform experiment``).

``Distribution`` is the order statistics of one measurement; ``fmt`` formats a number with a
format spec, ``quantity`` with a unit and a fixed number of significant places, and both say
``n/a`` for a value that is missing or not finite (a NaN in a table reads as a bug, "n/a" as
"not measured").
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from protocol.arrays import FloatArray


@dataclass(frozen=True, slots=True)
class Distribution:
    """Order statistics of the finite values of one measurement (NaN when there are none)."""

    n: int
    median: float
    p90: float
    p99: float
    max: float
    mean: float

    @staticmethod
    def of(values: Sequence[float] | FloatArray) -> Distribution:
        arr = np.asarray(values, dtype=np.float64).ravel()
        arr = arr[np.isfinite(arr)]
        if arr.size == 0:
            nan = math.nan
            return Distribution(0, nan, nan, nan, nan, nan)
        p50, p90, p99 = np.percentile(arr, [50, 90, 99])
        return Distribution(int(arr.size), float(p50), float(p90), float(p99),
                            float(arr.max()), float(arr.mean()))




def fmt(value: Any, spec: str = ".2f") -> str:
    """``format(value, spec)``; ``n/a`` for None or a non-finite float."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "n/a"
    return format(value, spec)


def quantity(value: Any, unit: str = "", digits: int = 3) -> str:
    """A summary value with its unit: integers as they are, floats with ``digits`` places
    (significant digits for very small or very large ones), ``n/a`` when missing."""
    if value is None:
        return "n/a"
    if isinstance(value, bool):
        return str(value)
    if isinstance(value, int):
        return f"{value}{unit}"
    if isinstance(value, float):
        if not math.isfinite(value):
            return "n/a"
        text = f"{value:.{digits}g}" if abs(value) < 1e-3 or abs(value) >= 1e4 \
            else f"{value:.{digits}f}"
        return f"{text}{unit}"
    return str(value)


def median_p99_max(value: Any, unit: str = "", digits: int = 3) -> str:
    """``median / p99 / max`` of a summary statistic (``coordinator.analysis.summary.stats``
    output); ``n/a`` when there is none."""
    if not isinstance(value, Mapping) or all(value.get(k) is None for k in ("median", "p99",
                                                                            "max")):
        return "n/a"
    return " / ".join(quantity(value.get(k), "", digits) for k in ("median", "p99", "max")) \
        + unit
