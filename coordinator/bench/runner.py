"""``safeform bench``: what a control step costs, against the number of robots N.

For every N it runs the real thing (a Zenoh router, the sim and N robot processes on loopback,
no injected faults) through ``coordinator.run.launcher.launch_run`` and measures, per control
step: wall time from the coordinator receiving tick k to it receiving the last of the N
controls of step k, ADMM rounds, the committed controls' optimality gap to the centralized QP
on the same recorded states (and that QP's solve time), the half-split filter's gap, and per
robot the CPU time, messages and bytes sent and received, and the peak resident memory of
every process.

N = 5 runs the paper's example 3; other N run a ring formation derived from
``scenarios/scale_20_formation.toml`` (same spacing, same proximity coupling with at most 6
coupled neighbours), so the work per robot is comparable across N.

It also measures the one-hop latency of the stack (two subprocesses ping-ponging 200-byte
payloads through the same router with the same asyncio hand-over as the robots), so each step
can be compared with its floor, ``rounds x one-hop latency + local solve time``.

Where the numbers come from:

- step wall time, controls, states, ``u_des``: the run's record (``coordinator.record.writer``);
- rounds and local solve time: the robots' telemetry (``rounds``, ``solve_time_s``);
- CPU time and peak RSS: ``/proc/<pid>/stat`` (utime + stime) and ``/proc/<pid>/status``
  (``VmHWM``) of every child, read at the tick that opens the measured window and at the
  last tick before the final one (the children are still alive then);
- messages and bytes: a subscriber in the bench's own router session counts every payload
  on the run's keys on the Zenoh thread (no decoding, no hand-over); "received" per robot is
  what the router delivers to it: its ticks plus the ADMM payloads on the keys it subscribes
  to.

Pure parts (statistics, floors, table rendering) are at the top and unit-tested; the rest is
IO. Benchmarks are never run as timed tests.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import datetime as dt_mod
import json
import math
import os
import platform
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from numpy.typing import NDArray

from agent.coupling import coupled_pairs
from agent.nominal import formation_neighbours
from agent.schedules import FormationSchedule
from coordinator.analysis.summary import json_safe
from coordinator.record.reader import LoadedRun, load_run
from coordinator.record.writer import RunRecorder
from coordinator.reference.central import (
    build_problem,
    joint_cost,
    optimality_gap,
    solve_central,
    solve_half_split,
)
from coordinator.run.launcher import (
    LaunchOptions,
    launch_run,
    open_coordinator_session,
    read_json_object,
    signals_handled,
)
from coordinator.run.monitor import PlainProgress
from protocol import keys
from protocol.messages import Tick
from protocol.scenario import Scenario, load_scenario, parse_scenario
from protocol.transport import ZenohEndpoint, client_config
from sim.options import Mode

FloatArray = NDArray[np.float64]

REPO_ROOT = Path(__file__).resolve().parents[2]
SCENARIO_DIR = REPO_ROOT / "scenarios"
PAPER_EX3 = SCENARIO_DIR / "paper_ex3_circle_to_triangle.toml"
FORMATION_TEMPLATE = SCENARIO_DIR / "scale_20_formation.toml"
PAPER_SCENARIOS = ("paper_ex1_rigid", "paper_ex2_scale_rotate", "paper_ex3_circle_to_triangle")
PAPER_ROBOTS = 5
DEFAULT_ROBOTS = (5, 10, 20, 50)
DEFAULT_STEPS = 200
# The first steps pay one-off costs (first factorisations, imports on first use, page faults):
# they are left out of every statistic and of the CPU window.
WARMUP_STEPS = 5
RING_SPACING_M = 1.2  # neighbour spacing of the scale_* rings (20 robots on radius 3.82 m)
TEMPLATE_RADIUS = "radius_m = 3.82"
PINGPONG_SAMPLES = 1000
PINGPONG_WARMUP = 50
PINGPONG_PAYLOAD_BYTES = 200
PINGPONG_GAP_S = 0.001  # between samples, so each is a fresh wake-up as in a real round
PINGPONG_TIMEOUT_S = 60.0
# Real time "keeps up" when at most this fraction of (step, robot) controls missed its tick.
KEEP_UP_HELD_FRACTION = 0.01
GAP_TARGET = 1e-3
CLK_TCK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100

# --------------------------------------------------------------------------- statistics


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


def parse_robot_counts(text: str) -> list[int]:
    """``"5,10,20,50"`` -> ``[5, 10, 20, 50]`` (each >= 2, no repeats, order kept)."""
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        if not part.isdigit() or int(part) < 2:
            raise ValueError(f"robot count {part!r} is not an integer >= 2")
        if int(part) in out:
            raise ValueError(f"robot count {part} given twice")
        out.append(int(part))
    if not out:
        raise ValueError("no robot counts given")
    return out


# --------------------------------------------------------------------------- results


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


# --------------------------------------------------------------------------- rendering


def _fmt(value: float, spec: str = ".2f") -> str:
    return format(value, spec) if math.isfinite(value) else "n/a"


def _dist(d: Distribution, spec: str = ".1f") -> str:
    """``median / p90 / p99 / max``."""
    return " / ".join(_fmt(x, spec) for x in (d.median, d.p90, d.p99, d.max))


def _mode_label(result: SizeResult) -> str:
    if result.mode == "realtime":
        if result.keeps_up:
            return "real time"
        return f"real time, **cannot keep up** ({100 * result.held_fraction:.0f}% held)"
    return "lock-step"


def render_table(results: Sequence[SizeResult], one_hop_ms: float) -> str:
    """The results as two markdown tables (timing and optimality; cost per robot)."""
    lines = [
        f"One-hop latency (median): {_fmt(one_hop_ms, '.3f')} ms. Step time is from the "
        "coordinator receiving a tick to it receiving the last committed control of that step. "
        "Floor = rounds x one-hop latency + the median robot's local solve time (all its "
        "OSQP solves of the step, commit included). CPU floor = the CPU time per step of every "
        "process of the run (robots, sim, coordinator with the router) added up, over the "
        "cores: the mean step time no schedule of that work can beat here.",
        "",
        "| N | mode | partners/robot | step ms median / p90 / p99 / max | step ms mean "
        "| rounds median (p90) | floor ms (median) | step/floor (median) "
        "| CPU floor ms | gap to central median / p90 | steps gap <= 1e-3 "
        "| half-split gap median | central QP ms solve / total |",
        "| ---: | --- | ---: | --- | ---: | --- | ---: | ---: | ---: | --- | ---: | ---: | --- |",
    ]
    for r in results:
        lines.append(
            f"| {r.n_robots} | {_mode_label(r)} | {_fmt(r.partners, '.1f')} | {_dist(r.step_ms)} "
            f"| {_fmt(r.step_ms.mean, '.1f')} "
            f"| {_fmt(r.rounds.median, '.0f')} ({_fmt(r.rounds.p90, '.0f')}) "
            f"| {_fmt(r.floor_ms.median)} | {_fmt(r.floor_ratio.median, '.1f')} "
            f"| {_fmt(r.cpu_floor_ms, '.1f')} "
            f"| {_fmt(r.optimality_gap.median, '.1e')} / {_fmt(r.optimality_gap.p90, '.1e')} "
            f"| {_fmt(100 * r.gap_within_target, '.1f')}% "
            f"| {_fmt(r.half_split_gap.median, '.2f')} "
            f"| {_fmt(r.central_solve_ms.median, '.2f')} / {_fmt(r.central_total_ms.median)} |")
    lines += [
        "",
        "| N | mode | CPU ms/robot/step (median, max; main thread) | msgs/robot/step out / in "
        "| bytes/robot/step out / in | ADMM msgs, bytes out | sim, coordinator CPU ms/step "
        "| peak RSS MiB robot (max) / sim / coordinator |",
        "| ---: | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in results:
        t = r.traffic
        lines.append(
            f"| {r.n_robots} | {_mode_label(r)} "
            f"| {_fmt(r.cpu_ms_per_robot_step.median)}, {_fmt(r.cpu_ms_per_robot_step.max)}; "
            f"{_fmt(r.main_thread_cpu_ms_per_robot_step.median)} "
            f"| {_fmt(t.msgs_out, '.1f')} / {_fmt(t.msgs_in, '.1f')} "
            f"| {_fmt(t.bytes_out, '.0f')} / {_fmt(t.bytes_in, '.0f')} "
            f"| {_fmt(t.admm_msgs_out, '.1f')}, {_fmt(t.admm_bytes_out, '.0f')} "
            f"| {_fmt(r.sim_cpu_ms_per_step)}, {_fmt(r.coordinator_cpu_ms_per_step)} "
            f"| {_fmt(r.peak_rss_mib_robot.median, '.0f')} "
            f"({_fmt(r.peak_rss_mib_robot.max, '.0f')}) / {_fmt(r.peak_rss_mib_sim, '.0f')} "
            f"/ {_fmt(r.peak_rss_mib_coordinator, '.0f')} |")
    return "\n".join(lines) + "\n"


def render_paper(checks: Sequence[PaperCheck]) -> str:
    lines = [
        "| scenario | steps | rounds median (p90, max) | gap median / p90 | steps gap <= 1e-3 |",
        "| --- | ---: | --- | --- | ---: |",
    ]
    for c in checks:
        lines.append(
            f"| {c.scenario} | {c.steps} | {_fmt(c.rounds.median, '.0f')} "
            f"({_fmt(c.rounds.p90, '.0f')}, {_fmt(c.rounds.max, '.0f')}) "
            f"| {_fmt(c.optimality_gap.median, '.1e')} / {_fmt(c.optimality_gap.p90, '.1e')} "
            f"| {_fmt(100 * c.gap_within_target, '.1f')}% |")
    return "\n".join(lines) + "\n"


def render_markdown(report: BenchReport) -> str:
    m = report.machine
    load_b = ", ".join(f"{x:.2f}" for x in report.load_before)
    load_a = ", ".join(f"{x:.2f}" for x in report.load_after)
    packages = ", ".join(f"{k} {v}" for k, v in m.get("packages", {}).items())
    out = [
        f"# safeform bench, {report.date}",
        "",
        f"- command: `{report.command}`",
        f"- machine: {m.get('nproc')} cores, {m.get('cpu_model')}, "
        f"{_fmt(float(m.get('ram_gib', math.nan)), '.1f')} GiB RAM, {m.get('os')}",
        f"- Python {m.get('python')}; {packages}",
        f"- load average (1, 5, 15 min) before: {load_b}; after: {load_a}",
        f"- one-hop latency: {report.pingpong.samples} samples of "
        f"{report.pingpong.payload_bytes} bytes, median / p90 / p99 / max "
        f"{_dist(report.pingpong.one_hop_ms, '.3f')} ms",
        "",
        render_table(report.sizes, report.pingpong.one_hop_ms.median),
    ]
    if report.paper:
        out += ["## Paper scenarios (warm-started ADMM, in-memory runner)", "",
                render_paper(report.paper)]
    return "\n".join(out)


# --------------------------------------------------------------------------- scenarios


def ring_radius_m(n_robots: int, spacing_m: float = RING_SPACING_M) -> float:
    """Radius of the regular N-gon whose neighbouring corners are ``spacing_m`` apart."""
    return spacing_m / (2.0 * math.sin(math.pi / n_robots))


def _set_duration(text: str, duration_s: float) -> str:
    # The top-level key comes first; a morph or ramp further down has its own duration_s.
    new, count = re.subn(r"(?m)^duration_s = .*$", f"duration_s = {duration_s!r}", text, count=1)
    if count != 1:
        raise ValueError("scenario template has no top-level duration_s")
    return new


def bench_scenario_text(n_robots: int, steps: int, *, ring: bool = False) -> str:
    """TOML of the scenario benchmarked with ``n_robots`` robots for ``steps`` steps: the
    paper's example 3 for 5 robots unless ``ring``, else the ring formation."""
    if n_robots == PAPER_ROBOTS and not ring:
        text = PAPER_EX3.read_text()
        dt_s = load_scenario(PAPER_EX3).dt_s
        return _set_duration(text, steps * dt_s)
    text = FORMATION_TEMPLATE.read_text()
    template = load_scenario(FORMATION_TEMPLATE)
    if TEMPLATE_RADIUS not in text:
        raise ValueError(f"{FORMATION_TEMPLATE} no longer has {TEMPLATE_RADIUS!r}")
    radius = round(ring_radius_m(n_robots), 3)
    text = text.replace(TEMPLATE_RADIUS, f"radius_m = {radius!r}")
    text = re.sub(r"(?m)^name = .*$", f'name = "bench_{n_robots}_formation"', text, count=1)
    text = re.sub(r"(?m)^description = .*$",
                  f'description = "{n_robots}-robot ring, proximity coupling (bench)"', text,
                  count=1)
    text = re.sub(r"(?m)^count = .*$", f"count = {n_robots}", text, count=1)
    text = re.sub(r"(?m)^seed = .*$", f"seed = {n_robots}", text, count=1)
    return _set_duration(text, steps * template.dt_s)


