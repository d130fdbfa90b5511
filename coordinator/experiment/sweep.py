"""``safeform experiment``: sweep a latency x drop-rate grid with real processes.

One ``safeform run`` equivalent (``coordinator.run.launcher.launch_run``: the embedded router, the
sim and one process per robot) per cell and seed, one after the other (the runs are timed by
the wall clock in real-time mode; running two at once would make them share the CPU and
measure each other). Seeds are ``first_seed .. first_seed + seeds - 1`` (the channel model's
seed; ``first_seed`` 0 by default), so a cell's drops are the same in every sweep and a sweep
can be extended with more seeds later.

Outputs in ``out_dir``:

- ``<cell>/seed<k>/``: each run's directory (``run.mcap``, ``summary.json``, logs, and the
  report unless ``report=False``); ``<cell>`` is ``lat<latency>_drop<p>``.
- ``experiment.csv``: one row per run (``RUN_FIELDS``).
- ``experiment.md``: one row per cell, aggregated over the seeds (``aggregate``): the
  smallest minimum distance, the total collisions, means of the final goal and formation
  errors, of the median ADMM rounds, optimality gap and step latency, of the fallback and
  brake steps and of the sim's held and stale (held beyond their age bound) controls, the
  worst p99 step latency and the largest age bound a tick carried.
- ``experiment.png``: heat maps of the minimum distance and the collisions over the grid.

Pure parts (list parsing, rows, aggregation, tables) take and return plain data; only
``run_experiment`` starts processes and ``write_outputs`` / ``heatmap`` write files.
"""

from __future__ import annotations

import asyncio
import csv
import math
import os
import re
import statistics
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from coordinator.analysis.figures import new_figure, save_png
from coordinator.record.reader import load_run
from coordinator.record.writer import RunRecorder
from coordinator.run.launcher import (
    LaunchOptions,
    RunOutcome,
    launch_run,
    read_json_object,
    signals_handled,
)
from coordinator.run.monitor import PlainProgress, ProgressView
from protocol import keys
from protocol.scenario import Scenario
from sim.channel import parse_latency_spec
from sim.options import Mode

CSV_NAME = "experiment.csv"
MD_NAME = "experiment.md"
FIGURE_NAME = "experiment.png"
HEATMAP_SIZE_IN = (11.0, 4.2)
HEATMAP_DPI = 120

RUN_FIELDS = (
    "scenario", "mode", "latency_ms", "drop", "seed", "exit", "completed", "wall_time_s",
    "steps", "min_pair_distance_m", "collisions", "active_collision_steps",
    "final_goal_error_m", "final_formation_error_m", "max_formation_error_m",
    "admm_rounds_median", "admm_rounds_max", "optimality_gap_median", "optimality_gap_p99",
    "fallback_steps", "brake_steps", "infeasible_steps", "step_latency_median_ms",
    "step_latency_p99_ms", "age_bound_max_s", "held", "late", "stale", "braked",
    "messages_sent", "messages_dropped_injected", "messages_rejected", "load_avg_1m",
    "run_dir",
)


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


# --------------------------------------------------------------------------- one run's row


def _stat(summary: Mapping[str, Any], key: str, field_name: str) -> float | None:
    value = summary.get(key)
    inner = value.get(field_name) if isinstance(value, dict) else None
    return float(inner) if isinstance(inner, int | float) else None


def _num(summary: Mapping[str, Any], key: str) -> float | None:
    value = summary.get(key)
    return float(value) if isinstance(value, int | float) and not isinstance(value, bool) \
        else None


