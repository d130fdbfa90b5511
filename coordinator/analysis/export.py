"""Export a recorded run as long-format tables (CSV, or Parquet when pyarrow is installed).

Two tables, written to ``<run_dir>/export/`` unless told otherwise:

- ``robots.<ext>``: one row per tick per robot (T x N rows), columns ``step``, ``t_s``,
  ``robot``, ``p_x_m`` ``p_y_m`` [``p_z_m``], ``v_*_mps``, ``u_*_mps2`` (what the world
  applied over ``[t_k, t_k + dt)``: the control plus any disturbance), ``u_committed_*_mps2``
  (what the robot committed), ``u_des_*_mps2`` (its nominal control), ``rounds``,
  ``primal_residual_mps2``, ``dual_residual_mps2``, ``solve_time_s``, ``status``. The final
  tick starts no step: its controls and telemetry are NaN and its status ``missing``, as
  ``coordinator.record.writer.load_run`` returns them.
- ``steps.<ext>``: one row per tick, columns of ``StepSeries`` (below).

Numbers are written as Python's shortest round-trip repr (``nan``/``inf`` for non-finite),
which pandas, numpy and the ``csv`` module read back exactly::

    import pandas as pd
    robots = pd.read_csv("run/export/robots.csv")
    robots.pivot(index="t_s", columns="robot", values="p_x_m")

``step_series`` is also what ``coordinator.analysis.report`` plots, so figures and tables agree.
"""

from __future__ import annotations

import csv
import importlib
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from coordinator.analysis.sampling import CentralSteps, central_sample_steps, requested_in
from coordinator.analysis.summary import (
    comparable_steps,
    formation_errors_m,
    pair_barrier_gap_m,
    pair_distance_m,
    segment_barrier_gaps_m,
    segment_min_distances_m,
    step_comparisons,
)
from coordinator.record.reader import LoadedRun, load_run
from protocol.arrays import FloatArray, IntArray

ExportFormat = Literal["csv", "parquet"]
EXPORT_DIR = "export"
ROBOTS_TABLE = "robots"
STEPS_TABLE = "steps"
_AXES = ("x", "y", "z")
# StepSeries fields that are not one value per tick (they say which steps were compared).
_NOT_COLUMNS = frozenset({"compared_steps", "comparable"})


class ExportError(RuntimeError):
    """An export that cannot be written (e.g. Parquet without pyarrow)."""


@dataclass(frozen=True)
class StepSeries:
    """Per-tick series of a run (T = ticks; the last tick starts no step).

    - ``step`` (T,) int, ``t_s`` (T,) tick time (s).
    - ``min_pair_distance_m`` (T,): smallest pair distance over the step's ZOH segment (as in
      the summary's ``collisions``), at the tick itself where the step's control is unknown
      (always so for the final tick); NaN where the state is unknown.
    - ``formation_error_m`` (T,): ``max_i |(p_i - centroid) - r_i(t)|``; in a goals scenario
      ``max_i |p_i - ref_i(t)|`` (``coordinator.analysis.summary.formation_errors_m``).
    - ``step_latency_ms`` (T,): tick received to the last control received; NaN if unknown
      or not measured.
    - ``optimality_gap`` (T,): relative cost of the robots' committed joint control above the
      centralized QP on the same state; ``half_split_gap`` the same for the no-communication
      half split (the baseline). NaN where not computed (``compute_gaps=False``, or a step
      outside the sample: ``compared_steps``), unknown, or the central QP failed. These are
      the values whose statistics ``summary.json`` reports
      (``coordinator.analysis.summary.step_comparisons``, same inputs, same sample).
    - ``active_collision_rows`` (T,) int: collision rows the nominal control would violate
      (the filter had to act where > 0); -1 where unknown.
    - ``max_rounds``, ``mean_rounds`` (T,): ADMM rounds over the robots;
      ``max_primal_residual_mps2`` (T,): largest primal residual (m/s^2); NaN where no robot
      reported.
    - ``min_barrier_gap_m`` (T,): smallest pair distance minus that pair's own barrier
      distance (``protocol.fleet``; negative: inside it), over the segment as
      ``min_pair_distance_m``; the one to read in a fleet of different robots.
    """

    step: IntArray
    t_s: FloatArray
    min_pair_distance_m: FloatArray
    formation_error_m: FloatArray
    step_latency_ms: FloatArray
    optimality_gap: FloatArray
    half_split_gap: FloatArray
    active_collision_rows: IntArray
    max_rounds: FloatArray
    mean_rounds: FloatArray
    max_primal_residual_mps2: FloatArray
    min_barrier_gap_m: FloatArray
    # Not a table column: the steps whose QPs were re-solved, and those that could have been.
    compared_steps: IntArray | None = None
    comparable: NDArray[np.bool_] | None = None


