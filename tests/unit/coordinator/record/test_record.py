"""RunRecorder -> run.mcap -> load_run round trips, fed with synthetic messages (no Zenoh)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

import coordinator.record.writer as record_mod
from coordinator.analysis.recorded import summarize_and_close
from coordinator.record.reader import RecordStore, counter_deltas, load_run, telemetry_counts
from coordinator.record.writer import RunRecorder
from coordinator.reference.inmemory import run_inmemory
from coordinator.reference.replay import summary_from_record
from protocol import keys
from protocol.dynamics import zoh_step
from protocol.messages import Control, ShareRound, Telemetry, Tick, pack
from protocol.scenario import Scenario, load_scenario

ROOT = Path(__file__).resolve().parents[4]
EX1 = ROOT / "scenarios" / "paper_ex1_rigid.toml"
RUN = "test-run"
T0_NS = 1_700_000_000_000_000_000
STEP_NS = 50_000_000
STEPS = 4


@pytest.fixture(scope="module")
def scenario() -> Scenario:
    return load_scenario(EX1)


def _synthetic(scenario: Scenario, steps: int = STEPS
               ) -> tuple[list[Tick], list[list[Control]], np.ndarray]:
    """Ticks 0..steps (the last final) and each step's controls, integrated exactly."""
    rng = np.random.default_rng(7)
    n, dim, dt = scenario.n_robots, scenario.dim, scenario.dt_s
    p, v = scenario.initial_state()
    ticks: list[Tick] = []
    controls: list[list[Control]] = []
    us = rng.uniform(-1, 1, size=(steps, n, dim))
    prev_u: np.ndarray | None = None
    for k in range(steps + 1):
        ticks.append(Tick(step=k, t_s=k * dt, n_robots=n, dim=dim, p=pack(p), v=pack(v),
                          u_applied=pack(prev_u) if prev_u is not None else (),
                          final=k == steps, braked=(1,) if k == 3 else ()))
        if k == steps:
            break
        u = us[k]
        controls.append([Control(step=k, robot=i, u=pack(u[i]), u_des=pack(u[i] + 0.5),
                                 status="fallback" if (k, i) == (2, 3) else "ok")
                         for i in range(n)])
        p, v = zoh_step(p, v, u, dt)
        prev_u = u
    return ticks, controls, us


# Per step, each synthetic robot sends 6 ADMM messages and its control, and receives the
# tick and 6 ADMM messages; fault injection drops one message of every step after the first.
SENT_PER_STEP = 7
RECEIVED_PER_STEP = 7


def _telemetry(step: int, robot: int) -> Telemetry:
    return Telemetry(step=step, robot=robot, rounds=3 + step + robot,
                     primal_residual_mps2=1e-3 * (robot + 1), dual_residual_mps2=2e-4,
                     solve_time_s=1e-4, step_time_s=2e-3, active_collision_rows=0,
                     infeasible=(step, robot) == (1, 0),
                     messages_sent=SENT_PER_STEP * (step + 1),
                     messages_received=RECEIVED_PER_STEP * (step + 1),
                     messages_dropped_injected=step, messages_rejected=0)


def _share(step: int, src: int, dst: int, rnd: int, done: bool = False) -> ShareRound:
    return ShareRound(step=step, src=src, dst=dst, history=((rnd, (0.1 * rnd,)),), ack=rnd - 1,
                      converged=(False,), done=done)


