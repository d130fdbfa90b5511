"""``protocol.reach.could_bind`` never skips a robot whose collision row binds: the exact row
(``agent.hocbf.noncooperative_row`` and ``row_could_bind``, as a robot builds it) is checked
against the vectorised test for random pairs, ages, gains, disturbances, barrier distances and
input bounds (two robots of different sizes and strengths), at the state itself and, with a
horizon, at every later state a robot may plan with after missed ticks."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.hocbf import HocbfGains, noncooperative_row, row_could_bind
from protocol.fleet import PairBounds
from protocol.reach import could_bind, pair_distance_m
from protocol.scenario import Safety

Case = tuple[np.ndarray, np.ndarray, Safety, PairBounds, float, float, float]

_coord = st.floats(-8.0, 8.0, allow_nan=False)
_speed = st.floats(-4.0, 4.0, allow_nan=False)


def _binds(d: np.ndarray, w: np.ndarray, safety: Safety, pair: PairBounds, gains: HocbfGains,
           disturbance_mps2: float, age_s: float, dt_s: float) -> bool:
    """The robot's own test (``RobotAdmm._local_rows``) for the pair with ``d``, ``w``."""
    p = np.stack([d, np.zeros_like(d)])
    v = np.stack([w, np.zeros_like(w)])
    worst_other = pair.u_max_j_mps2 + disturbance_mps2
    distance = pair_distance_m(safety, w, age_s, dt_s, pair)
    _, b, _ = noncooperative_row(0, 1, p, v, distance, gains, worst_other)
    b += disturbance_mps2
    return row_could_bind(b - worst_other + disturbance_mps2, pair.closing_accel_mps2)


def _kept(d: np.ndarray, w: np.ndarray, safety: Safety, pair: PairBounds, gains: HocbfGains,
          disturbance: float, age_s: float, dt_s: float, horizon_s: float = 0.0,
          drift_mps2: float = 0.0) -> bool:
    return bool(could_bind(d[None, :], w[None, :], safety, gains.a1, gains.a2, disturbance,
                           age_s, dt_s, horizon_s=horizon_s, drift_accel_mps2=drift_mps2,
                           barrier_m=np.array([pair.barrier_m]),
                           closing_accel_mps2=np.array([pair.closing_accel_mps2]))[0])


@st.composite
def pairs(draw: st.DrawFn) -> Case:
    dim = draw(st.sampled_from([2, 3]))
    d = np.array([draw(_coord) for _ in range(dim)])
    w = np.array([draw(_speed) for _ in range(dim)])
    safety = Safety(d_min_m=draw(st.floats(0.1, 1.0)), u_max_mps2=draw(st.floats(0.5, 4.0)),
                    alpha1_per_s=draw(st.floats(0.2, 4.0)),
                    alpha2_per_s=draw(st.floats(0.2, 4.0)),
                    sampling_margin_m=draw(st.floats(0.0, 0.05)))
    # Two robots of their own sizes and bounds, or both of the default ones.
    pair = draw(st.one_of(
        st.just(PairBounds(safety.d_min_m, safety.u_max_mps2, safety.u_max_mps2)),
        st.builds(PairBounds, st.floats(0.1, 2.0), st.floats(0.3, 5.0), st.floats(0.3, 5.0))))
    return (d, w, safety, pair, draw(st.floats(0.0, 0.5)), draw(st.floats(0.0, 0.3)),
            draw(st.floats(0.01, 0.2)))


@settings(max_examples=400, deadline=None)
@given(pairs())
def test_no_binding_row_is_skipped(case: Case) -> None:
    d, w, safety, pair, disturbance, age_s, dt_s = case
    gains = HocbfGains.from_safety(safety)
    kept = _kept(d, w, safety, pair, gains, disturbance, age_s, dt_s)
    if _binds(d, w, safety, pair, gains, disturbance, age_s, dt_s):
        assert kept


@settings(max_examples=300, deadline=None)
@given(pairs(), st.floats(0.0, 0.4), st.floats(0.0, 1.0), st.data())
def test_no_binding_row_is_skipped_over_the_horizon(
        case: Case, horizon_s: float, fraction: float, data: st.DataObject) -> None:
    d, w, safety, pair, disturbance, age_s, dt_s = case
    gains = HocbfGains.from_safety(safety)
    u_max = pair.u_max_i_mps2
    kept = _kept(d, w, safety, pair, gains, disturbance, age_s, dt_s, horizon_s, u_max)
    # A later state: moved on for tau <= horizon with a relative acceleration within the
    # robot's own u_max (its own known controls), planned with a state up to tau older.
    tau = fraction * horizon_s
    direction = np.array([data.draw(st.floats(-1.0, 1.0)) for _ in range(len(d))])
    norm = float(np.linalg.norm(direction))
    accel = np.zeros_like(d) if norm == 0.0 else u_max * direction / max(norm, 1.0)
    d_later = d + w * tau + 0.5 * accel * tau * tau
    w_later = w + accel * tau
    if _binds(d_later, w_later, safety, pair, gains, disturbance, age_s + tau, dt_s):
        assert kept
