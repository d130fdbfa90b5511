"""The figures of one run (the table in ``coordinator.analysis.report``) and its GIF, drawn from
a ``LoadedRun`` and its per-step series (``coordinator.analysis.export.step_series``, the same
numbers the export writes and ``summary.json`` summarises). 3D runs are drawn in the x-y
projection. Headless, like every figure (``coordinator.analysis.figures``); the GIF uses
matplotlib's ``PillowWriter`` (no ffmpeg).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.animation import PillowWriter
from matplotlib.axes import Axes
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Patch, Polygon

from agent.schedules import FormationSchedule
from coordinator.analysis.export import StepSeries, step_series
from coordinator.analysis.figures import FIGURE_SIZE_IN, new_figure, no_data
from coordinator.record.foxglove import robot_colour
from coordinator.record.reader import LoadedRun
from protocol.arrays import FloatArray
from protocol.profiles import disc_centre_m
from protocol.scenario import DiscObstacle, PolygonObstacle, Scenario

Obstacle = DiscObstacle | PolygonObstacle

GIF_SIZE_IN = FIGURE_SIZE_IN
DEFAULT_GIF_DPI = 80
MAX_GIF_FRAMES = 150
GIF_SPEEDUP = 2.0  # the GIF plays this many times faster than sim time ...
GIF_FPS_RANGE = (5.0, 20.0)  # ... within these frame rates
GIF_NAME = "run.gif"
SNAPSHOTS = 5  # formation snapshots on the trajectory figure, first and last included
MAX_LABELLED_ROBOTS = 20  # beyond this, robot numbers would only hide the robots


# --------------------------------------------------------------------------- helpers


def finite_ticks(run: LoadedRun) -> list[int]:
    return [k for k in range(run.n_ticks) if np.all(np.isfinite(run.p[k]))]


def _xy(a: FloatArray) -> FloatArray:
    """The x-y projection (a 3D run is drawn from above)."""
    return a[..., :2]


def _has_positive(values: FloatArray) -> bool:
    return bool(np.any(np.isfinite(values) & (values > 0)))


def _draw_obstacles(ax: Axes, obstacles: Sequence[Obstacle], t_s: float) -> list[Circle]:
    """Obstacles at ``t_s``; returns the disc patches (the GIF moves them)."""
    discs: list[Circle] = []
    for obs in obstacles:
        if isinstance(obs, DiscObstacle):
            c = disc_centre_m(obs, t_s)
            patch = Circle((float(c[0]), float(c[1])), obs.radius_m, facecolor="0.55",
                           edgecolor="0.25", alpha=0.6, zorder=1)
            ax.add_patch(patch)
            discs.append(patch)
        else:
            ax.add_patch(Polygon(np.asarray(obs.vertices_m)[:, :2], closed=True,
                                 facecolor="0.55", edgecolor="0.25", alpha=0.6, zorder=1))
    return discs


def _obstacle_extent(obstacles: Sequence[Obstacle], t_s: Sequence[float]) -> list[FloatArray]:
    """Points bounding the obstacles over the given times (for axis limits)."""
    pts: list[FloatArray] = []
    for obs in obstacles:
        if isinstance(obs, DiscObstacle):
            for t in t_s:
                c = disc_centre_m(obs, t)[:2]
                pts += [c - obs.radius_m, c + obs.radius_m]
        else:
            pts += list(np.asarray(obs.vertices_m, dtype=np.float64)[:, :2])
    return pts


def _set_limits(ax: Axes, points: list[FloatArray], margin_m: float) -> None:
    pts = np.vstack([np.atleast_2d(p) for p in points])
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if not len(pts):
        return
    lo, hi = pts.min(axis=0) - margin_m, pts.max(axis=0) + margin_m
    ax.set_xlim(float(lo[0]), float(hi[0]))
    ax.set_ylim(float(lo[1]), float(hi[1]))
    ax.set_aspect("equal", adjustable="box")


def _outside_legend(fig: Figure, handles: list[Any] | None = None, ncols: int = 3) -> None:
    # Outside the axes: inside, it would hide data wherever the robots happen to be.
    if handles is None:
        handles = [h for ax in fig.axes for h in ax.get_legend_handles_labels()[0]]
    fig.legend(handles=handles, loc="outside lower center", ncols=ncols, fontsize="small",
               frameon=False)


def _keeps_d_min(scenario: Scenario) -> bool:
    """Every robot alike with barrier distance ``d_min`` (``Fleet.keeps_d_min``): the figures
    speak of ``d_min``; otherwise of each robot's radius and each pair's barrier distance."""
    return scenario.fleet().keeps_d_min(scenario.safety.d_min_m)


def _disc_label(scenario: Scenario) -> str:
    if _keeps_d_min(scenario):
        return f"safety disc (radius d_min/2 = {scenario.safety.d_min_m / 2:.2f} m)"
    radius = scenario.fleet().radius_m
    return (f"body disc (each robot's own radius, {float(radius.min()):.2f}-"
            f"{float(radius.max()):.2f} m)")


def _formation_legend(fig: Figure, scenario: Scenario) -> None:
    handles: list[Any] = [
        Line2D([], [], marker="o", color="0.3", linestyle="", label="robot"),
        Patch(facecolor="0.6", alpha=0.3, edgecolor="0.3", label=_disc_label(scenario)),
    ]
    if scenario.formation is not None:
        handles += [
            Line2D([], [], color="0.3", label="formation edge"),
            Line2D([], [], marker="o", markerfacecolor="none", color="0.5", linestyle="--",
                   label="formation reference"),
            Line2D([], [], marker="+", color="k", linestyle="", markersize=8,
                   label="reference centre c(t)"),
        ]
    else:
        handles.append(Line2D([], [], marker="o", markerfacecolor="none", color="0.5",
                              linestyle="", label="robot's reference (own line to its goal)"))
    if scenario.obstacles:
        handles.append(Patch(facecolor="0.55", alpha=0.6, label="obstacle"))
    _outside_legend(fig, handles)


def draw_formation(ax: Axes, scenario: Scenario, p_m: FloatArray, t_s: float,
                   obstacles: Sequence[Obstacle] = (), *,
                   label_robots: bool | None = None) -> None:
    """Robots (N, dim) at ``t_s`` with safety discs, formation edges, the formation reference
    (each robot's own reference in a goals scenario) and ``obstacles`` (may be empty) on
    ``ax``. Robots are numbered unless there are more than ``MAX_LABELLED_ROBOTS`` (or
    ``label_robots`` says otherwise)."""
    if label_robots is None:
        label_robots = scenario.n_robots <= MAX_LABELLED_ROBOTS
    d_min = scenario.safety.d_min_m
    radius = scenario.fleet().radius_m
    ref = FormationSchedule(scenario).at(t_s)
    ref_xy, p_xy = _xy(ref.positions), _xy(p_m)
    edges = scenario.formation_edges()
    _draw_obstacles(ax, obstacles, t_s)
    for i, j in edges:
        ax.plot(ref_xy[[i, j], 0], ref_xy[[i, j], 1], color="0.5", linestyle="--", lw=0.8,
                zorder=2)
        ax.plot(p_xy[[i, j], 0], p_xy[[i, j], 1], color="0.3", lw=1.2, zorder=3)
    ax.scatter(ref_xy[:, 0], ref_xy[:, 1], s=40, facecolors="none", edgecolors="0.5",
               zorder=2)
    if scenario.formation is not None:  # a goals scenario has no common centre
        ax.plot(*ref.centre[:2], marker="+", color="k", markersize=8, zorder=2)
    for i, (x, y) in enumerate(p_xy):
        rgb = robot_colour(i)
        ax.add_patch(Circle((float(x), float(y)), float(radius[i]), facecolor=rgb, alpha=0.25,
                            edgecolor=rgb, zorder=3))
        ax.plot(x, y, marker="o", color=rgb, markersize=6, zorder=4)
        if label_robots:
            ax.annotate(str(i), (float(x), float(y)), xytext=(4, 4),
                        textcoords="offset points", fontsize="small", zorder=5)
    _set_limits(ax, [p_xy, ref_xy, *_obstacle_extent(obstacles, [t_s])], d_min)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(True, alpha=0.3)


# --------------------------------------------------------------------------- figures


def _title(run: LoadedRun, what: str) -> str:
    proj = " (x-y projection)" if run.scenario.dim == 3 else ""
    return f"{run.scenario.name}: {what}{proj}"


def formation_figure(run: LoadedRun, k: int, what: str, dpi: int) -> Figure:
    fig = new_figure(dpi)
    ax = fig.add_subplot()
    if k < 0:
        no_data(ax, "no tick recorded")
    else:
        t = float(run.t[k])
        draw_formation(ax, run.scenario, run.p[k], t, run.scenario.obstacles)
        _formation_legend(fig, run.scenario)
        what = f"{what} (t = {t:.2f} s)"
    ax.set_title(_title(run, what), fontsize="medium")
    return fig


def trajectories_figure(run: LoadedRun, dpi: int) -> Figure:
    sc = run.scenario
    fig = new_figure(dpi)
    ax = fig.add_subplot()
    ticks = finite_ticks(run)
    ax.set_title(_title(run, "trajectories"), fontsize="medium")
    if not ticks:
        no_data(ax, "no tick recorded")
        return fig
    t = run.t[ticks]
    p_xy = _xy(run.p[ticks])
    t0, t1 = float(t[0]), float(t[-1])
    _draw_obstacles(ax, sc.obstacles, t0)
    for obs in sc.obstacles:  # a moving obstacle's path over the run
        if isinstance(obs, DiscObstacle) and obs.velocity_mps is not None:
            path = np.stack([disc_centre_m(obs, t0), disc_centre_m(obs, t1)])[:, :2]
            ax.plot(path[:, 0], path[:, 1], color="0.4", linestyle=":", lw=1.0, zorder=1)
    edges = sc.formation_edges()
    snapshots = np.unique(np.linspace(0, len(ticks) - 1, SNAPSHOTS).round().astype(int))
    for s in snapshots:
        for i, j in edges:
            ax.plot(p_xy[s, [i, j], 0], p_xy[s, [i, j], 1], color="0.6", lw=0.8, zorder=2)
    goals = _xy(sc.goal_positions())
    for i in range(sc.n_robots):
        rgb = robot_colour(i)
        ax.plot(p_xy[:, i, 0], p_xy[:, i, 1], color=rgb, lw=1.3, zorder=3)
        ax.plot(*p_xy[0, i], marker="o", color=rgb, markersize=6, zorder=4)
        ax.plot(*p_xy[-1, i], marker="s", color=rgb, markersize=6, zorder=4)
        if sc.formation is None:  # goals: each robot's own straight reference line
            ax.plot(*np.stack([p_xy[0, i], goals[i]]).T, color=rgb, linestyle="--", lw=0.7,
                    alpha=0.6, zorder=2)
            ax.plot(*goals[i], marker="x", color=rgb, markersize=7, zorder=5)
    handles: list[Any] = [
        Line2D([], [], marker="o", color="0.3", linestyle="", label="start"),
        Line2D([], [], marker="s", color="0.3", linestyle="", label="end"),
    ]
    extent = [p_xy.reshape(-1, 2), goals]
    if sc.formation is not None:
        schedule = FormationSchedule(sc)
        centre = np.stack([schedule.at(float(s)).centre for s in t])[:, :2]
        goal = _xy(sc.goal_centre())
        ax.plot(centre[:, 0], centre[:, 1], color="k", linestyle="--", lw=1.0, zorder=2)
        ax.plot(*goal, marker="*", color="k", markersize=12, linestyle="", zorder=5)
        extent += [centre, goal]
        handles += [
            Line2D([], [], color="0.6", lw=0.8, label=f"formation at {len(snapshots)} instants"),
            Line2D([], [], color="k", linestyle="--", label="reference centre c(t)"),
            Line2D([], [], marker="*", color="k", linestyle="", markersize=10,
                   label="goal (formation centre)"),
        ]
    else:
        handles += [
            Line2D([], [], color="0.3", linestyle="--", lw=0.7, label="reference line"),
            Line2D([], [], marker="x", color="0.3", linestyle="", label="goal"),
        ]
    if sc.obstacles:
        handles.append(Patch(facecolor="0.55", alpha=0.6, label=f"obstacle at t = {t0:g} s"))
    _outside_legend(fig, handles)
    _set_limits(ax, [*extent, *_obstacle_extent(sc.obstacles, [t0, t1])], sc.safety.d_min_m)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(True, alpha=0.3)
    return fig


def _time_figure(run: LoadedRun, dpi: int, ylabel: str, what: str) -> tuple[Figure, Axes]:
    fig = new_figure(dpi)
    ax = fig.add_subplot()
    ax.set_title(_title(run, what), fontsize="medium")
    ax.set_xlabel("t (s)")
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    return fig, ax


def _shade_filter_active(ax: Axes, s: StepSeries) -> None:
    """Shade the steps where the nominal control violated a collision row."""
    active = s.active_collision_rows > 0
    if np.any(active):
        ax.fill_between(s.t_s, 0, 1, where=active, step="post", color="tab:orange",
                        alpha=0.15, transform=ax.get_xaxis_transform(), lw=0,
                        label="filter acted (nominal violates a collision row)")


def min_distance_figure(run: LoadedRun, s: StepSeries, dpi: int) -> Figure:
    fig, ax = _time_figure(run, dpi, "smallest pair distance (m)", "minimum pair distance")
    safety = run.scenario.safety
    if run.scenario.n_robots < 2 or not np.any(np.isfinite(s.min_pair_distance_m)):
        no_data(ax, "fewer than two robots" if run.scenario.n_robots < 2 else "no data")
        return fig
    _shade_filter_active(ax, s)
    if not _keeps_d_min(run.scenario):
        # Robots of different sizes: each pair has its own barrier distance, so the figure
        # shows how close the closest pair came to its own.
        ax.set_ylabel("smallest pair distance - its barrier distance (m)")
        ax.plot(s.t_s, s.min_barrier_gap_m, color="tab:blue",
                label="over each step's segment")
        ax.axhline(0.0, color="tab:red", label="barrier distance (radii + clearance)")
        if safety.sampling_margin_m > 0:
            ax.axhline(safety.sampling_margin_m, color="tab:red", ls=":",
                       label="+ sampling margin (barrier)")
        _outside_legend(fig, ncols=2)
        return fig
    ax.plot(s.t_s, s.min_pair_distance_m, color="tab:blue", label="over each step's segment")
    ax.axhline(safety.d_min_m, color="tab:red", label=f"d_min = {safety.d_min_m:.2f} m")
    if safety.sampling_margin_m > 0:
        ax.axhline(safety.d_min_m + safety.sampling_margin_m, color="tab:red", ls=":",
                   label="d_min + sampling margin (barrier)")
    ax.set_ylim(bottom=0)
    _outside_legend(fig, ncols=2)
    return fig


def formation_error_figure(run: LoadedRun, s: StepSeries, dpi: int) -> Figure:
    goals = run.scenario.formation is None
    what = "tracking error" if goals else "formation error"
    fig, ax = _time_figure(run, dpi, f"{what} (m)", what)
    if not np.any(np.isfinite(s.formation_error_m)):
        no_data(ax, "no data")
        return fig
    ax.plot(s.t_s, s.formation_error_m, color="tab:purple",
            label="max_i |p_i - ref_i(t)| (own reference line)" if goals
            else "max_i |(p_i - centroid) - r_i(t)|")
    ax.set_ylim(bottom=0)
    ax.legend(loc="best", fontsize="small")
    return fig


def admm_figure(run: LoadedRun, s: StepSeries, dpi: int) -> Figure:
    fig = new_figure(dpi)
    top, bottom = fig.subplots(2, 1, sharex=True)
    top.set_title(_title(run, "ADMM per step"), fontsize="medium")
    admm = run.scenario.admm
    if np.any(np.isfinite(s.max_rounds)):
        top.plot(s.t_s, s.max_rounds, color="tab:blue", label="max over robots")
        top.plot(s.t_s, s.mean_rounds, color="tab:cyan", lw=0.8, label="mean over robots")
        top.axhline(admm.max_rounds, color="0.4", ls="--", lw=0.8,
                    label=f"round budget {admm.max_rounds}")
        top.set_ylim(bottom=0)
        top.legend(loc="best", fontsize="x-small")
    else:
        no_data(top, "no telemetry")
    top.set_ylabel("rounds")
    top.grid(True, alpha=0.3)
    if _has_positive(s.max_primal_residual_mps2):
        bottom.plot(s.t_s, s.max_primal_residual_mps2, color="tab:green",
                    label="max over robots")
        bottom.axhline(admm.tolerance_mps2, color="0.4", ls="--", lw=0.8,
                       label=f"tolerance {admm.tolerance_mps2:g} m/s²")
        bottom.set_yscale("log", nonpositive="mask")
        bottom.legend(loc="best", fontsize="x-small")
    elif np.any(np.isfinite(s.max_primal_residual_mps2)):
        bottom.plot(s.t_s, s.max_primal_residual_mps2, color="tab:green")
    else:
        no_data(bottom, "no telemetry")
    bottom.set_ylabel("primal residual (m/s²)")
    bottom.set_xlabel("t (s)")
    bottom.grid(True, alpha=0.3)
    return fig


def gap_figure(run: LoadedRun, s: StepSeries, dpi: int) -> Figure:
    fig, ax = _time_figure(run, dpi, "relative cost above the centralized QP",
                           "optimality gap per step")
    if not (np.any(np.isfinite(s.optimality_gap)) or np.any(np.isfinite(s.half_split_gap))):
        no_data(ax, "gaps not computed")
        return fig
    _shade_filter_active(ax, s)
    for values, colour, name in ((s.half_split_gap, "tab:gray", "half split (no rounds)"),
                                 (s.optimality_gap, "tab:blue", "applied (ADMM)")):
        known = np.isfinite(values)
        finite = values[known]
        # The max, not the median: most steps have no active row and a gap of ~0.
        worst = f", max {np.max(finite):.2e}" if finite.size else ""
        # Only the compared steps: a sample leaves NaN between them, which would break a
        # plain line into invisible single points.
        sampled = int(np.sum(known)) < int(np.sum(s.active_collision_rows >= 0))
        ax.plot(s.t_s[known], finite, color=colour, marker="." if sampled else None,
                label=name + worst + (f" ({finite.size} steps)" if sampled else ""))
    # symlog: gaps span 1e-9 to 1, and rounding can make one slightly negative.
    ax.set_yscale("symlog", linthresh=1e-6)
    ax.legend(loc="best", fontsize="small")
    return fig


def latency_figure(run: LoadedRun, s: StepSeries, dpi: int) -> Figure:
    fig, ax = _time_figure(run, dpi, "step latency (ms)", "step latency")
    if not np.any(np.isfinite(s.step_latency_ms)):
        why = ("not measured (in-memory run: virtual clock)"
               if run.params.get("latency_measured") is False else "no step latency recorded")
        no_data(ax, why)
        if np.any(np.isfinite(s.t_s)):
            ax.set_xlim(float(np.nanmin(s.t_s)), float(np.nanmax(s.t_s)))
        return fig
    ax.plot(s.t_s, s.step_latency_ms, color="tab:brown",
            label="tick received to last control received")
    ax.axhline(run.scenario.dt_s * 1e3, color="0.4", ls="--", lw=0.8,
               label=f"dt = {run.scenario.dt_s * 1e3:g} ms (real-time budget)")
    ax.set_ylim(bottom=0)
    ax.legend(loc="best", fontsize="small")
    return fig


# --------------------------------------------------------------------------- GIF


def gif_frames(n_ticks: int, max_frames: int = MAX_GIF_FRAMES) -> list[int]:
    """Tick indices of the GIF: evenly spaced, first and last included, at most
    ``max_frames``."""
    if n_ticks <= 0:
        return []
    count = min(n_ticks, max_frames)
    return [int(k) for k in np.unique(np.linspace(0, n_ticks - 1, count).round())]


def write_gif(run: LoadedRun, path: Path, *, dpi: int = DEFAULT_GIF_DPI,
              max_frames: int = MAX_GIF_FRAMES) -> Path:
    """Animate ``run`` to ``path`` (GIF via PillowWriter): robots, safety discs, formation
    edges, the formation reference, obstacles and trails."""
    sc = run.scenario
    ticks = finite_ticks(run)
    if not ticks:
        raise ValueError("write_gif: the run has no tick with known positions")
    frames = [ticks[k] for k in gif_frames(len(ticks), max_frames)]
    schedule = FormationSchedule(sc)
    d_min, n = sc.safety.d_min_m, sc.n_robots
    edges = sc.formation_edges()
    p_xy = _xy(run.p)
    sim_span_s = float(run.t[frames[-1]] - run.t[frames[0]])
    lo_fps, hi_fps = GIF_FPS_RANGE
    fps = round(min(hi_fps, max(lo_fps, len(frames) * GIF_SPEEDUP / max(sim_span_s, 1e-9))))

    fig = new_figure(dpi, GIF_SIZE_IN)
    ax = fig.add_subplot()
    refs = [_xy(schedule.at(float(run.t[k])).positions) for k in frames]
    _set_limits(ax, [p_xy[ticks].reshape(-1, 2), *refs,
                     *_obstacle_extent(sc.obstacles, [float(run.t[k]) for k in frames])],
                d_min)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(True, alpha=0.3)
    ax.set_title(_title(run, "run"), fontsize="medium")
    obstacle_discs = _draw_obstacles(ax, sc.obstacles, float(run.t[frames[0]]))
    disc_obstacles = [o for o in sc.obstacles if isinstance(o, DiscObstacle)]
    ref_edges = LineCollection([], colors="0.6", linestyles="--", linewidths=0.8, zorder=2)
    robot_edges = LineCollection([], colors="0.3", linewidths=1.2, zorder=3)
    ax.add_collection(ref_edges)
    ax.add_collection(robot_edges)
    (ref_dots,) = ax.plot([], [], linestyle="", marker="o", markerfacecolor="none",
                          color="0.55", zorder=2)
    trails = [ax.plot([], [], color=robot_colour(i), lw=1.0, alpha=0.7, zorder=2)[0]
              for i in range(n)]
    radius = sc.fleet().radius_m
    keeps_d_min = _keeps_d_min(sc)
    discs = [Circle((0.0, 0.0), float(radius[i]), facecolor=robot_colour(i), alpha=0.25,
                    edgecolor=robot_colour(i), zorder=3) for i in range(n)]
    for disc in discs:
        ax.add_patch(disc)
    dots = [ax.plot([], [], marker="o", color=robot_colour(i), zorder=4)[0] for i in range(n)]
    label = ax.text(0.02, 0.98, "", transform=ax.transAxes, va="top", fontsize="small",
                    family="monospace")
    series = step_series(run, compute_gaps=False)

    def draw(frame: int, k: int) -> None:
        upto = [m for m in ticks if m <= k]
        ref = refs[frame]
        ref_dots.set_data(ref[:, 0], ref[:, 1])
        ref_edges.set_segments([ref[[i, j]] for i, j in edges])
        robot_edges.set_segments([p_xy[k, [i, j]] for i, j in edges])
        for i in range(n):
            trails[i].set_data(p_xy[upto, i, 0], p_xy[upto, i, 1])
            discs[i].set_center((float(p_xy[k, i, 0]), float(p_xy[k, i, 1])))
            dots[i].set_data([p_xy[k, i, 0]], [p_xy[k, i, 1]])
        for patch, obs in zip(obstacle_discs, disc_obstacles, strict=True):
            c = disc_centre_m(obs, float(run.t[k]))
            patch.set_center((float(c[0]), float(c[1])))
        if keeps_d_min:
            dist = series.min_pair_distance_m[k]
            label.set_text(f"t = {run.t[k]:6.2f} s   min distance {dist:.3f} m"
                           f" (d_min {d_min:.2f})")
        else:
            gap = series.min_barrier_gap_m[k]
            label.set_text(f"t = {run.t[k]:6.2f} s   min gap to barrier {gap:.3f} m")

    draw(0, frames[0])
    fig.canvas.draw()
    # The axes limits never change: solve the layout once, not on every frame (it dominates
    # the frame time otherwise).
    fig.set_layout_engine(None)
    writer = PillowWriter(fps=fps)
    with writer.saving(fig, str(path), dpi):
        for frame, k in enumerate(frames):
            draw(frame, k)
            writer.grab_frame()
    return path