def write_bench_scenario(n_robots: int, steps: int, directory: Path, *,
                         ring: bool = False) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    text = bench_scenario_text(n_robots, steps, ring=ring)
    import tomllib  # local: only needed here, to validate what was written

    scenario = parse_scenario(tomllib.loads(text), f"bench scenario for {n_robots} robots")
    if scenario.n_robots != n_robots or scenario.steps != steps:
        raise ValueError(f"bench scenario has {scenario.n_robots} robots and {scenario.steps} "
                         f"steps, expected {n_robots} and {steps}")
    path = directory / f"bench_{n_robots:03d}{'_ring' if ring else ''}.toml"
    path.write_text(text)
    return path


def mean_partners(scenario: Scenario, p_m: FloatArray) -> float:
    """Mean over robots and ticks of the robots each shares rows with, replaying the
    proximity coupling (with its hysteresis) on the recorded positions as the robots did."""
    n = scenario.n_robots
    adj = formation_neighbours(scenario.formation_edges(), n)
    formation = np.zeros((n, n), dtype=bool)
    for i, nbrs in enumerate(adj):
        formation[i, list(nbrs)] = True
    previous = None
    counts: list[float] = []
    for k in range(len(p_m)):
        if not np.all(np.isfinite(p_m[k])):
            continue
        coupled = coupled_pairs(p_m[k], scenario.coupling, scenario.max_neighbours(), previous)
        previous = coupled
        counts.append(float(np.mean(np.sum(coupled | formation, axis=1))))
    return float(np.mean(counts)) if counts else math.nan


