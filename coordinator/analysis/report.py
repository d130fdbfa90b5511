"""Figures, a Markdown report and an animated GIF from a run directory (docs/ARCHITECTURE.md,
"Records and reports").

``write_report(run_dir)`` reads ``run.mcap`` and ``summary.json`` (``coordinator.record.writer``)
and writes, to ``out_dir`` (default: ``run_dir``):

=========================  ==================================================================
``formation_initial.png``  robots at the first tick, each a disc of its own radius
                           (``d_min/2`` by default: two discs touch exactly at ``d_min``),
                           formation edges, the formation reference ``c(t) + r_i(t)``,
                           obstacles
``formation_final.png``    the same at the last tick
``trajectories.png``       every robot's path with start and end, formation snapshots, the
                           reference centre path ``c(t)`` and the goal
``min_distance.png``       smallest pair distance per step vs ``d_min`` (and the barrier's
                           ``d_min + sampling margin``); with robots that differ, the
                           smallest distance minus the pair's own barrier distance vs 0;
                           shaded where the filter acted
``formation_error.png``    ``max_i |(p_i - centroid) - r_i(t)|`` over time
``admm.png``               ADMM rounds (max and mean over robots) and the largest primal
                           residual per step
``optimality_gap.png``     per step, the applied control's cost gap to the centralized QP,
                           and the half split's (the no-communication baseline)
``step_latency.png``       tick received to last control received, per step
``report.md``              a summary table from ``summary.json`` and every figure above
``run.gif``                with ``gif=True``: the run animated (robots, safety discs,
                           formation edges, reference, obstacles, trails)
=========================  ==================================================================

Every PNG is ``FIGURE_SIZE_IN`` = 6.4 x 4.8 in at ``dpi`` (100 by default: 640 x 480 px;
``figure_size_px(dpi)``); the GIF is ``GIF_SIZE_IN`` at ``gif_dpi`` (80: 512 x 384 px) with
at most ``MAX_GIF_FRAMES`` frames, evenly subsampled. 3D runs are drawn in the x-y projection.

The figures are drawn by ``coordinator.analysis.run_figures`` (headless, like every figure:
``coordinator.analysis.figures``) from ``coordinator.analysis.export.step_series``, the same
numbers the CSV/Parquet export writes and ``summary.json`` summarises.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from matplotlib.figure import Figure

from coordinator.analysis.export import StepSeries, step_series
from coordinator.analysis.figures import save_png
from coordinator.analysis.numbers import median_p99_max, quantity
from coordinator.analysis.run_figures import (
    DEFAULT_GIF_DPI,
    GIF_NAME,
    admm_figure,
    finite_ticks,
    formation_error_figure,
    formation_figure,
    gap_figure,
    latency_figure,
    min_distance_figure,
    trajectories_figure,
    write_gif,
)
from coordinator.analysis.sampling import CentralSteps, compared_count, requested_in
from coordinator.analysis.summary import gap_fields, json_safe
from coordinator.record.channels import SUMMARY_NAME
from coordinator.record.reader import LoadedRun, load_run

REPORT_NAME = "report.md"

FIGURES: dict[str, str] = {
    "formation_initial": "Initial formation",
    "formation_final": "Final formation",
    "trajectories": "Trajectories",
    "min_distance": "Minimum pair distance",
    "formation_error": "Formation error",
    "admm": "ADMM rounds and primal residual",
    "optimality_gap": "Optimality gap",
    "step_latency": "Step latency",
}


@dataclass(frozen=True)
class ReportResult:
    """What ``write_report`` wrote: ``figures`` maps each name of ``FIGURES`` to its PNG."""

    report_md: Path
    figures: dict[str, Path] = field(default_factory=dict)
    gif: Path | None = None

    @property
    def paths(self) -> list[Path]:
        return [*self.figures.values(), self.report_md, *([self.gif] if self.gif else [])]



# --------------------------------------------------------------------------- Markdown


def summary_rows(summary: dict[str, Any], *, goals: bool = False) -> list[tuple[str, str]]:
    """The report's summary table: (quantity, value) rows from ``summary.json``; ``goals``:
    the run is a goals scenario (individual goals, no formation)."""
    get = summary.get
    raw_msgs = get("messages")
    msgs: dict[str, Any] = raw_msgs if isinstance(raw_msgs, dict) else {}
    d_min = get("d_min_m")
    rows = [
        ("steps", f"{quantity(get('steps'))} ({quantity(get('sim_time_s'), ' s', 2)} sim)"),
        ("wall time", quantity(get("wall_time_s"), " s", 2)),
        ("robots", f"{quantity(get('n_robots'))} ({quantity(get('dim'))}D)"),
        ("mode / seed", f"{quantity(get('mode'))} / {quantity(get('seed'))}"),
        ("minimum pair distance", f"{quantity(get('min_pair_distance_m'), ' m')} "
                                  f"(d_min = {quantity(d_min, ' m')})"),
        ("collisions (segments closer than d_min)", quantity(get("collisions"))),
        ("steps where the filter acted", quantity(get("active_collision_steps"))),
        ("final goal error (worst robot to its goal)" if goals else
         "final goal error (centroid to goal)", quantity(get("final_goal_error_m"), " m")),
        ("tracking error, final / max" if goals else "formation error, final / max",
         f"{quantity(get('final_formation_error_m'), ' m')} / "
         f"{quantity(get('max_formation_error_m'), ' m')}"),
        ("ADMM rounds, median / p99 / max", median_p99_max(get("admm_rounds"), digits=1)),
        ("primal residual, median / p99 / max", median_p99_max(get("primal_residual_mps2"),
                                                       " m/s²")),
        ("step latency, median / p99 / max", median_p99_max(get("step_latency_ms"), " ms")),
        ("optimality gap, median / p99 / max", median_p99_max(get("optimality_gap"))),
        ("half-split gap, median / p99 / max", median_p99_max(get("half_split_gap"))),
        ("steps compared with the central QP", _comparison_text(get("central_comparison"))),
        ("messages sent / received / dropped (injected) / rejected",
         " / ".join(quantity(msgs.get(k)) for k in ("sent", "received", "dropped_injected",
                                                  "rejected"))),
        ("infeasible / fallback steps", f"{quantity(get('infeasible_steps'))} / "
                                        f"{quantity(get('fallback_steps'))}"),
        ("exit", quantity(get("exit"))),
    ]
    if "robots_not_at_goal" in summary:  # goals scenarios only
        missed = get("robots_not_at_goal")
        tolerance = quantity(get("goal_tolerance_m"), " m")
        rows.insert(8, (f"robots not within {tolerance} of their goal",
                        ", ".join(map(str, missed)) if missed else "none"))
    if "fleet" in summary:  # robots that differ: each pair against its own barrier distance
        rows[5] = ("collisions (segments inside a pair's barrier distance)",
                   quantity(get("collisions")))
        rows.insert(6, ("smallest gap to a pair's own barrier distance",
                        quantity(get("min_barrier_gap_m"), " m")))
        rows.insert(7, ("largest control over its bound, max of norm(u_i) / u_max_i",
                        quantity(get("max_input_ratio"), "", 4)))
        rows = [("initial-split gap (by authority), median / p99 / max", value)
                if name.startswith("half-split gap") else (name, value) for name, value in rows]
    return rows


def _comparison_text(comparison: object) -> str:
    """``50 of 800 (evenly spaced)``, ``all 120``, or n/a for a summary without the field."""
    if not isinstance(comparison, dict):
        return "n/a"
    compared, comparable = comparison.get("compared_steps"), comparison.get("comparable_steps")
    if not isinstance(compared, int) or not isinstance(comparable, int):
        return "n/a"
    if compared == 0:
        return f"none of {comparable}"
    if compared == comparable:
        return f"all {comparable}"
    return f"{compared} of {comparable}, evenly spaced (all: `safeform report --central-steps all`)"


def update_summary_gaps(run_dir: Path, run: LoadedRun, series: StepSeries,
                        requested: CentralSteps) -> bool:
    """Put the comparison ``series`` holds into ``run_dir/summary.json`` when it covers more
    steps than the one the summary holds (an interrupted run's none, a sample after
    ``--central-steps all``), so the summary, report.md and an export agree; never replaces a
    comparison with a smaller one. ``requested``: the selection ``series`` was computed on.
    Returns whether the summary was rewritten."""
    if run.summary is None or series.compared_steps is None or series.comparable is None:
        return False
    if series.compared_steps.size <= compared_count(run.summary):
        return False
    k = run.n_steps
    run.summary.update(json_safe(gap_fields(
        series.optimality_gap[:k], series.half_split_gap[:k], requested=requested,
        comparable=series.comparable, compared=series.compared_steps)))
    tmp = run_dir / (SUMMARY_NAME + ".tmp")
    tmp.write_text(json.dumps(run.summary, indent=2, allow_nan=False) + "\n")
    os.replace(tmp, run_dir / SUMMARY_NAME)  # readers never see half a file
    return True


def _markdown(run: LoadedRun, figures: dict[str, Path], gif: Path | None,
              out_dir: Path) -> str:
    sc = run.scenario
    lines = [f"# Run report: {sc.name}", ""]
    if sc.description:
        lines += [sc.description, ""]
    lines += [f"Run `{run.run_id}`, mode `{run.mode}`, seed {run.seed}, {sc.n_robots} robots, "
              f"dt = {sc.dt_s:g} s, d_min = {sc.safety.d_min_m:g} m."
              + ("" if run.complete else " **The record is incomplete** (the coordinator "
                 "stopped before closing it)."), "", "## Summary", ""]
    if run.summary is None:
        lines += ["No summary was recorded.", ""]
    else:
        lines += ["| quantity | value |", "|---|---|"]
        rows = summary_rows(run.summary, goals=sc.formation is None)
        lines += [f"| {name} | {value} |" for name, value in rows]
        lines.append("")
    lines += ["## Figures", ""]
    for name, path in figures.items():
        rel = path.relative_to(out_dir).as_posix()
        lines += [f"### {FIGURES[name]}", "", f"![{FIGURES[name]}]({rel})", ""]
    if gif is not None:
        lines += ["### Animation", "", f"![Animation]({gif.relative_to(out_dir).as_posix()})",
                  ""]
    return "\n".join(lines)


# --------------------------------------------------------------------------- entry point


def write_report(run_dir: Path, *, gif: bool = False, dpi: int = 100,
                 out_dir: Path | None = None, gif_dpi: int = DEFAULT_GIF_DPI,
                 compute_gaps: bool = True,
                 central_steps: CentralSteps | None = None) -> ReportResult:
    """Draw every figure of ``FIGURES`` (and ``run.gif`` if ``gif``) and ``report.md`` for
    the run in ``run_dir``, into ``out_dir`` (default ``run_dir``).

    The optimality-gap QPs (about 5 ms a step at 5 robots, 0.1 s at 20) are re-solved on
    ``central_steps`` steps: a count (evenly spaced) or ``"all"``; None, the selection the
    run's summary asked for (the same steps it compared). A comparison over more steps than
    the summary holds is written back into ``summary.json`` (``update_summary_gaps``).
    ``compute_gaps=False`` skips them; the gap figure then says so.
    """
    run_dir = Path(run_dir)
    out = Path(out_dir) if out_dir is not None else run_dir
    out.mkdir(parents=True, exist_ok=True)
    run = load_run(run_dir)
    series = step_series(run, compute_gaps=compute_gaps, central_steps=central_steps)
    update_summary_gaps(run_dir, run, series, requested_in(run.summary)
                        if central_steps is None else central_steps)
    ticks = finite_ticks(run)
    first, last = (ticks[0], ticks[-1]) if ticks else (-1, -1)
    shape = "formation" if run.scenario.formation is not None else "positions"
    builders: dict[str, Callable[[], Figure]] = {
        "formation_initial": lambda: formation_figure(run, first, f"initial {shape}", dpi),
        "formation_final": lambda: formation_figure(run, last, f"final {shape}", dpi),
        "trajectories": lambda: trajectories_figure(run, dpi),
        "min_distance": lambda: min_distance_figure(run, series, dpi),
        "formation_error": lambda: formation_error_figure(run, series, dpi),
        "admm": lambda: admm_figure(run, series, dpi),
        "optimality_gap": lambda: gap_figure(run, series, dpi),
        "step_latency": lambda: latency_figure(run, series, dpi),
    }
    figures = {name: save_png(build(), out / f"{name}.png", dpi)
               for name, build in builders.items()}
    gif_path = write_gif(run, out / GIF_NAME, dpi=gif_dpi) if gif and ticks else None
    report = out / REPORT_NAME
    report.write_text(_markdown(run, figures, gif_path, out))
    return ReportResult(report_md=report, figures=figures, gif=gif_path)
