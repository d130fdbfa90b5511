"""MCAP run record: the coordinator's ``RunRecorder`` (writer) and ``load_run`` (reader).

A run directory holds ``run.mcap`` and, once the recorder is closed, ``summary.json``.

Channels of ``run.mcap`` (message encoding ``json``, schema encoding ``jsonschema``; Foxglove
and ``mcap.reader.make_reader`` read it as is). Each message's ``log_time`` is the time the
coordinator received it (ns, the clock of the ``t_recv_ns`` arguments); ``publish_time`` is the
sim time of its step (ns since the start of the run) where known.

Topics, each ``topic`` (schema): one message per ...

- ``/run/params`` (safeform.RunParams): run, written first: scenario parameters, the
  validated scenario and the TOML text it came from.
- ``safeform/@v1/<run>/sim/tick`` (safeform.Tick): received tick, the first per step.
- ``safeform/@v1/<run>/robot/<i>/control`` (safeform.Control): received control, the first
  per step and robot.
- ``safeform/@v1/<run>/robot/<i>/telemetry`` (safeform.Telemetry): likewise.
- ``safeform/@v1/<run>/robot/<i>/admm`` (safeform.AdmmStep): step and sending robot, the
  ADMM messages it sent aggregated.
- ``/metrics/step`` (safeform.StepMetrics): tick, derived live metrics (formation error,
  segment minimum distance, step latency, ADMM rounds and primal residual, ADMM messages,
  run totals of injected drops and rejected messages); each field plots directly in
  Foxglove's Plot panel (``/metrics/step.min_pair_distance_m``).
- ``/viz/scene`` (foxglove.SceneUpdate): tick, the 3D scene (robots, safety discs of radius
  ``d_min/2``, formation edges, formation reference, obstacles); see
  ``coordinator.record.foxglove``.
- ``/viz/robot/<i>/pose`` (foxglove.PoseInFrame): tick and robot, position and heading.
- ``/run/events`` (foxglove.Log): event (liveliness joins and losses, warnings).
- ``/run/summary`` (safeform.RunSummary): run, written last (also in ``summary.json``).

A recorder made with ``latency_measured=False`` (a replayed in-memory run, which has no
message latency) records step latency as unknown (``null`` / NaN) instead of a fabricated 0.

ADMM traffic is aggregated (count, neighbours, last round, flags) because it is O(rounds x
neighbours) messages a step and would dominate the file; the aggregate of step k is written
once tick k+2 arrives (or at close), and messages of a step already written are counted as
late and otherwise ignored.

Vectors are JSON arrays; a state or control of N robots is N arrays of ``dim`` numbers.
Non-finite numbers are written as ``null`` (JSON has no NaN) and read back as NaN.

The writer flushes a chunk about every second, so a coordinator that dies mid-run leaves a
readable prefix: ``load_run`` then returns what was recorded with ``complete = False``.
"""

from __future__ import annotations

import json
import math
import os
import struct
import threading
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import zstandard
from mcap.exceptions import McapError
from mcap.records import Channel, Footer, Message
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer
from numpy.typing import NDArray

from agent.schedules import FormationSchedule
from coordinator.analysis.summary import formation_errors_m, json_safe, pair_distance_m, summarize
from coordinator.record import foxglove
from protocol import keys
from protocol.messages import Command, Control, ShareRound, Telemetry, Tick
from protocol.scenario import Scenario, ScenarioError, parse_scenario
from sim.dynamics import segment_min_distance

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

MCAP_NAME = "run.mcap"
SUMMARY_NAME = "summary.json"
RECORD_FORMAT_VERSION = 1

TOPIC_PARAMS = "/run/params"
TOPIC_SUMMARY = "/run/summary"
TOPIC_EVENTS = "/run/events"
TOPIC_METRICS = "/metrics/step"

MISSING_STATUS = "missing"
EventLevel = Literal["debug", "info", "warning", "error"]
# foxglove.Log levels: UNKNOWN=0, DEBUG=1, INFO=2, WARNING=3, ERROR=4, FATAL=5.
_FOXGLOVE_LEVEL: dict[str, int] = {"debug": 1, "info": 2, "warning": 3, "error": 4}
_LEVEL_NAME = {v: k for k, v in _FOXGLOVE_LEVEL.items()}

# A chunk is written at most this often; smaller means less lost when the coordinator dies.
_FLUSH_PERIOD_S = 1.0
_CHUNK_SIZE_BYTES = 256 * 1024


# --------------------------------------------------------------------------- JSON schemas

_NUMBER = {"type": ["number", "null"]}
_INT = {"type": "integer"}


def _vectors(description: str) -> dict[str, Any]:
    return {"type": "array", "description": description,
            "items": {"type": "array", "items": _NUMBER}}


def _vector(description: str) -> dict[str, Any]:
    return {"type": "array", "description": description, "items": _NUMBER}


def _object(title: str, description: str, properties: dict[str, Any],
            open_ended: bool = False) -> dict[str, Any]:
    return {"title": title, "description": description, "type": "object",
            "properties": properties, "additionalProperties": open_ended}


