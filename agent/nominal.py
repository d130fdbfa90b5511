"""Nominal formation-tracking controller ``u_des`` (docs/ARCHITECTURE.md, "The math").

The paper's cost ``lambda sum |p_i - p_j - delta_ij|^2`` does not depend on ``u`` at time t,
so the formation pull lives here, and the QP is a pure safety filter
``min sum_i |u_i - u_des_i|^2 / 2``:

``u_des_i = r''_i + c'' + kp (c + r_i - p_i) + kd (c' + r'_i - v_i)
           - sum_{j in N_f(i)} [kf e_ij + kfd e'_ij]``, ``e_ij = p_i - p_j - delta_ij``,

saturated to ``|u_des_i| <= u_max``. The first line tracks the robot's own slot on the
reference trajectory with ``delta''`` feed-forward; the sum is the PD consensus term over
formation neighbours, which pulls the shape together even where the reference is far.
"""

from __future__ import annotations

import numpy as np

from agent.schedules import FormationReference
from protocol.arrays import FloatArray
from protocol.scenario import Nominal


def nominal_control(i: int, p: FloatArray, v: FloatArray, ref: FormationReference,
                    neighbours: list[int], gains: Nominal, u_max_mps2: float) -> FloatArray:
    """``u_des`` (m/s^2) of robot ``i`` given all states ``p, v`` (N, dim)."""
    target_p = ref.centre[None, :] + ref.offsets
    target_v = ref.centre_d1[None, :] + ref.offsets_d1
    u = (ref.centre_d2 + ref.offsets_d2[i]
         + gains.kp_per_s2 * (target_p[i] - p[i])
         + gains.kd_per_s * (target_v[i] - v[i]))
    for j in neighbours:
        e = p[i] - p[j] - (ref.offsets[i] - ref.offsets[j])
        e_dot = v[i] - v[j] - (ref.offsets_d1[i] - ref.offsets_d1[j])
        u = u - gains.k_formation_per_s2 * e - gains.kd_formation_per_s * e_dot
    return saturate(u, u_max_mps2)


def saturate(u: FloatArray, limit: float) -> FloatArray:
    """Scale ``u`` down to norm ``limit`` if it is longer."""
    n = float(np.linalg.norm(u))
    return u * (limit / n) if n > limit else u