def _record(out: Path, scenario: Scenario, *, skip: tuple[int, int] | None = None,
            duplicate: bool = False, record_admm: bool = False,
            scene_hz: float = record_mod.DEFAULT_SCENE_HZ
            ) -> tuple[RunRecorder, dict[str, object], np.ndarray]:
    """Record a synthetic run; every message of step k arrives at T0 + k * 50 ms + offset.
    The recorder is handed every ADMM message; it keeps them only with ``record_admm``."""
    ticks, controls, us = _synthetic(scenario)
    rec = RunRecorder(out, scenario, scenario_path=str(EX1), run_id=RUN, mode="lockstep",
                      seed=11, record_admm=record_admm, scene_hz=scene_hz)
    rec.on_event("robot/0 joined", T0_NS - 1000)
    for k, tick in enumerate(ticks):
        base = T0_NS + k * STEP_NS
        rec.on_tick(tick, base)
        if duplicate:  # a re-published tick with other values must not replace the first
            rec.on_tick(tick.model_copy(update={"t_s": 99.0}), base + 5)
        if k == len(controls):
            break
        for i in range(scenario.n_robots):
            for rnd in range(3):  # robot i sends 3 rounds to its two ring neighbours
                for dst in ((i + 1) % scenario.n_robots, (i - 1) % scenario.n_robots):
                    rec.on_admm(_share(k, i, dst, rnd, done=rnd == 2), base + 100 + rnd)
        for i, ctl in enumerate(controls[k]):
            if (k, i) == skip:
                continue
            rec.on_control(ctl, base + 1_000_000 * (i + 1))  # robot i answers after i+1 ms
            rec.on_telemetry(_telemetry(k, i), base + 1_000_000 * (i + 1) + 10)
            if duplicate:
                rec.on_control(ctl.model_copy(update={"u": pack(np.zeros(2))}), base + 9_999_999)
                rec.on_telemetry(_telemetry(k, i).model_copy(update={"rounds": 0}),
                                 base + 9_999_999)
    summary = summarize_and_close(rec, exit_reason="completed", wall_time_s=1.25,
                                  messages={"sent": 10, "received": 9, "dropped_injected": 1})
    return rec, summary, us


def test_round_trip_arrays_and_params(tmp_path: Path, scenario: Scenario) -> None:
    _, summary, us = _record(tmp_path, scenario)
    ticks, controls, _ = _synthetic(scenario)
    run = load_run(tmp_path)
    n, dim = scenario.n_robots, scenario.dim

    assert run.complete and run.run_id == RUN and run.mode == "lockstep" and run.seed == 11
    assert run.n_ticks == STEPS + 1 and run.n_steps == STEPS
    np.testing.assert_array_equal(run.t, [tk.t_s for tk in ticks])
    np.testing.assert_array_equal(run.p, np.stack([tk.positions() for tk in ticks]))
    np.testing.assert_array_equal(run.v, np.stack([tk.velocities() for tk in ticks]))
    # u[k] is the control applied over step k (from tick k+1); the final tick starts none.
    np.testing.assert_array_equal(run.u[:-1], us)
    assert np.all(np.isnan(run.u[-1]))
    want_des = np.stack([[np.asarray(c.u_des) for c in step] for step in controls])
    np.testing.assert_array_equal(run.u_des[:-1], want_des)
    np.testing.assert_array_equal(run.u_committed[:-1], us)
    assert run.status[2, 3] == "fallback" and run.fallback[2, 3] and run.fallback.sum() == 1
    assert run.status[-1].tolist() == ["missing"] * n
    assert run.infeasible[1, 0] and run.infeasible.sum() == 1
    # Tick 3 says the sim braked robot 1 over step 2.
    assert run.sim_braked is not None and run.sim_braked[2, 1] and run.sim_braked.sum() == 1
    want_rounds = np.asarray([[3 + k + i for i in range(n)] for k in range(STEPS)], float)
    np.testing.assert_array_equal(run.rounds[:-1], want_rounds)
    np.testing.assert_array_equal(run.primal_residual[0], 1e-3 * (np.arange(n) + 1))
    assert np.all(np.isnan(run.rounds[-1]))
    # The last control of every step arrives n ms after its tick.
    np.testing.assert_array_equal(run.step_latency_ms[:-1], np.full(STEPS, float(n)))
    assert math.isnan(run.step_latency_ms[-1])
    np.testing.assert_array_equal(run.tick_recv_ns, T0_NS + STEP_NS * np.arange(STEPS + 1))
    # ADMM, by default from telemetry: the counters' per-step increase, rounds - 1.
    assert not run.admm_recorded and not run.params["record_admm"]
    np.testing.assert_array_equal(run.messages_sent[:-1], np.full((STEPS, n), SENT_PER_STEP))
    np.testing.assert_array_equal(run.messages_received[:-1],
                                  np.full((STEPS, n), RECEIVED_PER_STEP))
    np.testing.assert_array_equal(run.messages_dropped_injected[:-1, 0], [0, 1, 1, 1])
    np.testing.assert_array_equal(run.messages_rejected[:-1], np.zeros((STEPS, n)))
    assert np.all(run.messages_sent[-1] == -1)  # the final tick has no telemetry
    np.testing.assert_array_equal(run.admm_messages[:-1], run.messages_sent[:-1])
    np.testing.assert_array_equal(run.admm_max_round[:-1], want_rounds.astype(int) - 1)
    assert np.all(run.admm_max_round[-1] == -1)
    assert run.events[0] == (T0_NS - 1000, "info", "robot/0 joined")

    sc = scenario.safety
    for key, want in (("d_min", sc.d_min_m), ("alpha1", sc.alpha1_per_s),
                      ("alpha2", sc.alpha2_per_s), ("u_max", sc.u_max_mps2),
                      ("dt", scenario.dt_s), ("n_robots", n), ("dim", dim)):
        assert run.params[key] == want, key
    assert run.params["scenario_toml"] == EX1.read_text()
    assert run.scenario == scenario
    assert run.summary == summary
    assert run.u.shape == run.u_des.shape == (STEPS + 1, n, dim)


