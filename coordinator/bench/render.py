"""``bench.md``: the bench's results as markdown tables, and the files it writes."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path

from coordinator.analysis.numbers import Distribution, fmt
from coordinator.bench.plots import plot
from coordinator.bench.results import BenchReport, PaperCheck, SizeResult
from coordinator.bench.targets import (
    BASE_ROBOTS,
    TargetResult,
    derived_json,
    evaluate_targets,
    report_ratios,
)


def _dist(d: Distribution, spec: str = ".1f") -> str:
    """``median / p90 / p99 / max``."""
    return " / ".join(fmt(x, spec) for x in (d.median, d.p90, d.p99, d.max))


def _mode_label(result: SizeResult) -> str:
    label = _clock_label(result)
    if result.robots_per_process > 1:
        label += f", {result.robots_per_process} robots a process"
    return label


def _clock_label(result: SizeResult) -> str:
    if result.mode == "realtime":
        if result.keeps_up:
            return "real time"
        return (f"real time, **cannot keep up** ({fmt(100 * result.missed_fraction, '.0f')}% "
                f"missed: {fmt(100 * result.held_fraction, '.0f')}% held, "
                f"{fmt(100 * result.braked_fraction, '.0f')}% braked)")
    if result.reference:
        return f"lock-step, {BASE_ROBOTS}-robot ring reference"
    return "lock-step"


def render_table(results: Sequence[SizeResult], one_hop_ms: float) -> str:
    """The results as two markdown tables (timing and optimality; cost per robot)."""
    lines = [
        f"One-hop latency (median): {fmt(one_hop_ms, '.3f')} ms. Step time is from the "
        "coordinator receiving a tick to it receiving the last committed control of that step. "
        "Floor = rounds x one-hop latency + the median robot's local solve time (all its "
        "OSQP solves of the step, commit included). CPU floor = the CPU time per step of every "
        "process of the run (robots, sim, coordinator, the router) added up, over the "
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
            f"| {r.n_robots} | {_mode_label(r)} | {fmt(r.partners, '.1f')} | {_dist(r.step_ms)} "
            f"| {fmt(r.step_ms.mean, '.1f')} "
            f"| {fmt(r.rounds.median, '.0f')} ({fmt(r.rounds.p90, '.0f')}) "
            f"| {fmt(r.floor_ms.median)} | {fmt(r.floor_ratio.median, '.1f')} "
            f"| {fmt(r.cpu_floor_ms, '.1f')} "
            f"| {fmt(r.optimality_gap.median, '.1e')} / {fmt(r.optimality_gap.p90, '.1e')} "
            f"| {fmt(100 * r.gap_within_target, '.1f')}% "
            f"| {fmt(r.half_split_gap.median, '.2f')} "
            f"| {fmt(r.central_solve_ms.median, '.2f')} / {fmt(r.central_total_ms.median)} |")
    lines += [
        "",
        "| N | mode | CPU ms/robot/step (median, max; main thread) | msgs/robot/step out / in "
        "| states in/robot/step | bytes/robot/step out / in | ADMM msgs, bytes out "
        "| sim, coordinator (main thread), router CPU ms/step "
        "| peak RSS MiB robot (max) / sim / coordinator |",
        "| ---: | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in results:
        t = r.traffic
        lines.append(
            f"| {r.n_robots} | {_mode_label(r)} "
            f"| {fmt(r.cpu_ms_per_robot_step.median)}, {fmt(r.cpu_ms_per_robot_step.max)}; "
            f"{fmt(r.main_thread_cpu_ms_per_robot_step.median)} "
            f"| {fmt(t.msgs_out, '.1f')} / {fmt(t.msgs_in, '.1f')} "
            f"| {fmt(t.states_in, '.1f')} "
            f"| {fmt(t.bytes_out, '.0f')} / {fmt(t.bytes_in, '.0f')} "
            f"| {fmt(t.admm_msgs_out, '.1f')}, {fmt(t.admm_bytes_out, '.0f')} "
            f"| {fmt(r.sim_cpu_ms_per_step)}, {fmt(r.coordinator_cpu_ms_per_step)} "
            f"({fmt(r.coordinator_main_cpu_ms_per_step)}), {fmt(r.router_cpu_ms_per_step)} "
            f"| {fmt(r.peak_rss_mib_robot.median, '.0f')} "
            f"({fmt(r.peak_rss_mib_robot.max, '.0f')}) / {fmt(r.peak_rss_mib_sim, '.0f')} "
            f"/ {fmt(r.peak_rss_mib_coordinator, '.0f')} |")
    return "\n".join(lines) + "\n"


def _times(value: float) -> str:
    return "n/a" if not math.isfinite(value) else f"{value:.2f}x"


def render_ratios(results: Sequence[SizeResult]) -> str:
    """Per run: the target ratios, what they divide, and the machine's load around it."""
    lines = [
        "IO overhead = a robot's CPU per step (median over robots) / the in-memory runner's "
        "CPU per robot-step (`coordinator.reference.inmemory`, its run loop only, in a "
        "process of its own) on the same scenario, clock mode and steps; the coordinator's "
        "CPU per step is given in the same unit. \"vs 5\" divides a ring lock-step run's "
        f"per-robot figure by the {BASE_ROBOTS}-robot ring lock-step run of this bench "
        "(example 3 is not compared with a ring). Missed: real-time (step, robot) pairs "
        "without a fresh control of the robot's own, held (its previous one went on acting) "
        "or braked by the sim (none within the age cap). Load: the 1-minute load average at "
        "the run's start and end (the in-memory run's in brackets).",
        "",
        "| N | mode | workload | CPU ms/robot/step distributed / in-memory "
        "| rounds/robot/step distributed / in-memory | IO overhead "
        "| coordinator CPU/step, in-memory robot-steps | step/floor (median) "
        "| CPU/robot/step vs 5 (ring) | bytes in/robot/step vs 5 (ring) | missed % "
        "| load 1 min start / end (in-memory) |",
        "| ---: | --- | --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | --- |",
    ]
    for r, q in zip(results, report_ratios(results), strict=True):
        im = r.inmemory
        lines.append(
            f"| {r.n_robots} | {_mode_label(r)} | {r.workload} "
            f"| {fmt(r.cpu_ms_per_robot_step.median)} / {fmt(im.cpu_ms_per_robot_step)} "
            f"| {fmt(r.robot_rounds_mean)} / {fmt(im.rounds_mean)} "
            f"| {_times(q.io_overhead)} | {fmt(q.coordinator_cpu_in_robot_steps, '.1f')} "
            f"| {fmt(q.step_over_floor, '.1f')} | {_times(q.cpu_per_robot_vs_5)} "
            f"| {_times(q.bytes_in_per_robot_vs_5)} | {fmt(q.missed_percent, '.1f')} "
            f"| {fmt(r.load_1min_start)} / {fmt(r.load_1min_end)} "
            f"({fmt(im.load_1min_start)} / {fmt(im.load_1min_end)}) |")
    return "\n".join(lines) + "\n"