# --------------------------------------------------------------------------- /proc


@dataclass(frozen=True, slots=True)
class ProcSample:
    cpu_s: float  # user + system, every thread
    main_cpu_s: float  # the main thread only (Python's; the rest is Zenoh's runtime)
    peak_rss_kib: float  # VmHWM


def _stat_cpu_s(stat: str) -> float:
    # Fields after the command name, which is in parentheses and may contain spaces.
    fields = stat[stat.rindex(")") + 2:].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime, stime (fields 14, 15)


def read_proc_sample(pid: int) -> ProcSample | None:
    """CPU time and peak RSS of a live process (None once it is gone)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        main = Path(f"/proc/{pid}/task/{pid}/stat").read_text()
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    hwm = math.nan
    for line in status.splitlines():
        if line.startswith("VmHWM:"):
            hwm = float(line.split()[1])
    return ProcSample(_stat_cpu_s(stat), _stat_cpu_s(main), hwm)


def child_processes(parent: int | None = None) -> dict[str, int]:
    """This process's children by role: ``sim``, ``robot-<i>`` (from their command lines)."""
    parent = os.getpid() if parent is None else parent
    out: dict[str, int] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            argv = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if int(stat[stat.rindex(")") + 2:].split()[1]) != parent:
            continue
        args = [a.decode(errors="replace") for a in argv if a]
        if "-m" in args and "agent" in args and "--id" in args:
            out[f"robot-{args[args.index('--id') + 1]}"] = int(entry.name)
        elif "-m" in args and "sim" in args:
            out["sim"] = int(entry.name)
    return out


# --------------------------------------------------------------------------- traffic