def _row_reduce(values: FloatArray, how: Literal["max", "mean"]) -> FloatArray:
    """Max or mean over robots of (T, N), NaN for rows with no finite entry (no warning)."""
    out = np.full(len(values), np.nan)
    for k, row in enumerate(values):
        finite = row[np.isfinite(row)]
        if finite.size:
            out[k] = float(finite.max() if how == "max" else finite.mean())
    return out


def step_series(run: LoadedRun, *, compute_gaps: bool = True,
                central_steps: CentralSteps | None = None) -> StepSeries:
    """The per-tick series of ``run``. ``compute_gaps`` re-solves the centralized QP and the
    half split (about 5 ms a step at 5 robots, 0.1 s at 20) on ``central_steps`` steps (a
    count, evenly spaced, or ``"all"``; None: what the run's summary asked for, so the
    series holds exactly the steps the summary compared); without it the gaps are NaN."""
    sc = run.scenario
    n_t, k = run.n_ticks, run.n_steps
    dist = np.full(n_t, np.nan)
    barrier_gap = np.full(n_t, np.nan)
    barrier = sc.fleet().barrier_matrix_m()
    if k:
        dist[:k] = segment_min_distances_m(run.p, run.v, run.u[:k], sc.dt_s)
        barrier_gap[:k] = segment_barrier_gaps_m(run.p, run.v, run.u[:k], sc.dt_s, barrier)
    for i in range(n_t):  # no segment: the distance at the tick
        if np.isnan(dist[i]) and np.all(np.isfinite(run.p[i])):
            dist[i] = pair_distance_m(run.p[i])
            barrier_gap[i] = pair_barrier_gap_m(run.p[i], barrier)
    active = np.full(n_t, -1, dtype=np.int64)
    gap = np.full(n_t, np.nan)
    half = np.full(n_t, np.nan)
    comparable = np.zeros(k, dtype=bool)
    compared = np.zeros(0, dtype=np.int64)
    if k:
        # The same call, on the same arrays and the same sample, as summarize_run: the
        # summary's gap statistics are statistics of exactly these values.
        comparable = comparable_steps(run.t, run.p, run.v, run.u_committed[:k])
        if compute_gaps:
            limit = requested_in(run.summary) if central_steps is None else central_steps
            compared = central_sample_steps(comparable, limit)
        active[:k], gap[:k], half[:k] = step_comparisons(
            sc, run.t, run.p, run.v, run.u_committed[:k], run.u_des[:k],
            compute_gaps=compute_gaps, steps=compared)
    return StepSeries(
        step=np.arange(n_t, dtype=np.int64), t_s=run.t.copy(),
        min_pair_distance_m=dist,
        formation_error_m=formation_errors_m(sc, run.t, run.p) if n_t else np.zeros(0),
        step_latency_ms=run.step_latency_ms.copy(), optimality_gap=gap, half_split_gap=half,
        active_collision_rows=active, max_rounds=_row_reduce(run.rounds, "max"),
        mean_rounds=_row_reduce(run.rounds, "mean"),
        max_primal_residual_mps2=_row_reduce(run.primal_residual, "max"),
        min_barrier_gap_m=barrier_gap, compared_steps=compared, comparable=comparable)


# --------------------------------------------------------------------------- tables

Column = FloatArray | IntArray | NDArray[np.str_]


