"""Run summary: one function from arrays to a JSON-safe dict, for every kind of run.

The in-memory runner (``coordinator.reference.inmemory.RunRecord``) and a distributed run
loaded back from its MCAP (``coordinator.record.writer.load_run``) go through the same
``summarize``, so their numbers mean the same thing and can be compared line by line.

Array conventions (K control steps, N robots, n = dim):

- ``t_s`` (K+1,), ``p_m``/``v_mps`` (K+1, N, n): the states at every tick, the last one after
  the last step. A tick that was never received is a NaN row.
- ``u_mps2`` (K, N, n): the control applied over step k, ``[t_k, t_k + dt)``.
- ``u_des_mps2`` (K, N, n) or None: the robots' nominal controls; where a step's row is
  complete the comparisons use it, else the formation-tracking controller's (recomputed).
- ``rounds``, ``primal_residual_mps2`` (K, N): per robot and step, NaN where unknown.
- ``step_latency_ms`` (K,): NaN where unknown; ``None`` when the run does not measure it
  (the in-memory runner has no wall-clock message latency).
- ``infeasible``, ``fallback`` (K, N): booleans (``fallback``: status ``fallback`` or
  ``brake``).
- ``sim_controls``: the sim's counters (``sim.latch.SimCounters``: ``held``, ``braked``, ...)
  or None when they are unknown (the sim left none).

Every statistic is ``{"median", "p99", "max"}`` over the finite values, each ``None`` when
there are none; NaN and infinities never reach the JSON (they become ``None``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agent.schedules import FormationSchedule
from coordinator.analysis.keeping_up import is_count, sim_count
from coordinator.analysis.sampling import (
    DEFAULT_CENTRAL_STEPS,
    CentralSteps,
    central_sample_steps,
    describe_selection,
)
from coordinator.reference.central import (
    active_collision_rows,
    build_problem,
    joint_cost,
    optimality_gap,
    solve_central,
    solve_half_split,
)
from protocol.arrays import BoolArray, FloatArray
from protocol.dynamics import segment_min_distance, segment_min_gap
from protocol.messages import Command
from protocol.profiles import disc_centre_m
from protocol.scenario import DiscObstacle, Scenario
from protocol.sensing import polygon_signed_distance_m

MESSAGE_COUNTERS = ("sent", "received", "dropped_injected", "rejected")


def stats(values: FloatArray | list[float]) -> dict[str, float | None]:
    """``{median, p99, max}`` of the finite entries; all ``None`` if there are none."""
    arr = np.asarray(values, dtype=np.float64).ravel()
    arr = arr[np.isfinite(arr)]
    if arr.size == 0:
        return {"median": None, "p99": None, "max": None}
    return {
        "median": float(np.median(arr)),
        "p99": float(np.percentile(arr, 99)),
        "max": float(np.max(arr)),
    }


def json_safe(value: Any) -> Any:
    """``value`` with numpy scalars/arrays turned into Python and non-finite floats into None."""
    if isinstance(value, Mapping):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return [json_safe(v) for v in value.tolist()]
    if isinstance(value, np.bool_ | bool):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        f = float(value)
        return f if math.isfinite(f) else None
    return value


def formation_errors_m(scenario: Scenario, t_s: FloatArray, p_m: FloatArray,
                       commands: Sequence[Command] = ()) -> FloatArray:
    """Per tick: max over robots of ``|(p_i - centroid) - r_i(t)|`` (shapes are zero-mean), or
    in a goals scenario of ``|p_i - ref_i(t)|`` (each robot against its own reference line).
    NaN for a tick with NaN states. ``commands``: runtime commands the run applied."""
    schedule = FormationSchedule(scenario)
    for cmd in commands:
        schedule.apply_command(cmd.name, dict(cmd.args), scenario.dt_s)
    return np.array([formation_error_m(scenario, schedule, float(t), p_m[k])
                     for k, t in enumerate(t_s)], dtype=np.float64).reshape(len(t_s))


def formation_error_m(scenario: Scenario, schedule: FormationSchedule, t_s: float,
                      p_m: FloatArray) -> float:
    """One tick's ``formation_errors_m`` against ``schedule`` (the scenario's reference with
    whatever commands it was given), for a caller that keeps one schedule across ticks."""
    if not (math.isfinite(t_s) and np.all(np.isfinite(p_m))):
        return math.nan
    rel = p_m if scenario.goals is not None else p_m - p_m.mean(axis=0)
    return float(np.max(np.linalg.norm(rel - schedule.at(t_s).offsets, axis=1)))


def obstacle_clearances_m(scenario: Scenario, t_s: FloatArray, p_m: FloatArray) -> FloatArray:
    """Per tick: the smallest gap (m) between a robot's disc (its own radius,
    ``protocol.fleet``) and an obstacle's surface; negative means contact; inf without
    obstacles, NaN for unknown ticks."""
    out = np.full(len(t_s), np.inf if not scenario.obstacles else np.nan)
    if not scenario.obstacles:
        return out
    robot_radius = scenario.fleet().radius_m
    for k, t in enumerate(t_s):
        if not (np.isfinite(t) and np.all(np.isfinite(p_m[k]))):
            continue
        best = math.inf
        for obs in scenario.obstacles:
            if isinstance(obs, DiscObstacle):
                centre = disc_centre_m(obs, float(t))
                gaps = np.linalg.norm(p_m[k] - centre, axis=1) - obs.radius_m
            else:
                verts = np.asarray(obs.vertices_m, dtype=np.float64)
                gaps = np.array([polygon_signed_distance_m(q, verts) for q in p_m[k]])
            best = min(best, float((gaps - robot_radius).min()))
        out[k] = best
    return out


def final_goal_error_m(scenario: Scenario, p_m: FloatArray,
                       commands: Sequence[Command] = ()) -> float:
    """Formation: distance of the centroid from the goal centre (the last commanded goal, if a
    ``goal`` command was given). Goals: the worst robot's distance from its own goal."""
    if scenario.goals is not None:
        return float(np.max(robot_goal_errors_m(scenario, p_m)))
    goal = scenario.goal_centre()
    if commands:
        schedule = FormationSchedule(scenario)
        for cmd in commands:
            schedule.apply_command(cmd.name, dict(cmd.args), scenario.dt_s)
        goal = schedule.at(math.inf).centre
    return float(np.linalg.norm(p_m.mean(axis=0) - goal))


