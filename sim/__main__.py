"""``python -m sim --scenario PATH --run RUN [--connect ENDPOINT] [overrides] [--stats FILE]``:
the world process (see ``sim.node``). Exit status: 0 when the scenario completed, 3 when it
was stopped before the end, 2 for a bad scenario or bad arguments, 1 when the Zenoh session
cannot be opened."""

from __future__ import annotations

import argparse
import asyncio
import logging
import sys
from pathlib import Path

import zenoh

from protocol.scenario import ScenarioError, load_scenario
from protocol.transport import resolve_connect, run_key_from_env
from sim.node import EXIT_STOPPED, run_sim
from sim.options import RunArgs, add_run_arguments, apply_run_args


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m sim", description="The safeform world.")
    add_run_arguments(parser)
    parser.add_argument("--stats", type=Path, default=None,
                        help="write the message counters here as JSON at exit")
    return parser


def main(argv: list[str] | None = None) -> int:
    ns = build_parser().parse_args(argv)
    args = RunArgs.from_namespace(ns)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s sim %(levelname)s %(message)s")
    try:
        scenario = apply_run_args(load_scenario(args.scenario_path), args)
    except (ScenarioError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    try:
        reason = asyncio.run(run_sim(scenario, run=args.run,
                                     connect=resolve_connect(args.connect),
                                     key=run_key_from_env(), stats_path=ns.stats))
    except zenoh.ZError as err:
        print(f"error: zenoh: {err}", file=sys.stderr)
        return 1
    return 0 if reason == "completed" else EXIT_STOPPED


if __name__ == "__main__":
    sys.exit(main())
