"""The debugging path that records every ADMM message (``safeform run --record-admm``).

Off by default: the coordinator then does not even subscribe to the ADMM keys, and the record's
per-step ADMM figures come from the robots' telemetry (``coordinator.record.reader``). When on,
``AdmmMessageLog`` is the one place that knows the ADMM message's shape: it aggregates the
messages each robot sent in a step (count, destinations, last round, flags, receive times)
into one ``safeform.AdmmStep`` message on ``.../robot/<i>/admm``, because the raw traffic is
O(rounds x neighbours) a step and would dominate the file. It takes the per-partner rounds
(``ShareRound``) the monitor unpacks from each ``ShareBundle`` publication, so ``messages``
counts entries, one per round and partner. The aggregate of step k is written
once tick k+2 arrives (or at the end); a message of a step already written is counted late.

Only ``on_message`` reads the message; when the wire's ADMM message changes, it is the one
function to adapt.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from protocol.messages import ShareRound

# write(step, robot, payload, log_time_ns): the recorder's channel writer for one aggregate.
AggregateWriter = Callable[[int, int, dict[str, Any], int], None]


@dataclass
class _Aggregate:
    first_recv_ns: int
    last_recv_ns: int
    messages: int = 0
    neighbours: set[int] = field(default_factory=set)
    max_round: int = -1
    settled: bool = False
    done_messages: int = 0


class AdmmMessageLog:
    """Per-step aggregates of the ADMM messages the coordinator received (not thread-safe:
    the recorder calls it under its lock)."""

    def __init__(self, n_robots: int, write: AggregateWriter) -> None:
        self._n = n_robots
        self._write = write
        self._pending: dict[tuple[int, int], _Aggregate] = {}
        self._flushed_below = 0  # aggregates of steps below this are written
        self.written: dict[tuple[int, int], dict[str, Any]] = {}  # (step, robot) -> payload
        self.late = 0  # messages of a step whose aggregate was already written
        self._step_messages: dict[int, int] = {}  # step -> messages counted (any robot)

    def on_message(self, msg: ShareRound, t_recv_ns: int) -> str | None:
        """Count one message; returns why it was not counted (None: counted)."""
        if msg.src >= self._n or msg.dst >= self._n:
            return f"ADMM message {msg.src} -> {msg.dst}: no such robot"
        if msg.step < self._flushed_below:
            self.late += 1
            return None
        agg = self._pending.get((msg.step, msg.src))
        if agg is None:
            agg = self._pending[(msg.step, msg.src)] = _Aggregate(t_recv_ns, t_recv_ns)
        agg.messages += 1
        self._step_messages[msg.step] = self._step_messages.get(msg.step, 0) + 1
        agg.neighbours.add(msg.dst)
        agg.max_round = max(agg.max_round, msg.round)
        agg.settled = agg.settled or msg.settled
        agg.done_messages += int(msg.done)
        agg.first_recv_ns = min(agg.first_recv_ns, t_recv_ns)
        agg.last_recv_ns = max(agg.last_recv_ns, t_recv_ns)
        return None

    def messages_of_step(self, step: int) -> int:
        """ADMM messages counted so far in ``step`` (for the live metrics); a running count,
        so the metrics of a long run do not rescan every aggregate."""
        return self._step_messages.get(step, 0)

    def flush(self, below: int | None) -> None:
        """Write the aggregates of every step below ``below`` (None: all of them)."""
        for key in sorted(k for k in self._pending if below is None or k[0] < below):
            agg = self._pending.pop(key)
            payload: dict[str, Any] = {
                "step": key[0], "robot": key[1], "messages": agg.messages,
                "neighbours": sorted(agg.neighbours), "max_round": agg.max_round,
                "settled": agg.settled, "done_messages": agg.done_messages,
                "first_recv_ns": agg.first_recv_ns, "last_recv_ns": agg.last_recv_ns}
            self.written[key] = payload
            self._write(key[0], key[1], payload, agg.first_recv_ns)
        if below is None:
            below = max([k[0] + 1 for k in self.written] + [self._flushed_below])
        self._flushed_below = max(self._flushed_below, below)