def robot_table(run: LoadedRun) -> dict[str, Column]:
    """The ``robots`` table as columns (T x N rows, tick-major)."""
    n_t, n, dim = run.n_ticks, run.scenario.n_robots, run.scenario.dim

    def flat(a: FloatArray) -> FloatArray:
        return np.asarray(a, dtype=np.float64).reshape(n_t * n)

    cols: dict[str, Column] = {
        "step": np.repeat(np.arange(n_t, dtype=np.int64), n),
        "t_s": np.repeat(run.t, n),
        "robot": np.tile(np.arange(n, dtype=np.int64), n_t),
    }
    for name, arr, unit in (("p", run.p, "m"), ("v", run.v, "mps"), ("u", run.u, "mps2"),
                            ("u_committed", run.u_committed, "mps2"),
                            ("u_des", run.u_des, "mps2")):
        for d in range(dim):
            cols[f"{name}_{_AXES[d]}_{unit}"] = flat(arr[:, :, d])
    cols["rounds"] = flat(run.rounds)
    cols["primal_residual_mps2"] = flat(run.primal_residual)
    cols["dual_residual_mps2"] = flat(run.dual_residual)
    cols["solve_time_s"] = flat(run.solve_time_s)
    cols["status"] = np.asarray(run.status).reshape(n_t * n)
    return cols


def step_table(series: StepSeries) -> dict[str, Column]:
    """The ``steps`` table as columns (one row per tick)."""
    return {f.name: getattr(series, f.name) for f in fields(series)
            if f.name not in _NOT_COLUMNS}


def _cell(value: object) -> str | int:
    if isinstance(value, float | np.floating):
        return repr(float(value))  # shortest exact round trip; nan / inf spelled out
    if isinstance(value, int | np.integer):
        return int(value)
    return str(value)


def _write_csv(path: Path, cols: dict[str, Column]) -> None:
    names = list(cols)
    n_rows = len(next(iter(cols.values()))) if cols else 0
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(names)
        for r in range(n_rows):
            writer.writerow([_cell(cols[c][r]) for c in names])


def _write_parquet(path: Path, cols: dict[str, Column]) -> None:
    # Imported by name: pyarrow is optional and has no type stubs here.
    pa = importlib.import_module("pyarrow")
    pq = importlib.import_module("pyarrow.parquet")
    table = pa.table({name: pa.array(np.asarray(col).tolist()
                                     if np.asarray(col).dtype.kind == "U" else col)
                      for name, col in cols.items()})
    pq.write_table(table, path)


def _require_pyarrow() -> None:
    try:
        importlib.import_module("pyarrow.parquet")
    except ImportError as err:
        raise ExportError("Parquet export needs pyarrow, which a plain install does not "
                          "bring: `pip install 'safeform[parquet]'` (or `pip install "
                          "pyarrow`), or export with fmt='csv'") from err


def export_run(run_dir: str | Path, *, fmt: ExportFormat, out_dir: Path | None = None,
               compute_gaps: bool = True) -> list[Path]:
    """Write the ``robots`` and ``steps`` tables of the run in ``run_dir``; return their paths.

    ``out_dir`` defaults to ``run_dir/export``. ``fmt="parquet"`` needs pyarrow (not a
    safeform dependency); without it an ``ExportError`` says how to get it, before any work.
    ``compute_gaps=False`` skips the optimality gaps (NaN), which cost QP solves per step;
    otherwise they are computed on the steps the run's summary compared (its sample, or every
    step after ``safeform report --central-steps all``), NaN on the others.
    """
    if fmt not in ("csv", "parquet"):
        raise ValueError(f"export format {fmt!r}: use 'csv' or 'parquet'")
    if fmt == "parquet":
        _require_pyarrow()
    run_dir = Path(run_dir)
    run = load_run(run_dir)
    out = Path(out_dir) if out_dir is not None else run_dir / EXPORT_DIR
    out.mkdir(parents=True, exist_ok=True)
    tables = {ROBOTS_TABLE: robot_table(run),
              STEPS_TABLE: step_table(step_series(run, compute_gaps=compute_gaps))}
    paths: list[Path] = []
    for name, cols in tables.items():
        path = out / f"{name}.{fmt}"
        (_write_csv if fmt == "csv" else _write_parquet)(path, cols)
        paths.append(path)
    return paths

