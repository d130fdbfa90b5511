"""The before/after table of EXPERIMENTS.md ("Graceful degradation") from two experiment
directories, with one definition of the braked-or-fallback fraction for both: robot-steps
whose status is brake, fallback or infeasible (read from each run's record) plus the controls
the sim braked, over all robot-steps. The "before" tables' own column also counted the
controls the sim held, which is the network's loss, not a brake.

    python docs/experiments/graceful_degradation/compare.py BEFORE_DIR AFTER_DIR
"""

from __future__ import annotations

import collections
import csv
import glob
import sys

import numpy as np

from coordinator.record.reader import load_run

Row = tuple[str, int, float, int, float, float, float, float]


def _rows(root: str) -> list[dict[str, str]]:
    out: list[dict[str, str]] = []
    for path in sorted(glob.glob(f"{root}/*/*/experiment.csv")):
        with open(path) as f:
            out += list(csv.DictReader(f))
    return out


def _braked(run_dir: str, sim_braked: int) -> float:
    status = np.asarray(load_run(run_dir).status)
    return float((np.isin(status, ["brake", "fallback", "infeasible"]).sum() + sim_braked)
                 / status.size)


def main(before: str, after: str) -> None:
    table: dict[tuple[str, float, float], list[Row]] = collections.defaultdict(list)
    for label, root in (("before", before), ("after", after)):
        for r in _rows(root):
            gap = float(r["optimality_gap_median"]) if r["optimality_gap_median"] else np.nan
            table[(r["scenario"], float(r["latency_ms"]), float(r["drop"]))].append((
                label, int(r["seed"]), float(r["min_pair_distance_m"]), int(r["collisions"]),
                float(r["share_violation_max_mps2"] or 0.0), float(r["final_goal_error_m"]),
                gap, _braked(r["run_dir"], int(r["braked"] or 0))))
    print("| scenario | latency, loss | code | collisions | min distance (m) | share "
          "violation, max | braked or fallback robot-steps, mean (max) | goal error, mean "
          "(max) (m) | optimality gap median, mean |")
    print("| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for (scenario, latency_ms, drop), runs in sorted(table.items()):
        for label in ("before", "after"):
            cell = [x for x in runs if x[0] == label]
            if not cell:
                continue
            braked = [x[7] for x in cell]
            goal = [x[5] for x in cell]
            print(f"| {scenario} | {latency_ms:g} ms, {drop:.0%} | {label} | "
                  f"{sum(x[3] for x in cell)} | {min(x[2] for x in cell):.3f} | "
                  f"{max(x[4] for x in cell):.1e} | {np.mean(braked):.1%} ({max(braked):.1%}) "
                  f"| {np.mean(goal):.3f} ({max(goal):.3f}) | "
                  f"{np.nanmean([x[6] for x in cell]):.2f} |")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
