"""The grid of a sweep: latency and drop lists as the CLI takes them, cell names, the options."""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from protocol.scenario import Scenario
from sim.channel import parse_latency_spec
from sim.options import Mode

# --------------------------------------------------------------------------- the grid


def parse_latency_list(text: str) -> list[str]:
    """``"0,5,20,50"`` (or any ``--latency-ms`` specs, comma-separated) as a list of specs;
    raises ValueError for an empty list or a bad spec."""
    specs = [part.strip() for part in text.split(",") if part.strip()]
    if not specs:
        raise ValueError("--latency-ms needs at least one value")
    for spec in specs:
        parse_latency_spec(spec)
    return specs


def parse_drop_list(text: str) -> list[float]:
    """``"0,0.1,0.3"`` as drop probabilities in [0, 1]; raises ValueError otherwise."""
    out = []
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        try:
            value = float(part)
        except ValueError:
            raise ValueError(f"drop probability {part!r} is not a number") from None
        if not 0.0 <= value <= 1.0:
            raise ValueError(f"drop probability {value} is outside [0, 1]")
        out.append(value)
    if not out:
        raise ValueError("--drop needs at least one value")
    return out


def cell_name(latency_ms: str, drop: float) -> str:
    """A directory name for one cell, e.g. ``lat20_drop0.3``."""
    lat = re.sub(r"[^A-Za-z0-9.-]+", "-", latency_ms)
    return f"lat{lat}_drop{drop:g}"


@dataclass(frozen=True)
class ExperimentOptions:
    scenario_path: Path
    out_dir: Path
    latencies_ms: tuple[str, ...]
    drops: tuple[float, ...]
    seeds: int = 1
    first_seed: int = 0  # seeds are first_seed .. first_seed + seeds - 1 (to extend a sweep)
    mode: Mode = "realtime"
    report: bool = True  # each run's figures and report.md
    timeout_s: float | None = None  # per run; None: the launcher's bound
    key_file: Path | None = None
    zenoh_config: Path | None = None

    def cells(self) -> list[tuple[str, float]]:
        return [(lat, drop) for drop in self.drops for lat in self.latencies_ms]


def estimate_s(scenario: Scenario, options: ExperimentOptions,
               overhead_s: float = 12.0) -> float:
    """A rough wall-time estimate of the sweep: per run the sim time (real time) plus start-up,
    summary and report (``overhead_s``, measured on a 2-core machine)."""
    runs = len(options.cells()) * options.seeds
    per_run = (scenario.duration_s if options.mode == "realtime" else 0.5 * scenario.duration_s)
    return runs * (per_run + overhead_s)


