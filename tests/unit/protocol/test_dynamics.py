from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.linalg import expm

from protocol.dynamics import segment_min_distance, zoh_matrices, zoh_step


def _continuous(dim: int) -> tuple[np.ndarray, np.ndarray]:
    """``x' = Ac x + Bc u`` for ``x = [p; v]``."""
    eye, zero = np.eye(dim), np.zeros((dim, dim))
    ac = np.block([[zero, eye], [zero, zero]])
    bc = np.vstack([zero, eye])
    return ac, bc


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("dt_s", [1e-3, 0.05, 0.1, 1.0, 2.5])
def test_zoh_matrices_equal_the_matrix_exponential(dim: int, dt_s: float) -> None:
    # Van Loan: expm([[Ac, Bc], [0, 0]] dt) = [[A, B], [0, I]] for u held over dt.
    ac, bc = _continuous(dim)
    n = 2 * dim
    aug = np.zeros((n + dim, n + dim))
    aug[:n, :n] = ac
    aug[:n, n:] = bc
    m = expm(aug * dt_s)
    a, b = zoh_matrices(dt_s, dim)
    assert a.shape == (n, n) and b.shape == (n, dim)
    np.testing.assert_allclose(a, m[:n, :n], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(b, m[:n, n:], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("dim", [2, 3])
def test_zoh_step_agrees_with_the_matrices(dim: int) -> None:
    rng = np.random.default_rng(3)
    p, v, u = (rng.normal(size=(6, dim)) for _ in range(3))
    dt_s = 0.07
    a, b = zoh_matrices(dt_s, dim)
    p1, v1 = zoh_step(p, v, u, dt_s)
    for i in range(6):
        x1 = a @ np.concatenate([p[i], v[i]]) + b @ u[i]
        np.testing.assert_allclose(np.concatenate([p1[i], v1[i]]), x1, rtol=1e-13, atol=1e-13)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("k", [1, 2, 3, 7, 10, 100])
def test_one_step_equals_k_substeps_with_u_held(dim: int, k: int) -> None:
    rng = np.random.default_rng(k)
    p, v, u = (rng.normal(size=(4, dim)) for _ in range(3))
    dt_s = 0.2
    p_one, v_one = zoh_step(p, v, u, dt_s)
    p_k, v_k = p, v
    for _ in range(k):
        p_k, v_k = zoh_step(p_k, v_k, u, dt_s / k)
    np.testing.assert_allclose(p_k, p_one, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(v_k, v_one, rtol=1e-12, atol=1e-12)


def test_constant_acceleration_from_rest_matches_the_closed_form() -> None:
    u = np.array([[1.0, -2.0], [0.5, 0.0]])
    p, v = np.zeros((2, 2)), np.zeros((2, 2))
    dt_s, steps = 0.05, 40
    for _ in range(steps):
        p, v = zoh_step(p, v, u, dt_s)
    t_s = dt_s * steps
    np.testing.assert_allclose(p, 0.5 * u * t_s**2, rtol=1e-12)
    np.testing.assert_allclose(v, u * t_s, rtol=1e-12)


def test_zero_dt_is_the_identity_and_inputs_are_not_modified() -> None:
    p = np.array([[1.0, 2.0, 3.0]])
    v = np.array([[0.1, 0.2, 0.3]])
    u = np.array([[5.0, 5.0, 5.0]])
    p_copy, v_copy = p.copy(), v.copy()
    p0, v0 = zoh_step(p, v, u, 0.0)
    np.testing.assert_array_equal(p0, p)
    np.testing.assert_array_equal(v0, v)
    p1, _ = zoh_step(p, v, u, 0.1)
    assert p1 is not p
    np.testing.assert_array_equal(p, p_copy)
    np.testing.assert_array_equal(v, v_copy)


def test_lists_are_accepted() -> None:
    p1, v1 = zoh_step([[0.0, 0.0]], [[1.0, 0.0]], [[0.0, 2.0]], 0.5)
    np.testing.assert_allclose(p1, [[0.5, 0.25]])
    np.testing.assert_allclose(v1, [[1.0, 1.0]])
    assert p1.dtype == np.float64


@pytest.mark.parametrize(
    ("p", "v", "u"),
    [
        (np.zeros((3, 4)), np.zeros((3, 4)), np.zeros((3, 4))),  # dim 4
        (np.zeros(2), np.zeros(2), np.zeros(2)),  # not (N, dim)
        (np.zeros((3, 2)), np.zeros((2, 2)), np.zeros((3, 2))),
        (np.zeros((3, 2)), np.zeros((3, 2)), np.zeros((3, 3))),
    ],
)
def test_bad_shapes_raise(p: np.ndarray, v: np.ndarray, u: np.ndarray) -> None:
    with pytest.raises(ValueError, match="shape"):
        zoh_step(p, v, u, 0.1)


@pytest.mark.parametrize("dt_s", [-0.1, float("nan"), float("inf")])
def test_bad_dt_raises(dt_s: float) -> None:
    z = np.zeros((1, 2))
    with pytest.raises(ValueError, match="dt_s"):
        zoh_step(z, z, z, dt_s)
    with pytest.raises(ValueError, match="dt_s"):
        zoh_matrices(dt_s, 2)


def test_zoh_matrices_reject_other_dims() -> None:
    with pytest.raises(ValueError, match="dim"):
        zoh_matrices(0.1, 4)


def test_segment_min_distance_samples_the_whole_step() -> None:
    # Head-on at 1 m/s each, 0.4 m apart: they meet half-way through a 0.4 s step, which the
    # ends alone (0.4 m apart at both) would miss.
    p = np.array([[-0.2, 0.0], [0.2, 0.0]])
    v = np.array([[1.0, 0.0], [-1.0, 0.0]])
    u = np.zeros((2, 2))
    assert segment_min_distance(p, v, u, 0.4) == pytest.approx(0.0, abs=1e-12)
    assert segment_min_distance(p[:1], v[:1], u[:1], 0.4) == math.inf