def robot_goal_errors_m(scenario: Scenario, p_m: FloatArray) -> FloatArray:
    """Each robot's distance (m) from its goal (its final formation slot, or its own goal)."""
    out: FloatArray = np.linalg.norm(p_m - scenario.goal_positions(), axis=1)
    return out


def pair_distance_m(p_m: FloatArray) -> float:
    """Smallest pair distance at one instant (inf with fewer than two robots)."""
    n = len(p_m)
    if n < 2:
        return math.inf
    iu, ju = np.triu_indices(n, k=1)
    return float(np.min(np.linalg.norm(p_m[iu] - p_m[ju], axis=1)))


def pair_barrier_gap_m(p_m: FloatArray, barrier_m: FloatArray) -> float:
    """Smallest ``|p_i - p_j| - barrier_m[i, j]`` at one instant (inf with fewer than two
    robots): how close the closest pair is to its own barrier distance."""
    n = len(p_m)
    if n < 2:
        return math.inf
    iu, ju = np.triu_indices(n, k=1)
    return float(np.min(np.linalg.norm(p_m[iu] - p_m[ju], axis=1) - barrier_m[iu, ju]))


def segment_min_distances_m(p_m: FloatArray, v_mps: FloatArray, u_mps2: FloatArray,
                            dt_s: float) -> FloatArray:
    """Per step k: smallest pair distance over the ZOH segment from tick k under ``u[k]``.

    NaN where the state or the control of a step is unknown; inf with fewer than two robots.
    """
    n_steps = len(u_mps2)
    out = np.full(n_steps, np.nan)
    for k in range(n_steps):
        if np.all(np.isfinite(p_m[k])) and np.all(np.isfinite(v_mps[k])) \
                and np.all(np.isfinite(u_mps2[k])):
            out[k] = (segment_min_distance(p_m[k], v_mps[k], u_mps2[k], dt_s)
                      if p_m.shape[1] > 1 else math.inf)
    return out