def _target_value(t: TargetResult) -> str:
    if not math.isfinite(t.measured):
        return t.source
    return f"{_with_unit(t.measured, t.unit, '.2f')} ({t.source})"


def _with_unit(value: float, unit: str, spec: str) -> str:
    if unit == "x":
        return f"{value:{spec}}x"
    if unit == "rounds":
        return f"{value:{spec}} rounds"
    return f"{value:{'.1f' if spec != 'g' else 'g'}} %"


def render_targets(targets: Sequence[TargetResult]) -> str:
    """The issue's targets against this bench: figure, measured, target, met?"""
    lines = ["| figure | measured | target | met? |", "| --- | --- | --- | --- |"]
    for t in targets:
        limit = f"<= {_with_unit(t.limit, t.unit, 'g')}"
        met = "n/a" if t.met is None else ("yes" if t.met else "**no**")
        lines.append(f"| {t.figure} | {_target_value(t)} | {limit} | {met} |")
    return "\n".join(lines) + "\n"


def render_paper(checks: Sequence[PaperCheck]) -> str:
    lines = [
        "| scenario | steps | rounds median (p90, max) | gap median / p90 | steps gap <= 1e-3 |",
        "| --- | ---: | --- | --- | ---: |",
    ]
    for c in checks:
        lines.append(
            f"| {c.scenario} | {c.steps} | {fmt(c.rounds.median, '.0f')} "
            f"({fmt(c.rounds.p90, '.0f')}, {fmt(c.rounds.max, '.0f')}) "
            f"| {fmt(c.optimality_gap.median, '.1e')} / {fmt(c.optimality_gap.p90, '.1e')} "
            f"| {fmt(100 * c.gap_within_target, '.1f')}% |")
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
        f"{fmt(float(m.get('ram_gib', math.nan)), '.1f')} GiB RAM, {m.get('os')}",
        f"- Python {m.get('python')}; {packages}",
        f"- load average (1, 5, 15 min) before: {load_b}; after: {load_a}",
        f"- one-hop latency: {report.pingpong.samples} samples of "
        f"{report.pingpong.payload_bytes} bytes, median / p90 / p99 / max "
        f"{_dist(report.pingpong.one_hop_ms, '.3f')} ms",
        "",
        "## Targets (ratios within this run)",
        "",
        render_targets(evaluate_targets(report.sizes)),
        render_ratios(report.sizes),
        "## Runs",
        "",
        render_table(report.sizes, report.pingpong.one_hop_ms.median),
    ]
    if report.paper:
        out += ["## Paper scenarios (warm-started ADMM, in-memory runner)", "",
                render_paper(report.paper)]
    return "\n".join(out)


def write_outputs(report: BenchReport, out_dir: Path) -> tuple[Path, Path]:
    """``bench.json`` and ``bench.md`` in ``out_dir``; a plot if there is more than one N."""
    out_dir.mkdir(parents=True, exist_ok=True)
    json_path = out_dir / "bench.json"
    md_path = out_dir / "bench.md"
    data = {**report.to_json(), **derived_json(report)}
    json_path.write_text(json.dumps(data, indent=2, allow_nan=False) + "\n")
    md_path.write_text(render_markdown(report))
    if len({r.n_robots for r in report.sizes}) > 1:
        plot(report, out_dir / "bench.png")
    return json_path, md_path
