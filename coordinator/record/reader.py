"""Reading a run record back: ``load_run(run_dir)`` -> ``LoadedRun`` (arrays), and the store
that both this reader and the live recorder (``coordinator.record.writer``) fill.

The record's files, topics and schemas are ``coordinator.record.channels``.

A record without its footer (the coordinator died mid-run) loads as the prefix the writer
had flushed, with ``complete = False``.
"""

from __future__ import annotations

import json
import math
import struct
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zstandard
from google.protobuf.message import DecodeError
from mcap.exceptions import McapError
from mcap.records import Channel, Footer, Message, Schema
from mcap.stream_reader import StreamReader
from mcap_protobuf.decoder import DecoderFactory
from numpy.typing import NDArray

from coordinator.record.channels import (
    MCAP_NAME,
    MISSING_STATUS,
    SUMMARY_NAME,
    TOPIC_EVENTS,
    TOPIC_PARAMS,
    TOPIC_SUMMARY,
    VIZ_PREFIX,
)
from coordinator.record.foxglove import LEVEL_NAME
from protocol.arrays import BoolArray, FloatArray, IntArray
from protocol.messages import Command
from protocol.scenario import Scenario, ScenarioError, parse_scenario

# The cumulative message counters every telemetry message carries (``protocol.messages``).
TELEMETRY_COUNTERS = ("messages_sent", "messages_received", "messages_dropped_injected",
                      "messages_rejected")


def counter_deltas(current: Mapping[str, Any], previous: Mapping[str, Any] | None
                   ) -> dict[str, int]:
    """What a robot counted between two of its telemetry messages (``previous``: its one
    before, None for its first). A counter below its previous value means the robot was
    restarted and counts from 0 again, so the new value is the whole delta."""
    out: dict[str, int] = {}
    for name in TELEMETRY_COUNTERS:
        now = int(current.get(name) or 0)
        before = 0 if previous is None else int(previous.get(name) or 0)
        out[name] = now - before if now >= before else now
    return out


def floats(value: Any) -> FloatArray:
    """A JSON number array as float64 (numpy turns JSON ``null`` into NaN)."""
    return np.array(value, dtype=np.float64)


# --------------------------------------------------------------------------- shared store


@dataclass
class RecordStore:
    """What a run recorded, keyed by step: filled live by the recorder or from an MCAP."""

    ticks: dict[int, tuple[dict[str, Any], int]] = field(default_factory=dict)
    controls: dict[tuple[int, int], tuple[dict[str, Any], int]] = field(default_factory=dict)
    telemetry: dict[tuple[int, int], tuple[dict[str, Any], int]] = field(default_factory=dict)
    # Aggregates of the ADMM messages themselves: only in a run recorded with --record-admm.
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
    - ``sim_braked`` (T, N) bool: the sim gave robot i its braking control over
      ``[t_k, t_k + dt)`` for want of one of its own (tick k+1's ``braked``); None for a
      record whose ticks do not say (written before they did).
    - per-step message counts (T, N) int, from each robot's telemetry (its cumulative
      counters, differenced between its consecutive telemetry messages; -1: no telemetry):
      ``messages_sent`` (its publications: ADMM bundles, its control and telemetry),
      ``messages_received``,
      ``messages_dropped_injected`` and ``messages_rejected``.
    - ADMM aggregates (T, N) int: ``admm_messages`` sent by robot i in step k and
      ``admm_max_round``, the last round index (-1: none). With ``admm_recorded`` (a run
      recorded with ``--record-admm``) they count the ADMM entries (one per round and
      partner) the coordinator saw;
      without, they come from telemetry: ``messages_sent`` (its control and telemetry too)
      and ``rounds - 1``.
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
    messages_sent: IntArray
    messages_received: IntArray
    messages_dropped_injected: IntArray
    messages_rejected: IntArray
    admm_recorded: bool
    commands: tuple[Command, ...] = ()  # runtime formation/goal commands, in arrival order
    age_bound_s: FloatArray | None = None  # (T,) each tick's age bound (s); NaN: not received
    sim_braked: BoolArray | None = None

    @property
    def n_ticks(self) -> int:
        return len(self.t)

    @property
    def n_steps(self) -> int:
        """Control steps the sim integrated: one fewer than the ticks."""
        return max(len(self.t) - 1, 0)


