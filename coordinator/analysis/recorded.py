"""Summaries of recorded runs: ``summarize_run`` on a ``LoadedRun``, and
``summarize_and_close`` for a live recorder (stop it, summarise what it holds, hand it the
summary to write). The recorder only records (``coordinator.record.writer``); the summary's
per-step QP re-solves run here, where the caller can choose to skip them.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Protocol

import numpy as np

from coordinator.analysis.sampling import DEFAULT_CENTRAL_STEPS, CentralSteps

if TYPE_CHECKING:  # the reader pulls in mcap; only its type is needed here
    from coordinator.record.reader import LoadedRun


class Recording(Protocol):
    """What ``summarize_and_close`` needs of a recorder (``RunRecorder`` is one)."""

    def stop(self) -> LoadedRun: ...
    def record_stats(self, run: LoadedRun) -> dict[str, object]: ...
    def close(self, summary: dict[str, object] | None = None) -> None: ...


def summarize_run(run: LoadedRun, *, wall_time_s: float, messages: dict[str, int],
                  exit_reason: str, compute_gaps: bool = True,
                  extra: dict[str, object] | None = None,
                  central_steps: CentralSteps = DEFAULT_CENTRAL_STEPS,
                  sim_controls: Mapping[str, object] | None = None) -> dict[str, object]:
    """``coordinator.analysis.summary.summarize`` on a recorded run: steps are the ticks but
    the last (the final tick starts no step). ``sim_controls``: the sim's counters (None:
    unknown)."""
    # On first use: the summary pulls in the reference QPs (scipy, OSQP), and the launcher
    # that imports this module is also imported by light commands (`safeform cmd`).
    from coordinator.analysis.summary import summarize

    sc = run.scenario
    n, dim = sc.n_robots, sc.dim
    if run.n_ticks == 0:
        # Nothing was received: one unknown tick, zero steps.
        t_s, p, v = np.full(1, np.nan), np.full((1, n, dim), np.nan), np.full((1, n, dim), np.nan)
    else:
        t_s, p, v = run.t, run.p, run.v
    k = run.n_steps
    return summarize(
        sc, t_s=t_s, p_m=p, v_mps=v, u_mps2=run.u[:k], u_des_mps2=run.u_des[:k],
        u_committed_mps2=run.u_committed[:k], rounds=run.rounds[:k],
        primal_residual_mps2=run.primal_residual[:k], step_latency_ms=run.step_latency_ms[:k],
        infeasible=run.infeasible[:k], fallback=run.fallback[:k], mode=run.mode, seed=run.seed,
        wall_time_s=wall_time_s, messages=messages, exit_reason=exit_reason,
        compute_gaps=compute_gaps, extra=extra, commands=run.commands,
        central_steps=central_steps, sim_controls=sim_controls,
        sim_braked=None if run.sim_braked is None else run.sim_braked[:k],
    )


def summarize_and_close(recorder: Recording, *, exit_reason: str, wall_time_s: float,
                        messages: dict[str, int], compute_gaps: bool = True,
                        extra: dict[str, object] | None = None,
                        central_steps: CentralSteps = DEFAULT_CENTRAL_STEPS,
                        sim_controls: Mapping[str, object] | None = None
                        ) -> dict[str, object]:
    """Stop ``recorder``, summarise what it recorded, write the summary into the record and
    ``summary.json``, close it; return the summary.

    ``messages`` holds the run's traffic counters (``sent``, ``received``,
    ``dropped_injected``, ``rejected``; missing keys count 0). The gap statistics re-solve
    the QPs of ``central_steps`` steps (a count, evenly spaced, or ``"all"``), about 5 ms a
    step at 5 robots and 0.1 s at 20; ``compute_gaps=False`` skips them (``safeform report``
    can still compute them from the record). ``extra`` is added to the
    summary as is (the launcher's fault and rejection reports); ``sim_controls``: the sim's
    counters (held, braked, ...; None: unknown), for ``fallback_fraction``. If summarising
    fails the record is still closed, with a minimal summary naming the error, and the error
    is raised.
    """
    run = recorder.stop()
    error: Exception | None = None
    summary: dict[str, object]
    try:
        summary = summarize_run(run, wall_time_s=wall_time_s, messages=messages,
                                exit_reason=exit_reason,
                                extra={**recorder.record_stats(run), **(extra or {})},
                                compute_gaps=compute_gaps, central_steps=central_steps,
                                sim_controls=sim_controls)
    except Exception as err:  # keep the record: write a minimal summary, then re-raise
        from coordinator.analysis.summary import json_safe

        error = err
        summary = json_safe({"scenario": run.scenario.name, "run_id": run.run_id,
                             "mode": run.mode, "seed": run.seed, "exit": exit_reason,
                             "wall_time_s": wall_time_s, "summary_error": repr(err)})
    recorder.close(summary)
    if error is not None:
        raise error
    return summary
