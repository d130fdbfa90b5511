"""The pure parts of ``safeform bench``: statistics, floors, scenario derivation, traffic
bookkeeping and table rendering (the benchmark itself never runs as a timed test)."""

from __future__ import annotations

import math
import os
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from coordinator.analysis.numbers import Distribution
from coordinator.bench.compare import GAP_TARGET
from coordinator.bench.proc import read_proc_sample
from coordinator.bench.render import render_markdown, render_paper, render_table, write_outputs
from coordinator.bench.results import (
    BenchReport,
    PaperCheck,
    PingPong,
    SizeResult,
    floor_ms,
    floor_ratio,
    growth,
    load_report,
)
from coordinator.bench.runner import parse_robot_counts
from coordinator.bench.scenarios import bench_scenario_text, ring_radius_m, write_bench_scenario
from coordinator.bench.traffic import TrafficCounter
from protocol.scenario import load_scenario
from tests.unit.coordinator.bench.synthetic import dist, size_result

NAN = math.nan


def test_distribution_of_known_values() -> None:
    d = Distribution.of(list(range(1, 101)))
    assert d.n == 100
    assert d.median == pytest.approx(50.5)
    assert d.p90 == pytest.approx(90.1)
    assert d.p99 == pytest.approx(99.01)
    assert d.max == 100.0
    assert d.mean == pytest.approx(50.5)


def test_distribution_ignores_non_finite_values() -> None:
    d = Distribution.of([1.0, NAN, 3.0, math.inf, -math.inf])
    assert (d.n, d.median, d.max) == (2, 2.0, 3.0)


def test_distribution_of_nothing_is_nan() -> None:
    d = Distribution.of([NAN])
    assert d.n == 0
    assert all(math.isnan(x) for x in (d.median, d.p90, d.p99, d.max, d.mean))


def test_floor_is_rounds_times_hop_plus_solve() -> None:
    floor = floor_ms(np.array([2.0, 5.0]), 0.2, np.array([0.5, 1.0]))
    np.testing.assert_allclose(floor, [0.9, 2.0])


def test_floor_ratio_and_a_zero_floor() -> None:
    ratio = floor_ratio(np.array([1.8, 3.0, 1.0]), np.array([0.9, 1.0, 0.0]))
    np.testing.assert_allclose(ratio[:2], [2.0, 3.0])
    assert math.isnan(ratio[2])


def test_growth() -> None:
    assert growth(2.0, 3.0) == 1.5
    assert math.isnan(growth(0.0, 3.0))
    assert math.isnan(growth(NAN, 3.0))


def test_parse_robot_counts() -> None:
    assert parse_robot_counts("5,10, 20,50") == [5, 10, 20, 50]
    assert parse_robot_counts("3") == [3]
    for bad in ("", "1", "5,x", "5,5", "-3"):
        with pytest.raises(ValueError):
            parse_robot_counts(bad)


def test_ring_radius_keeps_the_scale_scenarios_spacing() -> None:
    # scenarios/scale_20_formation.toml and scale_50 use 3.82 m and 9.55 m: 1.2 m apart.
    assert ring_radius_m(20) == pytest.approx(3.82, abs=0.02)
    assert ring_radius_m(50) == pytest.approx(9.55, abs=0.01)


def test_bench_scenarios(tmp_path: Path) -> None:
    paper = load_scenario(write_bench_scenario(5, 40, tmp_path))
    assert paper.name == "paper_ex3_circle_to_triangle"
    assert paper.steps == 40
    assert paper.formation is not None and paper.formation.morph is not None
    assert paper.formation.morph.duration_s == 8.0  # only the top-level duration changed
    ring = load_scenario(write_bench_scenario(10, 30, tmp_path))
    assert (ring.n_robots, ring.steps, ring.max_neighbours()) == (10, 30, 6)
    assert ring.name == "bench_10_formation"
    assert ring.coupling.max_neighbours == 6
    p0, _ = ring.initial_state()
    spacing = float(np.linalg.norm(p0[1] - p0[0]))
    assert spacing == pytest.approx(1.2, abs=0.01)
    assert "count = 50" in bench_scenario_text(50, 10)
    ring5 = load_scenario(write_bench_scenario(5, 20, tmp_path, ring=True))
    assert (ring5.name, ring5.n_robots, ring5.max_neighbours()) == ("bench_5_formation", 5, 4)


