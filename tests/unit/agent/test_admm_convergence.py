"""Edge-share ADMM reaches the centralized optimum (docs/ARCHITECTURE.md, "One step")."""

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

CASES_PER_SIZE = 17  # the full study (pytest -m slow)
CASES_PER_SIZE_DEFAULT = 4  # the default suite: the same sizes on fewer states
# The default suite's study: every size up to 12 robots in full, 20 robots on one state per
# dimension. The full study at 20 robots (17 states each, about 4 minutes on 2 cores) is
# ``pytest -m slow``; run it when changing agent/admm.py or agent/local_qp.py.
SIZES = (2, 3, 5, 8, 12)
LARGE = 20
LARGE_CASES_IN_DEFAULT_SUITE = 1
BUDGETS = (1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024)
REL_TARGET = 1e-3
# At least this fraction of the random states must leave the centralized QP feasible, or the
# study measures too little (150 of the original 204 states).
MIN_FEASIBLE_FRACTION = 150 / 204


def _relative_error(u: np.ndarray, u_star: np.ndarray) -> float:
    return float(np.linalg.norm(u - u_star) / max(np.linalg.norm(u_star), 1e-6))


def _study(rng: np.random.Generator, cases: list[tuple[int, int, int]]) -> str:
    """For ``cases`` = (robots, dim, states) on dense random states: with enough rounds the
    committed joint control is within ``REL_TARGET`` relative of the centralized QP. Returns
    the report of the rounds needed."""
    needed: dict[tuple[int, int], list[int]] = {}
    feasible = bound = infeasible_commits = 0
    half_split_excess: list[float] = []
    for n, dim, states in cases:
        for _ in range(states):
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
    assert feasible >= MIN_FEASIBLE_FRACTION * sum(states for _, _, states in cases)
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
    return "\n".join(lines)


def test_admm_matches_central_qp_on_random_states(record_property: object) -> None:
    """Dense random states (2-12 robots in full, 20 robots on a few; 2D and 3D): with enough
    rounds the committed joint control is within 1e-3 relative of the centralized QP; the
    rounds needed are reported."""
    rng = np.random.default_rng(20261212)
    cases = [(n, dim, CASES_PER_SIZE_DEFAULT) for dim in (2, 3) for n in SIZES]
    cases += [(LARGE, dim, LARGE_CASES_IN_DEFAULT_SUITE) for dim in (2, 3)]
    report = _study(rng, cases)
    print(report)
    record_property("admm_convergence", report)  # type: ignore[operator]


@pytest.mark.slow
def test_admm_matches_central_qp_on_every_random_state(record_property: object) -> None:
    """The default study on all of its states (2-12 robots, 2D and 3D)."""
    rng = np.random.default_rng(20261212)
    report = _study(rng, [(n, dim, CASES_PER_SIZE) for dim in (2, 3) for n in SIZES])
    print(report)
    record_property("admm_convergence_full", report)  # type: ignore[operator]


@pytest.mark.slow
def test_admm_matches_central_qp_on_random_states_at_20_robots(
        record_property: object) -> None:
    """The same study at 20 robots on as many states as every other size."""
    rng = np.random.default_rng(20261213)
    report = _study(rng, [(LARGE, dim, CASES_PER_SIZE) for dim in (2, 3)])
    print(report)
    record_property("admm_convergence_20_robots", report)  # type: ignore[operator]