def segment_barrier_gaps_m(p_m: FloatArray, v_mps: FloatArray, u_mps2: FloatArray,
                           dt_s: float, barrier_m: FloatArray) -> FloatArray:
    """Per step k: how close the closest pair came to its own barrier distance over the ZOH
    segment from tick k (``protocol.dynamics.segment_min_gap``; negative: inside it). NaN where
    the state or control is unknown; inf with fewer than two robots."""
    n_steps = len(u_mps2)
    out = np.full(n_steps, np.nan)
    for k in range(n_steps):
        if np.all(np.isfinite(p_m[k])) and np.all(np.isfinite(v_mps[k])) \
                and np.all(np.isfinite(u_mps2[k])):
            out[k] = (segment_min_gap(p_m[k], v_mps[k], u_mps2[k], dt_s, barrier_m)
                      if p_m.shape[1] > 1 else math.inf)
    return out


def input_bound_ratio(u_mps2: FloatArray, u_max_mps2: FloatArray) -> float:
    """The largest ``|u_i| / u_max_i`` over every known robot-step (NaN: none known): above 1
    a robot used more than its own input bound."""
    norms = np.linalg.norm(u_mps2, axis=2) / u_max_mps2[None, :]
    finite = norms[np.isfinite(norms)]
    return float(finite.max()) if finite.size else math.nan


def comparable_steps(t_s: FloatArray, p_m: FloatArray, v_mps: FloatArray,
                     u_mps2: FloatArray) -> BoolArray:
    """Per step: whether the central comparison can be made (the tick's time, states and the
    step's joint control all known). Sampling picks among these only, so a sample is never
    spent on a step with nothing to compare."""
    n_steps = len(u_mps2)
    out = np.zeros(n_steps, dtype=bool)
    for k in range(n_steps):
        out[k] = bool(np.isfinite(t_s[k]) and np.all(np.isfinite(p_m[k]))
                      and np.all(np.isfinite(v_mps[k])) and np.all(np.isfinite(u_mps2[k])))
    return out


def step_comparisons(scenario: Scenario, t_s: FloatArray, p_m: FloatArray, v_mps: FloatArray,
                     u_mps2: FloatArray, u_des_mps2: FloatArray | None = None, *,
                     compute_gaps: bool = True,
                     steps: Sequence[int] | NDArray[np.int64] | None = None
                     ) -> tuple[NDArray[np.int64], FloatArray, FloatArray]:
    """Per step, on the recorded states: the number of collision rows the nominal control
    violates, the applied control's relative cost gap to the centralized QP, and the half
    split's gap to it. Rows and costs are those of ``coordinator.reference.central``; -1 / NaN
    where a step's state or control is unknown, NaN where the central QP did not solve.

    The active rows are counted on every step (cheap); the QPs are solved only on ``steps``
    (None: every step; ``coordinator.analysis.sampling`` picks a sample), NaN elsewhere.
    The nominal control is the robots' recorded ``u_des`` where all of a step's are known (so
    the QPs compare against what the robots actually filtered), else recomputed."""
    n_steps = len(u_mps2)
    active = np.full(n_steps, -1, dtype=np.int64)
    gap = np.full(n_steps, np.nan)
    half_gap = np.full(n_steps, np.nan)
    schedule = FormationSchedule(scenario)
    weight = scenario.safety.formation_slack_weight
    solve = np.ones(n_steps, dtype=bool) if steps is None else np.zeros(n_steps, dtype=bool)
    if steps is not None:
        solve[np.asarray(steps, dtype=np.int64)] = True
    for k in range(n_steps):
        if not (np.isfinite(t_s[k]) and np.all(np.isfinite(p_m[k]))
                and np.all(np.isfinite(v_mps[k]))):
            continue
        nominal = None
        if u_des_mps2 is not None and np.all(np.isfinite(u_des_mps2[k])):
            nominal = u_des_mps2[k]
        problem = build_problem(scenario, float(t_s[k]), p_m[k], v_mps[k], schedule, nominal)
        active[k] = active_collision_rows(problem)
        if not compute_gaps or not solve[k] or not np.all(np.isfinite(u_mps2[k])):
            continue
        central = solve_central(scenario, problem)
        if not central.feasible:
            continue
        gap[k] = optimality_gap(joint_cost(u_mps2[k], problem, weight), central.cost)
        half_gap[k] = optimality_gap(solve_half_split(scenario, problem).cost, central.cost)
    return active, gap, half_gap


