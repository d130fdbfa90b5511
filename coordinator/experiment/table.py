"""An experiment's table: one row per run (``RUN_FIELDS``), one aggregated row per cell, and their
files: ``experiment.csv``, ``experiment.md`` and the heat map ``experiment.png``. Also merging
sweeps run at different times or on different machines (``merge_tables``)."""

from __future__ import annotations

import csv
import math
import statistics
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from coordinator.analysis.figures import new_figure, save_png
from coordinator.analysis.numbers import fmt
from coordinator.experiment.grid import ExperimentOptions, Runner
from coordinator.record.reader import load_run

CSV_NAME = "experiment.csv"
MD_NAME = "experiment.md"
FIGURE_NAME = "experiment.png"
HEATMAP_SIZE_IN = (11.0, 4.2)
HEATMAP_DPI = 120

RUN_FIELDS = (
    "scenario", "mode", "runner", "latency_ms", "drop", "seed", "exit", "completed",
    "wall_time_s", "steps", "min_pair_distance_m", "collisions", "active_collision_steps",
    "share_violation_max_mps2", "final_goal_error_m", "final_formation_error_m",
    "max_formation_error_m", "admm_rounds_median", "admm_rounds_max",
    "optimality_gap_median", "optimality_gap_p99", "held_gap_median", "held_gap_p99",
    "fallback_steps", "fallback_fraction",
    "brake_steps", "infeasible_steps", "step_latency_median_ms",
    "step_latency_p99_ms", "age_bound_max_s", "held", "late", "stale", "braked",
    "messages_sent", "messages_dropped_injected", "messages_rejected", "load_avg_1m",
    "run_dir",
)
# Columns an older table may lack: it reads as real-process runs (the only runner it can
# hold) with these unmeasured.
_LATER_FIELDS: dict[str, Any] = {"runner": "processes", "share_violation_max_mps2": None,
                                 "fallback_fraction": None, "held_gap_median": None,
                                 "held_gap_p99": None}
# What a run measures of its machine, not of the formation: the only fields that may differ
# between two sweeps of the same in-memory grid (and ``run_dir``, where it was written).
MEASURED_FIELDS = frozenset({"wall_time_s", "load_avg_1m", "run_dir"})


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
            load_avg_1m: float | None = None, runner: Runner = "processes",
            mode: str | None = None, share_violation_max_mps2: float | None = None
            ) -> dict[str, Any]:
    """One CSV row from a run's summary and what its record adds. ``mode``: the clock mode
    (None: the summary's; an in-memory summary says ``inmemory``);
    ``share_violation_max_mps2``: the worst miss of a collision row by committed shares (the
    in-memory reference checks every commit; None: not checked)."""
    messages = summary.get("messages") if isinstance(summary.get("messages"), dict) else {}
    assert isinstance(messages, dict)
    stats = sim_stats or {}
    return {
        "scenario": summary.get("scenario"),
        "mode": summary.get("mode") if mode is None else mode, "runner": runner,
        "latency_ms": latency_ms, "drop": drop, "seed": seed, "exit": summary.get("exit"),
        "completed": summary.get("exit") == "completed",
        "wall_time_s": _num(summary, "wall_time_s"), "steps": summary.get("steps"),
        "min_pair_distance_m": _num(summary, "min_pair_distance_m"),
        "collisions": summary.get("collisions"),
        "active_collision_steps": summary.get("active_collision_steps"),
        "share_violation_max_mps2": share_violation_max_mps2,
        "final_goal_error_m": _num(summary, "final_goal_error_m"),
        "final_formation_error_m": _num(summary, "final_formation_error_m"),
        "max_formation_error_m": _num(summary, "max_formation_error_m"),
        "admm_rounds_median": _stat(summary, "admm_rounds", "median"),
        "admm_rounds_max": _stat(summary, "admm_rounds", "max"),
        "optimality_gap_median": _stat(summary, "optimality_gap", "median"),
        "optimality_gap_p99": _stat(summary, "optimality_gap", "p99"),
        # Like for like: to the central QP of the rows the robots held (in-memory runs only).
        "held_gap_median": _stat(summary, "optimality_gap_held", "median"),
        "held_gap_p99": _stat(summary, "optimality_gap_held", "p99"),
        "fallback_steps": summary.get("fallback_steps"),
        "fallback_fraction": _num(summary, "fallback_fraction"), "brake_steps": brake_steps,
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


def record_extras(run_dir: Path) -> tuple[int | None, float | None]:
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
            "share_violation_max_mps2": max(_values(group, "share_violation_max_mps2"),
                                            default=None),
            "final_goal_error_m": _mean(_values(group, "final_goal_error_m")),
            "final_formation_error_m": _mean(_values(group, "final_formation_error_m")),
            "admm_rounds_median": _mean(_values(group, "admm_rounds_median")),
            "optimality_gap_median": _mean(_values(group, "optimality_gap_median")),
            "held_gap_median": _mean(_values(group, "held_gap_median")),
            "fallback_steps": _mean(_values(group, "fallback_steps")),
            "fallback_fraction": _mean(_values(group, "fallback_fraction")),
            "brake_steps": _mean(_values(group, "brake_steps")),
            "step_latency_median_ms": _mean(_values(group, "step_latency_median_ms")),
            "step_latency_p99_ms": max(p99) if p99 else None,
            "age_bound_max_s": max(_values(group, "age_bound_max_s"), default=None),
            "held": _mean(_values(group, "held")),
            "stale": _mean(_values(group, "stale")),
        })
    return out