class TrafficCounter:
    """Counts payloads and payload bytes per robot on the Zenoh threads of the bench's own
    session: nothing is decoded or handed over, so the run is not slowed down by it.

    ADMM keys may carry the destination (``robot/<src>/admm/<dst>``) or not
    (``robot/<src>/admm``, every other robot subscribes); "delivered" follows the routing.
    Counting only starts once ``start`` is called and stops at ``stop``.
    """

    def __init__(self, n_robots: int) -> None:
        n = n_robots
        self.n = n
        self._lock = threading.Lock()
        self._on = False
        self.admm_out = np.zeros((n, 2))  # msgs, bytes published by robot i
        self.admm_to = np.zeros((n, 2))  # msgs, bytes addressed (by key) to robot i
        self.admm_unaddressed = np.zeros((n, 2))  # published without a destination in the key
        self.other_out = np.zeros((n, 2))  # control + telemetry
        self.ticks = np.zeros(2)

    def start(self) -> None:
        with self._lock:
            self._on = True

    def stop(self) -> None:
        with self._lock:
            self._on = False

    def _add(self, table: FloatArray, row: int, size: int) -> None:
        with self._lock:
            if self._on and 0 <= row < self.n:
                table[row, 0] += 1
                table[row, 1] += size

    def declare(self, session: zenoh.Session, run: str) -> list[Any]:
        root = keys.run_root(run)

        def on_robot(sample: zenoh.Sample) -> None:
            parts = str(sample.key_expr)[len(root) + 1:].split("/")  # robot/<i>/<leaf>[/<dst>]
            size = len(sample.payload)
            if len(parts) < 3 or not parts[1].isdigit():
                return
            src = int(parts[1])
            if parts[2] == "admm":
                self._add(self.admm_out, src, size)
                if len(parts) == 4 and parts[3].isdigit():
                    self._add(self.admm_to, int(parts[3]), size)
                else:
                    self._add(self.admm_unaddressed, src, size)
            else:
                self._add(self.other_out, src, size)

        def on_tick(sample: zenoh.Sample) -> None:
            with self._lock:
                if self._on:
                    self.ticks[0] += 1
                    self.ticks[1] += len(sample.payload)

        return [session.declare_subscriber(f"{root}/robot/**", on_robot),
                session.declare_subscriber(keys.sim_tick(run), on_tick)]

    def per_robot(self, steps: int) -> Traffic:
        """Median over robots, per step."""
        if steps <= 0:
            nan = math.nan
            return Traffic(nan, nan, nan, nan, nan, nan)
        with self._lock:
            unaddressed = self.admm_unaddressed.sum(axis=0)
            # Without a destination in the key the router delivers every other robot's
            # ADMM payloads to each robot (its subscriber then drops the ones not for it).
            admm_in = self.admm_to + (unaddressed[None, :] - self.admm_unaddressed)
            msgs_out = self.admm_out[:, 0] + self.other_out[:, 0]
            bytes_out = self.admm_out[:, 1] + self.other_out[:, 1]
            msgs_in = admm_in[:, 0] + self.ticks[0]
            bytes_in = admm_in[:, 1] + self.ticks[1]
            return Traffic(
                msgs_out=float(np.median(msgs_out)) / steps,
                msgs_in=float(np.median(msgs_in)) / steps,
                bytes_out=float(np.median(bytes_out)) / steps,
                bytes_in=float(np.median(bytes_in)) / steps,
                admm_msgs_out=float(np.median(self.admm_out[:, 0])) / steps,
                admm_bytes_out=float(np.median(self.admm_out[:, 1])) / steps,
            )


# --------------------------------------------------------------------------- the recorder


class _WindowProbe:
    """Marks the measured window on the run's own ticks. At tick ``first`` it samples every
    child's /proc and starts the traffic counter; after that it samples again every
    ``every`` ticks and at tick ``last``, where it stops the counter. Each process's use is
    taken from its last sample: a run that falls behind may see its children leave before
    the coordinator gets round to tick ``last``."""

    def __init__(self, first: int, last: int, traffic: TrafficCounter, every: int = 10) -> None:
        self.first, self.last, self.every = first, last, every
        self.traffic = traffic
        self.start: dict[str, ProcSample] = {}
        self.latest: dict[str, tuple[int, ProcSample]] = {}
        self._seen: set[int] = set()

    @staticmethod
    def _sample() -> dict[str, ProcSample]:
        out: dict[str, ProcSample] = {}
        for name, pid in {**child_processes(), "coordinator": os.getpid()}.items():
            sample = read_proc_sample(pid)
            if sample is not None:
                out[name] = sample
        return out

    def on_tick(self, step: int) -> None:
        if step in self._seen or step < self.first or step > self.last:
            return  # a re-published tick, or outside the window
        self._seen.add(step)
        if step == self.first:
            self.start = self._sample()
            self.traffic.start()
            return
        if step == self.last:
            self.traffic.stop()
        elif (step - self.first) % self.every:
            return
        for name, sample in self._sample().items():
            self.latest[name] = (step, sample)

    def usage(self) -> dict[str, ProcessUse]:
        """Per process: CPU time per step over its sampled window, and its peak RSS."""
        out: dict[str, ProcessUse] = {}
        for name, (step, end) in self.latest.items():
            start = self.start.get(name)
            if start is not None and step > self.first:
                steps = step - self.first
                out[name] = ProcessUse((end.cpu_s - start.cpu_s) / steps,
                                       (end.main_cpu_s - start.main_cpu_s) / steps,
                                       end.peak_rss_kib / 1024.0)
        return out


class BenchRecorder(RunRecorder):
    """``RunRecorder`` that also drives the window probe from its ticks."""

    probe: _WindowProbe | None = None

    def on_tick(self, tick: Tick, t_recv_ns: int) -> None:
        super().on_tick(tick, t_recv_ns)
        if self.probe is not None:
            self.probe.on_tick(tick.step)


