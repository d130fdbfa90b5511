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


def _number(value: Any) -> float:
    return math.nan if value is None else float(value)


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
    # Other robots' states delivered (``coordinator.bench.traffic``: by the grid's routing);
    # NaN in a report written before it was measured.
    states_in: float = math.nan


# What a run's robots do: the paper's example 3 (5 robots) or the ring formation (any N).
WORKLOADS = ("paper_ex3", "ring")


def workload_of_scenario(name: str) -> str:
    """The workload a bench scenario name stands for: the ring scenarios are
    ``bench_<N>_formation`` (``coordinator.bench.scenarios``), anything else is example 3.
    For reports written before ``SizeResult.workload`` existed."""
    return "ring" if name.startswith("bench_") and name.endswith("_formation") else "paper_ex3"


@dataclass(frozen=True, slots=True)
class InMemoryCost:
    """The in-memory runner (``coordinator.reference.inmemory``) on the same scenario, clock
    mode and step window as one distributed run, in a process of its own: the CPU time of
    its run loop per robot-step, the work that the distributed run spreads over processes
    without the IO. ``rounds_mean`` (per robot-step) says whether both did the same work.
    ``solver_cpu_ms_per_robot_step``: the part of it inside OSQP's compiled calls (NaN: not
    measured, an older report)."""

    mode: str
    cpu_ms_per_robot_step: float
    measured_steps: int
    rounds_mean: float
    load_1min_start: float
    load_1min_end: float
    solver_cpu_ms_per_robot_step: float = math.nan

    @staticmethod
    def missing(mode: str) -> InMemoryCost:
        """Not measured (an old report, an interrupted bench, a failed child)."""
        nan = math.nan
        return InMemoryCost(mode, nan, 0, nan, nan, nan, nan)

    @staticmethod
    def from_json(data: Any, mode: str) -> InMemoryCost:
        """Back from its JSON (nulls are NaN); missing when ``data`` is not an object."""
        if not isinstance(data, dict):
            return InMemoryCost.missing(mode)
        return InMemoryCost(mode=str(data.get("mode", mode)),
                            cpu_ms_per_robot_step=_number(data.get("cpu_ms_per_robot_step")),
                            measured_steps=int(data.get("measured_steps") or 0),
                            rounds_mean=_number(data.get("rounds_mean")),
                            load_1min_start=_number(data.get("load_1min_start")),
                            load_1min_end=_number(data.get("load_1min_end")),
                            solver_cpu_ms_per_robot_step=_number(
                                data.get("solver_cpu_ms_per_robot_step")))


@dataclass(frozen=True, slots=True)
class SizeResult:
    """Everything measured for one N in one clock mode."""

    n_robots: int
    mode: str
    scenario: str
    workload: str  # one of WORKLOADS
    # Run only to be the 5-robot ring the N-vs-5 ratios divide by (the run's own 5-robot
    # workload is example 3, or it has no 5 robots).
    reference: bool
    steps: int
    measured_steps: int
    completed: bool
    exit_reason: str
    keeps_up: bool
    # Real time: the (step, robot) pairs integrated with the robot's previous control, its
    # new one lost or late (the sim's ``held``), over all of them.
    held_fraction: float
    partners: float  # mean robots a robot shares rows with (coupled or formation neighbours)
    step_ms: Distribution
    rounds: Distribution  # per step: the most rounds any robot ran
    robot_rounds_mean: float  # over robots and measured steps (compare inmemory.rounds_mean)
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
    # The 1-minute load average when the run started and when it ended: other jobs on a
    # shared machine inflate every absolute number.
    load_1min_start: float
    load_1min_end: float
    inmemory: InMemoryCost
    # The coordinator's main thread (decoding and recording; the rest of its CPU is its Zenoh
    # session's threads), and the bench's router process (relaying every robot's messages and
    # counting them, ``coordinator.bench.router``): NaN in reports written before either
    # was measured, where the router and the counter were part of the coordinator's CPU.
    coordinator_main_cpu_ms_per_step: float = math.nan
    router_cpu_ms_per_step: float = math.nan
    # Robots each robot process hosted (``safeform bench --robots-per-process``): the per-robot
    # CPU and memory are then each host's divided by its robots.
    robots_per_process: int = 1
    # Real time: the (step, robot) pairs the sim integrated with its braking control for want
    # of a control of the robot's own within the age cap (the sim's ``braked``: none yet,
    # none since the robot's token went, or the one in effect too old), over all of them. NaN
    # in reports written before it was measured, whose keeping up counted held ones alone.
    braked_fraction: float = math.nan

    @property
    def missed_fraction(self) -> float:
        """Real time: the (step, robot) pairs without a fresh control of the robot's own,
        held or braked (NaN where the braked ones were not measured)."""
        return self.held_fraction + self.braked_fraction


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