MD_COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("latency (ms)", "latency_ms", "s"), ("drop", "drop", "g"),
    ("runs ok", "completed", "d"), ("min distance (m)", "min_pair_distance_m", ".3f"),
    ("collisions", "collisions", "d"), ("goal error (m)", "final_goal_error_m", ".3f"),
    ("formation error (m)", "final_formation_error_m", ".3f"),
    ("ADMM rounds (median)", "admm_rounds_median", ".1f"),
    ("optimality gap (median)", "optimality_gap_median", ".2%"),
    ("gap to the rows held (median)", "held_gap_median", ".2%"),
    ("fallback steps", "fallback_steps", ".1f"), ("brake steps", "brake_steps", ".1f"),
    ("braked or fallback robot-steps (status brake/fallback/infeasible, or braked by the sim)",
     "fallback_fraction", ".1%"),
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
                parts.append(fmt(value, spec))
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
    memory = " --in-memory" if options.in_memory else ""
    if options.compute_cost is not None:
        memory += f" --compute-cost {options.compute_cost}"
    covered = list(seeds) if seeds is not None else list(
        range(options.first_seed, options.first_seed + options.seeds))
    lines = [
        f"# Experiment: {scenario}", "",
        f"`safeform experiment {options.scenario_path} --latency-ms {lats} --drop {drops} "
        f"--seeds {options.seeds}{first} --mode {options.mode}{memory}`", "",
        f"{len(cells)} cells, {_seed_text(covered)} "
        f"({sum(int(c.get('runs') or 0) for c in cells)} runs), {options.mode} mode, "
        f"{RUNNER_TEXT[options.runner]}, "
        f"{wall_time_s / 60:.1f} min wall for this sweep. Latency and drops on every network link. "
        + _HOW_TO_READ, "",
        markdown_table(cells), verdict(cells), "",
    ]
    return "\n".join(lines)


_HOW_TO_READ = ("Per cell the smallest minimum pair distance and the total collisions over the "
                "seeds, means of the rest (p99 latency: the worst).")