# --------------------------------------------------------------------------- analysis


@dataclass(frozen=True, slots=True)
class StepComparison:
    gap: FloatArray
    half_split_gap: FloatArray
    central_solve_ms: FloatArray
    central_total_ms: FloatArray


def compare_with_central(run: LoadedRun, steps: Sequence[int]) -> StepComparison:
    """For each of ``steps``: the committed joint control's gap to the centralized QP on the
    recorded state and ``u_des``, the half split's gap, and the central QP's times."""
    sc = run.scenario
    schedule = FormationSchedule(sc)
    weight = sc.safety.formation_slack_weight
    n = len(steps)
    gap, half, solve_ms, total_ms = (np.full(n, np.nan) for _ in range(4))
    for idx, k in enumerate(steps):
        if not (np.all(np.isfinite(run.p[k])) and np.all(np.isfinite(run.u_des[k]))
                and np.all(np.isfinite(run.u_committed[k]))):
            continue
        t0 = time.perf_counter()
        problem = build_problem(sc, float(run.t[k]), run.p[k], run.v[k], schedule, run.u_des[k])
        central = solve_central(sc, problem)
        total_ms[idx] = (time.perf_counter() - t0) * 1e3
        solve_ms[idx] = central.solve_time_s * 1e3
        if not central.feasible:
            continue
        gap[idx] = optimality_gap(joint_cost(run.u_committed[k], problem, weight), central.cost)
        half[idx] = optimality_gap(solve_half_split(sc, problem).cost, central.cost)
    return StepComparison(gap, half, solve_ms, total_ms)


def analyse_run(run: LoadedRun, *, mode: str, one_hop_ms: float, usage: dict[str, ProcessUse],
                traffic: Traffic, sim_stats: dict[str, Any], summary: dict[str, Any],
                first: int, last: int, completed: bool, exit_reason: str,
                wall_time_s: float, run_dir: Path) -> SizeResult:
    sc = run.scenario
    n = sc.n_robots
    window = list(range(first, min(last, run.n_steps)))
    k = np.asarray(window, dtype=np.int64)
    step_ms = run.step_latency_ms[k] if k.size else np.zeros(0)
    rounds = np.nanmax(run.rounds[k], axis=1) if k.size else np.zeros(0)
    # The median robot's solve time, not the slowest one's: with N processes on 2 cores the
    # slowest is usually one that was preempted mid-solve, which says nothing about a floor.
    solve_ms = np.nanmedian(run.solve_time_s[k], axis=1) * 1e3 if k.size else np.zeros(0)
    floor = floor_ms(rounds, one_hop_ms, solve_ms)
    comparison = compare_with_central(run, window)
    gaps = comparison.gap[np.isfinite(comparison.gap)]
    within = float(np.mean(gaps <= GAP_TARGET)) if gaps.size else math.nan
    robots = [usage[f"robot-{i}"] for i in range(n) if f"robot-{i}" in usage]
    held = sim_stats.get("held")
    held_fraction = (float(held) / (sc.steps * n)) if isinstance(held, int) and sc.steps else 0.0
    keeps_up = mode != "realtime" or held_fraction <= KEEP_UP_HELD_FRACTION

    def proc(name: str) -> ProcessUse | None:
        return usage.get(name)

    sim_use, coord_use = proc("sim"), proc("coordinator")
    cpu_total_s = sum(u.cpu_s_per_step for u in usage.values())
    cores = os.cpu_count() or 1
    cpu_floor = cpu_total_s * 1e3 / cores if usage else math.nan
    collisions = summary.get("collisions")
    min_d = summary.get("min_pair_distance_m")
    return SizeResult(
        n_robots=n, mode=mode, scenario=sc.name, steps=sc.steps, measured_steps=len(window),
        completed=completed, exit_reason=exit_reason, keeps_up=keeps_up,
        held_fraction=held_fraction, partners=mean_partners(sc, run.p[k] if k.size else run.p),
        step_ms=Distribution.of(step_ms), rounds=Distribution.of(rounds),
        local_solve_ms=Distribution.of(solve_ms), floor_ms=Distribution.of(floor),
        floor_ratio=Distribution.of(floor_ratio(step_ms, floor)),
        optimality_gap=Distribution.of(comparison.gap), gap_within_target=within,
        half_split_gap=Distribution.of(comparison.half_split_gap),
        central_solve_ms=Distribution.of(comparison.central_solve_ms),
        central_total_ms=Distribution.of(comparison.central_total_ms),
        cpu_ms_per_robot_step=Distribution.of([u.cpu_s_per_step * 1e3 for u in robots]),
        main_thread_cpu_ms_per_robot_step=Distribution.of(
            [u.main_cpu_s_per_step * 1e3 for u in robots]),
        sim_cpu_ms_per_step=sim_use.cpu_s_per_step * 1e3 if sim_use else math.nan,
        coordinator_cpu_ms_per_step=(coord_use.cpu_s_per_step * 1e3 if coord_use
                                     else math.nan),
        cpu_floor_ms=cpu_floor,
        traffic=traffic,
        peak_rss_mib_robot=Distribution.of([u.peak_rss_mib for u in robots]),
        peak_rss_mib_sim=sim_use.peak_rss_mib if sim_use else math.nan,
        peak_rss_mib_coordinator=coord_use.peak_rss_mib if coord_use else math.nan,
        collisions=int(collisions) if isinstance(collisions, int) else -1,
        min_pair_distance_m=float(min_d) if isinstance(min_d, int | float) else math.nan,
        wall_time_s=wall_time_s, run_dir=str(run_dir),
    )


# --------------------------------------------------------------------------- running


