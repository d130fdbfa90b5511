"""What a robot knows of the others (``agent.peers``): the freshest state of each, its age,
a lost robot moved on until it is braked, then by the braking law, and a pair's states of
one common step."""

from __future__ import annotations

import numpy as np
import pytest

from agent.peers import PeerStates
from protocol.dynamics import braking_mps2, zoh_step
from protocol.reach import silent_age_s

DT = 0.05


def _peers() -> PeerStates:
    return PeerStates(3, 2, DT, kd_per_s=2.0, u_max_mps2=2.0)


def test_the_freshest_state_is_kept_and_an_older_one_is_moved_on_with_its_age() -> None:
    peers = _peers()
    assert peers.store(1, 5, np.array([1.0, 0.0]), np.array([0.5, 0.0]))
    assert not peers.store(1, 4, np.array([9.0, 9.0]), np.zeros(2))  # older: ignored
    assert not peers.store(1, 5, np.array([9.0, 9.0]), np.zeros(2))  # a repeat: ignored
    peers.store(0, 7, np.zeros(2), np.zeros(2))
    states = peers.assemble(7)
    assert states.held() == (0, 1) and list(states.stamps) == [7, 5, -1]
    np.testing.assert_allclose(states.p[1], [1.0 + 0.5 * 2 * DT, 0.0])  # constant velocity
    np.testing.assert_allclose(states.staleness_s, [0.0, 2 * DT, 0.0])
    assert np.all(np.isnan(states.p[2]))  # never heard of
    assert peers.heard_since(6) == {0} and peers.heard_since(5) == {0, 1}
    peers.forget()
    assert peers.assemble(7).held() == ()


def test_a_lost_robot_moves_on_until_it_is_braked_and_is_aged_for_that() -> None:
    """Lost at step 3 (the world brakes it from then at the latest): the straight line up to
    step 3, the braking law after it, and the margin of ``silent_age_s`` for an onset of three
    steps; before step 3 the plain straight line and age of any state."""
    peers = _peers()
    p0, v0 = np.array([0.0, 0.0]), np.array([1.5, 0.0])
    peers.store(2, 0, p0, v0)
    states = peers.assemble(20, lost={2: 3})
    p, v = (p0 + 3 * DT * v0)[None], v0[None]
    for _ in range(17):
        p, v = zoh_step(p, v, braking_mps2(v, 2.0, 2.0), DT)
    np.testing.assert_allclose(states.p[2], p[0])
    np.testing.assert_allclose(states.v[2], v[0])
    assert states.staleness_s[2] == pytest.approx(silent_age_s(1.5, 20 * DT, 2.0, 2.0, 3 * DT))
    assert states.silent == ()  # known to have left: not the silence rule's
    early = peers.assemble(2, lost={2: 3})
    np.testing.assert_allclose(early.p[2], p0 + 2 * DT * v0)
    assert early.staleness_s[2] == pytest.approx(2 * DT)


def test_both_ends_get_the_same_numbers_for_a_common_step() -> None:
    """Robot 0 and robot 1 each hold both states of step 3 (each its own, the other's as it
    sent it): a pair built from step 3 is the same at both ends, bit for bit."""
    a, b = _peers(), _peers()
    s0 = (np.array([0.1, 0.2]), np.array([0.3, -0.1]))
    s1 = (np.array([1.7, 0.4]), np.array([-0.2, 0.05]))
    for peers in (a, b):
        peers.store(0, 3, *s0)
        peers.store(1, 3, *s1)
    a.store(0, 4, np.ones(2), np.ones(2))  # robot 0 has its own newer state too
    got_a, got_b = a.common(0, 1, 5, 3), b.common(0, 1, 5, 3)
    assert got_a is not None and got_b is not None
    for x, y in zip(got_a, got_b, strict=True):
        assert np.array_equal(x, y)
    assert a.common(0, 1, 5, 2) is None  # a step not held: no such rows