class ReportFormatError(ValueError):
    """A file that ``load_report`` cannot read as a bench report; says which file and why."""


def _dist_from(data: Any) -> Distribution:
    values = {k: math.nan if data.get(k) is None else float(data[k])
              for k in ("median", "p90", "p99", "max", "mean")}
    return Distribution(n=int(data.get("n") or 0), **values)


_INTEGER_FIELDS = ("n_robots", "steps", "measured_steps", "collisions")
_BOOL_FIELDS = ("completed", "keeps_up", "reference")
_TEXT_FIELDS = ("mode", "scenario", "workload", "exit_reason", "run_dir")


def _size_from(raw: dict[str, Any]) -> SizeResult:
    """One ``SizeResult`` from its JSON; a field a report was written without gets its "not
    measured" value (NaN, an empty distribution), its workload from the scenario name."""
    fields: dict[str, Any] = {}
    for name, spec in SizeResult.__dataclass_fields__.items():
        value = raw.get(name)
        if name == "traffic":
            counts = value if isinstance(value, dict) else {}
            fields[name] = Traffic(**{k: _number(counts.get(k))
                                      for k in Traffic.__dataclass_fields__})
        elif name == "inmemory":
            fields[name] = InMemoryCost.from_json(value, str(raw["mode"]))
        elif name == "workload":
            fields[name] = str(value) if value in WORKLOADS \
                else workload_of_scenario(str(raw["scenario"]))
        elif name == "robots_per_process":  # one per process before hosting existed
            fields[name] = int(value) if value is not None else 1
        elif name in _INTEGER_FIELDS:
            fields[name] = int(value) if value is not None else -1
        elif name in _BOOL_FIELDS:
            fields[name] = bool(value)
        elif name in _TEXT_FIELDS:
            fields[name] = "" if value is None else str(value)
        elif "Distribution" in str(spec.type):
            fields[name] = _dist_from(value) if isinstance(value, dict) else Distribution.of([])
        else:
            fields[name] = _number(value)
    return SizeResult(**fields)


def load_report(path: Path) -> BenchReport:
    """A ``bench.json`` back as a report (null numbers become NaN), e.g. to re-render it.
    Reports of older benches read too (what they did not measure is NaN); anything else
    raises ``ReportFormatError`` naming the file and what is wrong with it."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise ReportFormatError(f"{path}: cannot read it as JSON: {err}") from err
    if not isinstance(data, dict):
        raise ReportFormatError(f"{path}: not a bench report (not a JSON object)")
    missing = [k for k in ("command", "date", "machine", "load_before", "load_after",
                           "pingpong", "sizes") if k not in data]
    if missing:
        raise ReportFormatError(f"{path}: not a bench report: no {', '.join(missing)}")
    try:
        sizes = [_size_from(raw) for raw in data["sizes"]]
        ping = data["pingpong"]
        paper = [PaperCheck(c["scenario"], int(c["steps"]), _dist_from(c["rounds"]),
                            _dist_from(c["optimality_gap"]), _number(c["gap_within_target"]))
                 for c in data.get("paper", [])]
        load_before = tuple(float(x) for x in data["load_before"])
        load_after = tuple(float(x) for x in data["load_after"])
        if len(load_before) != 3 or len(load_after) != 3:
            raise ValueError("load_before and load_after must hold 3 load averages")
        return BenchReport(
            command=data["command"], date=data["date"], machine=data["machine"],
            load_before=(load_before[0], load_before[1], load_before[2]),
            load_after=(load_after[0], load_after[1], load_after[2]),
            pingpong=PingPong(int(ping["samples"]), int(ping["payload_bytes"]),
                              _dist_from(ping["one_hop_ms"])),
            sizes=sizes, paper=paper)
    except (KeyError, TypeError, ValueError, AttributeError) as err:
        raise ReportFormatError(f"{path}: malformed bench report: "
                                f"{type(err).__name__}: {err}") from err