def test_record_admm_aggregates_the_admm_messages(tmp_path: Path, scenario: Scenario) -> None:
    rec, _, _ = _record(tmp_path, scenario, record_admm=True)
    run = load_run(tmp_path)
    n = scenario.n_robots
    assert run.admm_recorded and run.params["record_admm"]
    # 3 rounds to 2 neighbours per robot and step, aggregated into one record.
    np.testing.assert_array_equal(run.admm_messages[:-1], np.full((STEPS, n), 6))
    np.testing.assert_array_equal(run.admm_max_round[:-1], np.full((STEPS, n), 2))
    # The telemetry counts are there as without the flag.
    np.testing.assert_array_equal(run.messages_sent[:-1], np.full((STEPS, n), SENT_PER_STEP))
    assert rec.counts["admm"] == STEPS * n * 6 and rec.counts["admm_ignored"] == 0
    with open(tmp_path / "run.mcap", "rb") as f:
        metrics = [json.loads(m.data) for _, _, m in
                   make_reader(f).iter_messages(topics=["/metrics/step"])]
    assert [m["admm_messages"] for m in metrics] == [6 * n, 6 * n, 0]


def test_without_record_admm_no_admm_message_is_recorded(tmp_path: Path,
                                                         scenario: Scenario) -> None:
    rec, summary, _ = _record(tmp_path, scenario)
    n = scenario.n_robots
    assert rec.counts["admm"] == 0 and rec.counts["admm_ignored"] == STEPS * n * 6
    with open(tmp_path / "run.mcap", "rb") as f:
        topics = {ch.topic for ch in make_reader(f).get_summary().channels.values()}
    assert not any(t.endswith("/admm") for t in topics)
    recorder_counts = summary["recorder"]
    assert isinstance(recorder_counts, dict) and recorder_counts["admm_ignored"] == STEPS * n * 6


