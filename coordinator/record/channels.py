"""What ``run.mcap`` holds: the run directory's file names, the record's own topics, and the
JSON schema of every safeform channel. Shared by the writer and the reader
(``coordinator.record``); the Foxglove channels' schemas are the Foxglove SDK's
(``coordinator.record.foxglove``).

The schemas of messages recorded as the model sends them (Control, Telemetry, Command) are
generated from the ``protocol.messages`` models, so a new field is described where it is
declared; Tick's is generated too, with its packed state arrays described as the per-robot
arrays the recorder writes.

A run directory holds ``run.mcap`` and, once the recorder is closed, ``summary.json``.

Channels of ``run.mcap``: safeform's own in message encoding ``json`` with schema encoding
``jsonschema``; Foxglove's well-known ones (``foxglove.*`` schemas) in ``protobuf``, with the
SDK's descriptors as schemas (records of format version 1 wrote them as JSON too, and
``load_run`` reads both). Foxglove and ``mcap.reader.make_reader`` read it as is. Each
message's ``log_time`` is the time the coordinator received it (ns, the clock of the
``t_recv_ns`` arguments); ``publish_time`` is the sim time of its step (ns since the start of
the run) where known.

Topics, each ``topic`` (schema): one message per ...

- ``/run/params`` (safeform.RunParams): run, written first: scenario parameters, the
  validated scenario and the TOML text it came from.
- ``safeform/v1/<run>/sim/tick`` (safeform.Tick): received tick, the first per step.
- ``safeform/v1/<run>/robot/<i>/control`` (safeform.Control): received control, the first
  per step and robot.
- ``safeform/v1/<run>/robot/<i>/telemetry`` (safeform.Telemetry): likewise. This is where
  the per-step ADMM figures come from: rounds, residuals and the robot's cumulative message
  counters, which ``load_run`` differences into per-step counts.
- ``safeform/v1/<run>/robot/<i>/admm`` (safeform.AdmmStep): only in a run recorded with
  ``--record-admm`` (``params["record_admm"]``): step and sending robot, the ADMM messages
  it sent as the coordinator saw them, aggregated.
- ``/metrics/step`` (safeform.StepMetrics): derived live metrics (formation error, segment
  minimum distance, step latency, controls received, braking and not applied as committed,
  ADMM rounds and primal residual, messages sent and received, ADMM messages seen, run
  totals of injected drops and rejected messages) at the
  scene rate (below); each field plots directly in Foxglove's Plot panel
  (``/metrics/step.min_pair_distance_m``).
- ``/viz/scene`` (foxglove.SceneUpdate): the 3D scene (robots, safety discs of radius
  ``d_min/2``, formation edges, formation reference, obstacles) at the scene rate; see
  ``coordinator.record.foxglove``.
- ``/viz/robot/<i>/pose`` (foxglove.PoseInFrame): robot, position and heading, at the scene
  rate.

The scene rate (``params["scene_hz"]``, ``--scene-hz``, 10 Hz of sim time by default) draws
one tick every ``params["scene_stride_steps"]`` steps, step 0 and the last tick always; the
ticks themselves are all recorded, and everything ``load_run`` returns comes from them, the
controls and the telemetry.
- ``/run/events`` (foxglove.Log): event (liveliness joins and losses, crashes, restarts,
  network faults, commands, warnings).
- ``/run/summary`` (safeform.RunSummary): run, written last (also in ``summary.json``).

In the JSON channels vectors are JSON arrays; a state or control of N robots is N arrays of
``dim`` numbers. Non-finite numbers are written as ``null`` (JSON has no NaN) and read back
as NaN.
"""

from __future__ import annotations

from typing import Any, Literal

from protocol.messages import Command, Control, Telemetry, Tick

MCAP_NAME = "run.mcap"
SUMMARY_NAME = "summary.json"
# 2: the Foxglove channels (scene, poses, events) in protobuf through the Foxglove SDK.
RECORD_FORMAT_VERSION = 2