def test_traffic_counter_follows_the_routing() -> None:
    counter = TrafficCounter(3)
    counter.start()
    # Keys with a destination: robot 0 sends 2 messages of 100 bytes to robot 1 and one of 50
    # bytes to robot 2; robot 1 answers robot 0 once.
    counter._add(counter.admm_out, 0, 100)
    counter._add(counter.admm_to, 1, 100)
    counter._add(counter.admm_out, 0, 100)
    counter._add(counter.admm_to, 1, 100)
    counter._add(counter.admm_out, 0, 50)
    counter._add(counter.admm_to, 2, 50)
    counter._add(counter.admm_out, 1, 80)
    counter._add(counter.admm_to, 0, 80)
    for robot in range(3):
        counter._add(counter.sensor, robot, 400)  # each robot's own sensor sample
    counter.stop()
    counter._add(counter.admm_out, 2, 10_000)  # after stop: not counted
    t = counter.per_robot(steps=1)
    # out: robot 0 sent 250 bytes in 3 msgs, robot 1 80 in 1, robot 2 nothing: median 80.
    assert (t.admm_msgs_out, t.admm_bytes_out) == (1.0, 80.0)
    # in: ADMM delivered 80 / 200 / 50 plus a 400-byte sensor sample each: 480, 600, 450.
    assert t.bytes_in == 480.0
    assert t.msgs_in == 2.0


def test_traffic_counter_reads_bundle_keys_states_and_sensor_samples() -> None:
    """A bundle on ``to-1-2-`` reaches robots 1 and 2 once each; a state reaches every other
    robot; sensor samples count per robot; the full tick is the coordinator's."""
    counter = TrafficCounter(3)
    counter.start()
    counter.count_robot_key("robot/0/admm/to-1-2-", 300)
    counter.count_robot_key("robot/1/admm/to-0-", 100)
    counter.count_robot_key("robot/2/control", 40)
    counter.count_robot_key("robot/2/state", 50)
    counter.ticks += [1, 900]  # the full tick: the coordinator's, not a robot's
    for robot, size in ((0, 60), (1, 70), (2, 80)):
        counter.count_sensor_key(f"safeform/v1/r/sim/sensor/{robot}", size)
    t = counter.per_robot(steps=1)
    # in: 100 + 60 + 50, 300 + 70 + 50, 300 + 80 -> median 380; out: 300, 100, 90 -> 100.
    assert (t.bytes_in, t.msgs_in, t.bytes_out) == (380.0, 3.0, 100.0)
    assert counter.admm_unaddressed.sum() == 0


def test_traffic_counter_without_destinations_delivers_everything_to_everyone() -> None:
    counter = TrafficCounter(3)
    counter.start()
    for robot, size in ((0, 100), (1, 200), (2, 300)):
        counter._add(counter.admm_out, robot, size)
        counter._add(counter.admm_unaddressed, robot, size)
    t = counter.per_robot(steps=1)
    # Robot i receives the others' payloads: 500, 400, 300 -> median 400.
    assert t.bytes_in == 400.0
    assert t.msgs_in == 2.0


def test_read_proc_sample_of_this_process() -> None:
    sample = read_proc_sample(os.getpid())
    assert sample is not None
    assert sample.cpu_s > 0.0
    assert 0.0 < sample.main_cpu_s <= sample.cpu_s
    assert sample.peak_rss_kib > 1000.0
    assert read_proc_sample(2**22 + 12345) is None  # above pid_max: never a process


_dist = dist


def _result(n: int, mode: str = "realtime", keeps_up: bool = True) -> SizeResult:
    return size_result(n, mode, keeps_up)


def test_render_table() -> None:
    text = render_table([_result(5), _result(50, keeps_up=False),
                         _result(50, mode="lockstep")], one_hop_ms=0.2)
    lines = text.splitlines()
    assert "One-hop latency (median): 0.200 ms" in lines[0]
    rows = [line for line in lines if line.startswith("| 5 ") or line.startswith("| 50 ")]
    assert len(rows) == 6  # two tables, three results
    assert "| 5 | real time | 4.0 | 3.0 / 6.0 / 9.0 / 12.0 | 3.0 | 2 (4) | 0.90 | 3.3 | 4.4 |" \
        in text
    assert "cannot keep up** (25% missed: 25% held, 0% braked)" in text
    assert "| 50 | lock-step |" in text
    assert "1.25, 5.00; 1.00" in text  # CPU median, max; main thread median
    assert "2000 / 2500" in text  # bytes out / in
    assert "80 (320) / 70 / n/a" in text  # RSS robot median (max) / sim / coordinator