def run_row(summary: Mapping[str, Any], *, latency_ms: str, drop: float, seed: int,
            brake_steps: int | None, age_bound_max_s: float | None,
            sim_stats: Mapping[str, Any] | None, run_dir: str,
            load_avg_1m: float | None = None) -> dict[str, Any]:
    """One CSV row from a run's summary and what its record adds."""
    messages = summary.get("messages") if isinstance(summary.get("messages"), dict) else {}
    assert isinstance(messages, dict)
    stats = sim_stats or {}
    return {
        "scenario": summary.get("scenario"), "mode": summary.get("mode"),
        "latency_ms": latency_ms, "drop": drop, "seed": seed, "exit": summary.get("exit"),
        "completed": summary.get("exit") == "completed",
        "wall_time_s": _num(summary, "wall_time_s"), "steps": summary.get("steps"),
        "min_pair_distance_m": _num(summary, "min_pair_distance_m"),
        "collisions": summary.get("collisions"),
        "active_collision_steps": summary.get("active_collision_steps"),
        "final_goal_error_m": _num(summary, "final_goal_error_m"),
        "final_formation_error_m": _num(summary, "final_formation_error_m"),
        "max_formation_error_m": _num(summary, "max_formation_error_m"),
        "admm_rounds_median": _stat(summary, "admm_rounds", "median"),
        "admm_rounds_max": _stat(summary, "admm_rounds", "max"),
        "optimality_gap_median": _stat(summary, "optimality_gap", "median"),
        "optimality_gap_p99": _stat(summary, "optimality_gap", "p99"),
        "fallback_steps": summary.get("fallback_steps"), "brake_steps": brake_steps,
        "infeasible_steps": summary.get("infeasible_steps"),
        "step_latency_median_ms": _stat(summary, "step_latency_ms", "median"),
        "step_latency_p99_ms": _stat(summary, "step_latency_ms", "p99"),
        "age_bound_max_s": age_bound_max_s,
        "held": stats.get("held"), "late": stats.get("late"), "stale": stats.get("stale"),
        "braked": stats.get("braked"),
        "messages_sent": messages.get("sent"),
        "messages_dropped_injected": messages.get("dropped_injected"),
        "messages_rejected": messages.get("rejected"), "load_avg_1m": load_avg_1m,
        "run_dir": run_dir,
    }


def _record_extras(run_dir: Path) -> tuple[int | None, float | None]:
    """Brake steps (any robot's control had status ``brake``) and the largest age bound the
    ticks carried, from the run's record; ``(None, None)`` if it cannot be read."""
    try:
        run = load_run(run_dir)
    except (OSError, ValueError):
        return None, None
    k = run.n_steps
    brake = int(np.sum(np.any(run.status[:k] == "brake", axis=1))) if k else 0
    ages = run.age_bound_s
    finite = ages[np.isfinite(ages)] if ages is not None else np.zeros(0)
    return brake, float(finite.max()) if finite.size else None


# --------------------------------------------------------------------------- aggregation


def _values(rows: Sequence[Mapping[str, Any]], name: str) -> list[float]:
    out = []
    for row in rows:
        value = row.get(name)
        if isinstance(value, int | float) and not isinstance(value, bool) \
                and math.isfinite(float(value)):
            out.append(float(value))
    return out


def _mean(values: list[float]) -> float | None:
    return statistics.fmean(values) if values else None


def aggregate(rows: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """One row per (latency, drop) cell, in first-seen order, over its seeds."""
    cells: dict[tuple[str, float], list[Mapping[str, Any]]] = {}
    for row in rows:
        cells.setdefault((str(row["latency_ms"]), float(row["drop"])), []).append(row)
    out = []
    for (lat, drop), group in cells.items():
        dist = _values(group, "min_pair_distance_m")
        collisions = _values(group, "collisions")
        p99 = _values(group, "step_latency_p99_ms")
        out.append({
            "latency_ms": lat, "drop": drop, "runs": len(group),
            "completed": sum(1 for r in group if r.get("completed")),
            "min_pair_distance_m": min(dist) if dist else None,
            "collisions": int(sum(collisions)) if collisions else None,
            "final_goal_error_m": _mean(_values(group, "final_goal_error_m")),
            "final_formation_error_m": _mean(_values(group, "final_formation_error_m")),
            "admm_rounds_median": _mean(_values(group, "admm_rounds_median")),
            "optimality_gap_median": _mean(_values(group, "optimality_gap_median")),
            "fallback_steps": _mean(_values(group, "fallback_steps")),
            "brake_steps": _mean(_values(group, "brake_steps")),
            "step_latency_median_ms": _mean(_values(group, "step_latency_median_ms")),
            "step_latency_p99_ms": max(p99) if p99 else None,
            "age_bound_max_s": max(_values(group, "age_bound_max_s"), default=None),
            "held": _mean(_values(group, "held")),
            "stale": _mean(_values(group, "stale")),
        })
    return out


def _fmt(value: Any, spec: str) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "n/a"
    return format(value, spec)


MD_COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("latency (ms)", "latency_ms", "s"), ("drop", "drop", "g"),
    ("runs ok", "completed", "d"), ("min distance (m)", "min_pair_distance_m", ".3f"),
    ("collisions", "collisions", "d"), ("goal error (m)", "final_goal_error_m", ".3f"),
    ("formation error (m)", "final_formation_error_m", ".3f"),
    ("ADMM rounds (median)", "admm_rounds_median", ".1f"),
    ("optimality gap (median)", "optimality_gap_median", ".2%"),
    ("fallback steps", "fallback_steps", ".1f"), ("brake steps", "brake_steps", ".1f"),
    ("step latency median (ms)", "step_latency_median_ms", ".1f"),
    ("step latency p99 (ms)", "step_latency_p99_ms", ".1f"),
    ("max age bound (s)", "age_bound_max_s", ".2f"),
    ("held controls", "held", ".0f"), ("stale controls", "stale", ".0f"),
)