@pytest.mark.parametrize("record_admm", [False, True])
def test_mcap_channels_schemas_and_counts(tmp_path: Path, scenario: Scenario,
                                          record_admm: bool) -> None:
    # Every tick drawn (a rate above 1/dt), to count one message per tick on every channel.
    _record(tmp_path, scenario, record_admm=record_admm, scene_hz=2.0 / scenario.dt_s)
    n = scenario.n_robots
    with open(tmp_path / "run.mcap", "rb") as f:
        reader = make_reader(f)
        mcap_summary = reader.get_summary()
        assert mcap_summary is not None and mcap_summary.statistics is not None
        by_topic = {ch.topic: ch for ch in mcap_summary.channels.values()}
        counts = {ch.topic: mcap_summary.statistics.channel_message_counts[cid]
                  for cid, ch in mcap_summary.channels.items()}
        payloads: dict[str, list[dict[str, object]]] = {}
        for schema, channel, message in reader.iter_messages():
            assert schema is not None
            if schema.name.startswith("foxglove."):  # the SDK's: tests/.../test_foxglove_record
                assert (schema.encoding, channel.message_encoding) == ("protobuf", "protobuf")
                continue
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            payload = json.loads(message.data)
            spec = json.loads(schema.data)
            if spec.get("additionalProperties") is False:
                props = spec["properties"]
                assert set(payload) <= set(props), (channel.topic, set(payload) - set(props))
            payloads.setdefault(channel.topic, []).append(payload)
    expected = {keys.sim_tick(RUN): STEPS + 1, "/run/params": 1, "/run/summary": 1,
                "/run/events": 1, "/metrics/step": STEPS + 1, "/viz/scene": STEPS + 1}
    for i in range(n):
        expected[f"/viz/robot/{i}/pose"] = STEPS + 1  # Foxglove channels, one per tick
        expected[keys.robot_control(RUN, i)] = STEPS
        expected[keys.robot_telemetry(RUN, i)] = STEPS
        if record_admm:
            expected[keys.robot_admm(RUN, i)] = STEPS  # one aggregate per step and robot
    assert counts == expected
    assert by_topic["/run/events"].schema_id in mcap_summary.schemas
    assert mcap_summary.schemas[by_topic["/run/events"].schema_id].name == "foxglove.Log"
    ticks = payloads[keys.sim_tick(RUN)]
    assert [t["step"] for t in ticks] == list(range(STEPS + 1)) and ticks[0]["u_applied"] == []
    metrics = payloads["/metrics/step"]
    assert [m["controls_received"] for m in metrics] == [n] * STEPS + [0]
    # The synthetic sim applies every committed control; robot 3 falls back in step 2.
    assert [m["overridden_controls"] for m in metrics] == [0] * STEPS + [None]
    assert [m["braking_controls"] for m in metrics] == [0, 0, 1, 0, 0]
    assert metrics[0]["step_latency_ms"] == float(n)
    assert [m["messages_sent"] for m in metrics] == [SENT_PER_STEP * n] * STEPS + [None]
    assert [m["admm_messages"] for m in metrics] == \
        ([6 * n] * STEPS + [0] if record_admm else [None] * (STEPS + 1))


def _drawn_steps(path: Path) -> dict[str, list[int]]:
    """Per drawn channel, the steps it was drawn at (from the publish time, sim time)."""
    out: dict[str, list[int]] = {}
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            if channel.topic.startswith("/viz/") or channel.topic == "/metrics/step":
                out.setdefault(channel.topic, []).append(round(message.publish_time / STEP_NS))
    return out


def test_scene_and_metrics_at_the_scene_rate_last_tick_always(tmp_path: Path,
                                                               scenario: Scenario) -> None:
    # 10 Hz at dt 0.05 s: every 2nd step; 4 Hz: every 5th, so of ticks 0..4 only 0, and the
    # final tick 4, which is always drawn.
    assert record_mod.scene_stride_steps(10.0, 0.05) == 2
    assert record_mod.scene_stride_steps(4.0, 0.05) == 5
    assert record_mod.scene_stride_steps(1000.0, 0.05) == 1
    for hz, want in ((10.0, [0, 2, 4]), (4.0, [0, 4])):
        out = tmp_path / f"hz{hz:g}"
        _record(out, scenario, scene_hz=hz)
        drawn = _drawn_steps(out / "run.mcap")
        assert drawn["/viz/scene"] == want and drawn["/metrics/step"] == want
        assert all(drawn[f"/viz/robot/{i}/pose"] == want for i in range(scenario.n_robots))
        run = load_run(out)  # every tick, control and telemetry is still recorded
        assert run.n_ticks == STEPS + 1 and np.all(run.tick_received)
        assert run.params["scene_hz"] == hz
        assert np.isfinite(run.rounds[:-1]).all()


