"""Formation schedules: values, derivatives, invertibility (docs/ARCHITECTURE.md, "The math")."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.schedules import CentreTrajectory, FormationSchedule, Morph, ScaleRotate
from protocol.scenario import (
    LinearTransition,
    MorphSchedule,
    ReferenceTrajectory,
    ScaleRotateSchedule,
    ScenarioError,
    SigmoidTransition,
    parse_scenario,
)
from tests.support import scenario_dict

H = 1e-5


def _fd(f, t: float) -> tuple[float, float]:  # type: ignore[no-untyped-def]
    return (f(t + H) - f(t - H)) / (2 * H), (f(t + H) - 2 * f(t) + f(t - H)) / (H * H)


SR = ScaleRotate(ScaleRotateSchedule(
    initial_scale=1.0, initial_rotation_rad=0.3,
    transitions=[SigmoidTransition(centre_s=4.0, rate_per_s=1.5, scale_to=0.2, rotate_by_rad=1.0),
                 LinearTransition(start_s=9.0, duration_s=5.0, scale_to=0.8, rotate_by_rad=0.5)],
))


@pytest.mark.parametrize("t", [0.5, 3.0, 4.0, 6.5, 9.7, 12.0, 16.0])
def test_scale_and_angle_derivatives_match_finite_differences(t: float) -> None:
    for sig in (SR.scale, SR.angle):
        d1, d2 = _fd(lambda x, s=sig: s(x).value, t)
        assert sig(t).d1 == pytest.approx(d1, abs=1e-6)
        assert sig(t).d2 == pytest.approx(d2, abs=1e-3)


def test_transitions_reach_their_targets_and_chain() -> None:
    assert SR.scale(0.0).value == pytest.approx(1.0 - 0.8 * (1 / (1 + math.exp(6.0))), abs=1e-12)
    assert SR.scale(8.9).value == pytest.approx(0.2, abs=2e-3)
    assert SR.scale(14.0).value == pytest.approx(0.8, abs=1e-3)
    assert SR.scale(100.0).value == pytest.approx(0.8, abs=1e-12)  # clamped, not growing
    assert SR.angle(100.0).value == pytest.approx(0.3 + 1.0 + 0.5, abs=1e-9)
    # Paper's linear form s = 1 + b1 t: slope b1 = (s1 - s0) / T inside the ramp.
    lin = ScaleRotate(ScaleRotateSchedule(transitions=[
        LinearTransition(start_s=0.0, duration_s=4.0, scale_to=3.0, rotate_by_rad=2.0)]))
    assert lin.scale(1.0).value == pytest.approx(1.5)
    assert lin.scale(1.0).d1 == pytest.approx(0.5)
    assert lin.angle(1.0).d1 == pytest.approx(0.5)


@pytest.mark.parametrize("kind", ["linear", "logistic"])
def test_morph_beta_runs_from_0_to_1_monotonically(kind: str) -> None:
    m = Morph(MorphSchedule(to_shape="x", start_s=2.0, duration_s=5.0, kind=kind))  # type: ignore[arg-type]
    ts = np.linspace(0, 10, 2001)
    beta = np.array([m.beta(float(t)).value for t in ts])
    assert beta[0] == 0.0 and beta[-1] == 1.0
    assert m.beta(2.0).value == pytest.approx(0.0, abs=1e-12)
    assert m.beta(7.0).value == pytest.approx(1.0, abs=1e-12)
    assert np.all(np.diff(beta) >= -1e-15)
    if kind == "linear":
        assert m.beta(4.5).value == pytest.approx(0.5)  # beta = (t - t0)/T, the paper's t/T
    for t in (3.0, 4.5, 6.0):
        d1, d2 = _fd(lambda x: m.beta(x).value, t)
        assert m.beta(t).d1 == pytest.approx(d1, abs=1e-6)
        assert m.beta(t).d2 == pytest.approx(d2, abs=1e-3)


def test_centre_trajectory_respects_speed_and_accel_and_stops_on_goal() -> None:
    traj = CentreTrajectory(ReferenceTrajectory(start_m=[1, 1], goal_m=[10, 10],
                                                max_speed_mps=1.0, max_accel_mps2=0.5))
    ts = np.linspace(0, 30, 3001)
    speeds = np.array([traj.arc(float(t)).d1 for t in ts])
    accels = np.array([abs(traj.arc(float(t)).d2) for t in ts])
    assert speeds.max() <= 1.0 + 1e-12 and accels.max() <= 0.5 + 1e-12
    c, v, a = traj.at(30.0)
    np.testing.assert_allclose(a, 0, atol=1e-12)
    np.testing.assert_allclose(c, [10, 10], atol=1e-12)
    np.testing.assert_allclose(v, 0, atol=1e-12)
    for t in (1.0, 8.0, 16.0):
        d1, _ = _fd(lambda x: traj.arc(x).value, t)
        assert traj.arc(t).d1 == pytest.approx(d1, abs=1e-6)
    short = CentreTrajectory(ReferenceTrajectory(start_m=[0, 0], goal_m=[1, 0],
                                                 max_speed_mps=5.0, max_accel_mps2=1.0))
    assert short.v_peak == pytest.approx(1.0)  # triangular profile: never reaches 5 m/s


@pytest.mark.parametrize("dim", [2, 3])
def test_offsets_derivatives_and_gamma_invertible(dim: int) -> None:
    data = scenario_dict(5, dim)
    data["formation"]["shapes"]["tri"] = {"shape": {"kind": "triangle", "radius_m": 2.0}}
    data["formation"]["morph"] = {"to_shape": "tri", "start_s": 1.0, "duration_s": 4.0,
                                  "kind": "logistic"}
    data["formation"]["scale_rotate"] = {"transitions": [
        {"kind": "sigmoid", "centre_s": 3.0, "rate_per_s": 2.0, "scale_to": 0.5,
         "rotate_by_rad": 1.2}]}
    data["duration_s"] = 8.0
    sched = FormationSchedule(parse_scenario(data))
    for t in (0.5, 2.0, 3.1, 4.4):
        ref = sched.at(t)
        plus, minus = sched.at(t + H), sched.at(t - H)
        np.testing.assert_allclose(ref.offsets_d1, (plus.offsets - minus.offsets) / (2 * H),
                                   atol=1e-6)
        np.testing.assert_allclose(
            ref.offsets_d2, (plus.offsets - 2 * ref.offsets + minus.offsets) / (H * H), atol=2e-3)
        gamma = sched.gamma(t)
        assert abs(np.linalg.det(gamma)) > 0
        # Offsets stay zero-mean: the centroid is the formation centre.
        np.testing.assert_allclose(ref.offsets.mean(axis=0), 0, atol=1e-12)


def test_a_schedule_through_zero_scale_is_rejected_at_load() -> None:
    data = scenario_dict(3, 2)
    data["formation"]["scale_rotate"] = {"initial_scale": 1.0, "transitions": [
        {"kind": "linear", "start_s": 0.0, "duration_s": 1.0, "scale_to": 1e-9}]}
    with pytest.raises(ScenarioError, match="invertible"):
        parse_scenario(data)
    data["formation"]["scale_rotate"]["transitions"][0]["scale_to"] = -0.5
    with pytest.raises(ScenarioError, match="scale_to"):
        parse_scenario(data)