@dataclass(frozen=True, slots=True)
class BenchOptions:
    robots: tuple[int, ...] = DEFAULT_ROBOTS
    steps: int = DEFAULT_STEPS
    out_dir: Path = Path("bench")
    modes: tuple[Mode, ...] = ("realtime",)
    lockstep_fallback: bool = True  # also run lock-step where real time cannot keep up
    pingpong_samples: int = PINGPONG_SAMPLES
    paper_check: bool = True
    ring: bool = False  # every N runs the ring formation (5 robots too)
    command: str = "safeform bench"


async def run_size(n_robots: int, mode: Mode, options: BenchOptions, router: str,
                   session: zenoh.Session, one_hop_ms: float,
                   interrupt: asyncio.Event) -> SizeResult:
    scenario_path = write_bench_scenario(n_robots, options.steps, options.out_dir / "scenarios",
                                         ring=options.ring)
    scenario = load_scenario(scenario_path)
    name = f"n{n_robots:03d}-{mode}"
    run_dir = options.out_dir / "runs" / name
    run_id = f"bench-{name}-{os.getpid()}"
    first = min(WARMUP_STEPS, max(scenario.steps - 2, 0))
    last = scenario.steps - 1
    traffic = TrafficCounter(n_robots)
    declared = traffic.declare(session, run_id)
    probe = _WindowProbe(first, last, traffic)

    def factory(out_dir: Path, eff: Scenario, **kwargs: Any) -> BenchRecorder:
        recorder = BenchRecorder(out_dir, eff, **kwargs)
        recorder.probe = probe
        return recorder

    # The summary skips its per-step QP re-solves: the bench solves them itself, timed, on
    # the same recorded states.
    launch = LaunchOptions(scenario_path=scenario_path, out_dir=run_dir, run_id=run_id,
                           mode=mode, router=router, summary_gaps=False)
    try:
        outcome = await launch_run(launch, scenario, PlainProgress(sys.stderr),
                                   recorder_factory=factory, interrupt=interrupt)
    finally:
        for sub in declared:
            with contextlib.suppress(zenoh.ZError):
                sub.undeclare()
    run = load_run(run_dir)
    measured = max(last - first, 1)
    return analyse_run(
        run, mode=mode, one_hop_ms=one_hop_ms, usage=probe.usage(),
        traffic=traffic.per_robot(measured),
        sim_stats=read_json_object(run_dir / "logs" / "sim-stats.json") or {},
        summary=dict(outcome.summary), first=first, last=last, completed=outcome.completed,
        exit_reason=outcome.exit_reason, wall_time_s=outcome.wall_time_s, run_dir=run_dir)


async def measure_pingpong(router: str, samples: int, log_dir: Path) -> PingPong:
    """Start a pong and a ping process on ``router``; the ping writes its samples (ms)."""
    log_dir.mkdir(parents=True, exist_ok=True)
    out = log_dir / "pingpong.json"
    out.unlink(missing_ok=True)
    prefix = f"bench-pingpong-{os.getpid()}"
    procs: list[asyncio.subprocess.Process] = []
    logs = []
    try:
        for role in ("pong", "ping"):
            log = open(log_dir / f"pingpong-{role}.log", "wb")  # noqa: SIM115 - closed below
            logs.append(log)
            procs.append(await asyncio.create_subprocess_exec(
                sys.executable, "-m", "coordinator.bench.runner", "pingpong", "--role", role,
                "--connect", router, "--prefix", prefix, "--samples", str(samples),
                "--out", str(out), stdin=asyncio.subprocess.DEVNULL, stdout=log,
                stderr=asyncio.subprocess.STDOUT))
        await asyncio.wait_for(procs[1].wait(), PINGPONG_TIMEOUT_S)
    finally:
        for proc in procs:
            if proc.returncode is None:
                with contextlib.suppress(ProcessLookupError):
                    proc.send_signal(signal.SIGTERM)
                try:
                    await asyncio.wait_for(proc.wait(), 5.0)
                except TimeoutError:
                    proc.kill()
                    await proc.wait()
        for log in logs:
            log.close()
    data = read_json_object(out) or {}
    rtt = np.asarray(data.get("rtt_ms", []), dtype=np.float64)
    if rtt.size == 0:
        raise RuntimeError(f"ping-pong measured nothing; see {log_dir}/pingpong-*.log")
    return PingPong(int(rtt.size), int(data.get("payload_bytes", PINGPONG_PAYLOAD_BYTES)),
                    Distribution.of(rtt / 2.0))


def paper_check(name: str) -> PaperCheck:
    """Rounds and gap of the warm-started ADMM on a paper scenario (in-memory runner)."""
    from coordinator.analysis.summary import step_comparisons
    from coordinator.reference.inmemory import run_inmemory

    scenario = load_scenario(SCENARIO_DIR / f"{name}.toml")
    record = run_inmemory(scenario)
    _, gap, _ = step_comparisons(scenario, np.asarray(record.t, dtype=np.float64), record.p,
                                 record.v, record.u, record.u_des)
    rounds = np.nanmax(np.asarray(record.rounds, dtype=np.float64), axis=1)
    finite = gap[np.isfinite(gap)]
    within = float(np.mean(finite <= GAP_TARGET)) if finite.size else math.nan
    return PaperCheck(name, scenario.steps, Distribution.of(rounds), Distribution.of(gap),
                      within)


def load_average() -> tuple[float, float, float]:
    try:
        return os.getloadavg()
    except OSError:
        return (math.nan, math.nan, math.nan)