def test_a_run_that_ends_early_draws_its_last_tick(tmp_path: Path, scenario: Scenario) -> None:
    ticks, _, _ = _synthetic(scenario)
    rec = RunRecorder(tmp_path, scenario, scenario_path=str(EX1), run_id=RUN, mode="lockstep",
                      seed=0, scene_hz=4.0)  # every 5th step
    for k in range(3):  # ticks 0..2, none final: the run was interrupted
        rec.on_tick(ticks[k], T0_NS + k * STEP_NS)
    summarize_and_close(rec, exit_reason="interrupted", wall_time_s=0.1, messages={})
    drawn = _drawn_steps(tmp_path / "run.mcap")
    assert drawn["/viz/scene"] == [0, 2] and drawn["/metrics/step"] == [0, 2]


def test_scene_rate_must_be_positive(tmp_path: Path, scenario: Scenario) -> None:
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="scene rate"):
            RunRecorder(tmp_path, scenario, scenario_path=str(EX1), run_id=RUN,
                        mode="lockstep", seed=0, scene_hz=bad)


def test_counter_deltas_difference_and_restart() -> None:
    first = {"messages_sent": 5, "messages_received": 4, "messages_dropped_injected": 1,
             "messages_rejected": 0}
    assert counter_deltas(first, None) == first
    later = {"messages_sent": 12, "messages_received": 10, "messages_dropped_injected": 1,
             "messages_rejected": 2}
    assert counter_deltas(later, first) == {"messages_sent": 7, "messages_received": 6,
                                            "messages_dropped_injected": 0,
                                            "messages_rejected": 2}
    # A restarted robot counts from 0 again: its new counts are the step's.
    restarted = {"messages_sent": 3, "messages_received": 2, "messages_dropped_injected": 0,
                 "messages_rejected": 0}
    assert counter_deltas(restarted, later) == restarted
    # Telemetry of a gap: the next one is differenced against the last before it.
    store = RecordStore()
    for step, msg in ((0, first), (3, later)):
        store.telemetry[(step, 0)] = ({"step": step, **msg}, 0)
    counts = telemetry_counts(store, 5, 1)
    np.testing.assert_array_equal(counts["messages_sent"][:, 0], [5, -1, -1, 7, -1])


def test_log_and_publish_times(tmp_path: Path, scenario: Scenario) -> None:
    _record(tmp_path, scenario)
    with open(tmp_path / "run.mcap", "rb") as f:
        ticks = [(m.log_time, m.publish_time)
                 for _, _, m in make_reader(f).iter_messages(topics=[keys.sim_tick(RUN)])]
    dt_ns = round(scenario.dt_s * 1e9)
    assert ticks == [(T0_NS + k * STEP_NS, k * dt_ns) for k in range(STEPS + 1)]


def test_duplicates_are_recorded_once_first_wins(tmp_path: Path, scenario: Scenario) -> None:
    rec, summary, us = _record(tmp_path, scenario, duplicate=True)
    run = load_run(tmp_path)
    n = scenario.n_robots
    assert rec.counts["duplicates"] == (STEPS + 1) + 2 * STEPS * n
    np.testing.assert_array_equal(run.t, np.arange(STEPS + 1) * scenario.dt_s)
    np.testing.assert_array_equal(run.u_committed[:-1], us)
    assert np.all(run.rounds[:-1] >= 3)
    with open(tmp_path / "run.mcap", "rb") as f:
        n_ticks = sum(1 for _ in make_reader(f).iter_messages(topics=[keys.sim_tick(RUN)]))
    assert n_ticks == STEPS + 1
    recorder_counts = summary["recorder"]
    assert isinstance(recorder_counts, dict) and recorder_counts["duplicates"] == rec.counts[
        "duplicates"]