def gap_fields(gap: FloatArray, half_gap: FloatArray, *, requested: CentralSteps,
               comparable: BoolArray, compared: NDArray[np.int64]) -> dict[str, object]:
    """The summary's central-comparison fields from per-step gaps (NaN where not compared):
    ``optimality_gap``, ``half_split_gap``, ``gap_steps`` (steps with a finite gap) and
    ``central_comparison``: what was asked (``requested``: a count or ``"all"``), how many
    steps could be compared, how many were, how they were chosen, and which they were when
    not all (so a report or export can tell it holds the same sample)."""
    n_comparable, n_compared = int(np.sum(comparable)), int(compared.size)
    comparison: dict[str, object] = {
        "requested": requested,
        "comparable_steps": n_comparable,
        "compared_steps": n_compared,
        "selection": describe_selection(n_comparable, n_compared),
    }
    if 0 < n_compared < n_comparable:
        comparison["steps"] = [int(k) for k in compared]
    return {"optimality_gap": stats(gap), "half_split_gap": stats(half_gap),
            "gap_steps": int(np.sum(np.isfinite(gap))), "central_comparison": comparison}


def summarize(
    scenario: Scenario,
    *,
    t_s: FloatArray,
    p_m: FloatArray,
    v_mps: FloatArray,
    u_mps2: FloatArray,
    u_des_mps2: FloatArray | None,
    rounds: FloatArray,
    primal_residual_mps2: FloatArray,
    step_latency_ms: FloatArray | None,
    infeasible: BoolArray,
    fallback: BoolArray,
    mode: str,
    seed: int,
    wall_time_s: float,
    messages: Mapping[str, int],
    exit_reason: str,
    compute_gaps: bool = True,
    extra: Mapping[str, object] | None = None,
    u_committed_mps2: FloatArray | None = None,
    commands: Sequence[Command] = (),
    central_steps: CentralSteps = DEFAULT_CENTRAL_STEPS,
    sim_controls: Mapping[str, object] | None = None,
    sim_braked: BoolArray | None = None,
) -> dict[str, object]:
    """The run summary (see the module docstring for the array shapes).

    ``collisions`` counts steps whose continuous segment has a pair closer than its own barrier
    distance (``protocol.fleet``: ``d_min`` for robots of the default size; the barrier itself
    keeps that plus ``sampling_margin``, so any count above 0 is a real failure);
    ``min_barrier_gap_m`` is how close any pair came to it (negative: inside).
    ``max_input_ratio`` is the largest ``|u_i| / u_max_i`` of the committed controls (the
    oracle's input bound, each robot's own). ``fleet`` (robots that differ only): every
    robot's radius, bound and class. ``active_collision_steps`` counts steps where the
    nominal controls would have violated a collision row, i.e. the filter had to act.
    ``optimality_gap`` compares the applied joint control with the centralized QP on the same
    recorded state, step by step; ``half_split_gap`` does the same for the no-communication half
    split, as the baseline.
    Both are re-solved on ``central_steps`` steps (at most that many, evenly spaced, or
    ``"all"``; ``coordinator.analysis.sampling``), which ``central_comparison`` reports; they
    cost about 5 ms a step at 5 robots and 0.1 s at 20. ``compute_gaps=False`` skips both.
    ``u_mps2`` is the acceleration the world integrated (control plus any disturbance);
    ``u_committed_mps2``, when given, is what the robots committed, and the gaps use it.
    ``fallback_fraction``: the share of robot-steps that braked instead of following their plan
    (see the function of that name): ``braked_robot_steps`` is its status part,
    ``fallback_robot_steps`` the ``brake`` and ``fallback`` statuses alone.
    """
    n_steps = len(t_s) - 1  # the ticks define the steps; every other array must fit them
    n_robots, dim, dt = scenario.n_robots, scenario.dim, scenario.dt_s
    _check_shapes(n_steps, n_robots, dim, t_s, p_m, v_mps, u_mps2, rounds,
                  primal_residual_mps2, infeasible, fallback, step_latency_ms)
    if u_des_mps2 is not None and u_des_mps2.shape != u_mps2.shape:
        raise ValueError(f"summarize: u_des_mps2 has shape {u_des_mps2.shape}, expected "
                         f"{u_mps2.shape}")
    d_min = scenario.safety.d_min_m

    seg = segment_min_distances_m(p_m, v_mps, u_mps2, dt)
    # The last tick ends no segment; its instantaneous distance still counts.
    inst = [pair_distance_m(p_m[k]) for k in range(len(p_m)) if np.all(np.isfinite(p_m[k]))]
    all_dist = np.concatenate([seg[~np.isnan(seg)], np.asarray(inst)])
    min_dist = float(np.min(all_dist)) if all_dist.size else math.nan
    fleet = scenario.fleet()
    barrier = fleet.barrier_matrix_m()
    gap_seg = segment_barrier_gaps_m(p_m, v_mps, u_mps2, dt, barrier)
    gap_inst = [pair_barrier_gap_m(p_m[k], barrier) for k in range(len(p_m))
                if np.all(np.isfinite(p_m[k]))]
    all_gaps = np.concatenate([gap_seg[~np.isnan(gap_seg)], np.asarray(gap_inst)])
    min_gap = float(np.min(all_gaps)) if all_gaps.size else math.nan
    # gap < 0 exactly when a distance is below its barrier (x - y < 0 iff x < y in IEEE
    # arithmetic), so a homogeneous run counts what ``seg < d_min`` counts.
    collisions = int(np.sum(gap_seg < 0.0))

    u_chosen = u_mps2 if u_committed_mps2 is None else u_committed_mps2
    comparable = comparable_steps(t_s, p_m, v_mps, u_chosen)
    compared = (central_sample_steps(comparable, central_steps) if compute_gaps
                else np.zeros(0, dtype=np.int64))
    active, gap, half_gap = step_comparisons(scenario, t_s, p_m, v_mps, u_chosen, u_des_mps2,
                                             compute_gaps=compute_gaps, steps=compared)
    form_err = formation_errors_m(scenario, t_s, p_m, commands)
    finite_ticks = [k for k in range(len(p_m)) if np.all(np.isfinite(p_m[k]))]
    last = finite_ticks[-1] if finite_ticks else None
    final_goal_err = (final_goal_error_m(scenario, p_m[last], commands) if last is not None
                      else math.nan)
    goal_extra: dict[str, object] = {}
    if scenario.goals is not None and last is not None:
        missed = robot_goal_errors_m(scenario, p_m[last]) > scenario.goals.tolerance_m
        goal_extra = {"robots_not_at_goal": [int(i) for i in np.flatnonzero(missed)],
                      "goal_tolerance_m": scenario.goals.tolerance_m}
    final_form_err = float(form_err[last]) if last is not None else math.nan
    sim_time = float(t_s[-1] - t_s[0]) if len(t_s) and np.all(np.isfinite(t_s[[0, -1]])) \
        else n_steps * dt

    summary: dict[str, object] = {
        "scenario": scenario.name,
        "n_robots": n_robots,
        "dim": dim,
        "mode": mode,
        "seed": seed,
        "steps": n_steps,
        "sim_time_s": sim_time,
        "wall_time_s": wall_time_s,
        "d_min_m": d_min,
        "min_pair_distance_m": min_dist,
        "collisions": collisions,
        "min_barrier_gap_m": min_gap,
        "max_input_ratio": input_bound_ratio(u_chosen, fleet.u_max_mps2),
        "active_collision_steps": int(np.sum(active > 0)),
        "final_goal_error_m": final_goal_err,
        "final_formation_error_m": final_form_err,
        "max_formation_error_m": float(np.nanmax(form_err)) if np.any(np.isfinite(form_err))
        else math.nan,
        "admm_rounds": stats(rounds),
        "primal_residual_mps2": stats(primal_residual_mps2),
        "step_latency_ms": stats(step_latency_ms if step_latency_ms is not None else []),
        **gap_fields(gap, half_gap, requested=central_steps, comparable=comparable,
                     compared=compared),
        "messages": {k: int(messages.get(k, 0)) for k in MESSAGE_COUNTERS},
        "infeasible_steps": int(np.sum(np.any(infeasible, axis=1))) if n_steps else 0,
        "fallback_steps": int(np.sum(np.any(fallback, axis=1))) if n_steps else 0,
        "fallback_robot_steps": int(np.sum(fallback)),
        "braked_robot_steps": int(np.sum(fallback | infeasible)),
        "fallback_fraction": fallback_fraction(fallback | infeasible, sim_controls,
                                               sim_braked),
        "exit": exit_reason,
    }
    if sim_controls is not None:  # the sim's counters, as it counted them (held, braked, ...)
        summary["sim_controls"] = {k: v for k, v in sim_controls.items() if is_count(v)}
    if scenario.obstacles:
        clear = obstacle_clearances_m(scenario, t_s, p_m)
        goal_extra["min_obstacle_clearance_m"] = float(np.nanmin(clear)) if np.any(
            np.isfinite(clear)) else math.nan
        goal_extra["obstacle_contacts"] = int(np.sum(clear < 0))
    summary.update(goal_extra)
    if not fleet.keeps_d_min(d_min):  # robots that differ: what each one is
        summary["fleet"] = {"radius_m": fleet.radius_m, "u_max_mps2": fleet.u_max_mps2,
                            "clearance_m": fleet.clearance_m,
                            "classes": [scenario.robot_class(i) for i in range(n_robots)]}
    if extra:
        summary.update(extra)
    out: dict[str, object] = json_safe(summary)
    return out


