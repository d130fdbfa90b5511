"""What ``safeform bench`` measures, as data: one ``SizeResult`` per robot count and clock
mode, the ping-pong latency, the paper checks, and the whole ``BenchReport`` with its JSON
form (``load_report`` reads a ``bench.json`` back). Pure: no IO but the file read."""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from coordinator.analysis.numbers import Distribution
from coordinator.analysis.summary import json_safe
from protocol.arrays import FloatArray


def floor_ms(rounds: FloatArray, one_hop_ms: float, local_solve_ms: FloatArray) -> FloatArray:
    """Per step: the time no implementation of these rounds can beat on this machine,
    ``rounds x one-hop latency + local solve time`` (ms)."""
    out: FloatArray = np.asarray(rounds, dtype=np.float64) * one_hop_ms \
        + np.asarray(local_solve_ms, dtype=np.float64)
    return out


def floor_ratio(step_ms: FloatArray, floor: FloatArray) -> FloatArray:
    """Per step: step time over its floor (NaN where the floor is not positive)."""
    step = np.asarray(step_ms, dtype=np.float64)
    low = np.asarray(floor, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio: FloatArray = np.where(low > 0.0, step / low, np.nan)
    return ratio


def growth(first: float, last: float) -> float:
    """``last / first`` (NaN unless both are finite and ``first`` is positive)."""
    if not (math.isfinite(first) and math.isfinite(last)) or first <= 0.0:
        return math.nan
    return last / first


@dataclass(frozen=True, slots=True)
class PingPong:
    """One-hop latency (half the round trip) between two processes through the router."""

    samples: int
    payload_bytes: int
    one_hop_ms: Distribution


@dataclass(frozen=True, slots=True)
class ProcessUse:
    """CPU time per step of one process over the measured window, and its peak memory."""

    cpu_s_per_step: float
    main_cpu_s_per_step: float
    peak_rss_mib: float


@dataclass(frozen=True, slots=True)
class Traffic:
    """Per robot and step: payloads and payload bytes the robot published and the router
    delivered to it (median over robots)."""

    msgs_out: float
    msgs_in: float
    bytes_out: float
    bytes_in: float
    admm_msgs_out: float
    admm_bytes_out: float


@dataclass(frozen=True, slots=True)
class SizeResult:
    """Everything measured for one N in one clock mode."""

    n_robots: int
    mode: str
    scenario: str
    steps: int
    measured_steps: int
    completed: bool
    exit_reason: str
    keeps_up: bool
    held_fraction: float
    partners: float  # mean robots a robot shares rows with (coupled or formation neighbours)
    step_ms: Distribution
    rounds: Distribution  # per step: the most rounds any robot ran
    local_solve_ms: Distribution  # per step: the median robot's summed OSQP solve time
    floor_ms: Distribution
    floor_ratio: Distribution
    optimality_gap: Distribution
    gap_within_target: float  # fraction of steps with gap <= GAP_TARGET
    half_split_gap: Distribution
    central_solve_ms: Distribution  # OSQP solve of the centralized QP
    central_total_ms: Distribution  # rows + setup + solve of the centralized QP
    cpu_ms_per_robot_step: Distribution  # over robots
    main_thread_cpu_ms_per_robot_step: Distribution  # over robots: Python's share of it
    sim_cpu_ms_per_step: float
    coordinator_cpu_ms_per_step: float
    # Every process's CPU per step added up, over the cores: no schedule of this work on this
    # machine finishes a step faster on average (compare with step_ms.mean).
    cpu_floor_ms: float
    traffic: Traffic
    peak_rss_mib_robot: Distribution  # over robots
    peak_rss_mib_sim: float
    peak_rss_mib_coordinator: float
    collisions: int
    min_pair_distance_m: float
    wall_time_s: float
    run_dir: str


@dataclass(frozen=True, slots=True)
class PaperCheck:
    """Warm-started ADMM on one paper scenario (in-memory runner: the same machine code and
    the same rounds as the lock-step distributed run)."""

    scenario: str
    steps: int
    rounds: Distribution
    optimality_gap: Distribution
    gap_within_target: float


@dataclass
class BenchReport:
    command: str
    date: str
    machine: dict[str, Any]
    load_before: tuple[float, float, float]
    load_after: tuple[float, float, float]
    pingpong: PingPong
    sizes: list[SizeResult] = field(default_factory=list)
    paper: list[PaperCheck] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = json_safe(asdict(self))
        return out


def _dist_from(data: Any) -> Distribution:
    values = {k: math.nan if data.get(k) is None else float(data[k])
              for k in ("median", "p90", "p99", "max", "mean")}
    return Distribution(n=int(data.get("n") or 0), **values)


def _number(value: Any) -> float:
    return math.nan if value is None else float(value)


def load_report(path: Path) -> BenchReport:
    """A ``bench.json`` back as a report (null numbers become NaN), e.g. to re-render it."""
    data = json.loads(path.read_text())
    sizes = []
    for raw in data["sizes"]:
        fields: dict[str, Any] = {}
        for name, value in raw.items():
            if isinstance(value, dict) and "median" in value:
                fields[name] = _dist_from(value)
            elif name == "traffic":
                fields[name] = Traffic(**{k: _number(v) for k, v in value.items()})
            elif isinstance(value, int | float | type(None)) and name not in (
                    "n_robots", "steps", "measured_steps", "collisions", "completed",
                    "keeps_up"):
                fields[name] = _number(value)
            else:
                fields[name] = value
        known = SizeResult.__dataclass_fields__
        for name, spec in known.items():  # a report written before a field existed
            if name not in fields:
                fields[name] = Distribution.of([]) if "Distribution" in str(spec.type) \
                    else math.nan
        sizes.append(SizeResult(**{k: v for k, v in fields.items() if k in known}))
    ping = data["pingpong"]
    paper = [PaperCheck(c["scenario"], int(c["steps"]), _dist_from(c["rounds"]),
                        _dist_from(c["optimality_gap"]), _number(c["gap_within_target"]))
             for c in data.get("paper", [])]
    return BenchReport(
        command=data["command"], date=data["date"], machine=data["machine"],
        load_before=tuple(data["load_before"]), load_after=tuple(data["load_after"]),
        pingpong=PingPong(int(ping["samples"]), int(ping["payload_bytes"]),
                          _dist_from(ping["one_hop_ms"])),
        sizes=sizes, paper=paper)
