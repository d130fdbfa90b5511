"""The hand-over from Zenoh's threads to the loop (``LoopFeed``): every call runs once, in
arrival order, with one loop wake-up per burst; a raising handler does not stop the others;
a flood does not hold the loop; nothing runs after close."""

from __future__ import annotations

import asyncio
import threading
from typing import Any

import pytest

from protocol.transport import LoopFeed


class CountingLoop:
    """The running loop, counting ``call_soon_threadsafe`` (the wake-ups)."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop
        self.wakeups = 0

    def call_soon_threadsafe(self, *args: Any) -> Any:
        self.wakeups += 1
        return self._loop.call_soon_threadsafe(*args)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._loop, name)


async def _until(predicate: Any, timeout_s: float = 10.0) -> None:
    async with asyncio.timeout(timeout_s):
        while not predicate():
            await asyncio.sleep(0.001)


@pytest.mark.asyncio
async def test_a_burst_is_one_wakeup_and_runs_in_order() -> None:
    loop = CountingLoop(asyncio.get_running_loop())
    feed = LoopFeed(loop)  # type: ignore[arg-type]  # the real loop, counted
    seen: list[int] = []
    def burst() -> None:
        for k in range(50):
            feed.push(seen.append, k)

    thread = threading.Thread(target=burst)
    thread.start()
    thread.join()
    assert seen == []  # nothing runs on the Zenoh thread
    await _until(lambda: len(seen) == 50)
    assert seen == list(range(50))
    assert loop.wakeups == 1
    # The next burst wakes the loop again, once.
    for k in range(50, 60):
        feed.push(seen.append, k)
    await _until(lambda: len(seen) == 60)
    assert seen == list(range(60)) and loop.wakeups == 2


@pytest.mark.asyncio
async def test_several_threads_keep_each_ones_order_and_lose_nothing() -> None:
    feed = LoopFeed(asyncio.get_running_loop())
    seen: list[tuple[int, int]] = []

    def producer(t: int) -> None:
        for k in range(2000):
            feed.push(lambda item: seen.append(item), (t, k))

    threads = [threading.Thread(target=producer, args=(t,)) for t in range(4)]
    for thread in threads:
        thread.start()
    await _until(lambda: len(seen) == 8000)
    for thread in threads:
        thread.join()
    for t in range(4):
        assert [k for u, k in seen if u == t] == list(range(2000))
    await asyncio.sleep(0.01)
    assert len(seen) == 8000  # and nothing twice


@pytest.mark.asyncio
async def test_a_raising_handler_is_reported_and_the_rest_still_run() -> None:
    loop = asyncio.get_running_loop()
    reported: list[dict[str, Any]] = []
    loop.set_exception_handler(lambda _loop, context: reported.append(context))
    try:
        feed = LoopFeed(loop)
        seen: list[int] = []

        def boom(_k: int) -> None:
            raise ValueError("bad sample")

        feed.push(seen.append, 1)
        feed.push(boom, 2)
        feed.push(seen.append, 3)
        await _until(lambda: len(seen) == 2)
        assert seen == [1, 3]
        assert len(reported) == 1 and isinstance(reported[0]["exception"], ValueError)
    finally:
        loop.set_exception_handler(None)


@pytest.mark.asyncio
async def test_a_flood_lets_the_loop_run_between_drains() -> None:
    loop = asyncio.get_running_loop()
    feed = LoopFeed(loop)
    calls = [0]
    ticks = [0]

    def handler() -> None:
        calls[0] += 1
        if calls[0] < 3000:  # every call brings the next: the deque is never empty
            feed.push(handler)

    async def other_work() -> None:
        while calls[0] < 3000:
            ticks[0] += 1
            await asyncio.sleep(0)

    feed.push(handler)
    await asyncio.wait_for(other_work(), 20.0)
    # Every drain runs only what was queued when it started, so the loop got a turn after
    # each (a drain that ran until the deque was empty would have run all 3000 in one).
    assert ticks[0] > 1000


@pytest.mark.asyncio
async def test_nothing_runs_after_close() -> None:
    feed = LoopFeed(asyncio.get_running_loop())
    seen: list[int] = []
    feed.push(seen.append, 1)
    feed.close()
    feed.push(seen.append, 2)
    await asyncio.sleep(0.01)
    assert seen == []