def test_missing_control_is_nan(tmp_path: Path, scenario: Scenario) -> None:
    _, summary, _ = _record(tmp_path, scenario, skip=(1, 2))
    run = load_run(tmp_path)
    assert np.all(np.isnan(run.u_des[1, 2])) and np.all(np.isnan(run.u_committed[1, 2]))
    assert run.status[1, 2] == "missing" and math.isnan(run.rounds[1, 2])
    assert run.control_recv_ns[1, 2] == -1
    # Step latency needs every robot's control; the applied u still comes from the tick.
    assert math.isnan(run.step_latency_ms[1]) and np.isfinite(run.step_latency_ms[0])
    assert np.all(np.isfinite(run.u[1]))
    recorder_counts = summary["recorder"]
    assert isinstance(recorder_counts, dict) and recorder_counts["missing_controls"] == 1


def test_messages_after_close_are_ignored(tmp_path: Path, scenario: Scenario) -> None:
    rec, summary, _ = _record(tmp_path, scenario)
    size = (tmp_path / "run.mcap").stat().st_size
    ticks, controls, _ = _synthetic(scenario)
    rec.on_tick(ticks[0].model_copy(update={"step": 50}), T0_NS)
    rec.on_control(controls[0][0], T0_NS)
    rec.on_telemetry(_telemetry(0, 0), T0_NS)
    rec.on_admm(_share(0, 0, 1, 0), T0_NS)
    rec.on_event("late", T0_NS)
    assert rec.counts["after_close"] == 5
    assert (tmp_path / "run.mcap").stat().st_size == size
    rec.close({"exit": "again"})  # closed already: nothing is written
    assert (tmp_path / "run.mcap").stat().st_size == size
    assert json.loads((tmp_path / "summary.json").read_text()) == summary
    assert load_run(tmp_path).n_ticks == STEPS + 1


def test_invalid_messages_are_counted_and_reported_once(tmp_path: Path,
                                                        scenario: Scenario) -> None:
    rec = RunRecorder(tmp_path, scenario, scenario_path=str(EX1), run_id=RUN, mode="lockstep",
                      seed=0)
    bad = Control(step=0, robot=99, u=(0.0, 0.0), u_des=(0.0, 0.0))
    rec.on_control(bad, T0_NS)
    rec.on_control(bad, T0_NS + 1)
    rec.on_tick(Tick(step=0, t_s=0.0, n_robots=2, dim=2, p=(0.0,) * 4, v=(0.0,) * 4), T0_NS)
    summarize_and_close(rec, exit_reason="aborted", wall_time_s=0.0, messages={})
    run = load_run(tmp_path)
    assert rec.counts["invalid"] == 3
    warnings = [e for e in run.events if e[1] == "warning"]
    assert len(warnings) == 2  # one per message kind, not per message
    assert run.n_ticks == 0 and run.summary is not None and run.summary["steps"] == 0


def _feed(rec: RunRecorder, ticks: list[Tick], controls: list[list[Control]],
          steps: int) -> None:
    """The first ``steps`` synthetic ticks, each followed by its controls."""
    for k in range(steps):
        rec.on_tick(ticks[k], T0_NS + k * STEP_NS)
        for ctl in controls[k]:
            rec.on_control(ctl, T0_NS + k * STEP_NS + 1)


def test_record_of_a_killed_coordinator_loads_its_prefix(
        tmp_path: Path, scenario: Scenario, monkeypatch: pytest.MonkeyPatch) -> None:
    # Flush a chunk on every tick, then read the file while the recorder is still open, as a
    # killed coordinator would leave it (no footer), and once more with its tail cut off.
    monkeypatch.setattr(record_mod, "_FLUSH_PERIOD_S", 0.0)
    ticks, controls, _ = _synthetic(scenario)
    live = tmp_path / "live"
    rec = RunRecorder(live, scenario, scenario_path=str(EX1), run_id=RUN, mode="lockstep",
                      seed=0)
    _feed(rec, ticks, controls, 3)
    data = (live / "run.mcap").read_bytes()
    for name, blob, at_least in (("killed", data, 3), ("cut", data[:-10], 2)):
        (tmp_path / name).mkdir()
        (tmp_path / name / "run.mcap").write_bytes(blob)
        run = load_run(tmp_path / name)
        assert not run.complete and run.summary is None
        got = int(run.tick_received.sum())
        assert at_least <= got <= 3, name
        np.testing.assert_array_equal(run.p[:got], np.stack([t.positions() for t in ticks[:got]]))
    summarize_and_close(rec, exit_reason="completed", wall_time_s=0.0, messages={})
    assert load_run(live).complete


