"""The one-hop latency probe: two processes ping-ponging payloads through the run's router with
the same asyncio hand-over as the robots. ``measure_pingpong`` starts both sides as
``python -m coordinator.bench.pingpong``."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np

from coordinator.analysis.numbers import Distribution
from coordinator.bench.results import PingPong
from coordinator.run.launcher import read_json_object
from protocol.transport import ZenohEndpoint, client_config

PINGPONG_SAMPLES = 1000
PINGPONG_WARMUP = 50
PINGPONG_PAYLOAD_BYTES = 200
PINGPONG_GAP_S = 0.001  # between samples, so each is a fresh wake-up as in a real round
PINGPONG_TIMEOUT_S = 60.0


async def measure_pingpong(router: str, samples: int, log_dir: Path) -> PingPong:
    """Start a pong and a ping process on ``router``; the ping writes its samples (ms)."""
    log_dir.mkdir(parents=True, exist_ok=True)
    out = log_dir / "pingpong.json"
    out.unlink(missing_ok=True)
    prefix = f"bench-pingpong-{os.getpid()}"
    procs: list[asyncio.subprocess.Process] = []
    logs = []
    try:
        for role in ("pong", "ping"):
            log = open(log_dir / f"pingpong-{role}.log", "wb")  # noqa: SIM115 - closed below
            logs.append(log)
            procs.append(await asyncio.create_subprocess_exec(
                sys.executable, "-m", "coordinator.bench.pingpong", "pingpong", "--role", role,
                "--connect", router, "--prefix", prefix, "--samples", str(samples),
                "--out", str(out), stdin=asyncio.subprocess.DEVNULL, stdout=log,
                stderr=asyncio.subprocess.STDOUT))
        await asyncio.wait_for(procs[1].wait(), PINGPONG_TIMEOUT_S)
    finally:
        for proc in procs:
            if proc.returncode is None:
                with contextlib.suppress(ProcessLookupError):
                    proc.send_signal(signal.SIGTERM)
                try:
                    await asyncio.wait_for(proc.wait(), 5.0)
                except TimeoutError:
                    proc.kill()
                    await proc.wait()
        for log in logs:
            log.close()
    data = read_json_object(out) or {}
    rtt = np.asarray(data.get("rtt_ms", []), dtype=np.float64)
    if rtt.size == 0:
        raise RuntimeError(f"ping-pong measured nothing; see {log_dir}/pingpong-*.log")
    return PingPong(int(rtt.size), int(data.get("payload_bytes", PINGPONG_PAYLOAD_BYTES)),
                    Distribution.of(rtt / 2.0))


async def _pingpong(role: str, connect: str, prefix: str, samples: int, out: Path) -> int:
    """One side of the latency probe. Both sides use ``ZenohEndpoint`` (Zenoh thread ->
    ``call_soon_threadsafe`` -> handler on the loop), exactly the path a robot's ADMM message
    takes, so the measured hop is the floor of one ADMM exchange."""
    loop = asyncio.get_running_loop()
    endpoint = ZenohEndpoint.open(client_config(connect), loop)
    try:
        ping_key, pong_key = f"{prefix}/ping", f"{prefix}/pong"
        if role == "pong":
            pub = endpoint.publisher(pong_key)
            done = asyncio.Event()

            def echo(payload: bytes) -> None:
                if payload == b"stop":
                    done.set()
                pub.put(payload)

            endpoint.subscribe(ping_key, echo)
            endpoint.declare_token(f"{prefix}/@alive/pong")
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(done.wait(), PINGPONG_TIMEOUT_S)
            return 0
        pub = endpoint.publisher(ping_key)
        replies: asyncio.Queue[float] = asyncio.Queue()
        endpoint.subscribe(pong_key, lambda _payload: replies.put_nowait(time.perf_counter()))
        ready = asyncio.Event()
        endpoint.watch_liveliness(f"{prefix}/@alive/*",
                                  lambda _key, alive: ready.set() if alive else None)
        await asyncio.wait_for(ready.wait(), PINGPONG_TIMEOUT_S)
        payload = bytes(PINGPONG_PAYLOAD_BYTES)
        # The pong's subscription may be routed a moment after its token: retry until the
        # first echo comes back.
        while True:
            pub.put(payload)
            try:
                await asyncio.wait_for(replies.get(), 0.2)
                break
            except TimeoutError:
                continue
        rtt_ms: list[float] = []
        for i in range(PINGPONG_WARMUP + samples):
            t0 = time.perf_counter()
            pub.put(payload)
            t1 = await asyncio.wait_for(replies.get(), 5.0)
            if i >= PINGPONG_WARMUP:
                rtt_ms.append((t1 - t0) * 1e3)
            await asyncio.sleep(PINGPONG_GAP_S)
        pub.put(b"stop")
        out.write_text(json.dumps({"rtt_ms": rtt_ms, "payload_bytes": len(payload)}) + "\n")
        await asyncio.sleep(0.05)  # let the stop go out before the session closes
        return 0
    finally:
        endpoint.close()


def _child_main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m coordinator.bench.pingpong")
    sub = parser.add_subparsers(dest="command", required=True)
    pp = sub.add_parser("pingpong", help="one side of the one-hop latency probe")
    pp.add_argument("--role", choices=("ping", "pong"), required=True)
    pp.add_argument("--connect", required=True)
    pp.add_argument("--prefix", required=True)
    pp.add_argument("--samples", type=int, default=PINGPONG_SAMPLES)
    pp.add_argument("--out", type=Path, required=True)
    ns = parser.parse_args(argv)
    return asyncio.run(_pingpong(ns.role, ns.connect, ns.prefix, ns.samples, ns.out))


if __name__ == "__main__":
    sys.exit(_child_main(sys.argv[1:]))