def markdown_table(cells: Sequence[Mapping[str, Any]]) -> str:
    """The aggregated cells as a markdown table (one row per cell)."""
    head = "| " + " | ".join(title for title, _, _ in MD_COLUMNS) + " |"
    rule = "|" + "|".join(" --- " for _ in MD_COLUMNS) + "|"
    lines = [head, rule]
    for cell in cells:
        parts = []
        for _, name, spec in MD_COLUMNS:
            value = cell.get(name)
            if name == "completed":
                parts.append(f"{value}/{cell.get('runs')}")
            else:
                parts.append(_fmt(value, spec))
        lines.append("| " + " | ".join(parts) + " |")
    return "\n".join(lines) + "\n"


def _seed_text(seeds: Sequence[int]) -> str:
    if not seeds:
        return "no seeds"
    if list(seeds) == list(range(seeds[0], seeds[-1] + 1)) and len(seeds) > 2:
        return f"seeds {seeds[0]}..{seeds[-1]}"
    return ("seed " if len(seeds) == 1 else "seeds ") + ", ".join(map(str, seeds))


def markdown_report(scenario: str, options: ExperimentOptions,
                    cells: Sequence[Mapping[str, Any]], wall_time_s: float,
                    seeds: Sequence[int] | None = None) -> str:
    """``experiment.md``: the command, what the table covers, the table, the verdict.
    ``seeds``: the seeds the rows cover (an extended sweep has more than this run's)."""
    lats = ",".join(options.latencies_ms)
    drops = ",".join(f"{d:g}" for d in options.drops)
    first = f" --first-seed {options.first_seed}" if options.first_seed else ""
    covered = list(seeds) if seeds is not None else list(
        range(options.first_seed, options.first_seed + options.seeds))
    lines = [
        f"# Experiment: {scenario}", "",
        f"`safeform experiment {options.scenario_path} --latency-ms {lats} --drop {drops} "
        f"--seeds {options.seeds}{first} --mode {options.mode}`", "",
        f"{len(cells)} cells, {_seed_text(covered)} "
        f"({sum(int(c.get('runs') or 0) for c in cells)} runs), {options.mode} mode, "
        f"{wall_time_s / 60:.1f} min wall for this sweep. Latency and drops on every link. "
        + _HOW_TO_READ, "",
        markdown_table(cells), verdict(cells), "",
    ]
    return "\n".join(lines)


_HOW_TO_READ = ("Per cell the smallest minimum pair distance and the total collisions over the "
                "seeds, means of the rest (p99 latency: the worst).")


def verdict(cells: Sequence[Mapping[str, Any]]) -> str:
    """The table's last line: total collisions, and the cells that had any."""
    total = sum(int(c.get("collisions") or 0) for c in cells)
    unsafe = [f"{c['latency_ms']} ms / {c['drop']:g}" for c in cells
              if (c.get("collisions") or 0) > 0]
    return (f"Collisions in total: {total}"
            + (f" (cells: {', '.join(unsafe)})" if unsafe else " (every cell is collision-free)")
            + ".")


# --------------------------------------------------------------------------- files


def write_csv(path: Path, rows: Sequence[Mapping[str, Any]]) -> None:
    with open(path, "w", newline="") as stream:
        writer = csv.DictWriter(stream, fieldnames=list(RUN_FIELDS))
        writer.writeheader()
        for row in rows:
            writer.writerow({k: "" if row.get(k) is None else row.get(k) for k in RUN_FIELDS})


_TEXT_FIELDS = frozenset({"scenario", "mode", "latency_ms", "exit", "run_dir"})
_INT_FIELDS = frozenset({
    "seed", "steps", "collisions", "active_collision_steps", "fallback_steps", "brake_steps",
    "infeasible_steps", "held", "late", "stale", "braked", "messages_sent",
    "messages_dropped_injected", "messages_rejected"})


class ExperimentFileError(ValueError):
    """An ``experiment.csv`` that cannot be read back (names the file, line and field)."""


