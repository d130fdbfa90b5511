"""The bench's Zenoh router, a process of its own that also counts the runs' payloads.

``safeform bench`` measures the coordinator as a client of a router, as a run through
``safeform run --router`` or the compose stack's zenohd is: the router relays every robot's
messages, which is the network's work and not the coordinator's, and the bench's payload
counter (``coordinator.bench.traffic.TrafficCounter``) runs on the router's own session,
where a sample is handed to it without crossing a socket. So neither the relaying nor the
counting is charged to the coordinator; the router's CPU is reported as its own process's.

The child (``python -m coordinator.bench.router --listen ENDPOINT``) prints
``router listening on ENDPOINT`` once up, then reads commands on stdin, one a line:

- ``count <run_id> <n_robots> <scenario path>``: count that run's payloads from now on
  (replies ``ok``);
- ``start`` / ``stop``: open and close the counted window (no reply: the bench sends them
  from its tick callback, which must not wait);
- ``report <steps>``: reply one JSON line, the run's ``Traffic`` per robot per ``steps``,
  and stop counting that run.

It ignores SIGINT (the bench stops its run first, which needs the router) and exits when its
stdin closes or on SIGTERM. ``BenchRouter`` is the bench's side of it.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import select
import signal
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import IO, Any

import zenoh

from agent.hearing import Hearing
from coordinator.bench.results import Traffic
from coordinator.bench.traffic import TrafficCounter
from protocol.scenario import load_scenario
from protocol.transport import free_tcp_port, router_config

ROUTER_MODULE = "coordinator.bench.router"
_READY_PREFIX = "router listening on "
_REPLY_TIMEOUT_S = 30.0
_START_ATTEMPTS = 5  # a free port may be taken before the child binds it


def serve(listen: str, commands: IO[str], replies: IO[str]) -> int:
    """Route on ``listen`` and answer ``commands`` until they end; returns the exit code."""
    try:
        session = zenoh.open(router_config(listen))
    except zenoh.ZError as err:
        print(f"error: zenoh router on {listen}: {err}", file=sys.stderr)
        return 1
    counter: TrafficCounter | None = None
    declared: list[Any] = []

    def undeclare() -> None:
        for sub in declared:
            with contextlib.suppress(zenoh.ZError):
                sub.undeclare()
        declared.clear()

    try:
        print(_READY_PREFIX + listen, file=replies, flush=True)
        for line in commands:
            words = line.strip().split(maxsplit=3)  # a count's scenario path: the rest
            if not words:
                continue
            if words[0] == "count" and len(words) == 4:
                undeclare()
                hearing = Hearing.for_scenario(load_scenario(Path(words[3])))
                counter = TrafficCounter(int(words[2]), hearing)
                declared.extend(counter.declare(session, words[1]))
                print("ok", file=replies, flush=True)
            elif words[0] == "start" and counter is not None:
                counter.start()
            elif words[0] == "stop" and counter is not None:
                counter.stop()
            elif words[0] == "report" and len(words) == 2:
                traffic = counter.per_robot(int(words[1])) if counter is not None \
                    else TrafficCounter(0).per_robot(0)
                undeclare()
                counter = None
                # NaN (nothing counted) as null: the reply is strict JSON.
                print(json.dumps({k: v if v == v else None
                                  for k, v in asdict(traffic).items()}),
                      file=replies, flush=True)
            else:
                print(f"error: unknown command {line.strip()!r}", file=sys.stderr)
        return 0
    finally:
        undeclare()
        session.close()  # type: ignore[no-untyped-call]


class BenchRouter:
    """The bench's side of the router child: its endpoint, the counter's commands, its end.

    ``start`` / ``stop`` are what ``coordinator.bench.probe.WindowProbe`` calls at the
    window's ticks; they write one line to the child and never wait for it."""

    def __init__(self, proc: subprocess.Popen[str], endpoint: str) -> None:
        self.proc = proc
        self.endpoint = endpoint

    @classmethod
    def launch(cls, log_path: Path) -> BenchRouter:
        """Start the child on a free loopback port and wait until it listens."""
        log_path.parent.mkdir(parents=True, exist_ok=True)
        last = ""
        for _ in range(_START_ATTEMPTS):
            endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
            with open(log_path, "a") as log:
                proc = subprocess.Popen(
                    [sys.executable, "-m", ROUTER_MODULE, "--listen", endpoint],
                    stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log, text=True,
                    bufsize=1, env={**os.environ, "PYTHONUNBUFFERED": "1"})
            router = cls(proc, endpoint)
            try:
                line = router._reply()
            except RuntimeError as err:
                last = str(err)
                router.close()
                continue
            if line == _READY_PREFIX + endpoint:
                return router
            last = f"unexpected first line {line!r}"
            router.close()
        raise RuntimeError(f"the bench's router did not start ({last}; see {log_path})")

    def _send(self, line: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()

    def _reply(self) -> str:
        assert self.proc.stdout is not None
        deadline = time.monotonic() + _REPLY_TIMEOUT_S
        while time.monotonic() < deadline:
            ready, _, _ = select.select([self.proc.stdout], [], [], 0.2)
            if ready:
                line = self.proc.stdout.readline()
                if not line:
                    break
                return line.strip()
            if self.proc.poll() is not None:
                break
        raise RuntimeError(f"no reply from the bench's router (exit code {self.proc.poll()})")

    def count(self, run_id: str, n_robots: int, scenario_path: Path) -> None:
        """Count run ``run_id``'s payloads (``n_robots`` robots, the scenario at
        ``scenario_path``: whom its states reach, ``agent.hearing``) until ``report``."""
        self._send(f"count {run_id} {n_robots} {scenario_path}")
        reply = self._reply()
        if reply != "ok":
            raise RuntimeError(f"the bench's router answered {reply!r} to count")

    def start(self) -> None:
        self._send("start")

    def stop(self) -> None:
        self._send("stop")

    def report(self, steps: int) -> Traffic:
        """The counted run's traffic per robot per step (``TrafficCounter.per_robot``)."""
        self._send(f"report {steps}")
        data = json.loads(self._reply())
        return Traffic(**{k: float("nan") if data.get(k) is None else float(data[k])
                          for k in Traffic.__dataclass_fields__})

    def close(self) -> None:
        """End the child: its stdin closed, then SIGTERM, then SIGKILL, each given time."""
        with contextlib.suppress(OSError, ValueError):
            if self.proc.stdin is not None:
                self.proc.stdin.close()
        try:
            self.proc.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self.proc.stdout is not None:
            self.proc.stdout.close()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog=f"python -m {ROUTER_MODULE}",
                                     description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--listen", required=True, help="endpoint, e.g. tcp/127.0.0.1:7447")
    ns = parser.parse_args(argv)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    return serve(ns.listen, sys.stdin, sys.stdout)


if __name__ == "__main__":
    sys.exit(main())
