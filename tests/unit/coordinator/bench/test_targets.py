"""The bench's target ratios and targets table from synthetic reports, the in-memory cost
window, and reading old and malformed reports back."""

from __future__ import annotations

import asyncio
import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from coordinator.bench.inmemory_cost import measure_inmemory, window_cost
from coordinator.bench.render import render_markdown, render_ratios, render_targets, write_outputs
from coordinator.bench.results import (
    InMemoryCost,
    ReportFormatError,
    load_report,
    workload_of_scenario,
)
from coordinator.bench.runner import BenchOptions, needs_ring_reference
from coordinator.bench.scenarios import bench_scenario
from coordinator.bench.targets import (
    TARGETS,
    evaluate_targets,
    report_ratios,
    ring_base,
    safe_ratio,
)
from coordinator.reference.inmemory import run_inmemory
from tests.unit.coordinator.bench.synthetic import report, size_result

ROOT = Path(__file__).resolve().parents[4]  # the checkout: its committed bench reports

# A bench of the default kind: example 3 at 5 robots in both modes, the 5-robot ring
# reference, rings at 10 and 50.
EX3_RT = size_result(5, "realtime", keeps_up=False, held_fraction=0.004, cpu_ms=8.0,
                     inmemory_ms=1.6)
EX3_LS = size_result(5, "lockstep", cpu_ms=9.0, inmemory_ms=1.5, coordinator_ms=3.0,
                     bytes_in=5000.0, floor_ratio=20.0)
RING5 = size_result(5, "lockstep", workload="ring", reference=True, cpu_ms=4.0,
                    inmemory_ms=1.0, coordinator_ms=2.0, bytes_in=2000.0, floor_ratio=25.0)
RING10_RT = size_result(10, "realtime", keeps_up=False, held_fraction=0.14, cpu_ms=5.5,
                        inmemory_ms=1.1)
RING10_LS = size_result(10, "lockstep", cpu_ms=5.0, inmemory_ms=1.0, coordinator_ms=4.0,
                        bytes_in=2600.0)
RING50_LS = size_result(50, "lockstep", cpu_ms=12.0, inmemory_ms=2.0, coordinator_ms=30.0,
                        bytes_in=7000.0)
DEFAULT_BENCH = [RING5, EX3_RT, EX3_LS, RING10_RT, RING10_LS, RING50_LS]


def test_safe_ratio_needs_two_positive_finite_costs() -> None:
    assert safe_ratio(3.0, 2.0) == 1.5
    for num, den in ((0.0, 2.0), (3.0, 0.0), (math.nan, 2.0), (3.0, math.inf), (-1.0, 2.0)):
        assert math.isnan(safe_ratio(num, den))


def test_ratios_per_run() -> None:
    ratios = {(r.n_robots, r.mode, r.reference): r for r in report_ratios(DEFAULT_BENCH)}
    ex3 = ratios[(5, "lockstep", False)]
    assert ex3.io_overhead == pytest.approx(9.0 / 1.5)
    assert ex3.coordinator_cpu_in_robot_steps == pytest.approx(3.0 / 1.5)
    assert ex3.step_over_floor == 20.0
    # Example 3 is not compared with the ring, in either direction.
    assert math.isnan(ex3.cpu_per_robot_vs_5) and math.isnan(ex3.bytes_in_per_robot_vs_5)
    assert math.isnan(ex3.missed_percent)  # lock-step holds nothing
    base = ratios[(5, "lockstep", True)]
    assert (base.cpu_per_robot_vs_5, base.bytes_in_per_robot_vs_5) == (1.0, 1.0)
    fifty = ratios[(50, "lockstep", False)]
    assert fifty.cpu_per_robot_vs_5 == pytest.approx(12.0 / 4.0)
    assert fifty.bytes_in_per_robot_vs_5 == pytest.approx(7000.0 / 2000.0)
    assert fifty.io_overhead == pytest.approx(6.0)
    assert fifty.coordinator_cpu_in_robot_steps == pytest.approx(15.0)
    rt10 = ratios[(10, "realtime", False)]
    assert rt10.missed_percent == pytest.approx(14.0)
    assert rt10.io_overhead == pytest.approx(5.5 / 1.1)
    assert math.isnan(rt10.cpu_per_robot_vs_5)  # the base is lock-step: no real-time ratio


