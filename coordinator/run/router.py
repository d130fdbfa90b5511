"""A Zenoh router as its own process: ``python -m coordinator.run.router --listen ENDPOINT``
(also ``safeform router``). It relays between the run's client sessions, so a machine with
safeform installed needs no zenohd; with safeform's session defaults (multicast scouting
off, the 1 s lease), and a ``--zenoh-config`` file on top, as every other process.

It stops on SIGINT or SIGTERM, closing its session (clients see their router go and
reconnect when one listens on the address again).
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path

import zenoh

from protocol import zconfig
from protocol.transport import router_config


def serve(listen: str, zenoh_config: Path | None) -> int:
    """Listen on ``listen`` until SIGINT/SIGTERM; returns the exit code."""
    try:
        user = None if zenoh_config is None else zconfig.load_user_config(zenoh_config)
    except zconfig.ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set())
                for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            session = zenoh.open(router_config(listen, user))
        except zenoh.ZError as err:
            print(f"error: zenoh router on {listen}: {err}", file=sys.stderr)
            return 1
        try:
            print(f"router listening on {listen}", flush=True)
            while not stop.wait(0.5):
                pass
        finally:
            session.close()  # type: ignore[no-untyped-call]
        return 0
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m coordinator.run.router",
                                     description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--listen", required=True, help="endpoint, e.g. tcp/0.0.0.0:7447")
    parser.add_argument("--zenoh-config", type=Path, default=None, help=zconfig.OPTION_HELP)
    ns = parser.parse_args(argv)
    return serve(ns.listen, ns.zenoh_config)


if __name__ == "__main__":
    sys.exit(main())
