"""The rows of issue 12's table that end at load time, through the real ``safeform run``: a
subprocess, as a user runs it. Each must exit 2 with one line on stderr that names the file
(and the field or the robots), without a traceback, and start nothing."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from agent.start_check import describe, start_violations
from coordinator.run.launcher import RunOutcome
from protocol.scenario import Scenario, parse_scenario

SAFEFORM = [sys.executable, "-m", "coordinator"]
TIMEOUT_S = 120.0  # import time on a loaded 2-core machine; a load-time refusal takes ~2 s

BASE = """
name = "bad_start"
dt_s = 0.05
duration_s = 2.0
[robots]
count = 2
positions_m = {positions}
velocities_mps = {velocities}
[goals]
positions_m = [[0.0, 6.0], [3.0, 6.0]]
[safety]
d_min_m = 0.5
u_max_mps2 = 2.0
[nominal]
kp_per_s2 = {kp}
{extra}
"""


def _scenario(tmp_path: Path, *, positions: str = "[[0.0, 0.0], [3.0, 0.0]]",
              velocities: str = "[[0.0, 0.0], [0.0, 0.0]]", kp: str = "2.0",
              extra: str = "") -> Path:
    path = tmp_path / "scenario.toml"
    path.write_text(BASE.format(positions=positions, velocities=velocities, kp=kp,
                                extra=extra))
    return path


def _run(path: Path, tmp_path: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*SAFEFORM, "run", str(path), "--out", str(tmp_path / "out"),
                           "--no-report", *extra],
                          capture_output=True, text=True, timeout=TIMEOUT_S, check=False)


def _refused(result: subprocess.CompletedProcess[str], path: Path, tmp_path: Path) -> str:
    assert result.returncode == 2, (result.returncode, result.stdout, result.stderr)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert "Traceback" not in result.stderr + result.stdout
    assert lines[0].startswith(f"error: {path}: "), lines[0]
    assert not (tmp_path / "out").exists()  # nothing launched, nothing written
    return lines[0]


def test_nan_position_is_refused_naming_the_field(tmp_path: Path) -> None:
    path = _scenario(tmp_path, positions="[[0.0, nan], [3.0, 0.0]]")
    line = _refused(_run(path, tmp_path), path, tmp_path)
    assert "robots.positions_m.0.1" in line and "finite" in line


def test_infinite_gain_is_refused_naming_the_field(tmp_path: Path) -> None:
    path = _scenario(tmp_path, kp="inf")
    line = _refused(_run(path, tmp_path), path, tmp_path)
    assert "nominal.kp_per_s2" in line and "finite" in line


def test_robots_too_close_are_refused_with_what_d_min_needs(tmp_path: Path) -> None:
    path = _scenario(tmp_path, positions="[[0.0, 0.0], [0.1, 0.0]]")
    line = _refused(_run(path, tmp_path), path, tmp_path)
    assert "robots 0 and 1 start 0.100 m apart" in line
    # d_min + the 0.02 m allowance + one held step at rest (u_max dt^2 = 0.005 m).
    assert "at least 0.525 m apart" in line and "d_min_m <=" in line


def test_a_robot_inside_an_obstacle_is_refused(tmp_path: Path) -> None:
    path = _scenario(tmp_path, extra="[[obstacles]]\nkind = \"disc\"\n"
                                     "centre_m = [3.2, 0.0]\nradius_m = 0.5")
    line = _refused(_run(path, tmp_path), path, tmp_path)
    assert "robot 1 starts inside disc obstacle 0" in line


def test_robots_closing_too_fast_are_outside_the_safe_set(tmp_path: Path) -> None:
    # 2 m apart, closing at 6 m/s (3 each), u_max 2: h >= 0 but h' + alpha1 h < 0.
    path = _scenario(tmp_path, positions="[[0.0, 0.0], [2.0, 0.0]]",
                     velocities="[[3.0, 0.0], [-3.0, 0.0]]")
    line = _refused(_run(path, tmp_path), path, tmp_path)
    assert "robots 0 and 1 start 2.000 m apart closing at 6.000 m/s" in line
    assert "h' + alpha1 h" in line and "closing speed must be at most" in line


def test_random_bytes_are_refused_naming_the_file(tmp_path: Path) -> None:
    path = tmp_path / "scenario.toml"
    path.write_bytes(bytes(range(256)) * 8)
    line = _refused(_run(path, tmp_path), path, tmp_path)
    assert "not a TOML text file" in line


def test_the_needed_values_are_right() -> None:
    # What the refusal says is needed is exactly the boundary of the safe set.
    def sc(positions: list[list[float]], velocities: list[list[float]]) -> Scenario:
        return parse_scenario({
            "name": "x", "dt_s": 0.05, "duration_s": 1.0,
            "robots": {"count": 2, "positions_m": positions, "velocities_mps": velocities},
            "goals": {"positions_m": [[0.0, 6.0], [3.0, 6.0]]},
            "safety": {"d_min_m": 0.5, "u_max_mps2": 2.0}})

    still = [[0.0, 0.0], [0.0, 0.0]]
    # At rest the pair keeps d_min + 0.02 + u_max dt^2 = 0.525 m.
    assert start_violations(sc([[0.0, 0.0], [0.525, 0.0]], still)) == []
    assert len(start_violations(sc([[0.0, 0.0], [0.524, 0.0]], still))) == 1
    # Closing at c, D = 0.525 + 0.05 c and h = 4 - D^2; psi1 = -4 c + 1.5 h = 0 at
    # c = 1.3679 m/s (the margin grows with the speed, so less than 1.5 h0 / 4 = 1.3966).
    ok = start_violations(sc([[0.0, 0.0], [2.0, 0.0]], [[0.6839, 0.0], [-0.6839, 0.0]]))
    bad = start_violations(sc([[0.0, 0.0], [2.0, 0.0]], [[0.6841, 0.0], [-0.6841, 0.0]]))
    assert ok == [] and len(bad) == 1 and "at most 1.368 m/s" in describe(bad)


@pytest.mark.parametrize(("summary", "code"), [
    ({"collisions": 0, "obstacle_contacts": 0}, 0),
    ({"collisions": 0}, 0),  # no obstacles
    ({"collisions": 0, "obstacle_contacts": 41}, 1),
    ({"collisions": 3, "obstacle_contacts": 0}, 1),
])
def test_obstacle_contacts_count_like_collisions(summary: dict[str, object], code: int) -> None:
    outcome = RunOutcome(exit_reason="completed", completed=True, interrupted=False,
                         summary=summary, out_dir=Path("."), wall_time_s=1.0)
    assert outcome.exit_code == code
