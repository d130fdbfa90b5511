"""HOCBF rows and the input polytope (docs/ARCHITECTURE.md, "The math")."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from agent.hocbf import HocbfGains, collision_row, formation_row
from protocol.polytope import input_polytope
from protocol.scenario import Safety

GAINS = HocbfGains.from_safety(Safety(d_min_m=0.5, u_max_mps2=2.0, alpha1_per_s=1.2,
                                      alpha2_per_s=2.0))


def test_gains_compose_two_class_k_stages() -> None:
    assert GAINS.a1 == pytest.approx(3.2)
    assert GAINS.a2 == pytest.approx(2.4)


@pytest.mark.parametrize("dim", [2, 3])
def test_collision_row_is_the_normalised_hocbf_condition(dim: int) -> None:
    """g.(u_i - u_j) - b equals (h'' + a1 h' + a2 h) / |2d| for any controls: the row is
    exactly psi2 >= 0, scaled by a positive number."""
    rng = np.random.default_rng(7)
    for _ in range(50):
        d, w = rng.normal(size=dim), rng.normal(size=dim)
        du = rng.normal(size=dim)
        g, b, h = collision_row(d, w, 0.5, GAINS)
        h_val = d @ d - 0.25
        h1 = 2 * d @ w
        h2 = 2 * w @ w + 2 * d @ du
        psi2 = h2 + GAINS.a1 * h1 + GAINS.a2 * h_val
        assert g @ du - b == pytest.approx(psi2 / (2 * np.linalg.norm(d)), rel=1e-10, abs=1e-12)
        assert np.linalg.norm(g) == pytest.approx(1.0)
        assert h == pytest.approx(h_val)


def test_formation_row_is_the_normalised_formation_hocbf() -> None:
    rng = np.random.default_rng(8)
    eps = 0.4
    for _ in range(50):
        d, w, du = rng.normal(size=2), rng.normal(size=2), rng.normal(size=2)
        delta, delta1, delta2 = rng.normal(size=2), rng.normal(size=2), rng.normal(size=2)
        g, b, h = formation_row(d, w, delta, delta1, delta2, eps, GAINS)
        e, e1 = d - delta, w - delta1
        hf = eps**2 - e @ e
        hf1 = -2 * e @ e1
        hf2 = -2 * e1 @ e1 - 2 * e @ (du - delta2)
        psi2 = hf2 + GAINS.a1 * hf1 + GAINS.a2 * hf
        scale = 2 * max(np.linalg.norm(e), 0.05 * eps)
        assert g @ du - b == pytest.approx(psi2 / scale, rel=1e-9, abs=1e-9)
        assert h == pytest.approx(hf)


def test_formation_row_stays_finite_when_the_formation_is_exact() -> None:
    g, b, _ = formation_row(np.array([1.0, 0.0]), np.zeros(2), np.array([1.0, 0.0]),
                            np.zeros(2), np.zeros(2), 0.5, GAINS)
    assert np.all(np.isfinite(g)) and np.isfinite(b) and b < 0  # slack: nothing to enforce


def _vertices(c: np.ndarray, h: np.ndarray) -> list[np.ndarray]:
    dim = c.shape[1]
    out = []
    for idx in itertools.combinations(range(len(h)), dim):
        m = c[list(idx)]
        if abs(np.linalg.det(m)) < 1e-9:
            continue
        x = np.linalg.solve(m, h[list(idx)])
        if np.all(c @ x <= h + 1e-9):
            out.append(x)
    return out


@pytest.mark.parametrize(("dim", "facets"), [(2, 4), (2, 16), (3, 6), (3, 14), (3, 24)])
def test_input_polytope_is_inscribed_in_the_u_max_ball(dim: int, facets: int) -> None:
    c, h = input_polytope(dim, facets, 2.0)
    assert c.shape == (facets, dim)
    radii = [np.linalg.norm(x) for x in _vertices(c, h)]
    assert max(radii) == pytest.approx(2.0, rel=1e-9)  # touches the ball, never leaves it
    assert min(h) > 0.5  # and is not degenerate


def test_3d_polytope_needs_six_facets() -> None:
    with pytest.raises(ValueError, match="6 facets"):
        input_polytope(3, 4, 1.0)
