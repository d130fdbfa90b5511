"""The commit slack (``Scenario.commit_slack_mps2``): how far a committed control may miss a
hard row and still be ``ok``, and every hard row built that much harder for each robot it
binds, so the row itself holds at such a commit. Real time's default, none in lock-step."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from agent.admm import RobotAdmm
from agent.local_qp import CommitQP, SlotRow
from coordinator.reference.central import build_problem
from protocol.polytope import input_polytope
from protocol.scenario import REALTIME_COMMIT_SLACK_MPS2, Scenario, ScenarioError
from tests.support import make_scenario

P = np.array([[0.0, 0.0], [0.9, 0.0], [0.0, 3.0]])
V = np.array([[0.5, 0.0], [-0.5, 0.0], [0.0, 0.0]])
OBSTACLE = [{"kind": "disc", "centre_m": [-1.5, 0.0], "radius_m": 0.5}]


def _scenario(**over: object) -> Scenario:
    return make_scenario(3, 2, P, obstacles=OBSTACLE, **over)


def test_real_time_allows_its_slack_and_lock_step_none_unless_told() -> None:
    assert _scenario().commit_slack_mps2() == 0.0
    assert _scenario(mode="realtime").commit_slack_mps2() == REALTIME_COMMIT_SLACK_MPS2
    for mode in ("lockstep", "realtime"):
        assert _scenario(mode=mode, **{"admm.commit_slack_mps2": 0.2}).commit_slack_mps2() \
            == 0.2
    with pytest.raises(ScenarioError, match=r"admm\.commit_slack_mps2"):
        _scenario(**{"admm.commit_slack_mps2": -0.01})


def _rows(sc: Scenario, robot: int) -> tuple[dict[tuple[int, str], float], dict[str, float]]:
    """Robot ``robot``'s shared rows' b (by neighbour and kind) and its local rows' b."""
    machine = RobotAdmm(robot, sc, max_rounds=0)
    machine.begin_step(0, 0.0, P, V, u_des=np.zeros(2))
    shared = {(j, r.kind): r.b for j, pair in machine.pairs.items() for r in pair.rows}
    local = {f"{r.kind}/{r.source}": r.b for r in machine.local_rows}
    return shared, local


def test_every_hard_row_asks_the_slack_of_each_robot_it_binds() -> None:
    slack = 0.3
    base = _scenario(**{"formation.edges": [[0, 1]]})
    harder = _scenario(**{"formation.edges": [[0, 1]], "admm.commit_slack_mps2": slack})
    shared0, local0 = _rows(base, 0)
    shared1, local1 = _rows(harder, 0)
    assert shared1[(1, "collision")] == pytest.approx(shared0[(1, "collision")] + 2 * slack)
    assert shared1[(1, "formation")] == shared0[(1, "formation")]  # soft: it yields anyway
    assert local1["obstacle/0"] == pytest.approx(local0["obstacle/0"] + slack)
    # Uncoupled: robot 1 takes its row with robot 0 alone, and allows itself the slack alone.
    alone = {"coupling.radius_m": 0.1}
    _, alone0 = _rows(_scenario(**alone), 1)
    _, alone1 = _rows(_scenario(**alone, **{"admm.commit_slack_mps2": slack}), 1)
    assert alone1["noncooperative/0"] == pytest.approx(alone0["noncooperative/0"] + slack)
    # The central problem the summary compares with is built with the same slack.
    central = {(r.i, r.j, r.kind): r.b for r in build_problem(harder, 0.0, P, V).rows}
    assert central[(0, 1, "collision")] == pytest.approx(shared1[(1, "collision")])


def test_a_commit_that_misses_by_no_more_than_its_slack_is_ok() -> None:
    reach = 2.0 * np.cos(np.pi / 16)  # the input polygon's facet along +x
    share = np.array([reach + 0.03])  # out of reach by 0.03 m/s^2
    for slack, status in ((0.05, "ok"), (0.02, "infeasible")):
        qp = CommitQP(2, 1, 0, input_polytope(2, 16, 2.0), slack_weight=10.0,
                      commit_slack_mps2=slack)
        qp.load_step(np.zeros(2), [SlotRow(np.array([1.0, 0.0]), 1.0, 0.0)], [])
        result = qp.solve(share, np.zeros(2))
        assert result.status == status, slack
        assert result.violation_mps2 == pytest.approx(0.03, abs=1e-3)
        assert np.linalg.norm(result.u) <= 2.0 + 1e-9


def test_the_docs_state_the_default_slack() -> None:
    root = Path(__file__).parents[3]
    said = f"{REALTIME_COMMIT_SLACK_MPS2:.2f} m/s^2"
    for doc in (root / "docs" / "ARCHITECTURE.md", root / "README.md"):
        text = " ".join(doc.read_text().split())
        assert f"commit_slack_mps2`, by default {said} in real time and 0 in lock-step" in text \
            or f"commit_slack_mps2`, {said} in real time by default, 0 in lock-step" in text, doc