def fallback_fraction(braked: BoolArray, sim_controls: Mapping[str, object] | None,
                      sim_braked: BoolArray | None = None) -> float | None:
    """The share (0..1) of robot-steps that braked instead of following their plan: those
    whose control status is ``brake``, ``fallback`` or ``infeasible`` (``braked``, (K, N):
    an infeasible commit minimises its violation leaning towards braking), or that the sim
    integrated with its braking control for want of one of the robot's own (``sim_braked``,
    (K, N), the ticks' ``braked``), each robot-step counted once, over all K N. A control the
    sim *held* (the robot's previous one went on acting, its new one lost or late on the
    way) is the network's loss, not a brake: the summary's sim counters report those.

    A record whose ticks do not say which robots the sim braked (``sim_braked`` None, written
    before they did) adds the sim's count instead (``sim_controls["braked"]``), which counts a
    robot-step twice where both happened (real time on an overloaded machine). None without
    robot-steps, or when neither is known."""
    robot_steps = int(braked.size)
    if robot_steps == 0:
        return None
    if sim_braked is not None:
        if sim_braked.shape != braked.shape:
            raise ValueError(f"fallback_fraction: sim_braked has shape {sim_braked.shape}, "
                             f"expected {braked.shape}")
        return int(np.sum(braked | sim_braked)) / robot_steps
    if sim_controls is None:
        return None
    return (int(np.sum(braked)) + sim_count(sim_controls, "braked")) / robot_steps


