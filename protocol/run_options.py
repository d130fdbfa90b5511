"""Options every run process shares (scenario, run id, endpoint, CLI overrides) and how they
turn into the scenario that actually runs.

The coordinator builds a child's argv with ``RunArgs.to_argv`` and the child parses it back
with ``add_run_arguments`` / ``RunArgs.from_namespace``, so both ends apply the same overrides
the same way (``effective_scenario``): ``--seed`` replaces ``scenario.seed`` (the channel
model's seed), ``--mode`` ``scenario.mode``, ``--drop`` / ``--latency-ms`` every network
link's drop probability / latency. Pure: no IO.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, cast

from protocol import keys, zconfig
from protocol.channel import ChannelModel, parse_latency_spec
from protocol.scenario import Scenario

Mode = Literal["lockstep", "realtime"]
MODES: tuple[Mode, ...] = ("lockstep", "realtime")


@dataclass(frozen=True, slots=True)
class RunArgs:
    """What a sim or agent process is started with (None: keep the scenario's value)."""

    scenario_path: Path
    run: str
    connect: str | None = None
    seed: int | None = None
    mode: Mode | None = None
    drop: float | None = None
    latency_ms: str | None = None
    zenoh_config: Path | None = None

    def to_argv(self) -> list[str]:
        """The child's command line. Never the run key: that goes by environment only."""
        argv = ["--scenario", str(self.scenario_path), "--run", self.run]
        if self.connect is not None:
            argv += ["--connect", self.connect]
        if self.seed is not None:
            argv += ["--seed", str(self.seed)]
        if self.mode is not None:
            argv += ["--mode", self.mode]
        if self.drop is not None:
            argv += ["--drop", repr(self.drop)]
        if self.latency_ms is not None:
            argv += ["--latency-ms", self.latency_ms]
        if self.zenoh_config is not None:
            argv += ["--zenoh-config", str(self.zenoh_config)]
        return argv

    @staticmethod
    def from_namespace(ns: argparse.Namespace) -> RunArgs:
        return RunArgs(scenario_path=Path(ns.scenario), run=ns.run, connect=ns.connect,
                       seed=ns.seed, mode=cast(Mode | None, ns.mode), drop=ns.drop,
                       latency_ms=ns.latency_ms,
                       zenoh_config=None if ns.zenoh_config is None else Path(ns.zenoh_config))


def robot_groups(n_robots: int, per_process: int) -> list[tuple[int, ...]]:
    """The robots each robot process hosts when every process hosts ``per_process`` of them
    (the last one the rest): contiguous ids, so neighbours along a ring or a line of ids
    share a process. One per process is the default: ``[(0,), (1,), ...]``."""
    if per_process < 1:
        raise ValueError(f"robots per process must be at least 1, got {per_process}")
    return [tuple(range(start, min(start + per_process, n_robots)))
            for start in range(0, n_robots, per_process)]


def format_robot_ids(ids: tuple[int, ...]) -> str:
    """``--id``'s value for a robot process hosting ``ids`` (contiguous, ascending): ``3``,
    or ``0-4`` for several."""
    if not ids or list(ids) != list(range(ids[0], ids[0] + len(ids))):
        raise ValueError(f"robot ids {list(ids)} are not a contiguous ascending range")
    return str(ids[0]) if len(ids) == 1 else f"{ids[0]}-{ids[-1]}"


def parse_robot_ids(text: str, n_robots: int) -> tuple[int, ...]:
    """The robots ``--id`` names (``format_robot_ids``): ``3`` or ``0-4``, each in
    ``0..n_robots - 1``; ValueError naming what is wrong otherwise."""
    first, sep, last = text.partition("-")
    try:
        lo = int(first)
        hi = int(last) if sep else lo
    except ValueError:
        raise ValueError(f"--id {text!r} is not a robot id or a range of them "
                         "(e.g. 3 or 0-4)") from None
    if not 0 <= lo <= hi < n_robots:
        raise ValueError(f"--id {text} is not in 0..{n_robots - 1}" if lo <= hi
                         else f"--id {text}: the range is empty")
    return tuple(range(lo, hi + 1))


def robot_process_name(spec: str) -> str:
    """What the launcher calls the robot process started with ``--id spec``: ``robot-3``, or
    ``robots-0-4`` hosting several."""
    return f"robots-{spec}" if "-" in spec else f"robot-{spec}"


def robot_process_spec(name: str) -> str:
    """``--id``'s value of the robot process ``name`` (``robot_process_name`` inverted)."""
    return name.removeprefix("robots-") if name.startswith("robots-") \
        else name.removeprefix("robot-")


def _run_id(text: str) -> str:
    try:
        return keys.check_run_id(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def _probability(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"drop probability {value} is outside [0, 1]")
    return value


def _latency(text: str) -> str:
    try:
        parse_latency_spec(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None
    return text


def add_run_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", required=True,
                        help="scenario TOML file, or the name of a shipped scenario")
    parser.add_argument("--run", required=True, type=_run_id, help="run id (key namespace)")
    parser.add_argument("--connect", default=None,
                        help="Zenoh router endpoint (default: $SAFEFORM_ZENOH_CONNECT or "
                             "tcp/127.0.0.1:7447)")
    parser.add_argument("--seed", type=int, default=None, help="channel model seed override")
    parser.add_argument("--mode", choices=MODES, default=None, help="clock mode override")
    parser.add_argument("--drop", type=_probability, default=None,
                        help="drop probability on every network link")
    parser.add_argument("--latency-ms", type=_latency, default=None,
                        help="latency on every network link: '10', '5-20' or 'lognormal:10:0.5'")
    parser.add_argument("--zenoh-config", default=None, help=zconfig.OPTION_HELP)
    parser.add_argument("--key-file", type=Path, default=None,
                        help="run key file (default: $SAFEFORM_KEY; none: unsigned payloads)")


def effective_scenario(scenario: Scenario, *, seed: int | None = None, mode: Mode | None = None,
                       drop: float | None = None, latency_ms: str | None = None) -> Scenario:
    """``scenario`` with the CLI overrides applied (raises ValueError for a bad latency)."""
    latency = parse_latency_spec(latency_ms) if latency_ms is not None else None
    network = scenario.network
    if drop is not None or latency is not None:
        network = ChannelModel(network, scenario.seed).with_overrides(
            drop_probability=drop, latency=latency).network
    return scenario.model_copy(update={
        "seed": scenario.seed if seed is None else seed,
        "mode": scenario.mode if mode is None else mode,
        "network": network,
    })


def apply_run_args(scenario: Scenario, args: RunArgs) -> Scenario:
    return effective_scenario(scenario, seed=args.seed, mode=args.mode, drop=args.drop,
                              latency_ms=args.latency_ms)