def verdict(cells: Sequence[Mapping[str, Any]]) -> str:
    """The table's last line: total collisions, and the cells that had any; where the runs
    checked their committed shares (in memory), the worst miss of a collision row."""
    total = sum(int(c.get("collisions") or 0) for c in cells)
    unsafe = [f"{c['latency_ms']} ms / {c['drop']:g}" for c in cells
              if (c.get("collisions") or 0) > 0]
    text = (f"Collisions in total: {total}"
            + (f" (cells: {', '.join(unsafe)})" if unsafe else " (every cell is collision-free)")
            + ".")
    misses = _values(cells, "share_violation_max_mps2")
    if misses:
        text += (f" Committed shares, checked at every commit: worst miss of a collision row "
                 f"{max(misses):.2e} m/s^2.")
    return text


# --------------------------------------------------------------------------- files


def write_csv(path: Path, rows: Sequence[Mapping[str, Any]]) -> None:
    with open(path, "w", newline="") as stream:
        writer = csv.DictWriter(stream, fieldnames=list(RUN_FIELDS))
        writer.writeheader()
        for row in rows:
            writer.writerow({k: "" if row.get(k) is None else row.get(k) for k in RUN_FIELDS})


_TEXT_FIELDS = frozenset({"scenario", "mode", "runner", "latency_ms", "exit", "run_dir"})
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
            missing = set(RUN_FIELDS) - set(reader.fieldnames or ()) - set(_LATER_FIELDS)
            if missing:
                raise ExperimentFileError(f"{path}: not an experiment table (no column "
                                          f"{', '.join(sorted(missing))})")
            rows = []
            for line, raw in enumerate(reader, start=2):
                row: dict[str, Any] = {}
                for name in RUN_FIELDS:
                    if name not in raw and name in _LATER_FIELDS:
                        row[name] = _LATER_FIELDS[name]
                        continue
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


def sweep_kind(row: Mapping[str, Any]) -> tuple[str, str, str]:
    """What a table holds one of: (scenario, clock mode, runner)."""
    return str(row.get("scenario")), str(row.get("mode")), str(row.get("runner"))


def describe_kind(kind: tuple[str, str, str]) -> str:
    scenario, mode, runner = kind
    return f"{scenario} ({mode}, {RUNNER_TEXT.get(runner, runner)})"


RUNNER_TEXT = {"processes": "real processes", "inmemory": "in memory"}


def merge_rows(earlier: Sequence[Mapping[str, Any]], later: Sequence[Mapping[str, Any]]
               ) -> list[dict[str, Any]]:
    """Rows of several sweeps of one scenario as one table: a run (cell and seed) that is in
    both is taken from ``later``; raises ExperimentFileError when scenarios, modes or runners
    (real processes or in memory: one table compares like with like) differ."""
    out: dict[tuple[str, float, int], dict[str, Any]] = {}
    kinds = set()
    for row in [*earlier, *later]:
        kinds.add(sweep_kind(row))
        out[run_key(row)] = dict(row)
    if len(kinds) > 1:
        listed = ", ".join(describe_kind(k) for k in sorted(kinds))
        raise ExperimentFileError(f"cannot merge sweeps of different scenarios, modes or "
                                  f"runners: {listed}")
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
        ax.set_xlabel("latency on every network link (ms)")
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
    scenario, mode, runner = sweep_kind(rows[0])
    wall_min = sum(float(r.get("wall_time_s") or 0.0) for r in rows) / 60.0
    text = "\n".join([
        f"# Experiment: {scenario}", "",
        "Merged from " + ", ".join(f"`{p}`" for p in paths) + ".", "",
        f"{len(cells)} cells, {_seed_text(seeds_of(rows))} ({len(rows)} runs), {mode} mode, "
        f"{RUNNER_TEXT.get(runner, runner)}, {wall_min:.1f} min of runs. " + _HOW_TO_READ, "",
        markdown_table(cells), verdict(cells), ""])
    return _write_tables(out_dir, rows, cells, text, scenario, mode)


def _latency_order(spec: str) -> tuple[int, float, str]:
    """Plain numbers first, by value; other specs (distributions) after, by name."""
    try:
        return 0, float(spec), spec
    except ValueError:
        return 1, 0.0, spec


