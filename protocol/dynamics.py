"""Exact zero-order-hold discretisation of the double integrator ``p' = v, v' = u``.

With ``u`` held over a step the solution is a polynomial in ``dt``, so the discrete update is
exact (no integration error), whatever ``dt`` is:
``p+ = p + v dt + u dt^2 / 2``, ``v+ = v + u dt``. Pure numpy.
"""

from __future__ import annotations

import functools
import math
from typing import Final

import numpy as np
from numpy.typing import ArrayLike

from protocol.arrays import FloatArray, IntArray


def _check_dt(dt_s: float) -> float:
    dt = float(dt_s)
    if not (math.isfinite(dt) and dt >= 0.0):
        raise ValueError(f"dt_s must be finite and >= 0, got {dt_s}")
    return dt


def zoh_step(
    p: ArrayLike, v: ArrayLike, u: ArrayLike, dt_s: float
) -> tuple[FloatArray, FloatArray]:
    """One exact step of N robots: positions ``p`` (m), velocities ``v`` (m/s) and held
    accelerations ``u`` (m/s^2), each of shape (N, dim) with dim 2 or 3. Returns new arrays
    ``(p_next, v_next)``; the inputs are not modified."""
    dt = _check_dt(dt_s)
    p_m = np.asarray(p, dtype=np.float64)
    v_mps = np.asarray(v, dtype=np.float64)
    u_mps2 = np.asarray(u, dtype=np.float64)
    if p_m.ndim != 2 or p_m.shape[1] not in (2, 3):
        raise ValueError(f"p must have shape (N, 2) or (N, 3), got {p_m.shape}")
    if v_mps.shape != p_m.shape or u_mps2.shape != p_m.shape:
        raise ValueError(
            f"p, v, u must have the same shape, got {p_m.shape}, {v_mps.shape}, {u_mps2.shape}"
        )
    p_next = p_m + v_mps * dt + u_mps2 * (0.5 * dt * dt)
    v_next = v_mps + u_mps2 * dt
    return p_next, v_next


def zoh_matrices(dt_s: float, dim: int) -> tuple[FloatArray, FloatArray]:
    """``(A, B)`` of one robot's discrete system ``x+ = A x + B u`` with ``x = [p; v]``:
    A is (2 dim, 2 dim), B is (2 dim, dim)."""
    dt = _check_dt(dt_s)
    if dim not in (2, 3):
        raise ValueError(f"dim must be 2 or 3, got {dim}")
    eye = np.eye(dim)
    zero = np.zeros((dim, dim))
    a = np.block([[eye, dt * eye], [zero, eye]])
    b = np.vstack([(0.5 * dt * dt) * eye, dt * eye])
    return a, b


def disturbance_mps2(seed: int, step: int, n_robots: int, dim: int,
                     bound_mps2: float) -> FloatArray:
    """Additive acceleration disturbance of step ``step``: per robot uniform in the ball of
    radius ``bound_mps2``; a pure function of ``(seed, step)`` so every runner draws the same."""
    if bound_mps2 <= 0.0:
        return np.zeros((n_robots, dim))
    rng = np.random.default_rng([seed, step, 0xD157])
    direction = rng.normal(size=(n_robots, dim))
    direction /= np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), 1e-300)
    radius = bound_mps2 * rng.uniform(size=(n_robots, 1)) ** (1.0 / dim)
    out: FloatArray = direction * radius
    return out


# The longest the world (the sim; a real robot's low-level watchdog) keeps a robot's last
# control acting without a newer one before it brakes the robot by ``braking_mps2`` (s):
# the real-time age cap (``sim.age``). A robot relies on it for a neighbour that hangs.
AGE_CAP_S: Final = 0.3


def braking_mps2(v_mps: ArrayLike, kd_per_s: float, u_max_mps2: float) -> FloatArray:
    """The braking control ``-kd v``, scaled down per robot to ``|u| <= u_max`` (m/s^2).

    What the sim applies for a robot that is lost (its liveliness token is gone) or whose
    control is missing in lock-step: every other robot takes its rows whole against any
    control within ``u_max``, so this one is covered, and it brings the robot to rest.
    ``v_mps`` is one robot's velocity (dim,) or all of them (N, dim).
    """
    v = np.asarray(v_mps, dtype=np.float64)
    u: FloatArray = -kd_per_s * v
    norm = np.linalg.norm(u, axis=-1, keepdims=True)
    scale = np.where(norm > u_max_mps2, u_max_mps2 / np.maximum(norm, 1e-300), 1.0)
    out: FloatArray = u * scale
    return out


@functools.lru_cache(maxsize=64)
def pair_indices(n: int) -> tuple[IntArray, IntArray]:
    """``np.triu_indices(n, k=1)`` (every pair i < j), built once per ``n``: numpy builds an
    n x n mask for it each call, which cost more than the distances it indexes. Read-only."""
    iu, ju = np.triu_indices(n, k=1)
    iu.setflags(write=False)
    ju.setflags(write=False)
    return iu, ju


def segment_min_distance(p: FloatArray, v: FloatArray, u: FloatArray, dt_s: float,
                         substeps: int = 8) -> float:
    """Smallest pair distance over one ZOH step, sampled at ``substeps`` instants and the ends.

    The recorder, the summary and the tests measure a step with this one function, so a
    recorded run and its summary agree on the closest approach."""
    iu, ju = pair_indices(len(p))
    if len(iu) == 0:
        return math.inf
    # All sample instants at once (the recorder calls this live, every tick); the arithmetic
    # per element is the loop's, so the result is the same to the bit.
    tau = (dt_s * np.arange(substeps + 1) / substeps)[:, None, None]
    q = p[None] + v[None] * tau + 0.5 * u[None] * tau * tau
    return float(np.linalg.norm(q[:, iu] - q[:, ju], axis=2).min())


def segment_min_gap(p: FloatArray, v: FloatArray, u: FloatArray, dt_s: float,
                    barrier_m: FloatArray, substeps: int = 8) -> float:
    """Smallest ``|p_i - p_j| - barrier_m[i, j]`` over one ZOH step, at the instants of
    ``segment_min_distance``: how far the closest pair came to its own barrier distance
    (negative: inside it). ``barrier_m`` (N, N): each pair's (``protocol.fleet``)."""
    iu, ju = pair_indices(len(p))
    if len(iu) == 0:
        return math.inf
    tau = (dt_s * np.arange(substeps + 1) / substeps)[:, None, None]
    q = p[None] + v[None] * tau + 0.5 * u[None] * tau * tau
    gaps = np.linalg.norm(q[:, iu] - q[:, ju], axis=2) - barrier_m[iu, ju][None, :]
    return float(gaps.min())
