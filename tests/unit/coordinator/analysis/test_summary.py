"""coordinator.analysis.summary: the run summary shared by in-memory and recorded runs."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from coordinator.analysis.summary import json_safe, stats, summarize
from coordinator.reference.inmemory import run_inmemory
from coordinator.reference.replay import summary_from_record
from protocol.scenario import Scenario, load_scenario

ROOT = Path(__file__).resolve().parents[4]

REQUIRED = {
    "scenario", "n_robots", "dim", "mode", "seed", "steps", "sim_time_s", "wall_time_s",
    "d_min_m", "min_pair_distance_m", "collisions", "active_collision_steps",
    "final_goal_error_m", "final_formation_error_m", "max_formation_error_m", "admm_rounds",
    "step_latency_ms", "optimality_gap", "half_split_gap", "messages", "infeasible_steps",
    "fallback_steps", "fallback_robot_steps", "braked_robot_steps", "fallback_fraction", "exit",
}
STAT_FIELDS = ("admm_rounds", "step_latency_ms", "optimality_gap", "half_split_gap")


def _scenario(name: str) -> Scenario:
    return load_scenario(ROOT / "scenarios" / f"{name}.toml")


def test_inmemory_rigid_run_summary() -> None:
    record = run_inmemory(_scenario("paper_ex1_rigid"), steps=40)
    summary = summary_from_record(record, "inmemory", 1, 0.5)
    assert set(summary) >= REQUIRED
    text = json.dumps(summary, allow_nan=False)  # JSON-safe: raises on NaN or numpy types
    assert json.loads(text) == summary
    for name in STAT_FIELDS:
        stat = summary[name]
        assert isinstance(stat, dict) and set(stat) == {"median", "p99", "max"}
    assert summary["steps"] == 40 and summary["sim_time_s"] == pytest.approx(2.0)
    assert summary["collisions"] == 0 and summary["active_collision_steps"] == 0
    gap = summary["optimality_gap"]
    assert isinstance(gap, dict) and gap["median"] is not None and gap["median"] < 1e-6
    assert summary["gap_steps"] == 40
    assert summary["mode"] == "inmemory" and summary["seed"] == 1
    assert summary["wall_time_s"] == 0.5 and summary["exit"] == "completed"
    messages = summary["messages"]
    assert isinstance(messages, dict)
    assert set(messages) == {"sent", "received", "dropped_injected", "rejected"}
    # The in-memory runner measures no wall-clock latency: null statistics, not zeros.
    assert summary["step_latency_ms"] == {"median": None, "p99": None, "max": None}
    # Same numbers as the record's own per-step metrics.
    assert summary["min_pair_distance_m"] == pytest.approx(float(record.min_pair_distance.min()))
    assert summary["max_formation_error_m"] == pytest.approx(
        float(record.formation_errors_m().max()))
    assert summary["final_goal_error_m"] == pytest.approx(record.final_goal_error_m())


def test_binding_rows_and_gaps_match_the_runner() -> None:
    # Example 3's collision rows start binding around step 61: the summary must count the
    # same active steps and find the same per-step gaps as the runner's own comparison.
    record = run_inmemory(_scenario("paper_ex3_circle_to_triangle"), steps=70,
                          compare_central=True)
    summary = summary_from_record(record, central_steps="all")  # the runner compares all
    assert summary["active_collision_steps"] == int(np.sum(record.active_collision_rows > 0))
    assert summary["active_collision_steps"] > 0
    gap = summary["optimality_gap"]
    assert isinstance(gap, dict)
    assert gap["max"] == pytest.approx(float(np.nanmax(record.optimality_gap)))
    assert gap["median"] == pytest.approx(float(np.nanmedian(record.optimality_gap)))
    half = summary["half_split_gap"]
    assert isinstance(half, dict) and half["max"] is not None and half["max"] >= 0.0


def _two_robot_arrays(sc: Scenario, gap_m: float) -> dict[str, np.ndarray]:
    """Two robots, three ticks. On step 1 they pass each other ``gap_m`` apart sideways:
    1 m apart along x at both ticks of the step, ``gap_m`` apart mid-segment."""
    dt = sc.dt_s
    p = np.zeros((3, 2, 2))
    v = np.zeros((3, 2, 2))
    p[0] = p[1] = [[0.0, 0.0], [1.0, gap_m]]
    speed = 1.0 / dt  # each robot covers 1 m over the step: x-distance 1 -> 0 -> -1
    v[1] = v[2] = [[speed, 0.0], [-speed, 0.0]]
    p[2] = [[1.0, 0.0], [0.0, gap_m]]
    return {"t_s": np.arange(3) * dt, "p_m": p, "v_mps": v, "u_mps2": np.zeros((2, 2, 2))}


def _summarize(sc: Scenario, arrays: dict[str, np.ndarray],
               sim_controls: dict[str, int] | None = None,
               sim_braked: np.ndarray | None = None) -> dict[str, object]:
    k, n = arrays["u_mps2"].shape[:2]
    return summarize(sc, t_s=arrays["t_s"], p_m=arrays["p_m"], v_mps=arrays["v_mps"],
                     u_mps2=arrays["u_mps2"], u_des_mps2=None, rounds=np.full((k, n), np.nan),
                     primal_residual_mps2=np.zeros((k, n)), step_latency_ms=np.array([3.0, 5.0]),
                     infeasible=arrays.get("infeasible", np.zeros((k, n), bool)),
                     fallback=np.eye(k, n, dtype=bool),
                     mode="lockstep", seed=0, wall_time_s=1.0, messages={"sent": 3},
                     exit_reason="completed", compute_gaps=False, sim_controls=sim_controls,
                     sim_braked=sim_braked)


def test_collisions_count_a_pass_inside_the_segment() -> None:
    base = _scenario("paper_ex1_rigid")
    sc = base.model_copy(update={"robots": base.robots.model_copy(update={"count": 2})})
    d_min = sc.safety.d_min_m
    close_pass = _summarize(sc, _two_robot_arrays(sc, 0.5 * d_min))
    # Both ticks of step 1 are 1 m apart; only the continuous segment dips below d_min.
    assert close_pass["collisions"] == 1
    assert close_pass["min_pair_distance_m"] == pytest.approx(0.5 * d_min)
    safe_pass = _summarize(sc, _two_robot_arrays(sc, 2.0 * d_min))
    assert safe_pass["collisions"] == 0
    assert close_pass["step_latency_ms"] == {"median": 4.0, "p99": pytest.approx(4.98),
                                             "max": 5.0}
    assert close_pass["admm_rounds"] == {"median": None, "p99": None, "max": None}
    assert close_pass["fallback_steps"] == 2 and close_pass["infeasible_steps"] == 0
    assert close_pass["messages"] == {"sent": 3, "received": 0, "dropped_injected": 0,
                                      "rejected": 0}
    assert close_pass["optimality_gap"] == {"median": None, "p99": None, "max": None}


def test_the_fallback_fraction_counts_braking_statuses_and_the_sims_braked_controls() -> None:
    base = _scenario("paper_ex1_rigid")
    sc = base.model_copy(update={"robots": base.robots.model_copy(update={"count": 2})})
    arrays = _two_robot_arrays(sc, 2.0 * sc.safety.d_min_m)
    # 2 steps x 2 robots; the status says fallback (or brake) on the diagonal: 2 of 4.
    by_status = _summarize(sc, arrays, {"held": 0, "braked": 0, "late": 5, "stale": 7})
    assert by_status["fallback_robot_steps"] == 2 and by_status["fallback_steps"] == 2
    assert by_status["fallback_fraction"] == pytest.approx(2 / 4)  # late and stale: not counted
    with_sim = _summarize(sc, arrays, {"held": 1, "braked": 1})
    assert with_sim["fallback_fraction"] == pytest.approx((2 + 1) / 4)  # held: not a brake
    infeasible = dict(arrays, infeasible=np.array([[False, True], [False, False]]))
    with_infeasible = _summarize(sc, infeasible, {"held": 0, "braked": 0})
    assert with_infeasible["braked_robot_steps"] == 3
    assert with_infeasible["fallback_fraction"] == pytest.approx(3 / 4)
    # Without the sim's counters the fraction is unknown, not the statuses' part alone.
    assert _summarize(sc, arrays)["fallback_fraction"] is None
    assert _summarize(sc, arrays, {})["fallback_fraction"] == pytest.approx(2 / 4)


def test_the_fallback_fraction_counts_a_robot_step_braked_both_ways_once() -> None:
    """With the ticks' word on which robots the sim braked, a robot-step whose status braked
    and that the sim braked too counts once: the fraction never passes 1 (the sim's count
    added to the statuses' did, 1.15 in an overloaded 50-robot real-time run)."""
    base = _scenario("paper_ex1_rigid")
    sc = base.model_copy(update={"robots": base.robots.model_copy(update={"count": 2})})
    arrays = _two_robot_arrays(sc, 2.0 * sc.safety.d_min_m)
    # Statuses brake on the diagonal; the sim braked (0, 0), the same robot-step, and (0, 1).
    sim_braked = np.array([[True, True], [False, False]])
    summary = _summarize(sc, arrays, {"held": 0, "braked": 2}, sim_braked)
    assert summary["fallback_fraction"] == pytest.approx(3 / 4)
    everything = _summarize(sc, arrays, {"held": 0, "braked": 4}, np.ones((2, 2), bool))
    assert everything["fallback_fraction"] == pytest.approx(1.0)
    # The mask is the robot-steps' own word: it needs no counters.
    assert _summarize(sc, arrays, None, sim_braked)["fallback_fraction"] == pytest.approx(3 / 4)


def test_an_in_memory_records_fallback_fraction_counts_its_sims_controls() -> None:
    record = run_inmemory(_scenario("paper_ex1_rigid"), steps=4)
    n = record.scenario.n_robots
    record.status[1, 0], record.status[2, 1] = "brake", "fallback"
    assert record.sim_braked.shape == (4, n) and not record.sim_braked.any()
    record.sim_braked[3, 1] = record.sim_braked[1, 0] = True  # (1, 0) braked both ways
    record.sim_counts = {"held": 3, "braked": 2, "late": 9, "stale": 9}
    summary = summary_from_record(record, compute_gaps=False)
    assert summary["fallback_robot_steps"] == 2
    assert summary["fallback_fraction"] == pytest.approx((2 + 1) / (4 * n))  # held 3: no


def test_shape_mismatch_is_an_error() -> None:
    sc = _scenario("paper_ex1_rigid")
    n, dim = sc.n_robots, sc.dim
    with pytest.raises(ValueError, match="u_mps2"):
        summarize(sc, t_s=np.zeros(3), p_m=np.zeros((3, n, dim)), v_mps=np.zeros((3, n, dim)),
                  u_mps2=np.zeros((3, n, dim)), u_des_mps2=None, rounds=np.zeros((2, n)),
                  primal_residual_mps2=np.zeros((2, n)), step_latency_ms=None,
                  infeasible=np.zeros((2, n), bool), fallback=np.zeros((2, n), bool),
                  mode="x", seed=0, wall_time_s=0.0, messages={}, exit_reason="x")


def test_stats_and_json_safe_drop_non_finite_values() -> None:
    assert stats([1.0, math.nan, 3.0, math.inf]) == {"median": 2.0, "p99": pytest.approx(2.98),
                                                     "max": 3.0}
    assert stats([]) == {"median": None, "p99": None, "max": None}
    safe = json_safe({"a": np.float64("nan"), "b": [np.int64(2), math.inf], "c": np.bool_(True),
                      "d": np.arange(2)})
    assert safe == {"a": None, "b": [2, None], "c": True, "d": [0, 1]}
    json.dumps(safe, allow_nan=False)
