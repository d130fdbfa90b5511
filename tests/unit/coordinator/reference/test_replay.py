"""coordinator.reference.replay: an in-memory run recorded through the real RunRecorder, and the
Foxglove channels of coordinator.record.writer / coordinator.record.foxglove."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader

from coordinator.analysis.export import step_series
from coordinator.record import foxglove
from coordinator.record.reader import LoadedRun, load_run
from coordinator.reference.inmemory import RunRecord, run_inmemory
from coordinator.reference.replay import record_inmemory, summary_from_record
from protocol import keys
from protocol.messages import Command
from protocol.scenario import DiscObstacle, PolygonObstacle, Scenario, load_scenario
from tests.foxglove_support import encoded, record_messages

ROOT = Path(__file__).resolve().parents[4]
EX3 = ROOT / "scenarios" / "paper_ex3_circle_to_triangle.toml"
STEPS = 60
RUN_ID = "inmemory"
LINE_LOOP, LINE_LIST = 1, 2  # foxglove.LinePrimitive.Type as a client decodes it


@pytest.fixture(scope="module")
def scenario() -> Scenario:
    return load_scenario(EX3)


@pytest.fixture(scope="module")
def record(scenario: Scenario) -> RunRecord:
    return run_inmemory(scenario, steps=STEPS)


@pytest.fixture(scope="module")
def run_dir(record: RunRecord, tmp_path_factory: pytest.TempPathFactory) -> Path:
    # The scene drawn at every tick (a rate of 1/dt), so every tick's scene, poses and
    # metrics can be checked against the arrays; the default rate is tested with the recorder.
    return record_inmemory(record, tmp_path_factory.mktemp("replay"), scenario_path=str(EX3),
                           t0_ns=1_000_000_000, scene_hz=1.0 / record.scenario.dt_s)


@pytest.fixture(scope="module")
def run(run_dir: Path) -> LoadedRun:
    return load_run(run_dir)


def _messages(run_dir: Path) -> tuple[dict[str, tuple[str, int]],
                                      dict[str, list[tuple[dict[str, Any], int]]],
                                      dict[str, dict[str, Any]]]:
    """Per topic: (schema name, message count), the decoded payloads with log times, and
    the JSON schemas by name (safeform's channels; Foxglove's are the SDK's protobuf)."""
    channels: dict[str, tuple[str, int]] = {}
    payloads: dict[str, list[tuple[dict[str, Any], int]]] = {}
    schemas: dict[str, dict[str, Any]] = {}
    with open(run_dir / "run.mcap", "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        for cid, ch in summary.channels.items():
            schema = summary.schemas[ch.schema_id]
            if schema.name.startswith("foxglove."):
                assert schema.encoding == "protobuf" and ch.message_encoding == "protobuf"
            else:
                assert schema.encoding == "jsonschema" and ch.message_encoding == "json"
                schemas[schema.name] = json.loads(schema.data)
            channels[ch.topic] = (schema.name,
                                  summary.statistics.channel_message_counts[cid])
    for topic, _, _, payload, log_ns, _ in record_messages(run_dir / "run.mcap"):
        payloads.setdefault(topic, []).append((payload, log_ns))
    return channels, payloads, schemas


def _conforms(value: Any, schema: dict[str, Any], where: str = "$") -> None:
    """The JSON Schema subset the recorded schemas use: type, properties, required, items,
    additionalProperties=false, minimum/maximum and const/oneOf enums."""
    types = schema.get("type")
    if types is not None:
        allowed = types if isinstance(types, list) else [types]
        py: dict[str, type | tuple[type, ...]] = {
            "object": dict, "array": list, "string": str, "boolean": bool,
              "integer": int, "number": (int, float), "null": type(None)}
        ok = any(isinstance(value, py[t]) and not (t in ("integer", "number")
                                                   and isinstance(value, bool))
                 for t in allowed)
        assert ok, f"{where}: {value!r} is not {allowed}"
    if "oneOf" in schema:
        assert value in [opt["const"] for opt in schema["oneOf"]], where
    if isinstance(value, int | float) and not isinstance(value, bool):
        assert value >= schema.get("minimum", -math.inf), where
        assert value <= schema.get("maximum", math.inf), where
    if isinstance(value, dict):
        props = schema.get("properties", {})
        missing = set(schema.get("required", [])) - set(value)
        assert not missing, f"{where}: missing {missing}"
        if schema.get("additionalProperties") is False:
            assert set(value) <= set(props), f"{where}: extra {set(value) - set(props)}"
        for key, sub in value.items():
            if key in props:
                _conforms(sub, props[key], f"{where}.{key}")
    if isinstance(value, list) and "items" in schema:
        for i, item in enumerate(value):
            _conforms(item, schema["items"], f"{where}[{i}]")


def test_replayed_arrays_are_the_in_memory_run(run: LoadedRun, record: RunRecord) -> None:
    assert run.complete and run.mode == "inmemory" and run.n_steps == STEPS
    np.testing.assert_array_equal(run.t, record.t)
    np.testing.assert_array_equal(run.p, record.p)
    np.testing.assert_array_equal(run.v, record.v)
    np.testing.assert_array_equal(run.u[:-1], record.u)
    np.testing.assert_array_equal(run.u_committed[:-1], record.u)
    np.testing.assert_array_equal(run.u_des[:-1], record.u_des)
    np.testing.assert_array_equal(run.rounds[:-1], record.rounds)
    np.testing.assert_array_equal(run.primal_residual[:-1], record.primal_residual)
    np.testing.assert_array_equal(run.status[:-1], record.status)
    assert np.all(np.isnan(run.u[-1])) and np.all(run.status[-1] == "missing")


def test_summary_matches_the_direct_summary(run: LoadedRun, record: RunRecord) -> None:
    direct = summary_from_record(record)
    assert run.summary is not None
    for key, value in direct.items():
        assert run.summary[key] == value, key
    # The in-memory bus has no wall-clock latency: unknown, not a fabricated 0.
    assert run.summary["step_latency_ms"] == {"median": None, "p99": None, "max": None}
    assert np.all(np.isnan(run.step_latency_ms)) and run.params["latency_measured"] is False
    assert run.params["scenario_toml"] == EX3.read_text()
    assert run.events[0][2].startswith("replayed from an in-memory run")


def test_without_a_scenario_file_the_recorded_model_is_used(
        record: RunRecord, scenario: Scenario, tmp_path: Path) -> None:
    # The scenario has an unlimited coupling radius (None): it must survive the JSON record.
    assert scenario.coupling.radius_m is None
    short = dataclasses.replace(record, t=record.t[:4], p=record.p[:4], v=record.v[:4],
                                u=record.u[:3], u_applied=record.u_applied[:3],
                                u_des=record.u_des[:3],
                                rounds=record.rounds[:3],
                                primal_residual=record.primal_residual[:3],
                                status=record.status[:3])
    loaded = load_run(record_inmemory(short, tmp_path))
    assert loaded.params["scenario_toml"] is None and loaded.scenario == scenario
    assert [e[1] for e in loaded.events] == ["info"]  # no "not readable" warning
    np.testing.assert_array_equal(loaded.p, record.p[:4])


def test_disturbed_run_keeps_applied_and_committed_apart(tmp_path: Path) -> None:
    sc = load_scenario(ROOT / "scenarios" / "disturbed_morph.toml")
    assert sc.disturbance.max_mps2 > 0
    record = run_inmemory(sc, steps=8)
    loaded = load_run(record_inmemory(record, tmp_path))
    assert np.any(record.u_applied != record.u)
    np.testing.assert_array_equal(loaded.u[:-1], record.u_applied)  # what the world did
    np.testing.assert_array_equal(loaded.u_committed[:-1], record.u)  # what the robots chose
    direct = summary_from_record(record)
    assert loaded.summary is not None
    for key in ("min_pair_distance_m", "collisions", "optimality_gap", "half_split_gap",
                "max_formation_error_m"):
        assert loaded.summary[key] == direct[key], key


def test_unrecorded_runtime_commands_are_flagged(record: RunRecord, tmp_path: Path) -> None:
    cmd = Command(name="goal", args={"goal_m": [5.0, 5.0], "at_step": 2})
    short = dataclasses.replace(record, t=record.t[:3], p=record.p[:3], v=record.v[:3],
                                u=record.u[:2], u_applied=record.u_applied[:2],
                                u_des=record.u_des[:2], rounds=record.rounds[:2],
                                primal_residual=record.primal_residual[:2],
                                status=record.status[:2], commands=(cmd,))
    loaded = load_run(record_inmemory(short, tmp_path, scenario_path=str(EX3)))
    warnings = [text for _, level, text in loaded.events if level == "warning"]
    assert len(warnings) == 1 and "runtime command(s)" in warnings[0]


def test_mismatched_record_is_rejected(record: RunRecord, tmp_path: Path) -> None:
    bad = dataclasses.replace(record, p=record.p[:-1])
    with pytest.raises(ValueError, match="ticks"):
        record_inmemory(bad, tmp_path)
    assert not (tmp_path / "run.mcap").exists()


def test_mcap_channels_schemas_and_counts(run_dir: Path, scenario: Scenario) -> None:
    channels, _, _ = _messages(run_dir)
    n, ticks = scenario.n_robots, STEPS + 1
    expected = {
        "/run/params": ("safeform.RunParams", 1),
        "/run/summary": ("safeform.RunSummary", 1),
        "/run/events": ("foxglove.Log", 1),
        keys.sim_tick(RUN_ID): ("safeform.Tick", ticks),
        "/metrics/step": ("safeform.StepMetrics", ticks),
        "/viz/scene": ("foxglove.SceneUpdate", ticks),
    }
    for i in range(n):
        expected[keys.robot_control(RUN_ID, i)] = ("safeform.Control", STEPS)
        expected[keys.robot_telemetry(RUN_ID, i)] = ("safeform.Telemetry", STEPS)
        expected[f"/viz/robot/{i}/pose"] = ("foxglove.PoseInFrame", ticks)
    # No .../admm channels: the in-memory record carries no per-step ADMM traffic.
    assert channels == expected


def test_every_message_conforms_to_its_schema(run_dir: Path) -> None:
    channels, payloads, schemas = _messages(run_dir)
    for topic, messages in payloads.items():
        if channels[topic][0].startswith("foxglove."):
            continue  # protobuf: the SDK's encoder wrote it to its own schema
        schema = schemas[channels[topic][0]]
        for payload, _ in messages[:3] + messages[-2:]:
            _conforms(payload, schema, topic)
    # The checker itself bites: a tick without its fields, a step that is not an integer.
    with pytest.raises(AssertionError, match="missing"):
        _conforms({"step": 0}, schemas["safeform.Tick"])
    tick = json.loads(json.dumps(payloads[keys.sim_tick(RUN_ID)][0][0]))
    tick["step"] = 0.5
    with pytest.raises(AssertionError, match=r"step"):
        _conforms(tick, schemas["safeform.Tick"])


def test_scene_shows_robots_discs_edges_and_reference(run_dir: Path, run: LoadedRun,
                                                      scenario: Scenario) -> None:
    _, payloads, _ = _messages(run_dir)
    scenes = payloads["/viz/scene"]
    d_min, n = scenario.safety.d_min_m, scenario.n_robots
    edges = scenario.formation_edges()
    for k in (0, STEPS):
        scene, log_ns = scenes[k]
        by_id = {e["id"]: e for e in scene["entities"]}
        assert set(by_id) == {f"robot/{i}" for i in range(n)} | {"formation_edges",
                                                                  "reference"}
        for i in range(n):
            robot = by_id[f"robot/{i}"]
            centre = robot["spheres"][0]["pose"]["position"]
            assert [centre["x"], centre["y"], centre["z"]] == [*run.p[k, i], 0.0]
            (disc,) = robot["cylinders"]  # 2D: the safety disc is a flat cylinder
            assert disc["size"]["x"] == disc["size"]["y"] == d_min  # radius d_min/2
            assert 0 < disc["color"]["a"] < 1
            assert robot["texts"][0]["text"] == str(i)
            assert robot["timestamp"] == {"sec": log_ns // 10**9, "nsec": log_ns % 10**9}
        (lines,) = by_id["formation_edges"]["lines"]
        assert lines["type"] == LINE_LIST and len(lines["points"]) == 2 * len(edges)
        first = lines["points"][0]
        assert [first["x"], first["y"]] == list(run.p[k, edges[0][0]])
        assert len(by_id["reference"]["spheres"]) == n
    # Velocity arrows appear once the robots move (they start at rest).
    assert not scenes[0][0]["entities"][0]["arrows"]
    assert scenes[STEPS][0]["entities"][0]["arrows"]


def test_poses_follow_the_robots(run_dir: Path, run: LoadedRun) -> None:
    _, payloads, _ = _messages(run_dir)
    poses = payloads["/viz/robot/2/pose"]
    got = np.array([[m["pose"]["position"][c] for c in "xy"] for m, _ in poses])
    np.testing.assert_array_equal(got, run.p[:, 2])
    last = poses[-1][0]["pose"]["orientation"]
    q = np.array([last[c] for c in "xyzw"])
    assert np.linalg.norm(q) == pytest.approx(1.0)
    # The heading rotates +x onto the velocity direction.
    v = run.v[-1, 2] / np.linalg.norm(run.v[-1, 2])
    yaw = 2 * math.atan2(q[2], q[3])
    assert [math.cos(yaw), math.sin(yaw)] == pytest.approx(list(v), abs=1e-9)


def test_step_metrics_plot_the_same_numbers_as_the_series(run_dir: Path,
                                                          run: LoadedRun) -> None:
    _, payloads, _ = _messages(run_dir)
    metrics = [m for m, _ in payloads["/metrics/step"]]
    series = step_series(run, compute_gaps=False)
    assert [m["step"] for m in metrics] == list(range(STEPS + 1))
    np.testing.assert_allclose([m["min_pair_distance_m"] for m in metrics],
                               series.min_pair_distance_m, rtol=0, atol=1e-12)
    np.testing.assert_allclose([m["formation_error_m"] for m in metrics],
                               series.formation_error_m, rtol=0, atol=1e-12)
    assert all(m["step_latency_ms"] is None for m in metrics)
    assert [m["max_rounds"] for m in metrics[:-1]] == list(np.max(run.rounds[:-1], axis=1))
    assert metrics[0]["messages_dropped_injected_total"] == 0
    assert metrics[0]["messages_rejected_total"] == 0
    assert metrics[-1]["messages_dropped_injected_total"] is None  # final tick: no telemetry


def test_heading_quaternion() -> None:
    assert foxglove.heading_quaternion(np.zeros(2)) is None
    assert foxglove.heading_quaternion(np.array([2.0, 0.0])) == pytest.approx((0, 0, 0, 1))
    assert foxglove.heading_quaternion(np.array([-1.0, 0.0, 0.0])) == (0.0, 0.0, 1.0, 0.0)
    # +z in 3D: a quarter turn about -y.
    q = foxglove.heading_quaternion(np.array([0.0, 0.0, 3.0]))
    assert q == pytest.approx((0.0, -math.sqrt(0.5), 0.0, math.sqrt(0.5)))


def test_scene_draws_obstacles_and_3d_safety_spheres() -> None:
    obstacles = [DiscObstacle(centre_m=[1.0, 2.0, 0.0], radius_m=0.5, velocity_mps=[1.0, 0, 0]),
                 DiscObstacle(centre_m=[0.0, 0.0, 1.0], radius_m=0.2)]
    p = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.5]])
    scene = encoded(foxglove.scene_update(
        t_ns=5, t_s=2.0, p_m=p, v_mps=np.zeros((2, 3)), d_min_m=0.4, edges=[(0, 1)],
        reference_m=p, reference_centre_m=p[0], obstacles=obstacles))
    by_id = {e["id"]: e for e in scene["entities"]}
    assert len(by_id["robot/0"]["spheres"]) == 2 and not by_id["robot/0"]["cylinders"]
    assert by_id["robot/0"]["spheres"][1]["size"]["x"] == 0.4
    moved = by_id["obstacles"]["spheres"][0]["pose"]["position"]
    assert (moved["x"], moved["y"]) == (3.0, 2.0)  # centre + velocity * t
    polygon = PolygonObstacle(vertices_m=[[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    flat = encoded(foxglove.scene_update(
        t_ns=5, t_s=0.0, p_m=p[:, :2], v_mps=np.zeros((2, 2)), d_min_m=0.4, edges=[],
        reference_m=p[:, :2], reference_centre_m=p[0, :2], obstacles=[polygon]))
    (loop,) = {e["id"]: e for e in flat["entities"]}["obstacles"]["lines"]
    assert loop["type"] == LINE_LOOP and len(loop["points"]) == 3
    assert {e["id"]: e for e in flat["entities"]}["formation_edges"]["lines"] == []


def test_scene_draws_each_robots_disc_at_its_own_radius() -> None:
    p = np.array([[0.0, 0.0], [2.0, 0.0], [0.0, 2.0]])
    scene = encoded(foxglove.scene_update(
        t_ns=5, t_s=0.0, p_m=p, v_mps=np.zeros((3, 2)), d_min_m=0.5, edges=[],
        reference_m=p, reference_centre_m=None, radius_m=np.array([0.45, 0.2, 0.25])))
    by_id = {e["id"]: e for e in scene["entities"]}
    sizes = [by_id[f"robot/{i}"]["cylinders"][0]["size"]["x"] for i in range(3)]
    assert sizes == pytest.approx([0.9, 0.4, 0.5])
