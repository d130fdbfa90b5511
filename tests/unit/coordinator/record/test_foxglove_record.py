"""The record's Foxglove channels as the Foxglove SDK writes them (protobuf, the SDK's
schemas), read back by a plain ``mcap`` reader, and older records (JSON Foxglove channels)
still loading with ``load_run``."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from coordinator.record.reader import LoadedRun, load_run
from coordinator.reference.inmemory import run_inmemory
from coordinator.reference.replay import record_inmemory
from protocol.messages import Command
from protocol.scenario import load_scenario
from tests.foxglove_support import record_messages

ROOT = Path(__file__).resolve().parents[4]
EX1 = ROOT / "scenarios" / "paper_ex1_rigid.toml"
# Written by the recorder of record format 1 (before the SDK): JSON Foxglove channels.
FORMAT_V1 = ROOT / "tests" / "data" / "record_format_v1"
STEPS = 12
T0_NS = 1_700_000_000_000_000_000


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    sc = load_scenario(EX1)
    record = run_inmemory(sc, steps=STEPS)
    # A command of the in-memory run: the replay says in a warning event that it is left out.
    record = dataclasses.replace(record, commands=(
        Command(name="goal", args={"goal_m": [1.0, 2.0]}),))
    return record_inmemory(record, tmp_path_factory.mktemp("fox"), scenario_path=str(EX1),
                           t0_ns=T0_NS, scene_hz=1.0 / sc.dt_s)


@pytest.fixture(scope="module")
def run(run_dir: Path) -> LoadedRun:
    return load_run(run_dir)


def test_foxglove_channels_carry_the_sdk_schemas(run_dir: Path, run: LoadedRun) -> None:
    with open(run_dir / "run.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    by_topic = {ch.topic: (summary.schemas[ch.schema_id], ch) for ch in
                summary.channels.values()}
    want = {"/viz/scene": "foxglove.SceneUpdate", "/run/events": "foxglove.Log",
            **{f"/viz/robot/{i}/pose": "foxglove.PoseInFrame"
               for i in range(run.scenario.n_robots)}}
    for topic, name in want.items():
        schema, channel = by_topic[topic]
        assert (schema.name, schema.encoding, channel.message_encoding) == \
            (name, "protobuf", "protobuf"), topic
        assert schema.data  # the SDK's FileDescriptorSet, which a viewer decodes with
    # safeform's own channels stay JSON.
    schema, channel = by_topic["/metrics/step"]
    assert (schema.encoding, channel.message_encoding) == ("jsonschema", "json")


def test_scene_and_poses_match_the_recorded_states(run_dir: Path, run: LoadedRun) -> None:
    messages = record_messages(run_dir / "run.mcap")
    scenes = [(m, log) for topic, _, _, m, log, _ in messages if topic == "/viz/scene"]
    assert len(scenes) == STEPS + 1  # every tick drawn (scene_hz = 1/dt)
    n = run.scenario.n_robots
    for k, (scene, log_ns) in enumerate(scenes):
        by_id = {e["id"]: e for e in scene["entities"]}
        assert {f"robot/{i}" for i in range(n)} <= set(by_id)
        assert {"formation_edges", "reference"} <= set(by_id)
        for i in range(n):
            robot = by_id[f"robot/{i}"]
            assert robot["frame_id"] == "world"
            assert robot["timestamp"] == {"sec": log_ns // 10**9, "nsec": log_ns % 10**9}
            centre = robot["spheres"][0]["pose"]["position"]
            np.testing.assert_array_equal([centre["x"], centre["y"]], run.p[k, i])
            assert centre["z"] == 0.0  # 2D runs lie in the plane z = 0
            assert robot["metadata"] == [{"key": "robot", "value": str(i)}]
        assert log_ns == run.tick_recv_ns[k]
    for i in range(n):
        poses = [m for topic, _, _, m, _, _ in messages if topic == f"/viz/robot/{i}/pose"]
        got = np.array([[p["pose"]["position"]["x"], p["pose"]["position"]["y"]]
                        for p in poses])
        np.testing.assert_array_equal(got, run.p[:, i])
        q = poses[-1]["pose"]["orientation"]
        assert np.linalg.norm([q["x"], q["y"], q["z"], q["w"]]) == pytest.approx(1.0)


def test_events_are_foxglove_logs_and_load_back(run_dir: Path, run: LoadedRun) -> None:
    logs = [m for topic, _, _, m, _, _ in record_messages(run_dir / "run.mcap")
            if topic == "/run/events"]
    got = [(log["timestamp"]["sec"] * 10**9 + log["timestamp"]["nsec"], log["level"],
            log["message"]) for log in logs]
    level = {"info": 2, "warning": 3}
    assert got == [(t, level[lv], text) for t, lv, text in run.events]
    assert all(log["name"] == "coordinator" for log in logs)
    assert any("runtime command" in text for _, _, text in run.events)


def test_a_record_of_format_1_still_loads() -> None:
    run = load_run(FORMAT_V1)
    assert run.params["format_version"] == 1 and run.complete
    assert run.n_ticks == 7 and bool(np.all(run.tick_received))
    assert run.events == ((T0_NS, "info",
                           "replayed from an in-memory run (coordinator.reference.inmemory)"),)
    assert run.summary is not None and np.isfinite(run.p).all()
