"""Record an in-memory run as a run directory, through the same ``RunRecorder`` as a real run.

``record_inmemory`` turns a ``coordinator.reference.inmemory.RunRecord`` into the ``run.mcap`` +
``summary.json`` a distributed run writes, by feeding the recorder the Tick, Control and
Telemetry messages the sim and the robots would have sent: ticks carry the states and the
acceleration the world applied (``record.u_applied``, control plus any disturbance) and the
age bound each announced (``record.age_bound_s``, 0 for a record without it), controls
the robots' committed ``record.u`` and nominal ``record.u_des``. Everything downstream
(``load_run``, ``safeform report``, the exports) then reads both kinds of run the same way.

What the in-memory record does not carry is recorded as unknown or zero, never invented:

- step latency: unknown (the recorder is made with ``latency_measured=False``); the in-memory
  bus runs on a virtual clock, so there is no message latency to report;
- ADMM traffic: no ``.../admm`` aggregates of ADMM messages (as in a real run without
  ``--record-admm``), and the per-step message counts ``load_run`` derives from telemetry are
  0 (the record has no per-step message counts); the run's totals are in
  ``summary.json["messages"]``;
- telemetry fields the record lacks (dual residual, solve and step times, per-robot collision
  rows and message counters) are 0, as the Telemetry model has no "unknown" value;
- runtime commands (``record.commands``): the record format has no channel for them yet; a
  warning event says they were left out.

The sim's counters (``record.sim_counts``: held, braked, late, stale controls; kept in real
time, and with process faults) go to the summary as the sim process's do, for
``fallback_fraction``; in lock-step a control a robot never committed is braked and shows as
that robot-step's status.

Receive times: tick k is "received" at ``t0_ns + t_k`` (sim time in ns), so the MCAP plays back
in Foxglove at sim speed; a step's controls and telemetry carry the same time.

A live view (``live``, ``safeform run --in-memory --live``) is fed by the same recorder. The
in-memory run is computed before it is replayed, in a fraction of its sim time, so a live
replay is paced (``paced``): tick k is handed to the recorder ``t_k`` of wall-clock time after
the replay started, and a viewer sees the fleet move at its own speed. Pacing changes when
messages are written, never what they hold.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from agent.step import control_status
from coordinator.analysis.recorded import summarize_and_close
from coordinator.analysis.sampling import DEFAULT_CENTRAL_STEPS, CentralSteps
from coordinator.analysis.summary import stats, summarize
from coordinator.record.channels import DEFAULT_SCENE_HZ
from coordinator.record.live import LiveSink
from coordinator.record.writer import RunRecorder
from coordinator.reference.inmemory import RunRecord
from protocol.messages import Control, Telemetry, Tick, pack

INMEMORY_MODE = "inmemory"


def record_inmemory(record: RunRecord, out_dir: Path, *, scenario_path: str | None = None,
                    run_id: str = "inmemory", seed: int | None = None,
                    t0_ns: int | None = None,
                    central_steps: CentralSteps = DEFAULT_CENTRAL_STEPS,
                    scene_hz: float | None = None, live: LiveSink | None = None,
                    paced: bool = False) -> Path:
    """Write ``record`` to ``out_dir`` (``run.mcap`` and ``summary.json``); return ``out_dir``.

    ``scenario_path``: the TOML file the scenario came from, stored in the record (None: the
    record holds the validated scenario model only). ``seed`` defaults to the scenario's (the
    one ``run_inmemory`` uses unless told otherwise), ``t0_ns`` to now; ``central_steps``:
    the steps the summary's central comparison re-solves; ``scene_hz``: the recorder's scene
    and metrics rate (None: its default); ``live``: a live view the recorder feeds;
    ``paced``: replay at the sim's pace (see the module docstring).
    """
    out_dir = Path(out_dir)
    sc = record.scenario
    n, dim = sc.n_robots, sc.dim
    n_steps = len(record.u)
    if record.p.shape != (n_steps + 1, n, dim) or len(record.t) != n_steps + 1:
        raise ValueError(f"record_inmemory: {n_steps} steps need {n_steps + 1} ticks of "
                         f"({n}, {dim}) states, got t {record.t.shape}, p {record.p.shape}")
    # What the world integrated (control plus any disturbance); older records lack it.
    applied = record.u_applied if record.u_applied.size else record.u
    if applied.shape != record.u.shape:
        raise ValueError(f"record_inmemory: u_applied has shape {applied.shape}, expected "
                         f"{record.u.shape}")
    t0 = time.time_ns() if t0_ns is None else int(t0_ns)
    recorder = RunRecorder(out_dir, sc, scenario_path=scenario_path or "", run_id=run_id,
                           mode=INMEMORY_MODE, seed=sc.seed if seed is None else seed,
                           latency_measured=False,
                           scene_hz=DEFAULT_SCENE_HZ if scene_hz is None else scene_hz,
                           live=live)
    wall0_s = time.monotonic()
    exit_reason = "error"
    try:
        recorder.on_event("replayed from an in-memory run (coordinator.reference.inmemory)", t0)
        if record.commands:
            # The record format has no command channel yet: say so instead of silently
            # measuring formation errors against the uncommanded schedule.
            recorder.on_event(f"{len(record.commands)} runtime command(s) of the in-memory run "
                              "are not recorded; formation errors and references in this "
                              "record ignore them", t0, "warning")
        for k in range(n_steps + 1):
            if paced:
                time.sleep(max(0.0, wall0_s + float(record.t[k]) - time.monotonic()))
            t_ns = t0 + round(float(record.t[k]) * 1e9)
            recorder.on_tick(Tick(step=k, t_s=float(record.t[k]), n_robots=n, dim=dim,
                                  p=pack(record.p[k]), v=pack(record.v[k]),
                                  u_applied=pack(applied[k - 1]) if k else (),
                                  braked=_braked(record, k - 1),
                                  age_bound_s=float(record.age_bound_s[k])
                                  if len(record.age_bound_s) == n_steps + 1 else 0.0,
                                  final=k == n_steps), t_ns)
            if k == n_steps:
                break
            for i in range(n):
                status = control_status(str(record.status[k, i]))
                # Validated like a received message: the status is one the model allows.
                recorder.on_control(Control.model_validate({
                    "step": k, "robot": i, "u": pack(record.u[k, i]),
                    "u_des": pack(record.u_des[k, i]), "status": status}), t_ns)
                primal = float(record.primal_residual[k, i])
                recorder.on_telemetry(Telemetry(
                    step=k, robot=i, rounds=max(int(record.rounds[k, i]), 0),
                    primal_residual_mps2=primal if np.isfinite(primal) and primal >= 0 else 0.0,
                    dual_residual_mps2=0.0, solve_time_s=0.0, step_time_s=0.0,
                    active_collision_rows=0, infeasible=status == "infeasible",
                    fallback=status in ("fallback", "brake")), t_ns)
        exit_reason = "completed"
    finally:
        # Close even on error: a half-fed recorder still leaves a readable record.
        held = record.held_gap
        extra: dict[str, object] | None = (
            {"optimality_gap_held": stats(held)} if np.any(np.isfinite(held)) else None)
        summarize_and_close(recorder, exit_reason=exit_reason,
                            wall_time_s=record.wall_time_s, messages=dict(record.messages),
                            central_steps=central_steps, sim_controls=record.sim_counts,
                            extra=extra)
    return out_dir


def summary_from_record(record: RunRecord, mode: str = "inmemory", seed: int | None = None,
                        wall_time_s: float | None = None, *, exit_reason: str = "completed",
                        compute_gaps: bool = True,
                        central_steps: CentralSteps = DEFAULT_CENTRAL_STEPS
                        ) -> dict[str, object]:
    """The summary of an in-memory run (``seed`` defaults to the scenario's, ``wall_time_s``
    to the record's; ``central_steps``: the steps the central comparison re-solves, see
    ``coordinator.analysis.sampling``)."""
    status = np.asarray(record.status)
    return summarize(
        record.scenario,
        t_s=np.asarray(record.t, dtype=np.float64),
        p_m=record.p,
        v_mps=record.v,
        u_mps2=record.u_applied,
        u_committed_mps2=record.u,
        u_des_mps2=record.u_des,
        rounds=np.asarray(record.rounds, dtype=np.float64),
        primal_residual_mps2=record.primal_residual,
        step_latency_ms=None,
        infeasible=status == "infeasible",
        fallback=(status == "fallback") | (status == "brake"),
        mode=mode,
        seed=record.scenario.seed if seed is None else seed,
        wall_time_s=record.wall_time_s if wall_time_s is None else wall_time_s,
        messages=record.messages,
        exit_reason=exit_reason,
        compute_gaps=compute_gaps,
        commands=record.commands,
        central_steps=central_steps,
        sim_controls=record.sim_counts,
        sim_braked=record.sim_braked if record.sim_braked.shape == status.shape else None,
    )


def _braked(record: RunRecord, step: int) -> tuple[int, ...]:
    """The robots the world braked over ``step`` (none before step 0, or in a record that
    does not say)."""
    if step < 0 or record.sim_braked.shape[0] <= step:
        return ()
    return tuple(int(r) for r in np.flatnonzero(record.sim_braked[step]))