def test_unreadable_scenario_path_falls_back_to_recorded_model(tmp_path: Path,
                                                               scenario: Scenario) -> None:
    rec = RunRecorder(tmp_path, scenario, scenario_path=str(tmp_path / "gone.toml"),
                      run_id=RUN, mode="lockstep", seed=0)
    summarize_and_close(rec, exit_reason="aborted", wall_time_s=0.0, messages={})
    run = load_run(tmp_path)
    assert run.params["scenario_toml"] is None and run.scenario == scenario
    assert any("not readable" in e[2] for e in run.events)


def test_recorded_inmemory_run_summarizes_like_the_record(tmp_path: Path,
                                                          scenario: Scenario) -> None:
    # Replay an in-memory run through the recorder: both summaries must agree, because the
    # same states and controls go through the same summarize().
    record = run_inmemory(scenario, steps=12)
    n, dim = scenario.n_robots, scenario.dim
    rec = RunRecorder(tmp_path, scenario, scenario_path=str(EX1), run_id=RUN,
                      mode="inmemory", seed=scenario.seed)
    for k in range(len(record.t)):
        u_prev = pack(record.u[k - 1]) if k else ()
        rec.on_tick(Tick(step=k, t_s=float(record.t[k]), n_robots=n, dim=dim,
                         p=pack(record.p[k]), v=pack(record.v[k]), u_applied=u_prev,
                         final=k == len(record.u)), T0_NS + k * STEP_NS)
        if k < len(record.u):
            for i in range(n):
                rec.on_control(Control(step=k, robot=i, u=pack(record.u[k, i]),
                                       u_des=pack(record.u_des[k, i]),
                                       status="ok"), T0_NS + k * STEP_NS + 1)
                rec.on_telemetry(Telemetry(
                    step=k, robot=i, rounds=int(record.rounds[k, i]),
                    primal_residual_mps2=float(record.primal_residual[k, i]),
                    dual_residual_mps2=0.0, solve_time_s=0.0, step_time_s=0.0,
                    active_collision_rows=0), T0_NS + k * STEP_NS + 2)
    recorded = summarize_and_close(rec, exit_reason="completed",
                                   wall_time_s=record.wall_time_s, messages=record.messages)
    direct = summary_from_record(record, "inmemory", scenario.seed, record.wall_time_s)
    for key in ("steps", "sim_time_s", "min_pair_distance_m", "collisions",
                "active_collision_steps", "final_goal_error_m", "final_formation_error_m",
                "max_formation_error_m", "admm_rounds", "optimality_gap", "half_split_gap",
                "messages", "infeasible_steps", "fallback_steps"):
        assert recorded[key] == direct[key], key
    assert direct["step_latency_ms"] == {"median": None, "p99": None, "max": None}
    latency = recorded["step_latency_ms"]
    assert isinstance(latency, dict) and latency["max"] == pytest.approx(1e-6)


def test_the_recorder_records_and_the_caller_summarises(tmp_path: Path,
                                                        scenario: Scenario) -> None:
    # stop() hands back what was recorded; close() without a summary finishes a complete
    # record and writes no summary: the recorder never runs the analysis itself.
    ticks, controls, _ = _synthetic(scenario)
    rec = RunRecorder(tmp_path, scenario, scenario_path=str(EX1), run_id=RUN, mode="lockstep",
                      seed=0)
    _feed(rec, ticks, controls, 3)
    stopped = rec.stop()
    assert stopped.n_ticks == 3 and stopped.summary is None and rec.stop() is stopped
    rec.on_tick(ticks[3], T0_NS + 3 * STEP_NS)
    assert rec.counts["after_close"] == 1
    rec.close()
    assert not (tmp_path / "summary.json").exists()
    run = load_run(tmp_path)
    assert run.complete and run.summary is None and run.n_ticks == 3
    np.testing.assert_array_equal(run.p, stopped.p)