def read_csv(path: Path) -> list[dict[str, Any]]:
    """The rows ``write_csv`` wrote, typed again (empty cells are None)."""
    try:
        with open(path, newline="") as stream:
            reader = csv.DictReader(stream)
            missing = set(RUN_FIELDS) - set(reader.fieldnames or ())
            if missing:
                raise ExperimentFileError(f"{path}: not an experiment table (no column "
                                          f"{', '.join(sorted(missing))})")
            rows = []
            for line, raw in enumerate(reader, start=2):
                row: dict[str, Any] = {}
                for name in RUN_FIELDS:
                    text = raw.get(name) or ""
                    try:
                        row[name] = _parse_cell(name, text)
                    except ValueError:
                        raise ExperimentFileError(
                            f"{path}:{line}: field {name!r} is {text!r}") from None
                rows.append(row)
    except OSError as err:
        raise ExperimentFileError(f"{path}: {err.strerror or err}") from None
    return rows


def _parse_cell(name: str, text: str) -> Any:
    if text == "":
        return None
    if name in _TEXT_FIELDS:
        return text
    if name == "completed":
        if text not in ("True", "False"):
            raise ValueError(text)
        return text == "True"
    if name in _INT_FIELDS:
        return int(float(text)) if float(text).is_integer() else float(text)
    return float(text)


def run_key(row: Mapping[str, Any]) -> tuple[str, float, int]:
    """Which run of a sweep a row is: (latency spec, drop probability, seed)."""
    return str(row["latency_ms"]), float(row["drop"]), int(row["seed"])


def merge_rows(earlier: Sequence[Mapping[str, Any]], later: Sequence[Mapping[str, Any]]
               ) -> list[dict[str, Any]]:
    """Rows of several sweeps of one scenario as one table: a run (cell and seed) that is in
    both is taken from ``later``; raises ExperimentFileError when scenarios or modes differ."""
    out: dict[tuple[str, float, int], dict[str, Any]] = {}
    kinds = set()
    for row in [*earlier, *later]:
        kinds.add((row.get("scenario"), row.get("mode")))
        out[run_key(row)] = dict(row)
    if len(kinds) > 1:
        listed = ", ".join(f"{s} ({m})" for s, m in sorted(kinds, key=str))
        raise ExperimentFileError(f"cannot merge sweeps of different scenarios or modes: "
                                  f"{listed}")
    return list(out.values())


def seeds_of(rows: Sequence[Mapping[str, Any]]) -> list[int]:
    return sorted({int(r["seed"]) for r in rows})


def heatmap(path: Path, cells: Sequence[Mapping[str, Any]], latencies: Sequence[str],
            drops: Sequence[float], title: str) -> Path:
    """Min distance and collisions over the grid, one panel each."""
    lookup = {(str(c["latency_ms"]), float(c["drop"])): c for c in cells}
    panels = (("min_pair_distance_m", "min pair distance (m)", "viridis", ".3f"),
              ("collisions", "collisions (all seeds)", "Reds", "d"))
    fig = new_figure(HEATMAP_DPI, HEATMAP_SIZE_IN)
    axes = fig.subplots(1, 2)
    for ax, (name, label, cmap, spec) in zip(axes, panels, strict=True):
        grid = np.full((len(drops), len(latencies)), np.nan)
        for r, drop in enumerate(drops):
            for c, lat in enumerate(latencies):
                value = lookup.get((lat, float(drop)), {}).get(name)
                if isinstance(value, int | float):
                    grid[r, c] = float(value)
        finite = grid[np.isfinite(grid)]
        vmin: float | None
        vmax: float | None
        if name == "collisions":  # zero is white, not the middle of an empty range
            vmin, vmax = 0.0, max(1.0, float(finite.max()) if finite.size else 1.0)
        else:
            vmin = float(finite.min()) if finite.size else None
            vmax = float(finite.max()) if finite.size else None
        image = ax.imshow(grid, origin="lower", cmap=cmap, aspect="auto", vmin=vmin, vmax=vmax)
        fig.colorbar(image, ax=ax, label=label)
        ax.set_xticks(range(len(latencies)), [f"{lat}" for lat in latencies])
        ax.set_yticks(range(len(drops)), [f"{d:g}" for d in drops])
        ax.set_xlabel("latency on every link (ms)")
        ax.set_ylabel("drop probability")
        ax.set_title(label)
        for r in range(len(drops)):
            for c in range(len(latencies)):
                value = grid[r, c]
                text = "n/a" if not math.isfinite(value) else format(
                    int(value) if spec == "d" else value, spec)
                ax.text(c, r, text, ha="center", va="center", fontsize=9,
                        color="white" if name == "min_pair_distance_m" else "black")
    fig.suptitle(title)
    return save_png(fig, path, HEATMAP_DPI)