def test_render_markdown_has_the_machine_command_and_both_tables() -> None:
    report = BenchReport(
        command="safeform bench --robots 5", date="2026-01-01T00:00:00+00:00",
        machine={"nproc": 2, "cpu_model": "Test CPU", "ram_gib": 24.0, "python": "3.11.7",
                 "os": "Linux", "packages": {"osqp": "1.1.3"}},
        load_before=(0.1, 0.2, 0.3), load_after=(0.4, 0.5, 0.6),
        pingpong=PingPong(1000, 200, _dist(0.1)), sizes=[_result(5)],
        paper=[PaperCheck("paper_ex1_rigid", 480, _dist(2.0), _dist(1e-8), 1.0)])
    text = render_markdown(report)
    for needle in ("`safeform bench --robots 5`", "2 cores, Test CPU, 24.0 GiB", "osqp 1.1.3",
                   "before: 0.10, 0.20, 0.30", "1000 samples of 200 bytes", "| 5 | real time",
                   "## Paper scenarios", "| paper_ex1_rigid | 480 | 2 (4, 8) |"):
        assert needle in text, needle
    assert render_paper([]).count("\n") == 2  # header only
    assert GAP_TARGET == 1e-3
    assert render_table([replace(_result(5), step_ms=Distribution.of([]))], 0.1).count("n/a")


def test_report_json_round_trip_renders_the_same(tmp_path: Path) -> None:
    report = BenchReport(
        command="safeform bench", date="2026-01-01T00:00:00+00:00",
        machine={"nproc": 2, "cpu_model": "Test CPU", "ram_gib": 24.0, "python": "3.11.7",
                 "os": "Linux", "packages": {}},
        load_before=(0.1, 0.2, 0.3), load_after=(0.4, 0.5, 0.6),
        pingpong=PingPong(1000, 200, _dist(0.1)),
        sizes=[_result(5), _result(50, mode="lockstep")],
        paper=[PaperCheck("paper_ex1_rigid", 480, _dist(2.0), _dist(1e-8), 1.0)])
    json_path, md_path = write_outputs(report, tmp_path)
    assert (tmp_path / "bench.png").stat().st_size > 10_000  # two N: the plot is drawn
    loaded = load_report(json_path)
    assert render_markdown(loaded) == md_path.read_text()
    assert math.isnan(loaded.sizes[0].peak_rss_mib_coordinator)  # null in the JSON


class _Window:
    def __init__(self) -> None:
        self.calls: list[str] = []

    def start(self) -> None:
        self.calls.append("start")

    def stop(self) -> None:
        self.calls.append("stop")


def test_window_probe_charges_its_own_proc_reading_to_no_one(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Reading /proc runs on the coordinator's thread: the probe's own thread time between
    the coordinator's first and latest readings is taken off the coordinator's CPU, and off
    no other process's."""
    from coordinator.bench import probe as probe_mod
    from coordinator.bench.proc import ProcSample

    clock = {"thread_s": 0.0, "coordinator_s": 0.0}
    read_cost_s = 0.001  # each /proc read costs the probe's thread 1 ms

    def fake_read(pid: int) -> ProcSample:
        clock["thread_s"] += read_cost_s
        if pid == os.getpid():
            return ProcSample(clock["coordinator_s"], clock["coordinator_s"], 100.0)
        return ProcSample(0.01 * pid, 0.01 * pid, 50.0)

    monkeypatch.setattr(probe_mod, "read_proc_sample", fake_read)
    monkeypatch.setattr(probe_mod, "child_processes", lambda: {"sim": 7, "robot-0": 8})
    monkeypatch.setattr(probe_mod.time, "thread_time", lambda: clock["thread_s"])
    window = _Window()
    probe = probe_mod.WindowProbe(first=5, last=25, traffic=window, every=10)
    for step in range(0, 30):
        # The run's own work: 2 ms of the coordinator's CPU a step, plus what the probe
        # spent on its thread (which /proc counts as the coordinator's too).
        before = clock["thread_s"]
        probe.on_tick(step)
        clock["coordinator_s"] += 0.002 + (clock["thread_s"] - before)
    assert window.calls == ["start", "stop"]
    use = probe.usage()
    assert use["coordinator"].cpu_s_per_step == pytest.approx(0.002)
    assert use["coordinator"].main_cpu_s_per_step == pytest.approx(0.002)
    assert use["sim"].cpu_s_per_step == 0.0  # a child's /proc is taken as read


def test_a_process_hosting_several_robots_is_divided_among_them() -> None:
    """``--robots-per-process``: each robot is charged its share of its host's CPU and
    memory, and a robot alone in its process all of its own."""
    from coordinator.bench.compare import per_robot_use
    from coordinator.bench.results import ProcessUse

    usage = {"robots-0-2": ProcessUse(0.030, 0.021, 90.0),
             "robot-3": ProcessUse(0.008, 0.005, 40.0),
             "sim": ProcessUse(0.002, 0.002, 30.0),
             "coordinator": ProcessUse(0.004, 0.003, 80.0)}
    robots = per_robot_use(usage, 4)
    assert len(robots) == 4
    for use in robots[:3]:
        assert (use.cpu_s_per_step, use.main_cpu_s_per_step, use.peak_rss_mib) == \
            pytest.approx((0.010, 0.007, 30.0))
    assert robots[3] == usage["robot-3"]

