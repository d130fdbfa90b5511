"""Edge-share ADMM reaches the centralized optimum (DESIGN.md §3)."""

from __future__ import annotations

import numpy as np
import pytest

from agent.local_qp import COMMIT_FEASIBILITY_TOL_MPS2
from coordinator.reference.central import (
    active_collision_rows,
    collision_violation,
    solve_central,
    solve_half_split,
)
from tests.support import admm_step, random_case

CASES_PER_SIZE = 17
SIZES = (2, 3, 5, 8, 12, 20)
BUDGETS = (1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024)
REL_TARGET = 1e-3


def _relative_error(u: np.ndarray, u_star: np.ndarray) -> float:
    return float(np.linalg.norm(u - u_star) / max(np.linalg.norm(u_star), 1e-6))


@pytest.mark.slow
def test_admm_matches_central_qp_on_random_states(record_property: object) -> None:
    """Hundreds of dense random states (2-20 robots, 2D and 3D): with enough rounds the committed
    joint control is within 1e-3 relative of the centralized QP; the rounds needed are reported."""
    rng = np.random.default_rng(20261212)
    needed: dict[tuple[int, int], list[int]] = {}
    feasible = bound = infeasible_commits = 0
    half_split_excess: list[float] = []
    for dim in (2, 3):
        for n in SIZES:
            for _ in range(CASES_PER_SIZE):
                # Tolerance below reach: every budget runs in full, so the budget is the count.
                case = random_case(rng, n, dim, tolerance=1e-12)
                central = solve_central(case.scenario, case.problem)
                if not central.feasible:
                    continue
                feasible += 1
                if active_collision_rows(case.problem) > 0:
                    bound += 1
                    half = solve_half_split(case.scenario, case.problem)
                    half_split_excess.append(half.cost / central.cost - 1.0)
                for budget in BUDGETS:
                    results = admm_step(case, max_rounds=budget)
                    u = np.stack([r.u for r in results])
                    if _relative_error(u, central.u) <= REL_TARGET:
                        break
                else:
                    pytest.fail(f"n={n} dim={dim}: not within {REL_TARGET} of the centralized QP "
                                f"after {BUDGETS[-1]} rounds ({_relative_error(u, central.u):.1e})")
                needed.setdefault((n, dim), []).append(budget)
                if all(r.status == "ok" for r in results):
                    assert collision_violation(u, case.problem.rows) <= (
                        2 * COMMIT_FEASIBILITY_TOL_MPS2)
                else:
                    # Not yet agreed shares can ask a robot for more than u_max allows; it says so.
                    infeasible_commits += 1
    assert feasible >= 150
    # The states must make the filter work, or the test proves nothing.
    assert bound >= 0.5 * feasible
    lines = [f"{feasible} feasible random states ({bound} where u_des violates a collision "
             f"row); there the half split "
             f"costs a median {100 * np.median(half_split_excess):.0f}% above the optimum; "
             f"{infeasible_commits} cases had a robot report an infeasible commit at that budget.",
             "rounds to reach 1e-3 relative (smallest power-of-two budget): robots dim: "
             "median / max"]
    for (n, dim), rounds in sorted(needed.items()):
        lines.append(f"  {n:2d} {dim}D: {np.median(rounds):5.0f} / {max(rounds)}")
    report = "\n".join(lines)
    print(report)
    record_property("admm_convergence", report)  # type: ignore[operator]