def assemble_run(store: RecordStore, scenario: Scenario, *, run_id: str, mode: str, seed: int,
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
        p[k] = floats(tick["p"])
        v[k] = floats(tick["v"])
        if k >= 1 and len(tick["u_applied"]):
            u[k - 1] = floats(tick["u_applied"])
    sim_braked: BoolArray | None = None
    if store.ticks and all("braked" in tick for tick, _ in store.ticks.values()):
        sim_braked = np.zeros((n_t, n), dtype=np.bool_)
        for k, (tick, _) in store.ticks.items():
            if k >= 1:
                sim_braked[k - 1, [r for r in tick["braked"] if 0 <= r < n]] = True
    u_c = np.full((n_t, n, dim), np.nan)
    u_des = np.full((n_t, n, dim), np.nan)
    status = np.full((n_t, n), MISSING_STATUS, dtype="<U10")
    control_recv = np.full((n_t, n), -1, dtype=np.int64)
    for (k, i), (ctl, recv_ns) in store.controls.items():
        u_c[k, i] = floats(ctl["u"])
        u_des[k, i] = floats(ctl["u_des"])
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
    counts = telemetry_counts(store, n_t, n)
    admm_recorded = bool(store.admm)
    if admm_recorded:
        admm_messages = np.zeros((n_t, n), dtype=np.int64)
        admm_round = np.full((n_t, n), -1, dtype=np.int64)
        for (k, i), agg in store.admm.items():
            if k < n_t:
                admm_messages[k, i] = agg["messages"]
                admm_round[k, i] = agg["max_round"]
    else:
        admm_messages = np.maximum(counts["messages_sent"], 0)
        admm_round = np.where(np.isfinite(tel["rounds"]), np.nan_to_num(tel["rounds"]) - 1,
                              -1).astype(np.int64)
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
        messages_sent=counts["messages_sent"], messages_received=counts["messages_received"],
        messages_dropped_injected=counts["messages_dropped_injected"],
        messages_rejected=counts["messages_rejected"], admm_recorded=admm_recorded,
        age_bound_s=np.asarray([float(store.ticks[k][0].get("age_bound_s", 0.0))
                                if k in store.ticks else math.nan for k in range(n_t)],
                               dtype=np.float64),
        sim_braked=sim_braked,
    )


def telemetry_counts(store: RecordStore, n_ticks: int, n_robots: int) -> dict[str, IntArray]:
    """Each robot's per-step message counts (``TELEMETRY_COUNTERS``, (T, N), -1 where it sent
    no telemetry): its cumulative counters differenced in step order (``counter_deltas``)."""
    out = {name: np.full((n_ticks, n_robots), -1, dtype=np.int64)
           for name in TELEMETRY_COUNTERS}
    previous: dict[int, dict[str, Any]] = {}
    for k, i in sorted(store.telemetry):
        msg = store.telemetry[(k, i)][0]
        if k < n_ticks and i < n_robots:
            for name, value in counter_deltas(msg, previous.get(i)).items():
                out[name][k, i] = value
        previous[i] = msg
    return out


# --------------------------------------------------------------------------- loader


def _read_mcap(path: Path) -> tuple[list[tuple[str, dict[str, Any], int]], bool]:
    """Every message as ``(topic, payload, log_time_ns)`` in file order, and whether the file
    is complete. A truncated file (coordinator killed) yields what precedes the damage.

    JSON channels are decoded as they are; of the protobuf ones (Foxglove's) only the events
    are read (``_log_payload``), the scene and poses are skipped: they are drawn from the
    ticks, and decoding them would only cost time."""
    out: list[tuple[str, dict[str, Any], int]] = []
    channels: dict[int, Channel] = {}
    schemas: dict[int, Schema] = {}
    decoders: dict[int, Callable[[bytes], Any]] = {}
    protobuf = DecoderFactory()  # per file: it caches its decoders by the file's schema ids
    complete = False
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Message) and record.channel_id in channels:
                    channel = channels[record.channel_id]
                    if channel.topic.startswith(VIZ_PREFIX):
                        continue
                    if channel.message_encoding == "json":
                        out.append((channel.topic, json.loads(record.data), record.log_time))
                    elif channel.topic == TOPIC_EVENTS:
                        decode = decoders.get(channel.id)
                        if decode is None:
                            decode = protobuf.decoder_for(channel.message_encoding,
                                                           schemas.get(channel.schema_id))
                            if decode is None:
                                continue  # an encoding no decoder knows: not ours
                            decoders[channel.id] = decode
                        out.append((channel.topic, _log_payload(decode(record.data)),
                                    record.log_time))
                elif isinstance(record, Footer):
                    complete = True
        except (McapError, EOFError, ValueError, OSError, struct.error, zstandard.ZstdError,
                DecodeError):
            # Truncated or damaged tail: what came before is still a valid prefix.
            complete = False
    return out, complete


def _log_payload(log: Any) -> dict[str, Any]:
    """A decoded ``foxglove.Log`` (protobuf) as the JSON ``foxglove.Log`` of older records."""
    return {"timestamp": {"sec": int(log.timestamp.seconds), "nsec": int(log.timestamp.nanos)},
            "level": int(log.level), "message": str(log.message), "name": str(log.name)}


def _robot_of(topic: str) -> int:
    parts = topic.split("/")
    return int(parts[parts.index("robot") + 1])


def load_run(run_dir: str | Path) -> LoadedRun:
    """Read ``run_dir/run.mcap`` (and ``summary.json`` if present) back into arrays."""
    run_dir = Path(run_dir)
    messages, complete = _read_mcap(run_dir / MCAP_NAME)
    params: dict[str, Any] | None = None
    mcap_summary: dict[str, Any] | None = None
    store = RecordStore()
    for topic, payload, log_ns in messages:
        if topic == TOPIC_PARAMS:
            params = params or payload
        elif topic == TOPIC_SUMMARY:
            mcap_summary = payload
        elif topic == TOPIC_EVENTS:
            ts = payload["timestamp"]
            store.events.append((ts["sec"] * 1_000_000_000 + ts["nsec"],
                                 LEVEL_NAME.get(payload["level"], "info"), payload["message"]))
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
    return assemble_run(store, scenario, run_id=params["run_id"], mode=params["mode"],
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
