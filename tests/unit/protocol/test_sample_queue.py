"""The coordinator's bounded intake: a flood from Zenoh's threads costs bounded memory and
bounded work per loop iteration, and what it could not hold is counted."""

from __future__ import annotations

import asyncio
import threading

import pytest

from protocol.transport import SampleQueue


@pytest.mark.asyncio
async def test_a_flood_is_bounded_counted_and_drained_in_batches() -> None:
    loop = asyncio.get_running_loop()
    queue = SampleQueue(loop, capacity=1000)
    seen: list[int] = []
    batches: list[int] = []
    current = [0]

    def handler(_key: str, payload: bytes, _t_ns: int) -> None:
        seen.append(int(payload))
        current[0] += 1

    # 5,000 samples from another thread, as Zenoh delivers them, while nothing drains.
    def flood() -> None:
        for k in range(5000):
            queue.put(("k", str(k).encode(), k))

    thread = threading.Thread(target=flood)
    thread.start()
    thread.join(timeout=30.0)
    assert not thread.is_alive()
    assert len(queue) == 1000 and queue.overflow == 4000

    ticks = 0

    async def other_work() -> None:
        # Runs between batches: the loop is never held for the whole backlog.
        nonlocal ticks
        while len(seen) < 1000:
            ticks += 1
            batches.append(current[0])
            current[0] = 0
            await asyncio.sleep(0)

    drain = asyncio.create_task(queue.drain(handler, batch=100))
    try:
        await asyncio.wait_for(other_work(), 10.0)
    finally:
        drain.cancel()
        with pytest.raises(asyncio.CancelledError):
            await drain
    assert seen == list(range(1000))  # the oldest kept, in order
    # 10 batches of 100: the other task ran between each of them (and before the first).
    assert ticks >= 9 and max(batches) <= 100
    assert queue.close() == 0 and queue.overflow == 4000


@pytest.mark.asyncio
async def test_close_counts_what_was_left_unread_and_takes_nothing_more() -> None:
    queue = SampleQueue(asyncio.get_running_loop(), capacity=10)
    for k in range(3):
        queue.put(("k", b"x", k))
    assert queue.close() == 3 and queue.overflow == 3
    queue.put(("k", b"x", 4))
    assert len(queue) == 0 and queue.overflow == 3
