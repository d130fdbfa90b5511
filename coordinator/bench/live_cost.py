"""What ``--live`` costs the coordinator: the recorder's CPU time for the same in-memory run
replayed into it (as fast as it goes) without a live view, with one nobody watches, and with
one client subscribed to every channel it shows; and the view's own cost per message handed
to it (``publish``), without and with that client, which the replays' noise can hide.

The recorder is the coordinator's only part a live view touches (it hands the view the bytes
it writes), so its CPU time, the SDK's server threads included (``time.process_time`` counts
every thread of the process), is what ``--live`` can add. The client is a process of its own
(``python -m coordinator.bench.live_cost --client URL``, on the ``websockets`` package of the
dev extra), so its CPU is not counted.

    python -m coordinator.bench.live_cost scenarios/goal_swap_20.toml --steps 400 --repeats 5

``--processes`` measures a whole ``safeform run`` instead (real processes, lock-step as the
scenario says): the coordinator process's CPU time (every thread, from ``/proc``) without
``--live``, with it and no client, and with one client.

    python -m coordinator.bench.live_cost scenarios/goal_swap_20.toml --processes \
        --duration-s 10 --repeats 2
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from coordinator.record.live import SUBPROTOCOL, LiveView
from coordinator.record.writer import live_channels
from coordinator.reference.inmemory import RunRecord, run_inmemory
from coordinator.reference.replay import record_inmemory
from protocol.scenario import load_scenario

CLIENT_TIMEOUT_S = 60.0
PUBLISH_CALLS = 2000


def _replay_cpu_s(record: RunRecord, out: Path, live: LiveView | None, scene_hz: float
                  ) -> float:
    cpu0 = time.process_time()
    record_inmemory(record, out, run_id="live-cost", live=live, scene_hz=scene_hz,
                    central_steps=0)
    return time.process_time() - cpu0


def _wait_until_listened(view: LiveView, topics: list[str]) -> None:
    deadline = time.monotonic() + CLIENT_TIMEOUT_S
    while not all(view.listened(t) for t in topics):
        if time.monotonic() > deadline:
            raise TimeoutError(f"the client did not subscribe to {topics} within "
                               f"{CLIENT_TIMEOUT_S} s")
        time.sleep(0.01)


def _publish_cost_us(view: LiveView, topic: str, data: bytes, calls: int) -> float:
    """CPU microseconds per ``publish`` of ``data`` on ``topic``."""
    schema = dict(live_channels(0))[topic]
    cpu0 = time.process_time()
    for k in range(calls):
        view.publish(topic, schema, data, k)
    return (time.process_time() - cpu0) / calls * 1e6


def _scene_bytes(run_dir: Path) -> bytes:
    from mcap.reader import make_reader

    with open(run_dir / "run.mcap", "rb") as f:
        for _, _, message in make_reader(f).iter_messages(topics=["/viz/scene"]):
            data: bytes = message.data
    return data


def measure(scenario_path: Path, steps: int | None, repeats: int, scene_hz: float | None
            ) -> dict[str, list[float]]:
    """CPU seconds of each replay, per setting (``none``, ``live_no_client``,
    ``live_one_client``)."""
    scenario = load_scenario(scenario_path)
    record = run_inmemory(scenario, steps=steps)
    hz = scene_hz if scene_hz is not None else 1.0 / scenario.dt_s
    channels = live_channels(scenario.n_robots)
    topics = [t for t, _ in channels]
    out: dict[str, list[float]] = {"none": [], "live_no_client": [], "live_one_client": [],
                                   "publish_us_no_client": [], "publish_us_one_client": []}
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(repeats):
            out["none"].append(_replay_cpu_s(record, Path(tmp) / f"none{k}", None, hz))
            scene = _scene_bytes(Path(tmp) / f"none{k}")
            with LiveView(0, channels=channels) as view:
                out["live_no_client"].append(
                    _replay_cpu_s(record, Path(tmp) / f"idle{k}", view, hz))
                out["publish_us_no_client"].append(
                    _publish_cost_us(view, "/viz/scene", scene, PUBLISH_CALLS))
            with LiveView(0, channels=channels) as view:
                client = subprocess.Popen(
                    [sys.executable, "-m", "coordinator.bench.live_cost", "--client",
                     view.url, *topics], stdout=subprocess.PIPE, text=True)
                try:
                    _wait_until_listened(view, topics)
                    out["live_one_client"].append(
                        _replay_cpu_s(record, Path(tmp) / f"client{k}", view, hz))
                    out["publish_us_one_client"].append(
                        _publish_cost_us(view, "/viz/scene", scene, PUBLISH_CALLS))
                finally:
                    view.close()  # the client's connection ends with the server
                    client.wait(CLIENT_TIMEOUT_S)
    return out


def _coordinator_cpu_s(scenario_path: Path, out: Path, live: bool, client: bool) -> float:
    """CPU seconds of one ``safeform run`` coordinator (sampled until it exits)."""
    import re

    from coordinator.bench.proc import read_proc_sample

    argv = [sys.executable, "-m", "coordinator", "run", str(scenario_path), "--no-report",
            "--central-steps", "0", "--out", str(out), *(["--live", "0"] if live else [])]
    coord = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    watcher: subprocess.Popen[str] | None = None
    cpu_s = 0.0
    try:
        assert coord.stdout is not None
        if client:
            for line in coord.stdout:
                found = re.search(r"live view: (ws://\S+)", line)
                if found:
                    topics = [t for t, _ in live_channels(load_scenario(scenario_path)
                                                          .n_robots)]
                    watcher = subprocess.Popen(
                        [sys.executable, "-m", "coordinator.bench.live_cost", "--client",
                         found.group(1), *topics], stdout=subprocess.PIPE, text=True)
                    break
        drain = threading.Thread(target=coord.stdout.read, daemon=True)
        drain.start()
        while coord.poll() is None:
            sample = read_proc_sample(coord.pid)
            if sample is not None:
                cpu_s = sample.cpu_s
            time.sleep(0.02)
    finally:
        if coord.poll() is None:
            coord.kill()
        coord.wait()
        if watcher is not None:
            watcher.wait(CLIENT_TIMEOUT_S)
    return cpu_s


def measure_processes(scenario_path: Path, repeats: int, duration_s: float | None
                      ) -> dict[str, list[float]]:
    """Coordinator CPU seconds of each run, per setting (the scenario cut to
    ``duration_s`` of sim time if given)."""
    from protocol.scenario_toml import with_duration

    out: dict[str, list[float]] = {"run": [], "run_live_no_client": [],
                                   "run_live_one_client": []}
    with tempfile.TemporaryDirectory() as tmp:
        if duration_s is not None:
            scenario_path = with_duration(scenario_path, duration_s, Path(tmp) / "cut.toml")
        for k in range(repeats):
            for name, live, client in (("run", False, False),
                                       ("run_live_no_client", True, False),
                                       ("run_live_one_client", True, True)):
                out[name].append(_coordinator_cpu_s(scenario_path, Path(tmp) / f"{name}{k}",
                                                    live, client))
    return out


async def _client(url: str, topics: list[str]) -> int:
    """Subscribe to ``topics`` and count the messages until the server closes."""
    import websockets  # the dev extra: only this client needs it

    received = 0
    async with websockets.connect(url, subprotocols=[SUBPROTOCOL]) as ws:  # type: ignore[list-item]
        channels: dict[str, int] = {}
        while not all(t in channels for t in topics):
            msg = json.loads(await ws.recv())
            if msg["op"] == "advertise":
                channels.update({c["topic"]: c["id"] for c in msg["channels"]})
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": i, "channelId": channels[t]} for i, t in enumerate(topics)]}))
        try:
            async for raw in ws:
                received += isinstance(raw, bytes)
        except websockets.ConnectionClosed:
            pass
    return received


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenario", type=Path, nargs="?")
    parser.add_argument("--steps", type=int, default=None)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--scene-hz", type=float, default=None,
                        help="default: every tick (1/dt), the most a view is sent")
    parser.add_argument("--processes", action="store_true",
                        help="measure whole safeform runs (the coordinator process)")
    parser.add_argument("--duration-s", type=float, default=None,
                        help="with --processes: cut the scenario to this much sim time")
    parser.add_argument("--client", nargs="+", metavar=("URL", "TOPIC"),
                        help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.client:
        print(asyncio.run(_client(args.client[0], args.client[1:])))
        return 0
    if args.scenario is None:
        parser.error("a scenario is needed")
    result = measure_processes(args.scenario, args.repeats, args.duration_s) \
        if args.processes \
        else measure(args.scenario, args.steps, args.repeats, args.scene_hz)
    for name, values in result.items():
        unit = ("us per scene message" if name.startswith("publish") else
                "s coordinator CPU" if args.processes else "s recorder CPU")
        print(f"{name:22s} min {min(values):.3f} median {statistics.median(values):.3f} "
              f"{unit} (runs: {', '.join(f'{v:.3f}' for v in values)})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
