"""The run's keys are reachable the ways the README tells a user to subscribe with Zenoh's own
tools: ``safeform/**`` (every run), ``safeform/v1/<run>/**`` (one run) and a wildcard over
runs. With the old ``@v1`` chunk (verbatim in Zenoh 1.x) ``safeform/**`` saw nothing."""

from __future__ import annotations

import queue

import pytest
import zenoh

from protocol import keys
from protocol.codec import Envelope, decode
from protocol.messages import Tick
from protocol.transport import Outbound, client_config, free_tcp_port, router_config

pytestmark = pytest.mark.integration

RUN = "layout"
TIMEOUT_S = 30.0


@pytest.mark.parametrize("key_expr", ["safeform/**", f"safeform/v1/{RUN}/**",
                                      "safeform/v1/*/sim/tick", "safeform/*/*/robot/*/control"])
def test_a_subscriber_the_documented_way_sees_the_runs_messages(key_expr: str) -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    got: queue.Queue[tuple[str, bytes]] = queue.Queue()
    router = zenoh.open(router_config(endpoint))
    try:
        watcher = zenoh.open(client_config(endpoint))
        try:
            sub = watcher.declare_subscriber(
                key_expr, lambda s: got.put((str(s.key_expr), s.payload.to_bytes())))
            publisher = zenoh.open(client_config(endpoint))
            try:
                tick = Tick(step=0, t_s=0.0, n_robots=1, dim=2, p=(0.0, 0.0), v=(0.0, 0.0))
                ticks = publisher.declare_publisher(keys.sim_tick(RUN))
                controls = publisher.declare_publisher(keys.robot_control(RUN, 0))
                out = Outbound("sim", key=None)
                # Subscriptions propagate asynchronously: publish until one arrives (bounded).
                wanted = keys.robot_control(RUN, 0) if "control" in key_expr \
                    else keys.sim_tick(RUN)
                key, payload = "", b""
                for _ in range(int(TIMEOUT_S / 0.1)):
                    ticks.put(out.encode(tick))
                    controls.put(out.encode(tick))
                    try:
                        key, payload = got.get(timeout=0.1)
                    except queue.Empty:
                        continue
                    if key == wanted:
                        break
                assert key == wanted, f"nothing on {wanted} through {key_expr!r}"
                assert key.startswith("safeform/v1/")
                assert isinstance(decode(payload), Envelope)
                ticks.undeclare()  # type: ignore[no-untyped-call]  # the stub lacks -> None
                controls.undeclare()  # type: ignore[no-untyped-call]
            finally:
                publisher.close()  # type: ignore[no-untyped-call]
            sub.undeclare()  # type: ignore[no-untyped-call]
        finally:
            watcher.close()  # type: ignore[no-untyped-call]
    finally:
        router.close()  # type: ignore[no-untyped-call]