_SCHEMAS: dict[str, dict[str, Any]] = {
    "safeform.RunParams": _object(
        "safeform.RunParams",
        "Run parameters: d_min (m), alpha1/alpha2 (1/s), u_max (m/s^2), dt (s), the scenario "
        "as validated (scenario) and the TOML text it was loaded from (scenario_toml).",
        {"format_version": _INT, "run_id": {"type": "string"}, "mode": {"type": "string"},
         "seed": _INT, "scenario_name": {"type": "string"},
         "scenario_path": {"type": "string"}, "d_min": _NUMBER, "alpha1": _NUMBER,
         "alpha2": _NUMBER, "u_max": _NUMBER, "dt": _NUMBER, "n_robots": _INT, "dim": _INT,
         "steps": _INT, "sampling_margin": _NUMBER, "scenario_toml": {"type": ["string", "null"]},
         "scenario": {"type": "object"}, "t_start_ns": _INT,
         "latency_measured": {"type": "boolean"}},
        open_ended=True,
    ),
    "safeform.Tick": _object(
        "safeform.Tick",
        "The sim's tick: states (m, m/s) at step, and the control (m/s^2) applied over the "
        "previous step (empty at step 0).",
        {"step": _INT, "t_s": _NUMBER, "n_robots": _INT, "dim": _INT, "final": {"type": "boolean"},
         "p": _vectors("positions (m), one array per robot"),
         "v": _vectors("velocities (m/s), one array per robot"),
         "u_applied": _vectors("control applied over the previous step (m/s^2)"),
         "age_bound_s": {"type": "number", "description": "bound on the state's age when a "
                         "control computed from it takes effect (s; 0 in lock-step)"}},
    ),
    "safeform.Control": _object(
        "safeform.Control",
        "A robot's committed control and its nominal control (m/s^2) for step.",
        {"step": _INT, "robot": _INT, "u": _vector("committed control (m/s^2)"),
         "u_des": _vector("nominal control (m/s^2)"),
         "status": {"type": "string", "enum": ["ok", "infeasible", "fallback", "brake"]}},
    ),
    "safeform.Telemetry": Telemetry.model_json_schema(),
    "safeform.Command": Command.model_json_schema(),
    "safeform.AdmmStep": _object(
        "safeform.AdmmStep",
        "The ADMM messages one robot sent in one step, as seen by the coordinator.",
        {"step": _INT, "robot": _INT, "messages": _INT,
         "neighbours": {"type": "array", "items": _INT},
         "max_round": _INT, "settled": {"type": "boolean"}, "done_messages": _INT,
         "first_recv_ns": _INT, "last_recv_ns": _INT},
    ),
    "safeform.StepMetrics": _object(
        "safeform.StepMetrics",
        "Live metrics at a tick: formation error (m), smallest pair distance over the step's "
        "segment (m; at the tick itself if the step's control is unknown), step latency (ms, "
        "tick received to last control received; null if not measured), the largest ADMM "
        "round count and primal residual (m/s^2) over the robots' telemetry, ADMM messages "
        "seen, and the run totals so far of messages dropped by fault injection and rejected "
        "(sums of the robots' cumulative telemetry counters; null without telemetry).",
        {"step": _INT, "t_s": _NUMBER, "formation_error_m": _NUMBER,
         "min_pair_distance_m": _NUMBER, "step_latency_ms": _NUMBER, "controls_received": _INT,
         "max_rounds": {"type": ["integer", "null"]}, "max_primal_residual_mps2": _NUMBER,
         "admm_messages": _INT,
         "messages_dropped_injected_total": {"type": ["integer", "null"]},
         "messages_rejected_total": {"type": ["integer", "null"]}},
    ),
    "safeform.RunSummary": {"title": "safeform.RunSummary", "type": "object",
                            "description": "coordinator.analysis.summary.summarize output",
                            "additionalProperties": True},
    "foxglove.Log": _object(
        "foxglove.Log", "A log message",
        {"timestamp": {"type": "object", "properties": {
            "sec": {"type": "integer", "minimum": 0},
            "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}},
         "level": {"type": "integer", "enum": [0, 1, 2, 3, 4, 5]},
         "message": {"type": "string"}, "name": {"type": "string"},
         "file": {"type": "string"}, "line": {"type": "integer", "minimum": 0}},
    ),
    **foxglove.SCHEMAS,
}


def _encode(payload: dict[str, Any]) -> bytes:
    try:
        # Fast path: payloads of plain finite JSON values (the 3D scene of 50 robots encodes
        # 4x faster without the json_safe walk, and it is written every tick).
        return json.dumps(payload, separators=(",", ":"), allow_nan=False).encode()
    except (TypeError, ValueError):  # numpy values, NaN or inf: make them JSON first
        return json.dumps(json_safe(payload), separators=(",", ":"), allow_nan=False).encode()


def _floats(value: Any) -> FloatArray:
    """A JSON number array as float64 (numpy turns JSON ``null`` into NaN)."""
    return np.array(value, dtype=np.float64)


# --------------------------------------------------------------------------- shared store


@dataclass
class _Store:
    """What a run recorded, keyed by step: filled live by the recorder or from an MCAP."""

    ticks: dict[int, tuple[dict[str, Any], int]] = field(default_factory=dict)
    controls: dict[tuple[int, int], tuple[dict[str, Any], int]] = field(default_factory=dict)
    telemetry: dict[tuple[int, int], tuple[dict[str, Any], int]] = field(default_factory=dict)
    admm: dict[tuple[int, int], dict[str, Any]] = field(default_factory=dict)
    events: list[tuple[int, str, str]] = field(default_factory=list)
    commands: list[Command] = field(default_factory=list)

    def n_ticks(self) -> int:
        """Ticks spanned: a control of a step whose tick never arrived still gets a row."""
        steps = list(self.ticks)
        steps += [s for s, _ in self.controls] + [s for s, _ in self.telemetry]
        return max(steps) + 1 if steps else 0

    def step_latency_ms(self, step: int, n_robots: int) -> float:
        tick = self.ticks.get(step)
        recv = [self.controls[(step, i)][1] for i in range(n_robots) if (step, i) in self.controls]
        if tick is None or len(recv) < n_robots:
            return math.nan
        return (max(recv) - tick[1]) / 1e6


# --------------------------------------------------------------------------- loaded run


@dataclass(frozen=True)
class LoadedRun:
    """A recorded run as arrays. T = number of ticks (steps 0..T-1), N robots, n = dim.

    Missing data (a tick or a control the coordinator never received) is NaN in float
    arrays, -1 in integer ones, ``"missing"`` in ``status``.

    - ``t`` (T,) tick time (s); ``k * dt`` where tick k was not received.
    - ``tick_received`` (T,) bool; ``tick_recv_ns`` (T,) int receive time (ns).
    - ``p`` (T, N, n) positions (m), ``v`` (T, N, n) velocities (m/s) at each tick.
    - ``u`` (T, N, n) the control (m/s^2) the sim applied over ``[t_k, t_k + dt)``, taken
      from tick k+1's ``u_applied``; the last row is NaN (no step starts at the final tick),
      as is any row whose next tick is missing. ``u[:-1]`` pairs with ``p[:-1]``.
    - ``u_committed`` (T, N, n) the robots' committed controls, ``u_des`` (T, N, n) their
      nominal controls (m/s^2), ``status`` (T, N) str, ``control_recv_ns`` (T, N) int.
    - ``step_latency_ms`` (T,) from receiving tick k to receiving the last of the N controls
      of step k; NaN unless the tick and all N controls were received, and everywhere when
      ``params["latency_measured"]`` is False (a replayed in-memory run).
    - telemetry, (T, N): ``rounds`` (float, NaN = missing), ``primal_residual``,
      ``dual_residual`` (m/s^2), ``solve_time_s``, ``step_time_s``,
      ``active_collision_rows`` (as the robot counted it; float).
    - ``infeasible``, ``fallback`` (T, N) bool: from telemetry flags or the control status
      (``fallback`` includes ``brake``).
    - ADMM aggregates (T, N) int: ``admm_messages`` sent by robot i in step k and
      ``admm_max_round`` (-1: none seen).
    - ``events``: ``(t_ns, level, text)`` in recording order.
    - ``params``: at least ``d_min`` (m), ``alpha1``, ``alpha2`` (1/s), ``u_max`` (m/s^2),
      ``dt`` (s), ``n_robots``, ``dim``, plus ``run_id``, ``mode``, ``seed``,
      ``scenario_path``, ``scenario_toml`` (text or None), ``scenario`` (validated model dump).
    - ``scenario``: parsed from ``params["scenario_toml"]``; if that text is absent, does not
      parse, or differs from the scenario that actually ran (``params["scenario"]``, e.g.
      when the CLI overrode fields), the recorded model is used instead.
    - ``summary``: ``summary.json`` if present, else the ``/run/summary`` message, else None.
    - ``complete``: the MCAP ends with its footer (the recorder was closed).
    """

    run_id: str
    mode: str
    seed: int
    params: dict[str, Any]
    scenario: Scenario
    summary: dict[str, Any] | None
    complete: bool
    t: FloatArray
    tick_received: BoolArray
    tick_recv_ns: IntArray
    p: FloatArray
    v: FloatArray
    u: FloatArray
    u_committed: FloatArray
    u_des: FloatArray
    status: NDArray[np.str_]
    control_recv_ns: IntArray
    step_latency_ms: FloatArray
    rounds: FloatArray
    primal_residual: FloatArray
    dual_residual: FloatArray
    solve_time_s: FloatArray
    step_time_s: FloatArray
    active_collision_rows: FloatArray
    infeasible: BoolArray
    fallback: BoolArray
    admm_messages: IntArray
    admm_max_round: IntArray
    events: tuple[tuple[int, str, str], ...]
    commands: tuple[Command, ...] = ()  # runtime formation/goal commands, in arrival order
    age_bound_s: FloatArray | None = None  # (T,) each tick's age bound (s); NaN: not received

    @property
    def n_ticks(self) -> int:
        return len(self.t)

    @property
    def n_steps(self) -> int:
        """Control steps the sim integrated: one fewer than the ticks."""
        return max(len(self.t) - 1, 0)


def _assemble(store: _Store, scenario: Scenario, *, run_id: str, mode: str, seed: int,
              params: dict[str, Any], summary: dict[str, Any] | None,
              complete: bool) -> LoadedRun:
    n, dim, dt = scenario.n_robots, scenario.dim, scenario.dt_s
    n_t = store.n_ticks()
    t = np.arange(n_t, dtype=np.float64) * dt
    tick_received = np.zeros(n_t, dtype=np.bool_)
    tick_recv = np.full(n_t, -1, dtype=np.int64)
    p = np.full((n_t, n, dim), np.nan)
    v = np.full((n_t, n, dim), np.nan)
    u = np.full((n_t, n, dim), np.nan)
    for k, (tick, recv_ns) in store.ticks.items():
        t[k] = tick["t_s"]
        tick_received[k] = True
        tick_recv[k] = recv_ns
        p[k] = _floats(tick["p"])
        v[k] = _floats(tick["v"])
        if k >= 1 and len(tick["u_applied"]):
            u[k - 1] = _floats(tick["u_applied"])
    u_c = np.full((n_t, n, dim), np.nan)
    u_des = np.full((n_t, n, dim), np.nan)
    status = np.full((n_t, n), MISSING_STATUS, dtype="<U10")
    control_recv = np.full((n_t, n), -1, dtype=np.int64)
    for (k, i), (ctl, recv_ns) in store.controls.items():
        u_c[k, i] = _floats(ctl["u"])
        u_des[k, i] = _floats(ctl["u_des"])
        status[k, i] = ctl["status"]
        control_recv[k, i] = recv_ns
    tel = {name: np.full((n_t, n), np.nan) for name in (
        "rounds", "primal_residual_mps2", "dual_residual_mps2", "solve_time_s", "step_time_s",
        "active_collision_rows")}
    infeasible = np.isin(status, ["infeasible"])
    fallback = np.isin(status, ["fallback", "brake"])
    for (k, i), (msg, _) in store.telemetry.items():
        for name, arr in tel.items():
            arr[k, i] = math.nan if msg.get(name) is None else float(msg[name])
        infeasible[k, i] |= bool(msg.get("infeasible", False))
        fallback[k, i] |= bool(msg.get("fallback", False))
    admm_messages = np.zeros((n_t, n), dtype=np.int64)
    admm_round = np.full((n_t, n), -1, dtype=np.int64)
    for (k, i), agg in store.admm.items():
        if k < n_t:
            admm_messages[k, i] = agg["messages"]
            admm_round[k, i] = agg["max_round"]
    latency = np.asarray([store.step_latency_ms(k, n) for k in range(n_t)], dtype=np.float64)
    if params.get("latency_measured") is False:
        latency[:] = np.nan
    return LoadedRun(
        run_id=run_id, mode=mode, seed=seed, params=params, scenario=scenario, summary=summary,
        complete=complete, t=t, tick_received=tick_received, tick_recv_ns=tick_recv, p=p, v=v,
        u=u, u_committed=u_c, u_des=u_des, status=status, control_recv_ns=control_recv,
        step_latency_ms=latency, rounds=tel["rounds"],
        primal_residual=tel["primal_residual_mps2"], dual_residual=tel["dual_residual_mps2"],
        solve_time_s=tel["solve_time_s"], step_time_s=tel["step_time_s"],
        active_collision_rows=tel["active_collision_rows"], infeasible=infeasible,
        fallback=fallback, admm_messages=admm_messages, admm_max_round=admm_round,
        events=tuple(store.events), commands=tuple(store.commands),
        age_bound_s=np.asarray([float(store.ticks[k][0].get("age_bound_s", 0.0))
                                if k in store.ticks else math.nan for k in range(n_t)],
                               dtype=np.float64),
    )


def summarize_run(run: LoadedRun, *, wall_time_s: float, messages: dict[str, int],
                  exit_reason: str, compute_gaps: bool = True,
                  extra: dict[str, object] | None = None) -> dict[str, object]:
    """``coordinator.analysis.summary.summarize`` on a recorded run: steps are the ticks but
    the last (the final tick starts no step)."""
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
    )


# --------------------------------------------------------------------------- recorder


@dataclass
class _AdmmAggregate:
    first_recv_ns: int
    last_recv_ns: int
    messages: int = 0
    neighbours: set[int] = field(default_factory=set)
    max_round: int = -1
    settled: bool = False
    done_messages: int = 0


class RunRecorder:
    """Streams one run to ``out_dir/run.mcap``; ``close`` adds ``summary.json``.

    Thread-safe (one lock), so it may be fed from Zenoh callback threads or the asyncio loop.
    Re-published ticks, controls and telemetry are recorded once per step (and robot): the
    first copy wins. Messages that do not fit the scenario (robot id, dimensions) are counted
    and reported once per reason as an event, never raised. After ``close`` every call is a
    no-op.
    """

    def __init__(self, out_dir: Path, scenario: Scenario, *, scenario_path: str, run_id: str,
                 mode: str, seed: int, latency_measured: bool = True) -> None:
        """``scenario_path`` is the TOML file the scenario came from ("" for none: the record
        then holds the validated model only). ``latency_measured=False`` marks a run without
        message latency (a replayed in-memory run): step latency is recorded as unknown."""
        self.out_dir = Path(out_dir)
        self.scenario = scenario
        self.run_id = keys.check_run_id(run_id)
        self.mode = mode
        self.seed = seed
        self.scenario_path = scenario_path
        self._n = scenario.n_robots
        self._dim = scenario.dim
        self._dt = scenario.dt_s
        self._schedule = FormationSchedule(scenario)
        self._latency_measured = latency_measured
        self._edges = scenario.formation_edges()
        # Last heading per robot, so a robot that stops keeps facing where it went.
        self._heading = [foxglove.IDENTITY] * self._n
        self._lock = threading.Lock()
        self._store = _Store()
        self._admm_pending: dict[tuple[int, int], _AdmmAggregate] = {}
        self._admm_flushed_below = 0  # aggregates of steps below this are written
        self._metrics_done: set[int] = set()
        self._closed = False
        self._summary: dict[str, object] | None = None
        self.counts: dict[str, int] = {
            "tick": 0, "control": 0, "telemetry": 0, "admm": 0, "event": 0, "command": 0,
            "duplicates": 0, "invalid": 0, "late_admm": 0, "after_close": 0,
        }
        self._reported: set[str] = set()
        self._schema_ids: dict[str, int] = {}
        self._channel_ids: dict[str, int] = {}

        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.path = self.out_dir / MCAP_NAME
        self._stream = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        self._writer = Writer(self._stream, chunk_size=_CHUNK_SIZE_BYTES,
                              compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="safeform")
        self._last_flush = time.monotonic()
        self._t_start_ns = time.time_ns()
        toml_text = self._read_toml(scenario_path)
        self.params = self._params(toml_text)
        self._writer.add_metadata("safeform", {
            "run_id": run_id, "mode": mode, "seed": str(seed), "scenario": scenario.name,
            "scenario_path": scenario_path, "format_version": str(RECORD_FORMAT_VERSION)})
        self._write(TOPIC_PARAMS, "safeform.RunParams", self.params, self._t_start_ns, 0)
        if toml_text is None and scenario_path:
            self._event_locked(f"recorder: scenario file {scenario_path!r} is not readable; "
                               "load_run will use the recorded model", self._t_start_ns,
                               "warning")

    # ----------------------------------------------------------------- public callbacks

    def on_tick(self, tick: Tick, t_recv_ns: int) -> None:
        with self._lock:
            if not self._accept("tick"):
                return
            n_u, n_x = len(tick.u_applied), self._n * self._dim
            if tick.n_robots != self._n or tick.dim != self._dim or n_u not in (0, n_x) \
                    or len(tick.p) != n_x or len(tick.v) != n_x:
                self._invalid("tick", f"tick {tick.step}: n_robots={tick.n_robots} dim="
                              f"{tick.dim} u_applied={n_u} values do not fit the scenario "
                              f"({self._n} robots, dim {self._dim})", t_recv_ns)
                return
            if tick.step in self._store.ticks:
                self.counts["duplicates"] += 1
                return
            shape = (self._n, self._dim)
            payload: dict[str, Any] = {
                "step": tick.step, "t_s": tick.t_s, "n_robots": tick.n_robots, "dim": tick.dim,
                "final": tick.final, "p": tick.positions().tolist(),
                "v": tick.velocities().tolist(),
                "u_applied": np.asarray(tick.u_applied).reshape(shape).tolist() if n_u else [],
                "age_bound_s": tick.age_bound_s,
            }
            self._store.ticks[tick.step] = (payload, t_recv_ns)
            self._write(keys.sim_tick(self.run_id), "safeform.Tick", payload, t_recv_ns,
                        _sim_ns(tick.t_s))
            self._write_viz(tick, t_recv_ns)
            prev = tick.step - 1
            if prev in self._store.ticks and prev not in self._metrics_done:
                self._write_metrics(prev)
            self._flush_admm(below=tick.step - 1)
            self._maybe_flush_file()

    def on_control(self, control: Control, t_recv_ns: int) -> None:
        with self._lock:
            if not self._accept("control"):
                return
            if control.robot >= self._n or len(control.u) != self._dim \
                    or len(control.u_des) != self._dim:
                self._invalid("control", f"control from robot {control.robot}: robot id or "
                              f"vector length does not fit the scenario", t_recv_ns)
                return
            key = (control.step, control.robot)
            if key in self._store.controls:
                self.counts["duplicates"] += 1
                return
            payload: dict[str, Any] = {
                "step": control.step, "robot": control.robot, "u": list(control.u),
                "u_des": list(control.u_des), "status": control.status}
            self._store.controls[key] = (payload, t_recv_ns)
            self._write(keys.robot_control(self.run_id, control.robot), "safeform.Control",
                        payload, t_recv_ns, self._step_ns(control.step))

    def on_telemetry(self, telemetry: Telemetry, t_recv_ns: int) -> None:
        with self._lock:
            if not self._accept("telemetry"):
                return
            if telemetry.robot >= self._n:
                self._invalid("telemetry", f"telemetry from robot {telemetry.robot}: no such "
                              "robot in the scenario", t_recv_ns)
                return
            key = (telemetry.step, telemetry.robot)
            if key in self._store.telemetry:
                self.counts["duplicates"] += 1
                return
            payload = telemetry.model_dump(mode="json")
            self._store.telemetry[key] = (payload, t_recv_ns)
            self._write(keys.robot_telemetry(self.run_id, telemetry.robot),
                        "safeform.Telemetry", payload, t_recv_ns,
                        self._step_ns(telemetry.step))

    def on_admm(self, msg: ShareRound, t_recv_ns: int) -> None:
        with self._lock:
            if not self._accept("admm"):
                return
            if msg.src >= self._n or msg.dst >= self._n:
                self._invalid("admm", f"ADMM message {msg.src} -> {msg.dst}: no such robot",
                              t_recv_ns)
                return
            if msg.step < self._admm_flushed_below:
                self.counts["late_admm"] += 1
                return
            agg = self._admm_pending.get((msg.step, msg.src))
            if agg is None:
                agg = self._admm_pending[(msg.step, msg.src)] = _AdmmAggregate(t_recv_ns,
                                                                               t_recv_ns)
            agg.messages += 1
            agg.neighbours.add(msg.dst)
            agg.max_round = max(agg.max_round, msg.round)
            agg.settled = agg.settled or msg.settled
            agg.done_messages += int(msg.done)
            agg.first_recv_ns = min(agg.first_recv_ns, t_recv_ns)
            agg.last_recv_ns = max(agg.last_recv_ns, t_recv_ns)

    def on_command(self, command: Command, t_recv_ns: int) -> None:
        """A runtime command (``formation``, ``goal``, ``stop``) on ``.../cmd/<name>``; the
        summary re-applies formation and goal commands to the reference."""
        with self._lock:
            if not self._accept("command"):
                return
            if command.name != "stop":
                self._store.commands.append(command)
            payload = command.model_dump(mode="json")
            self._write(keys.command(self.run_id, command.name), "safeform.Command", payload,
                        t_recv_ns, 0)

    def on_event(self, text: str, t_ns: int, level: EventLevel = "info") -> None:
        """A free-text event (liveliness join/loss, warning) on ``/run/events``."""
        with self._lock:
            if not self._accept("event"):
                return
            self._event_locked(text, t_ns, level)

    def close(self, *, exit_reason: str, wall_time_s: float,
              messages: dict[str, int], compute_gaps: bool = True,
              extra: dict[str, object] | None = None) -> dict[str, object]:
        """Finish the MCAP (footer and index), write ``summary.json``, return the summary.

        ``messages`` holds the run's traffic counters (``sent``, ``received``,
        ``dropped_injected``, ``rejected``; missing keys count 0). Calling again returns the
        first summary. The summary's gap statistics re-solve every step's QPs, about 5 ms a
        step for 5 robots; ``compute_gaps=False`` skips them (``safeform report`` can still
        compute them from the record). ``extra`` is added to the summary as is (the
        launcher's fault and rejection reports).
        """
        with self._lock:
            if self._summary is not None or self._closed:
                return self._summary or {}
            self._closed = True
            self._flush_admm(below=None)
            for k in sorted(self._store.ticks):
                if k not in self._metrics_done:
                    self._write_metrics(k)
        # Closed: no callback mutates the store any more, so summarize without the lock.
        summary: dict[str, object]
        error: Exception | None = None
        try:
            run = _assemble(self._store, self.scenario, run_id=self.run_id, mode=self.mode,
                            seed=self.seed, params=self.params, summary=None, complete=True)
            summary = summarize_run(run, wall_time_s=wall_time_s, messages=messages,
                                    exit_reason=exit_reason,
                                    extra={**self._summary_extra(run), **(extra or {})},
                                    compute_gaps=compute_gaps)
        except Exception as err:  # keep the record: write a minimal summary, then re-raise
            error = err
            summary = json_safe({"scenario": self.scenario.name, "run_id": self.run_id,
                                 "mode": self.mode, "seed": self.seed, "exit": exit_reason,
                                 "wall_time_s": wall_time_s, "summary_error": repr(err)})
        try:
            self._write(TOPIC_SUMMARY, "safeform.RunSummary", summary, time.time_ns(),
                        self._step_ns(max(self._store.ticks, default=0)))
            self._writer.finish()  # type: ignore[no-untyped-call]  # mcap leaves it unannotated
        finally:
            self._stream.close()
        tmp = self.out_dir / (SUMMARY_NAME + ".tmp")
        tmp.write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")
        os.replace(tmp, self.out_dir / SUMMARY_NAME)  # readers never see half a file
        self._summary = summary
        if error is not None:
            raise error
        return summary

    @property
    def closed(self) -> bool:
        return self._closed

    # ----------------------------------------------------------------- internals

    def _accept(self, kind: str) -> bool:
        if self._closed:
            self.counts["after_close"] += 1
            return False
        self.counts[kind] += 1
        return True

    def _invalid(self, kind: str, text: str, t_ns: int) -> None:
        self.counts["invalid"] += 1
        if kind not in self._reported:  # once per kind: a misconfigured robot floods
            self._reported.add(kind)
            self._event_locked(f"recorder: ignored {text} (further ones counted only)", t_ns,
                               "warning")

    def _event_locked(self, text: str, t_ns: int, level: EventLevel) -> None:
        t_ns = max(0, int(t_ns))
        self._store.events.append((t_ns, level, text))
        payload = {"timestamp": {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000},
                   "level": _FOXGLOVE_LEVEL[level], "message": text, "name": "coordinator",
                   "file": "", "line": 0}
        self._write(TOPIC_EVENTS, "foxglove.Log", payload, t_ns, 0)

    def _step_ns(self, step: int) -> int:
        tick = self._store.ticks.get(step)
        return _sim_ns(tick[0]["t_s"] if tick is not None else step * self._dt)

    def _write(self, topic: str, schema: str, payload: dict[str, Any], log_time_ns: int,
               publish_time_ns: int) -> None:
        channel = self._channel_ids.get(topic)
        if channel is None:
            schema_id = self._schema_ids.get(schema)
            if schema_id is None:
                schema_id = int(self._writer.register_schema(
                    name=schema, encoding="jsonschema",
                    data=json.dumps(_SCHEMAS[schema]).encode()))
                self._schema_ids[schema] = schema_id
            channel = int(self._writer.register_channel(
                topic=topic, message_encoding="json", schema_id=schema_id))
            self._channel_ids[topic] = channel
        self._writer.add_message(channel_id=channel, log_time=max(0, int(log_time_ns)),
                                 data=_encode(payload), publish_time=max(0, publish_time_ns))

    def _maybe_flush_file(self) -> None:
        now = time.monotonic()
        if now - self._last_flush >= _FLUSH_PERIOD_S:
            self._writer.flush()  # type: ignore[no-untyped-call]  # mcap leaves it unannotated
            self._last_flush = now

    def _flush_admm(self, below: int | None) -> None:
        ready = sorted(k for k in self._admm_pending if below is None or k[0] < below)
        for key in ready:
            agg = self._admm_pending.pop(key)
            payload: dict[str, Any] = {
                "step": key[0], "robot": key[1], "messages": agg.messages,
                "neighbours": sorted(agg.neighbours), "max_round": agg.max_round,
                "settled": agg.settled, "done_messages": agg.done_messages,
                "first_recv_ns": agg.first_recv_ns, "last_recv_ns": agg.last_recv_ns}
            self._store.admm[key] = payload
            self._write(keys.robot_admm(self.run_id, key[1]), "safeform.AdmmStep", payload,
                        agg.first_recv_ns, self._step_ns(key[0]))
        if below is None:
            below = max([k[0] + 1 for k in self._store.admm] + [self._admm_flushed_below])
        self._admm_flushed_below = max(self._admm_flushed_below, below)

    def _write_viz(self, tick: Tick, t_recv_ns: int) -> None:
        """Foxglove channels of one tick: the 3D scene and every robot's pose."""
        p, v = tick.positions(), tick.velocities()
        ref = self._schedule.at(float(tick.t_s)) if math.isfinite(tick.t_s) else None
        if ref is not None:
            scene = foxglove.scene_update(
                t_ns=t_recv_ns, t_s=float(tick.t_s), p_m=p, v_mps=v,
                d_min_m=self.scenario.safety.d_min_m, edges=self._edges,
                reference_m=ref.positions,
                reference_centre_m=ref.centre if self.scenario.formation is not None else None,
                obstacles=self.scenario.obstacles)
            self._write(foxglove.TOPIC_SCENE, "foxglove.SceneUpdate", scene, t_recv_ns,
                        _sim_ns(tick.t_s))
        for i in range(self._n):
            if not np.all(np.isfinite(p[i])):
                continue  # JSON has no NaN; a pose of null coordinates helps no one
            heading = foxglove.heading_quaternion(v[i]) if np.all(np.isfinite(v[i])) else None
            if heading is not None:
                self._heading[i] = heading
            self._write(foxglove.robot_pose_topic(i), "foxglove.PoseInFrame",
                        foxglove.pose_in_frame(p[i], self._heading[i], t_recv_ns), t_recv_ns,
                        _sim_ns(tick.t_s))

    def _write_metrics(self, step: int) -> None:
        """Live metrics of tick ``step``; its segment needs the next tick's ``u_applied``."""
        self._metrics_done.add(step)
        tick, recv_ns = self._store.ticks[step]
        p, v = _floats(tick["p"]), _floats(tick["v"])
        nxt = self._store.ticks.get(step + 1)
        if nxt is not None and len(nxt[0]["u_applied"]):
            dist = segment_min_distance(p, v, _floats(nxt[0]["u_applied"]), self._dt) \
                if self._n > 1 else math.inf
        else:
            dist = pair_distance_m(p)
        # The summary's definition (centroid-relative, or per robot in a goals scenario).
        form_err = float(formation_errors_m(self.scenario, np.array([float(tick["t_s"])]),
                                            p[None])[0])
        tels = [self._store.telemetry[(step, i)][0] for i in range(self._n)
                if (step, i) in self._store.telemetry]
        admm = sum(a["messages"] for (s, _), a in self._store.admm.items() if s == step)
        admm += sum(a.messages for (s, _), a in self._admm_pending.items() if s == step)
        payload: dict[str, Any] = {
            "step": step, "t_s": tick["t_s"], "formation_error_m": form_err,
            "min_pair_distance_m": dist,
            "step_latency_ms": self._store.step_latency_ms(step, self._n)
            if self._latency_measured else None,
            "controls_received": sum(1 for i in range(self._n)
                                     if (step, i) in self._store.controls),
            "max_rounds": max((t["rounds"] for t in tels), default=None),
            "max_primal_residual_mps2": max((t["primal_residual_mps2"] for t in tels),
                                            default=None),
            "admm_messages": admm,
            "messages_dropped_injected_total": sum(t["messages_dropped_injected"] for t in tels)
            if tels else None,
            "messages_rejected_total": sum(t["messages_rejected"] for t in tels)
            if tels else None}
        self._write(TOPIC_METRICS, "safeform.StepMetrics", payload, recv_ns,
                    _sim_ns(tick["t_s"]))

    def _read_toml(self, scenario_path: str) -> str | None:
        try:
            return Path(scenario_path).read_text()
        except (OSError, UnicodeDecodeError):
            return None

    def _params(self, toml_text: str | None) -> dict[str, Any]:
        sc, safety = self.scenario, self.scenario.safety
        return {
            "format_version": RECORD_FORMAT_VERSION, "run_id": self.run_id, "mode": self.mode,
            "seed": self.seed, "scenario_name": sc.name, "scenario_path": self.scenario_path,
            "d_min": safety.d_min_m, "alpha1": safety.alpha1_per_s,
            "alpha2": safety.alpha2_per_s, "u_max": safety.u_max_mps2, "dt": sc.dt_s,
            "n_robots": sc.n_robots, "dim": sc.dim, "steps": sc.steps,
            "sampling_margin": safety.sampling_margin_m, "scenario_toml": toml_text,
            # Non-finite floats (e.g. an unlimited coupling radius) as "inf" strings, which
            # pydantic parses back; the JSON encoder would turn them into null, which it
            # rejects.
            "scenario": _nonfinite_as_strings(sc.model_dump(mode="json")),
            "t_start_ns": self._t_start_ns, "latency_measured": self._latency_measured,
        }

    def _summary_extra(self, run: LoadedRun) -> dict[str, object]:
        k = run.n_steps
        return {
            "run_id": self.run_id,
            "scenario_path": self.scenario_path,
            "recorder": {
                **self.counts,
                "ticks_recorded": int(run.tick_received.sum()),
                "missing_ticks": int((~run.tick_received).sum()),
                "missing_controls": int(np.sum(run.status[:k] == MISSING_STATUS)),
            },
        }


def _nonfinite_as_strings(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _nonfinite_as_strings(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_nonfinite_as_strings(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return repr(value)  # "inf", "-inf", "nan"
    return value


def _sim_ns(t_s: float) -> int:
    return max(0, round(float(t_s) * 1e9)) if math.isfinite(t_s) else 0


# --------------------------------------------------------------------------- loader


def _read_mcap(path: Path) -> tuple[list[tuple[str, dict[str, Any], int]], bool]:
    """Every message as ``(topic, payload, log_time_ns)`` in file order, and whether the file
    is complete. A truncated file (coordinator killed) yields what precedes the damage."""
    out: list[tuple[str, dict[str, Any], int]] = []
    channels: dict[int, Channel] = {}
    complete = False
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f).records:
                if isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Message) and record.channel_id in channels:
                    topic = channels[record.channel_id].topic
                    if topic.startswith(_VIZ_PREFIX):
                        continue  # derived from the ticks; decoding it would only cost time
                    out.append((topic, json.loads(record.data), record.log_time))
                elif isinstance(record, Footer):
                    complete = True
        except (McapError, EOFError, ValueError, OSError, struct.error, zstandard.ZstdError):
            # Truncated or damaged tail: what came before is still a valid prefix.
            complete = False
    return out, complete


_VIZ_PREFIX = "/viz/"


def _robot_of(topic: str) -> int:
    parts = topic.split("/")
    return int(parts[parts.index("robot") + 1])


def load_run(run_dir: str | Path) -> LoadedRun:
    """Read ``run_dir/run.mcap`` (and ``summary.json`` if present) back into arrays."""
    run_dir = Path(run_dir)
    messages, complete = _read_mcap(run_dir / MCAP_NAME)
    params: dict[str, Any] | None = None
    mcap_summary: dict[str, Any] | None = None
    store = _Store()
    for topic, payload, log_ns in messages:
        if topic == TOPIC_PARAMS:
            params = params or payload
        elif topic == TOPIC_SUMMARY:
            mcap_summary = payload
        elif topic == TOPIC_EVENTS:
            ts = payload["timestamp"]
            store.events.append((ts["sec"] * 1_000_000_000 + ts["nsec"],
                                 _LEVEL_NAME.get(payload["level"], "info"), payload["message"]))
        elif topic.endswith("/sim/tick"):
            store.ticks.setdefault(payload["step"], (payload, log_ns))
        elif topic.endswith("/control"):
            store.controls.setdefault((payload["step"], _robot_of(topic)), (payload, log_ns))
        elif topic.endswith("/telemetry"):
            store.telemetry.setdefault((payload["step"], _robot_of(topic)), (payload, log_ns))
        elif topic.endswith("/admm"):
            store.admm.setdefault((payload["step"], _robot_of(topic)), payload)
        elif "/cmd/" in topic and payload.get("name") != "stop":
            store.commands.append(Command.model_validate(payload))
    if params is None:
        raise ValueError(f"{run_dir / MCAP_NAME}: no {TOPIC_PARAMS} message; not a safeform "
                         "run record")
    scenario = _scenario_from_params(params)
    summary_path = run_dir / SUMMARY_NAME
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else mcap_summary
    return _assemble(store, scenario, run_id=params["run_id"], mode=params["mode"],
                     seed=int(params["seed"]), params=params, summary=summary,
                     complete=complete)


def _scenario_from_params(params: dict[str, Any]) -> Scenario:
    """The scenario from the stored TOML text; the recorded model when the text is absent or
    unusable, or parses to something other than what ran (fields overridden at launch)."""
    from_toml: Scenario | None = None
    text = params.get("scenario_toml")
    if isinstance(text, str):
        try:
            from_toml = parse_scenario(tomllib.loads(text), str(params.get("scenario_path")))
        except (tomllib.TOMLDecodeError, ScenarioError):
            from_toml = None
    recorded: Scenario | None = None
    try:
        recorded = parse_scenario(params["scenario"], "recorded scenario")
    except (KeyError, TypeError, ScenarioError):
        recorded = None  # a record from another version; the TOML text may still do
    if from_toml is not None and (recorded is None or from_toml == recorded):
        return from_toml
    if recorded is not None:
        return recorded
    raise ValueError("the run record holds no usable scenario (neither TOML text nor model)")