def write_outputs(options: ExperimentOptions, scenario: str, rows: Sequence[Mapping[str, Any]],
                  wall_time_s: float) -> dict[str, Path]:
    cells = aggregate(rows)
    text = markdown_report(scenario, options, cells, wall_time_s, seeds_of(rows))
    return _write_tables(options.out_dir, rows, cells, text, scenario, options.mode,
                         options.latencies_ms, options.drops)


def _write_tables(out_dir: Path, rows: Sequence[Mapping[str, Any]],
                  cells: Sequence[Mapping[str, Any]], markdown: str, scenario: str, mode: str,
                  latencies: Sequence[str] = (), drops: Sequence[float] = ()) -> dict[str, Path]:
    """The CSV, the markdown and the heat map of one table. The heat map's axes are the given
    latencies and drops (a sweep's own order) followed by any other the rows hold."""
    out_dir.mkdir(parents=True, exist_ok=True)
    write_csv(out_dir / CSV_NAME, rows)
    (out_dir / MD_NAME).write_text(markdown)
    axis_lat = list(dict.fromkeys([*latencies, *sorted({str(r["latency_ms"]) for r in rows},
                                                       key=_latency_order)]))
    axis_drop = sorted({*drops, *(float(r["drop"]) for r in rows)})
    figure = heatmap(out_dir / FIGURE_NAME, cells, axis_lat, axis_drop,
                     f"{scenario}: {mode}, {_seed_text(seeds_of(rows))}")
    return {"csv": out_dir / CSV_NAME, "md": out_dir / MD_NAME, "figure": figure}


def merge_tables(sources: Sequence[Path], out_dir: Path) -> dict[str, Path]:
    """``safeform experiment-table``: the sweeps in ``sources`` (experiment directories or
    their ``experiment.csv``; later ones win for a run in several) as one table in
    ``out_dir``: ``experiment.csv``, ``experiment.md`` and ``experiment.png``."""
    if not sources:
        raise ExperimentFileError("name at least one experiment directory or experiment.csv")
    rows: list[dict[str, Any]] = []
    paths = [src / CSV_NAME if src.is_dir() else src for src in sources]
    for path in paths:
        rows = merge_rows(rows, read_csv(path))
    if not rows:
        raise ExperimentFileError(f"no runs in {', '.join(map(str, paths))}")
    cells = aggregate(rows)
    scenario, mode = str(rows[0]["scenario"]), str(rows[0]["mode"])
    wall_min = sum(float(r.get("wall_time_s") or 0.0) for r in rows) / 60.0
    text = "\n".join([
        f"# Experiment: {scenario}", "",
        "Merged from " + ", ".join(f"`{p}`" for p in paths) + ".", "",
        f"{len(cells)} cells, {_seed_text(seeds_of(rows))} ({len(rows)} runs), {mode} mode, "
        f"{wall_min:.1f} min of runs. " + _HOW_TO_READ, "",
        markdown_table(cells), verdict(cells), ""])
    return _write_tables(out_dir, rows, cells, text, scenario, mode)


def _latency_order(spec: str) -> tuple[int, float, str]:
    """Plain numbers first, by value; other specs (distributions) after, by name."""
    try:
        return 0, float(spec), spec
    except ValueError:
        return 1, 0.0, spec


# --------------------------------------------------------------------------- the sweep


class _RunLog(PlainProgress):
    """A run's progress lines go to its own log file, not the experiment's console."""


@dataclass
class ExperimentResult:
    rows: list[dict[str, Any]] = field(default_factory=list)
    outputs: dict[str, Path] = field(default_factory=dict)
    interrupted: bool = False
    wall_time_s: float = 0.0

    @property
    def collisions(self) -> int:
        return int(sum(int(r.get("collisions") or 0) for r in self.rows))