def _check_shapes(n_steps: int, n: int, dim: int, t_s: FloatArray, p_m: FloatArray,
                  v_mps: FloatArray, u_mps2: FloatArray, rounds: FloatArray,
                  primal: FloatArray, infeasible: BoolArray, fallback: BoolArray,
                  latency: FloatArray | None) -> None:
    # A shape slip (T vs K rows) would silently shift every per-step statistic by one step.
    expected: dict[str, tuple[tuple[int, ...], tuple[int, ...]]] = {
        "t_s": (t_s.shape, (n_steps + 1,)),
        "p_m": (p_m.shape, (n_steps + 1, n, dim)),
        "v_mps": (v_mps.shape, (n_steps + 1, n, dim)),
        "u_mps2": (u_mps2.shape, (n_steps, n, dim)),
        "rounds": (rounds.shape, (n_steps, n)),
        "primal_residual_mps2": (primal.shape, (n_steps, n)),
        "infeasible": (infeasible.shape, (n_steps, n)),
        "fallback": (fallback.shape, (n_steps, n)),
    }
    if latency is not None:
        expected["step_latency_ms"] = (latency.shape, (n_steps,))
    for name, (got, want) in expected.items():
        if got != want:
            raise ValueError(f"summarize: {name} has shape {got}, expected {want}")
