"""What docs/ARCHITECTURE.md ("Robots it cannot hear") and ``agent.step`` rest on about
zenoh-python: it calls each subscriber, the liveliness watch too, on a Python thread of its
own, so nothing orders a presence token with the ticks a robot receives, and a robot must
date a token by its step, never by when it arrived. Should zenoh-python ever call them on one
thread in order, this fails, and those texts must change with it."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import pytest
import zenoh

from protocol.transport import client_config, free_tcp_port, router_config

pytestmark = pytest.mark.integration

TIMEOUT_S = 30.0


def test_each_subscriber_and_the_liveliness_watch_is_called_on_a_thread_of_its_own() -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    threads: dict[str, set[int]] = {"tick": set(), "state": set(), "token": set()}
    lock = threading.Lock()

    def on(name: str) -> Callable[[zenoh.Sample], None]:
        def record(_: zenoh.Sample) -> None:
            with lock:
                threads[name].add(threading.get_ident())
        return record

    router = zenoh.open(router_config(endpoint))
    try:
        robot = zenoh.open(client_config(endpoint))
        try:
            subscribers = [
                robot.declare_subscriber("threads/tick", on("tick")),
                robot.declare_subscriber("threads/state", on("state")),
                robot.liveliness().declare_subscriber("threads/token/**", on("token")),
            ]
            other = zenoh.open(client_config(endpoint))
            try:
                tokens: list[zenoh.LivelinessToken] = []
                deadline = time.monotonic() + TIMEOUT_S
                # Declarations propagate asynchronously: publish until every callback ran.
                while time.monotonic() < deadline:
                    tokens.append(other.liveliness().declare_token(
                        f"threads/token/{len(tokens)}"))
                    other.put("threads/tick", b"t")
                    other.put("threads/state", b"s")
                    time.sleep(0.05)
                    with lock:
                        if all(threads.values()):
                            break
                for token in tokens:
                    token.undeclare()  # type: ignore[no-untyped-call]  # the stub lacks -> None
            finally:
                other.close()  # type: ignore[no-untyped-call]
            for sub in subscribers:
                sub.undeclare()  # type: ignore[no-untyped-call]
        finally:
            robot.close()  # type: ignore[no-untyped-call]
    finally:
        router.close()  # type: ignore[no-untyped-call]
    with lock:
        assert all(threads.values()), f"a callback never ran: {threads}"
        seen = {name: next(iter(ids)) for name, ids in threads.items()}
        assert all(len(ids) == 1 for ids in threads.values()), threads
    assert len(set(seen.values())) == 3, f"callbacks share a thread: {seen}"
    assert threading.get_ident() not in seen.values()