def test_without_a_ring_at_5_the_n_vs_5_ratios_are_not_available() -> None:
    sizes = [EX3_LS, RING50_LS]
    assert ring_base(sizes) is None
    assert all(math.isnan(r.cpu_per_robot_vs_5) for r in report_ratios(sizes))
    by_figure = {t.figure: t for t in evaluate_targets(sizes)}
    cpu = by_figure["per-robot CPU per step, 50 vs 5 (ring, lock-step)"]
    assert cpu.met is None and math.isnan(cpu.measured)
    assert "no 5-robot ring lock-step run" in cpu.source
    assert "not available" in render_targets(list(by_figure.values()))


def test_a_ring_run_that_stopped_early_is_no_base() -> None:
    broken = replace(RING5, completed=False)
    assert ring_base([broken, RING50_LS]) is None
    assert ring_base([broken, RING5]) is RING5


def test_targets_table_holds_the_issues_numbers() -> None:
    table = {(t.metric, t.n_robots, t.mode, t.ring): (t.limit, t.unit) for t in TARGETS}
    assert table == {
        ("inmemory_over_solver", 5, "lockstep", False): (4.0, "x"),
        ("inmemory_rounds", 5, "lockstep", False): (3.0, "rounds"),
        ("io_overhead", 5, "lockstep", False): (1.5, "x"),
        ("coordinator_cpu_in_robot_steps", None, "lockstep", False): (1.0, "x"),
        ("step_over_floor", 5, "lockstep", False): (5.0, "x"),
        ("cpu_per_robot_vs_5", 50, "lockstep", True): (1.3, "x"),
        ("bytes_in_per_robot_vs_5", 50, "lockstep", True): (1.5, "x"),
        ("missed_percent", 5, "realtime", False): (1.0, "%"),
        ("missed_percent", 10, "realtime", False): (1.0, "%"),
        ("missed_percent", 20, "realtime", False): (2.0, "%"),
        ("missed_percent", 50, "realtime", True): (10.0, "%"),
    }
    assert len({t.figure for t in TARGETS}) == len(TARGETS)


def test_targets_against_the_default_bench() -> None:
    results = {t.figure: t for t in evaluate_targets(DEFAULT_BENCH)}
    io = results["IO overhead, 5 robots lock-step"]
    # The run's own 5-robot workload (example 3), not the ring reference: 9.0 / 1.5.
    assert (io.measured, io.met) == (pytest.approx(6.0), False)
    assert io.source == "N=5 lock-step, paper_ex3"
    coord = results["coordinator CPU per step, in in-memory robot-steps (lock-step, worst N)"]
    assert (coord.measured, coord.met) == (pytest.approx(15.0), False)
    assert coord.source.startswith("N=50 lock-step")  # the worst N
    floor = results["step median / floor, 5 robots lock-step"]
    assert (floor.measured, floor.met) == (20.0, False)
    cpu = results["per-robot CPU per step, 50 vs 5 (ring, lock-step)"]
    assert (cpu.measured, cpu.met) == (pytest.approx(3.0), False)
    held5 = results["real time, controls missed (held or braked), 5 robots"]
    assert (held5.measured, held5.met) == (pytest.approx(0.4), True)
    held20 = results["real time, controls missed (held or braked), 20 robots"]
    assert held20.met is None and "no completed N=20 real time run" in held20.source


def test_a_control_braked_for_want_of_a_fresh_one_counts_as_missed() -> None:
    """Real time misses its tick where the sim held the robot's previous control and where
    it braked the robot for want of any control of its own within the age cap; a run that
    held little but braked much does not keep up."""
    braked = size_result(20, "realtime", held_fraction=0.004, braked_fraction=0.9)
    ratios = report_ratios([braked])[0]
    assert ratios.missed_percent == pytest.approx(90.4)
    result = next(t for t in evaluate_targets([braked])
                  if t.figure == "real time, controls missed (held or braked), 20 robots")
    assert (result.measured, result.met) == (pytest.approx(90.4), False)
    # A report written before the braked ones were counted: not measured, not 0.4 %.
    old = replace(braked, braked_fraction=math.nan)
    assert math.isnan(report_ratios([old])[0].missed_percent)