def run_experiment(options: ExperimentOptions, scenario: Scenario, *,
                   say: Callable[[str], None] = print,
                   interrupt: asyncio.Event | None = None,
                   report: Callable[[Path], object] | None = None) -> ExperimentResult:
    """Run every cell and seed, sequentially; write the outputs after every run (so an
    interrupted sweep leaves the tables of what ran). ``report``: called with each run's
    directory when ``options.report`` (the CLI passes
    ``coordinator.analysis.report.write_report``)."""
    result = ExperimentResult()
    earlier = earlier_rows(options, scenario.name)
    if earlier:
        say(f"extending the sweep in {options.out_dir}: keeping {len(earlier)} earlier run(s)")
    t0 = time.perf_counter()
    total = len(options.cells()) * options.seeds
    index = 0
    name = re.sub(r"[^A-Za-z0-9_-]+", "-", scenario.name)[:24]
    for lat, drop in options.cells():
        for seed in range(options.first_seed, options.first_seed + options.seeds):
            index += 1
            run_dir = options.out_dir / cell_name(lat, drop) / f"seed{seed}"
            run_id = keys.check_run_id(
                re.sub(r"[^A-Za-z0-9_-]+", "-", f"x{name}-l{lat}-d{drop:g}-s{seed}")[:64])
            launch = LaunchOptions(
                scenario_path=options.scenario_path, out_dir=run_dir, run_id=run_id,
                seed=seed, mode=options.mode, drop=drop, latency_ms=lat,
                timeout_s=options.timeout_s, key_file=options.key_file,
                zenoh_config=options.zenoh_config)
            run_dir.mkdir(parents=True, exist_ok=True)
            load = os.getloadavg()[0]  # real-time runs share the machine: say how busy it was
            with open(run_dir / "progress.log", "w") as log:
                progress: ProgressView = _RunLog(log)
                outcome = asyncio.run(_launch(launch, scenario, progress, interrupt))
            if outcome.interrupted:
                result.interrupted = True
                say(f"[{index}/{total}] interrupted")
                break
            if options.report and report is not None:
                try:
                    report(run_dir)
                except (OSError, ValueError) as err:
                    say(f"  report of {run_dir} failed: {err}")
            brake, age_max = _record_extras(run_dir)
            row = run_row(outcome.summary, latency_ms=lat, drop=drop, seed=seed,
                          brake_steps=brake, age_bound_max_s=age_max,
                          sim_stats=read_json_object(run_dir / "logs" / "sim-stats.json"),
                          run_dir=str(run_dir), load_avg_1m=load)
            result.rows.append(row)
            say(f"[{index}/{total}] latency {lat} ms, drop {drop:g}, seed {seed}: "
                f"{outcome.exit_reason}; min distance {_fmt(row['min_pair_distance_m'], '.3f')}"
                f" m, collisions {row['collisions']}, brake steps {row['brake_steps']}, "
                f"{outcome.wall_time_s:.1f} s")
            result.wall_time_s = time.perf_counter() - t0
            result.outputs = write_outputs(options, scenario.name,
                                           merge_rows(earlier, result.rows), result.wall_time_s)
        if result.interrupted:
            break
    result.wall_time_s = time.perf_counter() - t0
    if result.rows:
        result.outputs = write_outputs(options, scenario.name, merge_rows(earlier, result.rows),
                                       result.wall_time_s)
    return result


def earlier_rows(options: ExperimentOptions, scenario: str) -> list[dict[str, Any]]:
    """The rows already in ``out_dir/experiment.csv`` that this sweep will not re-run, so that
    extending a sweep (``--first-seed``, more cells) into the same directory keeps them in the
    table instead of overwriting them. Raises ExperimentFileError when the directory holds a
    sweep of another scenario or mode (or a file that is not an experiment table)."""
    path = options.out_dir / CSV_NAME
    if not path.exists():
        return []
    rows = read_csv(path)
    other = {(r.get("scenario"), r.get("mode")) for r in rows} - {(scenario, options.mode)}
    if other:
        listed = ", ".join(f"{s} ({m})" for s, m in sorted(other, key=str))
        raise ExperimentFileError(f"{options.out_dir} holds a sweep of {listed}, not "
                                  f"{scenario} ({options.mode}): choose another --out")
    planned = {(lat, drop, seed) for lat, drop in options.cells()
               for seed in range(options.first_seed, options.first_seed + options.seeds)}
    return [r for r in rows if run_key(r) not in planned]


async def _launch(options: LaunchOptions, scenario: Scenario, progress: ProgressView,
                  interrupt: asyncio.Event | None) -> RunOutcome:
    stop = asyncio.Event()
    if interrupt is not None and interrupt.is_set():
        stop.set()

    def on_signal(_name: str) -> None:
        stop.set()
        if interrupt is not None:
            interrupt.set()

    with signals_handled(on_signal):
        return await launch_run(options, scenario, progress, recorder_factory=RunRecorder,
                                interrupt=stop)
