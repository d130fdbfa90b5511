"""``python -m agent --id 3 --scenario PATH --run RUN [--connect ENDPOINT] [overrides]``: one
robot process (see ``agent.node``). ``--id 0-4`` hosts robots 0 to 4 in this one process, on
one event loop and one Zenoh session (``safeform run --robots-per-process``; each is the same
robot it is in a process of its own). Exit status: 0 after a clean stop, 2 for a bad
scenario, bad arguments, a bad key or Zenoh config, 1 when the Zenoh session cannot be
opened. The run key comes from ``--key-file`` or ``$SAFEFORM_KEY``."""

from __future__ import annotations

import argparse
import asyncio
import logging
import sys

from protocol.startup import imports_uncollected

with imports_uncollected(__name__ == "__main__"):  # see protocol.startup
    import zenoh

    from agent.node import run_agents
    from protocol.run_options import RunArgs, add_run_arguments, apply_run_args, parse_robot_ids
    from protocol.scenario import ScenarioError, load_scenario
    from protocol.scenario_catalog import find_scenario
    from protocol.transport import resolve_connect, resolve_run_key
    from protocol.zconfig import ConfigError, load_user_config


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m agent", description="One safeform robot.")
    parser.add_argument("--id", required=True,
                        help="robot id, 0..N-1, or a range of them (0-4) to host in one process")
    add_run_arguments(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    ns = build_parser().parse_args(argv)
    args = RunArgs.from_namespace(ns)
    who = f"robots/{ns.id}" if "-" in ns.id else f"robot/{ns.id}"
    logging.basicConfig(level=logging.INFO,
                        format=f"%(asctime)s {who} %(levelname)s %(message)s")
    try:
        scenario = apply_run_args(load_scenario(find_scenario(args.scenario_path)), args)
        key = resolve_run_key(ns.key_file)
        user = None if args.zenoh_config is None else load_user_config(args.zenoh_config)
    except (ScenarioError, ConfigError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    try:
        robots = parse_robot_ids(ns.id, scenario.n_robots)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    try:
        asyncio.run(run_agents(robots, scenario, run=args.run,
                               connect=resolve_connect(args.connect), key=key,
                               zenoh_user=user))
    except zenoh.ZError as err:
        print(f"error: zenoh: {err}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