def test_a_bench_that_meets_every_target() -> None:
    good = [
        size_result(5, "realtime", held_fraction=0.0),
        size_result(5, "lockstep", cpu_ms=1.2, inmemory_ms=1.0, coordinator_ms=0.9,
                    floor_ratio=4.0),
        size_result(5, "lockstep", workload="ring", reference=True, cpu_ms=1.0,
                    inmemory_ms=1.0, coordinator_ms=0.5, bytes_in=1000.0),
        size_result(10, "realtime", held_fraction=0.01),
        size_result(20, "realtime", held_fraction=0.02),
        size_result(50, "realtime", held_fraction=0.1),
        size_result(50, "lockstep", cpu_ms=1.3, inmemory_ms=1.0, coordinator_ms=1.0,
                    bytes_in=1500.0),
    ]
    results = evaluate_targets(good)
    assert [t.met for t in results] == [True] * len(TARGETS), results  # limits are inclusive
    text = render_targets(results)
    assert "| IO overhead, 5 robots lock-step | 1.20x (N=5 lock-step, paper_ex3) | <= 1.5x " \
           "| yes |" in text
    assert "| real time, controls missed (held or braked), 20 robots | 2.0 % " \
           "(N=20 real time, ring) | <= 2 % | yes |" in text
    assert "| mean ADMM rounds per robot-step over the bench's steps, in memory, 5 robots " \
           "lock-step | 2.00 rounds " \
           "(N=5 lock-step, paper_ex3) | <= 3 rounds | yes |" in text
    assert "| in-memory CPU per robot-step / its time inside OSQP's compiled calls, 5 robots " \
           "lock-step | 4.00x (N=5 lock-step, paper_ex3) | <= 4x | yes |" in text
    assert "**no**" not in text


def test_render_ratios_row() -> None:
    text = render_ratios([RING5, RING50_LS])
    assert "| 5 | lock-step, 5-robot ring reference | ring | 4.00 / 1.00 | 2.00 / 2.00 " \
           "| 4.00x | 2.0 | 25.0 | 1.00x | 1.00x | n/a | 1.50 / 2.50 (2.50 / 2.75) |" in text
    assert "| 50 | lock-step | ring | 12.00 / 2.00 |" in text
    assert "| 6.00x | 15.0 | 3.3 | 3.00x | 3.50x |" in text


def test_bench_json_holds_ratios_and_targets_and_reads_back(tmp_path: Path) -> None:
    bench = report(DEFAULT_BENCH)
    json_path, md_path = write_outputs(bench, tmp_path)
    data = json.loads(json_path.read_text())
    assert len(data["ratios"]) == len(DEFAULT_BENCH)
    assert data["ratios"][0]["reference"] is True
    assert [t["figure"] for t in data["targets"]] == [t.figure for t in TARGETS]
    io = next(t for t in data["targets"] if t["figure"] == "IO overhead, 5 robots lock-step")
    assert io["measured"] == pytest.approx(6.0)
    assert data["sizes"][2]["inmemory"]["cpu_ms_per_robot_step"] == 1.5
    assert data["sizes"][2]["load_1min_start"] == 1.5
    loaded = load_report(json_path)
    assert loaded.to_json() == bench.to_json()  # every measurement, NaN as null
    assert render_markdown(loaded) == md_path.read_text()
    assert "## Targets (ratios within this run)" in md_path.read_text()


@pytest.mark.parametrize("name", ["bench-after.json", "bench-before.json", "bench-ring-5.json",
                                  "bench-ring-50.json"])
def test_old_reports_still_read_and_render(name: str) -> None:
    old = load_report(ROOT / "docs" / "figures" / "bench" / name)
    assert old.sizes
    for r in old.sizes:
        assert r.workload == ("paper_ex3" if r.scenario.startswith("paper_ex3") else "ring")
        assert not r.reference
        assert math.isnan(r.inmemory.cpu_ms_per_robot_step)  # not measured then
        assert math.isnan(r.load_1min_start)
    text = render_markdown(old)
    assert "| IO overhead, 5 robots lock-step | not available" in text