TOPIC_PARAMS = "/run/params"
TOPIC_SUMMARY = "/run/summary"
TOPIC_EVENTS = "/run/events"
TOPIC_METRICS = "/metrics/step"
# Foxglove's scene, poses and live metrics: 10 Hz of sim time plays back smoothly, and at the
# usual dt of 0.05 s halves their cost; a rate at or above 1/dt draws every tick.
DEFAULT_SCENE_HZ = 10.0

MISSING_STATUS = "missing"
EventLevel = Literal["debug", "info", "warning", "error"]

# Channels derived from the ticks (Foxglove's 3D scene and poses); a reader may skip them.
VIZ_PREFIX = "/viz/"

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


def _from_model(model: type[Tick | Control], *, vectors: dict[str, str] | None = None,
                vector: dict[str, str] | None = None) -> dict[str, Any]:
    """The recorded message's schema, generated from its ``protocol.messages`` model: the same
    fields, types and enums (a control's status list is the model's). Float arrays are
    rewritten as recorded: ``vectors`` (packed N x dim in the message) as one array per robot,
    ``vector`` as one array, both with ``null`` for a non-finite number."""
    schema = model.model_json_schema()
    schema["title"] = f"safeform.{model.__name__}"
    props = schema["properties"]
    for name, description in (vectors or {}).items():
        props[name] = _vectors(description)
    for name, description in (vector or {}).items():
        props[name] = _vector(description)
    return schema


SCHEMAS: dict[str, dict[str, Any]] = {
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
    "safeform.Tick": _from_model(
        Tick, vectors={"p": "positions (m), one array per robot",
                       "v": "velocities (m/s), one array per robot",
                       "u_applied": "control applied over the previous step (m/s^2)"}),
    "safeform.Control": _from_model(
        Control, vector={"u": "committed control (m/s^2)", "u_des": "nominal control (m/s^2)"}),
    "safeform.Telemetry": Telemetry.model_json_schema(),
    "safeform.Command": Command.model_json_schema(),
    "safeform.AdmmStep": _object(
        "safeform.AdmmStep",
        "The ADMM messages one robot sent in one step, as seen by the coordinator "
        "(recorded with --record-admm only).",
        {"step": _INT, "robot": _INT, "messages": _INT,
         "neighbours": {"type": "array", "items": _INT},
         "max_round": _INT, "settled": {"type": "boolean"}, "done_messages": _INT,
         "first_recv_ns": _INT, "last_recv_ns": _INT},
    ),
    "safeform.StepMetrics": _object(
        "safeform.StepMetrics",
        "Live metrics at a tick: formation error (m), smallest pair distance over the step's "
        "segment (m; at the tick itself if the step's control is unknown), step latency (ms, "
        "tick received to last control received; null if not measured), the controls "
        "received, those braking (status brake or fallback) and those the sim did not apply "
        "as committed (held after a loss or lateness, braked for a missing one, or "
        "disturbed; null until the next tick), the largest ADMM "
        "round count and primal residual (m/s^2) over the robots' telemetry, the messages the "
        "robots sent and received in the step (their telemetry counters' increase: ADMM "
        "messages, controls, ticks), the ADMM messages the coordinator saw (null unless "
        "recorded with --record-admm), and the run totals so far of messages dropped by fault "
        "injection and rejected (sums of the robots' cumulative telemetry counters; null "
        "without telemetry).",
        {"step": _INT, "t_s": _NUMBER, "formation_error_m": _NUMBER,
         "min_pair_distance_m": _NUMBER, "step_latency_ms": _NUMBER, "controls_received": _INT,
         "braking_controls": _INT, "overridden_controls": {"type": ["integer", "null"]},
         "max_rounds": {"type": ["integer", "null"]}, "max_primal_residual_mps2": _NUMBER,
         "messages_sent": {"type": ["integer", "null"]},
         "messages_received": {"type": ["integer", "null"]},
         "admm_messages": {"type": ["integer", "null"]},
         "messages_dropped_injected_total": {"type": ["integer", "null"]},
         "messages_rejected_total": {"type": ["integer", "null"]}},
    ),
    "safeform.RunSummary": {"title": "safeform.RunSummary", "type": "object",
                            "description": "coordinator.analysis.summary.summarize output",
                            "additionalProperties": True},
}


