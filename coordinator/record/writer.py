"""The run recorder: ``RunRecorder`` streams one run's messages to ``run.mcap`` (channels and
schemas: ``coordinator.record.channels``) and writes the summary it is handed.

The recorder only records. The caller summarises: ``stop()`` returns what was recorded as a
``LoadedRun``, and ``close(summary)`` writes that summary into the record and next to it
(``coordinator.analysis.recorded.summarize_and_close`` does both for a live run).

A recorder made with ``latency_measured=False`` (a replayed in-memory run, which has no
message latency) records step latency as unknown (``null`` / NaN) instead of a fabricated 0.

Ticks, controls and telemetry are all recorded. The per-step ADMM figures (rounds,
residuals, messages sent, received, dropped and rejected) are the robots' telemetry, read back
by ``coordinator.record.reader``; the ADMM messages themselves are recorded only with
``record_admm`` (``safeform run --record-admm``, for debugging: the coordinator then also
subscribes to them), aggregated per step and robot by
``coordinator.record.admm_messages.AdmmMessageLog``.

The channels drawn from the ticks for viewing (the 3D scene, the robots' poses and the live
metrics) are written at ``scene_hz`` of sim time (every k-th step), and always for step 0 and
the last tick: they cost more to build than everything else the recorder writes, and the
summary and ``load_run`` work from the ticks, controls and telemetry, never from them.

Foxglove's channels (scene, poses, events) are the Foxglove SDK's typed messages, encoded
once (``coordinator.record.foxglove``); with a live view (``live``, ``safeform run --live``)
every message on a channel the view shows is handed to it as written
(``coordinator.record.live``), so a viewer sees the record itself.

The writer flushes a chunk about every second, so a coordinator that dies mid-run leaves a
readable prefix: ``load_run`` then returns what was recorded with ``complete = False``.
"""

from __future__ import annotations

import functools
import itertools
import json
import math
import os
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from mcap.writer import CompressionType, Writer

from agent.schedules import FormationSchedule
from coordinator.analysis.summary import formation_error_m, json_safe, pair_distance_m
from coordinator.record import foxglove
from coordinator.record.admm_messages import AdmmMessageLog
from coordinator.record.channels import (
    DEFAULT_SCENE_HZ,
    MCAP_NAME,
    MISSING_STATUS,
    RECORD_FORMAT_VERSION,
    SCHEMAS,
    SUMMARY_NAME,
    TOPIC_EVENTS,
    TOPIC_METRICS,
    TOPIC_PARAMS,
    TOPIC_SUMMARY,
    EventLevel,
)
from coordinator.record.live import ChannelSchema, LiveSink
from coordinator.record.reader import (
    LoadedRun,
    RecordStore,
    assemble_run,
    counter_deltas,
    floats,
)
from protocol import keys
from protocol.dynamics import segment_min_distance
from protocol.messages import Command, Control, ShareRound, Telemetry, Tick
from protocol.scenario import Scenario

# A chunk is written at most this often; smaller means less lost when the coordinator dies.
_FLUSH_PERIOD_S = 1.0
_CHUNK_SIZE_BYTES = 256 * 1024


# One encoder for every message: ``json.dumps`` with options builds a new one per call.
_JSON = json.JSONEncoder(separators=(",", ":"), allow_nan=False)


def _encode(payload: dict[str, Any]) -> bytes:
    try:
        # Fast path: payloads of plain finite JSON values (the 3D scene of 50 robots encodes
        # 4x faster without the json_safe walk, and it is written every tick).
        return _JSON.encode(payload).encode()
    except (TypeError, ValueError):  # numpy values, NaN or inf: make them JSON first
        return _JSON.encode(json_safe(payload)).encode()


@functools.cache
def channel_schema(schema: str) -> ChannelSchema:
    """How channels of ``schema`` are encoded: a Foxglove schema is the SDK's (protobuf), any
    other one of safeform's JSON schemas (``channels.SCHEMAS``)."""
    sdk = foxglove.SCHEMAS.get(schema)
    if sdk is None:
        return ChannelSchema(schema, "jsonschema", json.dumps(SCHEMAS[schema]).encode(), "json")
    return ChannelSchema(sdk.name, sdk.encoding, sdk.data, foxglove.MESSAGE_ENCODING)


