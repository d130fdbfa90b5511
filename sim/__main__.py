"""``python -m sim --scenario PATH --run RUN [--connect ENDPOINT] [overrides] [--stats FILE]
[--checkpoint FILE] [--resume FILE]``: the world process (see ``sim.node``). Exit status: 0
when the scenario completed, 3 when it was stopped before the end, 2 for a bad scenario, bad
arguments, a bad key or Zenoh config or checkpoint, 1 when the Zenoh session cannot be opened.

``--checkpoint FILE`` writes the sim's state there at every tick; ``--resume FILE`` starts
from such a file instead of the scenario's initial state (the same file may be given to both:
a resumed sim goes on checkpointing). The run key comes from ``--key-file`` or
``$SAFEFORM_KEY``.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import sys
from pathlib import Path

from protocol.startup import imports_uncollected

with imports_uncollected(__name__ == "__main__"):  # see protocol.startup
    import zenoh

    from protocol.run_options import RunArgs, add_run_arguments, apply_run_args
    from protocol.scenario import ScenarioError, load_scenario
    from protocol.scenario_catalog import find_scenario
    from protocol.transport import resolve_connect, resolve_run_key
    from protocol.zconfig import ConfigError, load_user_config
    from sim import checkpoint as ckpt
    from sim.node import EXIT_FAILED, EXIT_STOPPED, FAILED_PREFIX, run_sim


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m sim", description="The safeform world.")
    add_run_arguments(parser)
    parser.add_argument("--stats", type=Path, default=None,
                        help="write the message counters here as JSON at exit")
    parser.add_argument("--checkpoint", type=Path, default=None,
                        help="write the state here at every tick (for --resume)")
    parser.add_argument("--resume", type=Path, default=None,
                        help="go on from this checkpoint instead of the initial state")
    return parser


def main(argv: list[str] | None = None) -> int:
    ns = build_parser().parse_args(argv)
    args = RunArgs.from_namespace(ns)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s sim %(levelname)s %(message)s")
    try:
        scenario = apply_run_args(load_scenario(find_scenario(args.scenario_path)), args)
        key = resolve_run_key(ns.key_file)
        user = None if args.zenoh_config is None else load_user_config(args.zenoh_config)
        resume = None if ns.resume is None else ckpt.read(ns.resume)
        if resume is not None and (resume.run != args.run or resume.scenario != scenario.name
                                   or not resume.fits(scenario.n_robots, scenario.dim)):
            raise ckpt.CheckpointError(
                f"checkpoint {ns.resume} is of run {resume.run!r} ({resume.scenario}), not of "
                f"run {args.run!r} ({scenario.name}) with {scenario.n_robots} robots")
    except (ScenarioError, ConfigError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    try:
        reason = asyncio.run(run_sim(scenario, run=args.run,
                                     connect=resolve_connect(args.connect), key=key,
                                     stats_path=ns.stats, checkpoint_path=ns.checkpoint,
                                     resume=resume, zenoh_user=user))
    except zenoh.ZError as err:
        print(f"error: zenoh: {err}", file=sys.stderr)
        return 1
    if reason.startswith(FAILED_PREFIX):
        print(f"error: {reason.removeprefix(FAILED_PREFIX)}", file=sys.stderr)
        return EXIT_FAILED
    return 0 if reason == "completed" else EXIT_STOPPED


if __name__ == "__main__":
    sys.exit(main())