def machine_info() -> dict[str, Any]:
    cpu_model = "unknown"
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu_model = line.split(":", 1)[1].strip()
                break
    ram_gib = math.nan
    with contextlib.suppress(OSError, ValueError, IndexError):
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                ram_gib = float(line.split()[1]) / 1024.0 ** 2
    packages: dict[str, str] = {}
    for dist in ("eclipse-zenoh", "osqp", "numpy", "scipy", "msgpack", "pydantic"):
        with contextlib.suppress(metadata.PackageNotFoundError):
            packages[dist] = metadata.version(dist)
    return {"nproc": os.cpu_count(), "cpu_model": cpu_model, "ram_gib": ram_gib,
            "python": platform.python_version(), "os": platform.platform(),
            "packages": packages, "commit": git_commit()}


async def run_bench(options: BenchOptions, interrupt: asyncio.Event) -> BenchReport:
    loop = asyncio.get_running_loop()
    load_before = load_average()
    # One router for everything: the ping-pong and every run use the same setup.
    endpoint, router = open_coordinator_session(None, loop)
    try:
        pingpong = await measure_pingpong(router, options.pingpong_samples,
                                          options.out_dir / "logs")
        one_hop = pingpong.one_hop_ms.median
        print(f"one-hop latency: median {one_hop:.3f} ms", file=sys.stderr)
        report = BenchReport(command=options.command,
                             date=dt_mod.datetime.now().astimezone().isoformat(timespec="seconds"),
                             machine=machine_info(), load_before=load_before,
                             load_after=load_before, pingpong=pingpong)
        for n in options.robots:
            for mode in options.modes:
                if interrupt.is_set():
                    break
                result = await run_size(n, mode, options, router, endpoint.session, one_hop,
                                        interrupt)
                report.sizes.append(result)
                _progress(result)
                if mode == "realtime" and not result.keeps_up and options.lockstep_fallback \
                        and "lockstep" not in options.modes and not interrupt.is_set():
                    fallback = await run_size(n, "lockstep", options, router,
                                              endpoint.session, one_hop, interrupt)
                    report.sizes.append(fallback)
                    _progress(fallback)
    finally:
        endpoint.close()
    if options.paper_check and not interrupt.is_set():
        report.paper = [paper_check(name) for name in PAPER_SCENARIOS]
    report.load_after = load_average()
    return report


def _progress(result: SizeResult) -> None:
    print(f"N={result.n_robots} {result.mode}: step median {result.step_ms.median:.2f} ms, "
          f"p99 {result.step_ms.p99:.2f} ms, rounds median {result.rounds.median:.0f}, "
          f"CPU/robot/step {result.cpu_ms_per_robot_step.median:.2f} ms, "
          f"{'keeps up' if result.keeps_up else 'cannot keep up'}", file=sys.stderr)


def write_outputs(report: BenchReport, out_dir: Path) -> tuple[Path, Path]:
    """``bench.json`` and ``bench.md`` in ``out_dir``; a plot if there is more than one N."""
    out_dir.mkdir(parents=True, exist_ok=True)
    json_path = out_dir / "bench.json"
    md_path = out_dir / "bench.md"
    json_path.write_text(json.dumps(report.to_json(), indent=2, allow_nan=False) + "\n")
    md_path.write_text(render_markdown(report))
    if len({r.n_robots for r in report.sizes}) > 1:
        plot(report, out_dir / "bench.png")
    return json_path, md_path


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


