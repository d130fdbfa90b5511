"""``python -m agent --id 3 --scenario PATH --run RUN [--connect ENDPOINT] [overrides]``: one
robot process (see ``agent.node``). Exit status: 0 after a clean stop, 2 for a bad scenario,
bad arguments, a bad key or Zenoh config, 1 when the Zenoh session cannot be opened. The run
key comes from ``--key-file`` or ``$SAFEFORM_KEY``."""

from __future__ import annotations

import argparse
import asyncio
import logging
import sys

from protocol.startup import imports_uncollected

with imports_uncollected(__name__ == "__main__"):  # see protocol.startup
    import zenoh

    from agent.node import run_agent
    from protocol.run_options import RunArgs, add_run_arguments, apply_run_args
    from protocol.scenario import ScenarioError, load_scenario
    from protocol.scenario_catalog import find_scenario
    from protocol.transport import resolve_connect, resolve_run_key
    from protocol.zconfig import ConfigError, load_user_config


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m agent", description="One safeform robot.")
    parser.add_argument("--id", type=int, required=True, help="robot id, 0..N-1")
    add_run_arguments(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    ns = build_parser().parse_args(argv)
    args = RunArgs.from_namespace(ns)
    logging.basicConfig(level=logging.INFO,
                        format=f"%(asctime)s robot/{ns.id} %(levelname)s %(message)s")
    try:
        scenario = apply_run_args(load_scenario(find_scenario(args.scenario_path)), args)
        key = resolve_run_key(ns.key_file)
        user = None if args.zenoh_config is None else load_user_config(args.zenoh_config)
    except (ScenarioError, ConfigError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if not 0 <= ns.id < scenario.n_robots:
        print(f"error: --id {ns.id} is not in 0..{scenario.n_robots - 1}", file=sys.stderr)
        return 2
    try:
        asyncio.run(run_agent(ns.id, scenario, run=args.run,
                              connect=resolve_connect(args.connect), key=key,
                              zenoh_user=user))
    except zenoh.ZError as err:
        print(f"error: zenoh: {err}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
