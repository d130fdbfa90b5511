"""``--allow-unsafe-start`` runs a scenario the start check refuses, for recovery studies:
the summary says so, and obstacle contacts at run time fail the run like collisions, with a
console line that says which (issue 12, row 4)."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.integration.harness import Launcher

pytestmark = [pytest.mark.integration, pytest.mark.asyncio(loop_scope="module")]

RUN_TIMEOUT_S = 240.0

SCENARIO = """
name = "inside_obstacle"
dt_s = 0.05
duration_s = 1.0
[robots]
count = 2
positions_m = [[0.0, 0.0], [3.0, 0.0]]
[goals]
positions_m = [[0.0, 4.0], [3.0, 4.0]]
[safety]
d_min_m = 0.5
u_max_mps2 = 2.0
[[obstacles]]
kind = "disc"
centre_m = [3.2, 0.0]
radius_m = 0.5
"""


async def test_an_allowed_unsafe_start_is_recorded_and_its_contacts_fail_the_run(
        launcher: Launcher, tmp_path: Path) -> None:
    path = tmp_path / "inside_obstacle.toml"
    path.write_text(SCENARIO)
    code, coord = await launcher.run("unsafe", str(path), "--allow-unsafe-start",
                                     "--no-report", timeout_s=RUN_TIMEOUT_S)
    summary = coord.summary()
    assert summary["exit"] == "completed", coord.output
    assert summary["obstacle_contacts"] > 0 and summary["collisions"] == 0
    assert code == 1, coord.output
    assert any("robot 1 starts inside disc obstacle 0" in s for s in summary["unsafe_start"])
    out = coord.output
    assert "completed, but not safely" in out
    assert f"obstacle contacts {summary['obstacle_contacts']}" in out
    assert "unsafe start allowed (--allow-unsafe-start): robot 1 starts inside" in out
