"""An obstacle that appears at the edge of a robot's sensing range is never hit
(``protocol.sensing``'s docstring has the argument): a robot at its speed cap, driven
straight at a disc obstacle that comes at it at the scenario's top obstacle speed from just
beyond its range, with the range anywhere from the shortest the scenario's load check admits
upward, and every cap the load check admits (up to the fastest the robot's authority holds
an obstacle row at, faster than the obstacle). The robot's machine is stepped as a robot
process steps it (its sensor sample, then the step), the world integrated exactly, and the
gap between the robot's body and the obstacle's surface is checked over every held step, not
only at the samples. In 2D and in 3D (a sphere, and the 3D input polytope's authority)."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import assume, event, given, settings
from hypothesis import strategies as st

from agent.admm import RobotAdmm
from agent.local_qp import COMMIT_FEASIBILITY_TOL_MPS2
from protocol.dynamics import zoh_step
from protocol.fleet import authority_closing_mps, range_for_speed_m
from protocol.messages import Tick, pack
from protocol.polytope import inner_accel_mps2
from protocol.profiles import disc_centre_m
from protocol.scenario import DiscObstacle
from protocol.sensing import Sensors
from tests.support import make_scenario

SUBSTEPS = 32  # instants per held step at which the gap is measured
SAMPLING_MARGIN_M = 0.02


@settings(max_examples=60, deadline=None)
@given(dt_s=st.floats(0.02, 0.05), radius_m=st.floats(0.1, 0.5), u_max=st.floats(0.8, 3.0),
       speed_fraction=st.floats(0.0, 1.0), slack=st.floats(1.0, 1.5),
       obstacle_radius_m=st.floats(0.1, 1.5), obstacle_fraction=st.floats(0.0, 0.35),
       offset_m=st.floats(-0.8, 0.8), approach_rad=st.floats(-0.4, 0.4),
       dim=st.sampled_from([2, 3]), lift_m=st.floats(-0.8, 0.8))
def test_an_obstacle_appearing_at_the_edge_of_range_is_never_hit(
        dt_s: float, radius_m: float, u_max: float, speed_fraction: float, slack: float,
        obstacle_radius_m: float, obstacle_fraction: float, offset_m: float,
        approach_rad: float, dim: int, lift_m: float) -> None:
    alpha1 = 1.5
    # Up to the fastest the robot's authority allows against an obstacle of that speed.
    facets = 16 if dim == 2 else 14  # tests.support's scenarios'
    authority = authority_closing_mps(alpha1, alpha1, inner_accel_mps2(dim, facets, u_max),
                                      0.0)
    obstacle_speed_mps = obstacle_fraction * authority
    # The scenario's check: faster than the obstacle by what one held step adds.
    slowest = obstacle_speed_mps + u_max * dt_s + 1e-3
    fastest = authority - obstacle_speed_mps
    assume(fastest > slowest)
    speed_mps = slowest + speed_fraction * (fastest - slowest)
    range_m = (slack + 1e-9) * range_for_speed_m(speed_mps, radius_m, u_max, dt_s, alpha1,
                                                 SAMPLING_MARGIN_M, obstacle_speed_mps)
    # The obstacle's surface starts just beyond the range, straight ahead (up to an offset
    # across the robot's path), coming at the robot at its top speed (up to an angle).
    # In 3D also lifted off the robot's path, and coming at it in the x-y plane.
    start = range_m + 1e-3 + obstacle_radius_m
    centre = np.array([start, offset_m, lift_m][:dim])
    velocity = -obstacle_speed_mps * np.array(
        [math.cos(approach_rad), math.sin(approach_rad), 0.0][:dim])
    p = np.zeros((1, dim))
    # Until a little after the obstacle would have reached the robot's start.
    reach_s = start / max(speed_mps + obstacle_speed_mps, 1e-3)
    sc = make_scenario(1, dim, p, dt_s=dt_s, duration_s=min(reach_s + 2.0, 12.0), **{
        "robots.radius_m": [radius_m], "robots.u_max_mps2": [u_max],
        "robots.sensing_range_m": [range_m], "safety.alpha1_per_s": alpha1,
        "safety.alpha2_per_s": alpha1, "safety.sampling_margin_m": SAMPLING_MARGIN_M,
        "formation.trajectory.max_speed_mps": speed_mps,
        "obstacles": [{"kind": "disc", "centre_m": centre.tolist(),
                       "radius_m": obstacle_radius_m, "velocity_mps": velocity.tolist()}]})
    obstacle = sc.obstacles[0]
    assert isinstance(obstacle, DiscObstacle)
    robot = RobotAdmm(0, sc, max_rounds=0)
    cap = robot.speed_cap_mps
    assert cap >= speed_mps - 1e-9  # the load check admitted the range for this speed
    v = np.eye(dim)[:1] * cap  # at the cap, towards the obstacle
    u_des = np.eye(dim)[0] * u_max  # and pushing on at all it has
    sensors = Sensors(sc.obstacles, sc.fleet().sensing_range_m)
    worst = math.inf
    seen_at = None
    infeasible = 0
    for k in range(sc.steps):
        t = k * dt_s
        tick = Tick(step=k, t_s=t, n_robots=1, dim=dim, p=pack(p), v=pack(v))
        sample = sensors.sample(tick, 0)
        if sample.seen and seen_at is None:
            seen_at = k
        robot.sense(sample)
        robot.begin_step(k, t, p, v, u_des=u_des)
        result = robot.commit()
        infeasible += result.status != "ok"
        u = result.u[None, :]
        assert float(np.linalg.norm(u)) <= u_max * (1 + 1e-6)
        # Every instant of the step at once (a column of times): the body's path and the
        # disc's centre, which moves at constant velocity, so is affine in time.
        tau = dt_s * np.arange(SUBSTEPS + 1)[:, None] / SUBSTEPS
        q = p[0] + v[0] * tau + 0.5 * u[0] * tau * tau
        centre_start, centre_end = disc_centre_m(obstacle, t), disc_centre_m(obstacle, t + dt_s)
        centres = centre_start + (centre_end - centre_start) * (tau / dt_s)
        gaps = np.linalg.norm(q - centres, axis=1) - obstacle_radius_m - radius_m
        worst = min(worst, float(gaps.min()))
        # The cap holds at every instant of the step (the speed is largest at an end), to
        # the solver's tolerance.
        assert float(np.linalg.norm(v[0] + u[0] * dt_s)) \
            <= cap + 10 * COMMIT_FEASIBILITY_TOL_MPS2 * dt_s
        p, v = zoh_step(p, v, u, dt_s)
        if p[0, 0] > disc_centre_m(obstacle, t + dt_s)[0] + obstacle_radius_m + radius_m:
            break  # past it
    event(f"seen: {'yes' if seen_at is not None else 'no'}")
    event(f"dim: {dim}")
    event(f"infeasible commits: {'some' if infeasible else 'none'}")
    # It appeared at the edge, not at the start; one that passes wide of a slow robot may
    # never come within its range (then it never came nearer than that either).
    assert seen_at is None or seen_at > 0
    assert seen_at is not None or worst > range_m - radius_m
    assert worst >= -1e-9, f"the robot's body came {-worst:.4f} m into the obstacle"
