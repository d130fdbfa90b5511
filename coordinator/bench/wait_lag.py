"""How far behind the sim ``coordinator.api``'s ``wait_for_step`` returns: for a run of
processes in lock-step (the sim never waits for the coordinator), the step it returns
against the sim's own step at that moment (the sim's checkpoint, written at every tick).

Two cases. A free loop: ``wait_for_step(k)`` at every ``--every`` steps, nothing else on the
loop. A held loop: after each such wait a blocking call of ``--block-s`` (what a test's sync
computation does to the coordinator, which runs in its event loop), then
``wait_for_step(k + 1)``. ``--busy N`` runs N busy loops beside the run, to load the machine.

    python -m coordinator.bench.wait_lag --robots 2 --samples 20 --busy 2
    python -m coordinator.bench.wait_lag --robots 2 --samples 4 --block-s 0.5
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from coordinator.api import start_run
from coordinator.run.launcher import CHECKPOINT_NAME
from protocol.scenario import Scenario, parse_scenario

EVERY_STEPS = 100
LONG_S = 600.0  # the run is left once the samples are taken


def _scenario(n_robots: int) -> Scenario:
    """``n_robots`` on a circle of 3 m holding their places (the API tests' run): every step
    is a short one, so the sim steps as fast as lock-step goes."""
    points = [[3.0 * math.cos(2 * math.pi * i / n_robots),
               3.0 * math.sin(2 * math.pi * i / n_robots)] for i in range(n_robots)]
    return parse_scenario({
        "name": f"wait_lag_{n_robots}", "dim": 2, "dt_s": 0.05, "duration_s": LONG_S,
        "seed": 0, "robots": {"count": n_robots, "positions_m": points},
        "formation": {"initial_shape": "here", "edges": "ring",
                      "shapes": {"here": {"shape": {"kind": "points", "points_m": points}}},
                      "trajectory": {"start_m": [0.0, 0.0], "goal_m": [0.0, 0.0]}},
        "safety": {"d_min_m": 0.5, "u_max_mps2": 2.0, "input_facets": 16},
    })


async def measure(n_robots: int, samples: int, every: int, block_s: float,
                  out: Path) -> list[tuple[int, int, int]]:
    """(step of the wait at k, step returned, the sim's step then) for each sample; without
    a block the first two are the same wait's."""
    rows: list[tuple[int, int, int]] = []
    scenario = _scenario(n_robots)
    async with start_run(scenario, out=out, mode="lockstep", central_steps=0,
                         run_id=f"wait-lag-{n_robots}") as run:
        for k in range(every, every * (samples + 1), every):
            first = await run.wait_for_step(k, timeout_s=120)
            step = first
            if block_s > 0.0:
                time.sleep(block_s)  # the loop held, as by a sync call in a test
                step = await run.wait_for_step(first.step + 1, timeout_s=120)
            sim = json.loads((out / CHECKPOINT_NAME).read_text())["step"]
            rows.append((first.step, step.step, int(sim)))
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, default=2)
    parser.add_argument("--samples", type=int, default=20)
    parser.add_argument("--every", type=int, default=EVERY_STEPS)
    parser.add_argument("--block-s", type=float, default=0.0)
    parser.add_argument("--busy", type=int, default=0, help="busy loops beside the run")
    args = parser.parse_args(argv)
    spinners = [subprocess.Popen([sys.executable, "-c", "while True: pass"])
                for _ in range(args.busy)]
    try:
        with tempfile.TemporaryDirectory() as tmp:
            rows = asyncio.run(measure(args.robots, args.samples, args.every, args.block_s,
                                       Path(tmp) / "run"))
    finally:
        for spinner in spinners:
            spinner.kill()
            spinner.wait()
    behind = [sim - step for _, step, sim in rows]
    print(f"robots {args.robots}, block {args.block_s:g} s, busy loops {args.busy}: "
          f"the wait returned a step behind the sim by median {statistics.median(behind):g}, "
          f"max {max(behind)}")
    if args.block_s > 0.0:
        went_on = [sim - first for first, _, sim in rows]
        print(f"  while the loop was held the sim went on by {min(went_on)} to {max(went_on)} "
              "steps")
    print("  (before the block / returned / sim: "
          + ", ".join(f"{a}/{b}/{c}" for a, b, c in rows) + ")")
    return 0


if __name__ == "__main__":
    sys.exit(main())