def plot(report: BenchReport, path: Path) -> None:
    """Step time (median, p99) and per-robot cost (CPU, bytes) against N."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_t, ax_c) = plt.subplots(1, 2, figsize=(11, 4.2))
    for mode, marker in (("realtime", "o"), ("lockstep", "s")):
        rs = sorted((r for r in report.sizes if r.mode == mode), key=lambda r: r.n_robots)
        if not rs:
            continue
        ns = [r.n_robots for r in rs]
        label = "real time" if mode == "realtime" else "lock-step"
        ax_t.plot(ns, [r.step_ms.median for r in rs], marker=marker, label=f"{label} median")
        ax_t.plot(ns, [r.step_ms.p99 for r in rs], marker=marker, linestyle="--",
                  label=f"{label} p99")
        ax_t.plot(ns, [r.floor_ms.median for r in rs], marker=marker, linestyle=":",
                  label=f"{label} latency floor (median)")
        ax_t.plot(ns, [r.cpu_floor_ms for r in rs], marker=marker, linestyle="-.",
                  label=f"{label} CPU floor (mean)")
        ax_c.plot(ns, [r.cpu_ms_per_robot_step.median for r in rs], marker=marker,
                  label=f"CPU ms ({label})")
    # Traffic of the mode that runs every round of every step: lock-step when it ran (a real
    # time run that falls behind skips rounds and so sends less).
    traffic_mode = "lockstep" if any(r.mode == "lockstep" for r in report.sizes) else "realtime"
    rs = sorted((r for r in report.sizes if r.mode == traffic_mode), key=lambda r: r.n_robots)
    if rs:
        ns = [r.n_robots for r in rs]
        label = "real time" if traffic_mode == "realtime" else "lock-step"
        ax_b = ax_c.twinx()
        ax_b.plot(ns, [r.traffic.bytes_out / 1024.0 for r in rs], marker="^", color="C3",
                  linestyle="--", label=f"KiB out ({label})")
        ax_b.plot(ns, [r.traffic.bytes_in / 1024.0 for r in rs], marker="v", color="C4",
                  linestyle="--", label=f"KiB in ({label})")
        ax_b.set_ylabel("KiB per robot per step (dashed)")
        ax_b.set_ylim(bottom=0)
        ax_b.legend(loc="upper right", fontsize=8)
    ax_t.set_xlabel("robots N")
    ax_t.set_ylabel("step time, ms (tick to last control)")
    ax_t.set_yscale("log")
    ax_t.grid(True, which="both", alpha=0.3)
    ax_t.legend(fontsize=8)
    ax_c.set_xlabel("robots N")
    ax_c.set_ylabel("CPU ms per robot per step")
    ax_c.set_ylim(bottom=0)
    ax_c.grid(True, alpha=0.3)
    ax_c.legend(loc="upper left", fontsize=8)
    fig.suptitle("safeform bench: step time and per-robot cost against N")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def bench_main(options: BenchOptions) -> BenchReport:
    """Run the bench with SIGINT/SIGTERM stopping the current run cleanly."""

    async def main() -> BenchReport:
        interrupt = asyncio.Event()
        with signals_handled(lambda _name: interrupt.set()):
            return await run_bench(options, interrupt)

    report = asyncio.run(main())
    write_outputs(report, options.out_dir)
    return report


def bench_command(robots: str, steps: int, out_dir: Path, mode: Mode, paper: bool,
                  ring: bool = False) -> int:
    """``safeform bench``: 0 when every run completed without a collision, 1 otherwise,
    2 for bad options, 130 when interrupted."""
    try:
        counts = parse_robot_counts(robots)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    command = " ".join(["safeform bench", f"--robots {','.join(map(str, counts))}",
                        f"--steps {steps}", f"--out {out_dir}", f"--mode {mode}",
                        "--paper" if paper else "--no-paper", *(["--ring"] if ring else [])])
    options = BenchOptions(robots=tuple(counts), steps=steps, out_dir=out_dir, modes=(mode,),
                           paper_check=paper, ring=ring, command=command)
    report = bench_main(options)
    print(render_markdown(report))
    print(f"wrote {out_dir / 'bench.json'} and {out_dir / 'bench.md'}", file=sys.stderr)
    if len(report.sizes) < len(counts):
        return 130
    ok = all(r.completed and r.collisions == 0 for r in report.sizes)
    return 0 if ok else 1


# --------------------------------------------------------------------------- ping-pong child


async def _pingpong(role: str, connect: str, prefix: str, samples: int, out: Path) -> int:
    """One side of the latency probe. Both sides use ``ZenohEndpoint`` (Zenoh thread ->
    ``call_soon_threadsafe`` -> handler on the loop), exactly the path a robot's ADMM message
    takes, so the measured hop is the floor of one ADMM exchange."""
    loop = asyncio.get_running_loop()
    endpoint = ZenohEndpoint.open(client_config(connect), loop)
    try:
        ping_key, pong_key = f"{prefix}/ping", f"{prefix}/pong"
        if role == "pong":
            pub = endpoint.publisher(pong_key)
            done = asyncio.Event()

            def echo(payload: bytes) -> None:
                if payload == b"stop":
                    done.set()
                pub.put(payload)

            endpoint.subscribe(ping_key, echo)
            endpoint.declare_token(f"{prefix}/@alive/pong")
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(done.wait(), PINGPONG_TIMEOUT_S)
            return 0
        pub = endpoint.publisher(ping_key)
        replies: asyncio.Queue[float] = asyncio.Queue()
        endpoint.subscribe(pong_key, lambda _payload: replies.put_nowait(time.perf_counter()))
        ready = asyncio.Event()
        endpoint.watch_liveliness(f"{prefix}/@alive/*",
                                  lambda _key, alive: ready.set() if alive else None)
        await asyncio.wait_for(ready.wait(), PINGPONG_TIMEOUT_S)
        payload = bytes(PINGPONG_PAYLOAD_BYTES)
        # The pong's subscription may be routed a moment after its token: retry until the
        # first echo comes back.
        while True:
            pub.put(payload)
            try:
                await asyncio.wait_for(replies.get(), 0.2)
                break
            except TimeoutError:
                continue
        rtt_ms: list[float] = []
        for i in range(PINGPONG_WARMUP + samples):
            t0 = time.perf_counter()
            pub.put(payload)
            t1 = await asyncio.wait_for(replies.get(), 5.0)
            if i >= PINGPONG_WARMUP:
                rtt_ms.append((t1 - t0) * 1e3)
            await asyncio.sleep(PINGPONG_GAP_S)
        pub.put(b"stop")
        out.write_text(json.dumps({"rtt_ms": rtt_ms, "payload_bytes": len(payload)}) + "\n")
        await asyncio.sleep(0.05)  # let the stop go out before the session closes
        return 0
    finally:
        endpoint.close()


def _child_main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m coordinator.bench.runner")
    sub = parser.add_subparsers(dest="command", required=True)
    pp = sub.add_parser("pingpong", help="one side of the one-hop latency probe")
    pp.add_argument("--role", choices=("ping", "pong"), required=True)
    pp.add_argument("--connect", required=True)
    pp.add_argument("--prefix", required=True)
    pp.add_argument("--samples", type=int, default=PINGPONG_SAMPLES)
    pp.add_argument("--out", type=Path, required=True)
    ns = parser.parse_args(argv)
    return asyncio.run(_pingpong(ns.role, ns.connect, ns.prefix, ns.samples, ns.out))


def git_commit() -> str:
    """The checked-out commit (read only), with "+changes" when the tree differs."""
    try:
        return subprocess.run(["git", "-C", str(REPO_ROOT), "rev-parse", "--short", "HEAD"],
                              capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


if __name__ == "__main__":
    sys.exit(_child_main(sys.argv[1:]))

