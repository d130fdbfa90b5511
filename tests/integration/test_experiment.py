"""``safeform experiment`` with real processes (issue 4): a grid of one latency (20 ms) and
two drop rates (0 and 30 %) in real-time mode, one seed, on example 3 with its morph (where collision rows bind)
moved to 0.5 s and cut at 1 s; every cell must be collision-free, and the CSV, the markdown
table and the heat map must be written."""

from __future__ import annotations

import asyncio
import csv
import os
import sys
from pathlib import Path

import pytest

from coordinator.experiment.table import CSV_NAME, FIGURE_NAME, MD_NAME
from tests.integration.harness import ex3_morph_early, group_alive

pytestmark = [pytest.mark.integration, pytest.mark.asyncio(loop_scope="module")]

# Real time: a cell lasts its sim time, plus ~6 s of starting and stopping its processes.
# The file's morph starts at 3 s, so a 3.5 s cut spent 3 s of every cell in plain travel
# before the rows began to bind; moved to 0.5 s, 1 s holds the same binding steps.
MORPH_START_S = 0.5
DURATION_S = 1.0
TIMEOUT_S = 240.0


async def test_a_small_realtime_grid_is_collision_free_in_every_cell(tmp_path: Path) -> None:
    scenario = ex3_morph_early(MORPH_START_S, DURATION_S, tmp_path / "ex3_early_morph.toml")
    out = tmp_path / "exp"
    env = {**os.environ, "CI": "1", "PYTHONUNBUFFERED": "1"}
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "coordinator", "experiment", str(scenario), "--latency-ms", "20",
        "--drop", "0,0.3", "--seeds", "1", "--mode", "realtime", "--out", str(out),
        "--no-report", stdin=asyncio.subprocess.DEVNULL, stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.STDOUT, env=env, start_new_session=True)
    try:
        stdout, _ = await asyncio.wait_for(proc.communicate(), TIMEOUT_S)
    finally:
        if proc.returncode is None:
            os.killpg(proc.pid, 9)
            await proc.wait()
    text = stdout.decode(errors="replace")
    assert not group_alive(proc.pid), f"processes left behind:\n{text}"
    assert proc.returncode == 0, text
    with open(out / CSV_NAME, newline="") as stream:
        rows = list(csv.DictReader(stream))
    assert len(rows) == 2
    assert {(r["latency_ms"], float(r["drop"])) for r in rows} == {("20", 0.0), ("20", 0.3)}
    for row in rows:
        assert row["exit"] == "completed", row
        assert int(row["collisions"]) == 0, row
        assert float(row["min_pair_distance_m"]) >= 0.5, row
        assert float(row["age_bound_max_s"]) >= 0.05  # real time: at least one step
        assert Path(row["run_dir"], "summary.json").exists()
    lossy = [r for r in rows if float(r["drop"]) > 0]
    assert all(int(r["messages_dropped_injected"]) > 0 for r in lossy), lossy
    assert all(int(r["brake_steps"]) > 0 for r in lossy), lossy  # 30 % of ticks lost: brakes
    # The coordinator sees ticks and controls without injected latency; the robots see ticks
    # 20 ms late, so every step takes at least that.
    assert all(float(r["step_latency_median_ms"]) >= 20.0 for r in rows), rows
    table = (out / MD_NAME).read_text()
    assert table.count("\n| ") == 4  # header, rule and two cells
    assert "every cell is collision-free" in table
    assert (out / FIGURE_NAME).stat().st_size > 10_000