def test_a_report_of_an_old_ring_bench_gives_its_ratios() -> None:
    # bench-ring-5.json: the 5-robot ring (4.64 ms, 2252 bytes in) and a 50-robot ring run
    # that never started (its zero costs are no measurement).
    old = load_report(ROOT / "docs" / "figures" / "bench" / "bench-ring-5.json")
    ratios = report_ratios(old.sizes)
    assert ratios[0].cpu_per_robot_vs_5 == 1.0
    assert math.isnan(ratios[1].bytes_in_per_robot_vs_5)
    assert not ratios[1].completed


def test_malformed_reports_fail_with_the_file_named(tmp_path: Path) -> None:
    cases = {"not.json": "{", "list.json": "[]", "partial.json": json.dumps({"command": "x"}),
             "bad_size.json": json.dumps({
                 "command": "x", "date": "d", "machine": {}, "load_before": [0, 0, 0],
                 "load_after": [0, 0, 0],
                 "pingpong": {"samples": 1, "payload_bytes": 200, "one_hop_ms": {}},
                 "sizes": [{"n_robots": 5}]})}
    for name, text in cases.items():
        path = tmp_path / name
        path.write_text(text)
        with pytest.raises(ReportFormatError, match=str(path)):
            load_report(path)
    with pytest.raises(ReportFormatError, match="no date, machine"):
        load_report(tmp_path / "partial.json")


def test_workload_of_scenario_name() -> None:
    assert workload_of_scenario("bench_50_formation") == "ring"
    assert workload_of_scenario("paper_ex3_circle_to_triangle") == "paper_ex3"


def test_the_ring_reference_runs_only_when_the_ratios_need_it() -> None:
    def needs(robots: tuple[int, ...], ring: bool = False, on: bool = True) -> bool:
        return needs_ring_reference(BenchOptions(robots=robots, ring=ring, ring_reference=on))

    assert needs((5, 10, 20, 50))  # 5 is example 3: the ring is not in the run
    assert needs((10, 50), ring=True)  # no 5 at all
    assert not needs((5, 50), ring=True)  # the run's own 5 is the ring
    assert not needs((5,))  # no N above 5: no ratio wanted
    assert not needs((3,))
    assert not needs((5, 50), on=False)


def test_window_cost_of_an_in_memory_record() -> None:
    scenario = bench_scenario(3, 12, ring=True)
    record = run_inmemory(scenario, steps=8)
    assert record.step_cpu_s.shape == (8,)
    assert np.all(record.step_cpu_s > 0.0)  # every step's loop costs some CPU
    # The window's arithmetic on known per-step times: steps 2..5, 3 robots.
    assert record.solver_cpu_s.shape == (8,)
    assert np.all(record.solver_cpu_s > 0.0) and np.all(record.solver_cpu_s < record.step_cpu_s)
    known = replace(record, step_cpu_s=np.array([9.0, 9.0, 0.3, 0.3, 0.6, 0.6, 9.0, 9.0]),
                    solver_cpu_s=np.array([1.0, 1.0, 0.1, 0.1, 0.2, 0.2, 1.0, 1.0]),
                    rounds=np.tile(np.array([[1], [1], [2], [2], [4], [4], [1], [1]]), (1, 3)))
    cost = window_cost(known, "lockstep", 2, 6, (1.0, 2.0))
    assert cost == InMemoryCost("lockstep", pytest.approx(1.8 * 1e3 / 12), 4, 3.0, 1.0, 2.0,
                                pytest.approx(0.6 * 1e3 / 12))
    assert math.isnan(window_cost(known, "lockstep", 6, 6, (1.0, 2.0)).cpu_ms_per_robot_step)


def test_a_failed_in_memory_child_is_a_missing_cost_and_names_its_log(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "logs" / "inmemory.log"
    cost = asyncio.run(measure_inmemory(tmp_path / "no-such.toml", "lockstep", 2, 6, log,
                                        asyncio.Event()))
    assert math.isnan(cost.cpu_ms_per_robot_step) and cost.measured_steps == 0
    assert str(log) in capsys.readouterr().err
    assert "no-such.toml" in log.read_text()  # the child's traceback says what it missed