def live_channels(n_robots: int) -> list[tuple[str, ChannelSchema]]:
    """The channels a live view shows for a run of ``n_robots``: ``(topic, schema)``."""
    named = [(TOPIC_PARAMS, "safeform.RunParams"), (TOPIC_EVENTS, foxglove.LOG_SCHEMA),
             (TOPIC_METRICS, "safeform.StepMetrics"),
             (foxglove.TOPIC_SCENE, foxglove.SCENE_SCHEMA),
             *((foxglove.robot_pose_topic(i), foxglove.POSE_SCHEMA) for i in range(n_robots)),
             (TOPIC_SUMMARY, "safeform.RunSummary")]
    return [(topic, channel_schema(schema)) for topic, schema in named]


def scene_stride_steps(scene_hz: float, dt_s: float) -> int:
    """Every how many steps the scene, poses and metrics are drawn for ``scene_hz`` of sim
    time (at least every step). Raises ValueError for a rate that is not a positive number."""
    if not (math.isfinite(scene_hz) and scene_hz > 0.0):
        raise ValueError(f"scene rate must be a positive number of Hz, not {scene_hz}")
    return max(1, round(1.0 / (scene_hz * dt_s)))


# --------------------------------------------------------------------------- recorder


class RunRecorder:
    """Streams one run to ``out_dir/run.mcap``; ``stop`` ends the recording and returns it,
    ``close(summary)`` writes the caller's summary and finishes the file.

    Thread-safe (one lock), so it may be fed from Zenoh callback threads or the asyncio loop.
    Re-published ticks, controls and telemetry are recorded once per step (and robot): the
    first copy wins. Messages that do not fit the scenario (robot id, dimensions) are counted
    and reported once per reason as an event, never raised. After ``stop`` every message
    is ignored.
    """

    def __init__(self, out_dir: Path, scenario: Scenario, *, scenario_path: str, run_id: str,
                 mode: str, seed: int, latency_measured: bool = True,
                 record_admm: bool = False, scene_hz: float = DEFAULT_SCENE_HZ,
                 live: LiveSink | None = None) -> None:
        """``scenario_path`` is the TOML file the scenario came from ("" for none: the record
        then holds the validated model only). ``latency_measured=False`` marks a run without
        message latency (a replayed in-memory run): step latency is recorded as unknown.
        ``record_admm``: record the ADMM messages ``on_admm`` is handed (else they are only
        counted, ``admm_ignored``). ``scene_hz``: the rate (Hz of sim time) of the scene,
        poses and live metrics (``scene_stride_steps``). ``live``: a live view
        (``coordinator.record.live``) handed every message written on a channel it shows."""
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
        self._radius_m = scenario.fleet().radius_m  # each robot's disc in the scene
        # Last heading per robot, so a robot that stops keeps facing where it went.
        self._heading = [foxglove.IDENTITY] * self._n
        self._lock = threading.Lock()
        self._store = RecordStore()
        self._admm_log = AdmmMessageLog(self._n, self._write_admm) if record_admm else None
        self._scene_stride = scene_stride_steps(scene_hz, self._dt)
        self._scene_hz = scene_hz
        self._metrics_done: set[int] = set()
        self._viz_done: set[int] = set()
        self._newest_tick: tuple[Tick, int] | None = None  # drawn at stop if it was not
        # Per step and robot, what the robot counted since its previous telemetry (live
        # metrics), and each robot's newest telemetry counters to difference against.
        self._tel_deltas: dict[tuple[int, int], dict[str, int]] = {}
        self._tel_newest: dict[int, tuple[int, dict[str, Any]]] = {}
        self._closed = False  # stopped: messages are no longer recorded
        self._stopped: LoadedRun | None = None
        self._finished = False  # the MCAP has its footer
        self.summary: dict[str, object] | None = None  # as written by close
        self.counts: dict[str, int] = {
            "tick": 0, "control": 0, "telemetry": 0, "admm": 0, "event": 0, "command": 0,
            "duplicates": 0, "invalid": 0, "late_admm": 0, "admm_ignored": 0,
            "after_close": 0,
        }
        self._reported: set[str] = set()
        self._live = live
        self._schema_ids: dict[str, int] = {}
        self._channel_ids: dict[str, int] = {}
        # Every message names its topic: built once per robot, not per message.
        self._tick_topic = keys.sim_tick(self.run_id)
        self._control_topics = [keys.robot_control(self.run_id, i) for i in range(self._n)]
        self._telemetry_topics = [keys.robot_telemetry(self.run_id, i) for i in range(self._n)]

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
        if live is not None:
            live.set_params(self.params)
            # Every channel the view shows exists from the start, so a client subscribes
            # to them before the first tick (a robot's pose before the robot is first drawn).
            for topic, schema in live_channels(self._n):
                live.advertise(topic, schema)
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
            braked = tick.braked
            if any(not 0 <= r < self._n for r in braked) \
                    or any(a >= b for a, b in itertools.pairwise(braked)):
                self._invalid("tick", f"tick {tick.step}: braked robots {list(braked)} are not "
                              f"increasing robot ids of the {self._n}", t_recv_ns)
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
                "age_bound_s": tick.age_bound_s, "braked": list(braked),
            }
            self._store.ticks[tick.step] = (payload, t_recv_ns)
            self._write(self._tick_topic, "safeform.Tick", payload, t_recv_ns,
                        _sim_ns(tick.t_s))
            if self._newest_tick is None or tick.step > self._newest_tick[0].step:
                self._newest_tick = (tick, t_recv_ns)
            if self._scene_due(tick.step, tick.final):
                self._write_viz(tick, t_recv_ns)
            prev = tick.step - 1
            prev_tick = self._store.ticks.get(prev)
            if prev_tick is not None and prev not in self._metrics_done \
                    and self._scene_due(prev, prev_tick[0]["final"]):
                self._write_metrics(prev)
            if self._admm_log is not None:
                self._admm_log.flush(below=tick.step - 1)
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
            self._write(self._control_topics[control.robot], "safeform.Control",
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
            # Differenced against the robot's telemetry of the step before, else its newest
            # older one (steps in between sent none); the reader does the same in step order.
            newest = self._tel_newest.get(telemetry.robot)
            before = self._store.telemetry.get((telemetry.step - 1, telemetry.robot))
            previous = before[0] if before is not None else (
                newest[1] if newest is not None and newest[0] < telemetry.step else None)
            self._tel_deltas[key] = counter_deltas(payload, previous)
            if newest is None or telemetry.step > newest[0]:
                self._tel_newest[telemetry.robot] = (telemetry.step, payload)
            self._write(self._telemetry_topics[telemetry.robot], "safeform.Telemetry",
                        payload, t_recv_ns, self._step_ns(telemetry.step))

    def on_admm(self, msg: ShareRound, t_recv_ns: int) -> None:
        """An ADMM message: aggregated only when recording them (``record_admm``)."""
        with self._lock:
            if self._admm_log is None and not self._closed:
                self.counts["admm_ignored"] += 1  # not subscribed: a stray one, not recorded
                return
            if not self._accept("admm") or self._admm_log is None:
                return
            late = self._admm_log.late
            problem = self._admm_log.on_message(msg, t_recv_ns)
            if problem is not None:
                self._invalid("admm", problem, t_recv_ns)
            self.counts["late_admm"] += self._admm_log.late - late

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
            # Also an event: a viewer's log shows when the operator steered the run.
            args = " ".join(f"{k}={v}" for k, v in sorted(command.args.items()))
            self._event_locked(f"command {command.name} {args}".rstrip(), t_recv_ns, "info")

    def on_event(self, text: str, t_ns: int, level: EventLevel = "info") -> None:
        """A free-text event (liveliness join/loss, warning) on ``/run/events``."""
        with self._lock:
            if not self._accept("event"):
                return
            self._event_locked(text, t_ns, level)

    def stop(self) -> LoadedRun:
        """Stop recording and return what was recorded, for the caller to summarise.

        Writes the ADMM aggregates and live metrics still pending, and the scene of the
        newest tick if it was not drawn (a run that ended early); every later message is
        ignored (counted ``after_close``). Calling again returns the same run. The MCAP stays
        open until ``close``, so the summary can still go into it."""
        with self._lock:
            if self._stopped is None:
                self._closed = True
                if self._admm_log is not None:
                    self._admm_log.flush(below=None)
                newest = max(self._store.ticks, default=None)
                for k in sorted(self._store.ticks):
                    if k not in self._metrics_done and (
                            k == newest or self._scene_due(k, self._store.ticks[k][0]["final"])):
                        self._write_metrics(k)
                if self._newest_tick is not None \
                        and self._newest_tick[0].step not in self._viz_done:
                    self._write_viz(*self._newest_tick)
                # Stopped: no callback mutates the store any more.
                self._stopped = assemble_run(
                    self._store, self.scenario, run_id=self.run_id, mode=self.mode,
                    seed=self.seed, params=self.params, summary=None, complete=True)
            return self._stopped

    def close(self, summary: dict[str, object] | None = None) -> None:
        """Stop (if not yet), then write ``summary`` (JSON-safe, as
        ``coordinator.analysis.recorded.summarize_and_close`` makes it) as the record's last
        message and as ``summary.json``, and finish the MCAP (footer and index). Without a
        summary the record is finished without one. Calling again does nothing."""
        self.stop()
        if self._finished:
            return
        self._finished = True
        try:
            if summary is not None:
                self._write(TOPIC_SUMMARY, "safeform.RunSummary", summary, time.time_ns(),
                            self._step_ns(max(self._store.ticks, default=0)))
            self._writer.finish()  # type: ignore[no-untyped-call]  # mcap leaves it unannotated
        finally:
            self._stream.close()
        if summary is not None:
            tmp = self.out_dir / (SUMMARY_NAME + ".tmp")
            tmp.write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")
            os.replace(tmp, self.out_dir / SUMMARY_NAME)  # readers never see half a file
            self.summary = summary

    def record_stats(self, run: LoadedRun) -> dict[str, object]:
        """What the recorder itself saw (message counts, duplicates, gaps), for the summary."""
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
        self._write_foxglove(TOPIC_EVENTS, foxglove.LOG_SCHEMA,
                             foxglove.log_message(text, t_ns, level), t_ns, 0)

    def _step_ns(self, step: int) -> int:
        tick = self._store.ticks.get(step)
        return _sim_ns(tick[0]["t_s"] if tick is not None else step * self._dt)

    def _write(self, topic: str, schema: str, payload: dict[str, Any], log_time_ns: int,
               publish_time_ns: int) -> None:
        """One message of a safeform channel (JSON, ``channels.SCHEMAS[schema]``)."""
        self._write_bytes(topic, channel_schema(schema), _encode(payload), log_time_ns,
                          publish_time_ns)

    def _write_foxglove(self, topic: str, schema: str, message: foxglove.FoxgloveMessage,
                        log_time_ns: int, publish_time_ns: int) -> None:
        """One message of a Foxglove channel: the SDK's typed message, encoded once (protobuf)
        for the file and the live view alike."""
        self._write_bytes(topic, channel_schema(schema), message.encode(), log_time_ns,
                          publish_time_ns)

    def _write_bytes(self, topic: str, schema: ChannelSchema, data: bytes, log_time_ns: int,
                     publish_time_ns: int) -> None:
        channel = self._channel_ids.get(topic)
        if channel is None:
            schema_id = self._schema_ids.get(schema.name)
            if schema_id is None:
                schema_id = int(self._writer.register_schema(
                    name=schema.name, encoding=schema.encoding, data=schema.data))
                self._schema_ids[schema.name] = schema_id
            channel = int(self._writer.register_channel(
                topic=topic, message_encoding=schema.message_encoding, schema_id=schema_id))
            self._channel_ids[topic] = channel
        log_time_ns = max(0, int(log_time_ns))
        self._writer.add_message(channel_id=channel, log_time=log_time_ns, data=data,
                                 publish_time=max(0, publish_time_ns))
        if self._live is not None and self._live.shows(topic):
            self._live.publish(topic, schema, data, log_time_ns)

    def _maybe_flush_file(self) -> None:
        now = time.monotonic()
        if now - self._last_flush >= _FLUSH_PERIOD_S:
            self._writer.flush()  # type: ignore[no-untyped-call]  # mcap leaves it unannotated
            self._last_flush = now

    def _write_admm(self, step: int, robot: int, payload: dict[str, Any],
                    log_time_ns: int) -> None:
        """One step's aggregate of a robot's ADMM messages (``AdmmMessageLog``)."""
        self._store.admm[(step, robot)] = payload
        self._write(keys.robot_admm(self.run_id, robot), "safeform.AdmmStep", payload,
                    log_time_ns, self._step_ns(step))

    def _scene_due(self, step: int, final: bool) -> bool:
        """Whether the scene, poses and metrics of ``step`` are drawn (``scene_hz``)."""
        return final or step % self._scene_stride == 0

    def _write_viz(self, tick: Tick, t_recv_ns: int) -> None:
        """Foxglove channels of one tick: the 3D scene and every robot's pose."""
        self._viz_done.add(tick.step)
        p, v = tick.positions(), tick.velocities()
        ref = self._schedule.at(float(tick.t_s)) if math.isfinite(tick.t_s) else None
        if ref is not None:
            scene = foxglove.scene_update(
                t_ns=t_recv_ns, t_s=float(tick.t_s), p_m=p, v_mps=v,
                d_min_m=self.scenario.safety.d_min_m, edges=self._edges,
                reference_m=ref.positions,
                reference_centre_m=ref.centre if self.scenario.formation is not None else None,
                obstacles=self.scenario.obstacles, radius_m=self._radius_m)
            self._write_foxglove(foxglove.TOPIC_SCENE, foxglove.SCENE_SCHEMA, scene,
                                 t_recv_ns, _sim_ns(tick.t_s))
        finite = np.all(np.isfinite(p), axis=1).tolist()
        for i in range(self._n):
            if not finite[i]:
                continue  # a pose of NaN coordinates helps no one
            heading = foxglove.heading_quaternion(v[i])  # None for a NaN velocity
            if heading is not None:
                self._heading[i] = heading
            self._write_foxglove(foxglove.robot_pose_topic(i), foxglove.POSE_SCHEMA,
                                 foxglove.pose_in_frame(p[i], self._heading[i], t_recv_ns),
                                 t_recv_ns, _sim_ns(tick.t_s))

    def _write_metrics(self, step: int) -> None:
        """Live metrics of tick ``step``; its segment needs the next tick's ``u_applied``."""
        self._metrics_done.add(step)
        tick, recv_ns = self._store.ticks[step]
        p, v = floats(tick["p"]), floats(tick["v"])
        nxt = self._store.ticks.get(step + 1)
        if nxt is not None and len(nxt[0]["u_applied"]):
            dist = segment_min_distance(p, v, floats(nxt[0]["u_applied"]), self._dt) \
                if self._n > 1 else math.inf
        else:
            dist = pair_distance_m(p)
        # The summary's definition (centroid-relative, or per robot in a goals scenario).
        form_err = formation_error_m(self.scenario, self._schedule, float(tick["t_s"]), p)
        tels = [self._store.telemetry[(step, i)][0] for i in range(self._n)
                if (step, i) in self._store.telemetry]
        deltas = [self._tel_deltas[(step, i)] for i in range(self._n)
                  if (step, i) in self._tel_deltas]
        payload: dict[str, Any] = {
            "step": step, "t_s": tick["t_s"], "formation_error_m": form_err,
            "min_pair_distance_m": dist,
            "step_latency_ms": self._store.step_latency_ms(step, self._n)
            if self._latency_measured else None,
            "controls_received": sum(1 for i in range(self._n)
                                     if (step, i) in self._store.controls),
            "braking_controls": sum(1 for i in range(self._n)
                                    if (step, i) in self._store.controls
                                    and self._store.controls[(step, i)][0]["status"]
                                    in BRAKING_STATUSES),
            "overridden_controls": _overridden(self._store, step, self._n,
                                               None if nxt is None else nxt[0]),
            "max_rounds": max((t["rounds"] for t in tels), default=None),
            "max_primal_residual_mps2": max((t["primal_residual_mps2"] for t in tels),
                                            default=None),
            "messages_sent": sum(d["messages_sent"] for d in deltas) if deltas else None,
            "messages_received": sum(d["messages_received"] for d in deltas)
            if deltas else None,
            "admm_messages": None if self._admm_log is None
            else self._admm_log.messages_of_step(step),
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
            "record_admm": self._admm_log is not None, "scene_hz": self._scene_hz,
            "scene_stride_steps": self._scene_stride,
        }


# A control with one of these statuses brakes instead of following the formation.
BRAKING_STATUSES = ("brake", "fallback")
# The applied control matches the committed one to the tick's float round trip.
_APPLIED_TOLERANCE_MPS2 = 1e-9


def _overridden(store: RecordStore, step: int, n_robots: int,
                next_tick: dict[str, Any] | None) -> int | None:
    """How many robots' applied control over ``step`` (the next tick's ``u_applied``) is not
    the one they committed for it: held after a lost or late control, braked by the sim for
    a missing one, or with a scenario's disturbance added. None while the next tick is
    unknown."""
    if next_tick is None or not len(next_tick["u_applied"]):
        return None
    applied = floats(next_tick["u_applied"])
    committed = np.full(applied.shape, np.nan)  # a missing control matches nothing (NaN)
    for i in range(n_robots):
        control = store.controls.get((step, i))
        if control is not None:
            committed[i] = control[0]["u"]
    matches = np.all(np.abs(applied - committed) <= _APPLIED_TOLERANCE_MPS2, axis=1)
    return int(n_robots - np.count_nonzero(matches))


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


