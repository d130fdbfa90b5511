"""What an event line of a run's record (``/run/events``) is about: its kind (a crash, a
restart, a partition, ...) and the process it names. The lines are the launcher's, the
monitor's and the network faults' (``coordinator.run.launcher``, ``.monitor``,
``.netfaults``); ``tests/unit/coordinator/run/test_events.py`` holds one of each."""

from __future__ import annotations

import re
from typing import Literal

EventKind = Literal["started", "joined", "lost", "crash", "hang", "restart", "partition",
                    "partition_end", "router_restart", "info"]
# The kinds that take a process away from the run, as a sentence names them.
LOSS_KINDS: dict[EventKind, str] = {"crash": "crash", "hang": "hang", "lost": "loss",
                                    "partition": "partition"}

# A process as the launcher names it: the sim, one robot's, or one hosting several
# (``protocol.run_options.robot_process_name``).
_PROCESS = r"robot-\d+|robots-\d+-\d+|sim"
# The launcher's, the monitor's and the network faults' event lines, by kind.
_EVENT_PATTERNS: tuple[tuple[str, EventKind], ...] = (
    (r"^started sim \(pid", "started"),
    (rf"^(?P<p>{_PROCESS}) crashed", "crash"),
    (r"^(?P<p>robot-\d+|sim) is hung", "hang"),
    (r"^restarted (?P<p>robot-\d+|sim)", "restart"),
    (r"^partition: (?P<p>robot-\d+)'s link is down", "partition"),
    (r"^partition: (?P<p>robot-\d+)'s link is up", "partition_end"),
    (r"^router (killed|started again)", "router_restart"),
    (r"^(?P<r>robot|sim) (?P<i>\d+) joined", "joined"),
    (r"^(?P<r>robot|sim) (?P<i>\d+) left at step", "lost"),
)
_EVENT_KINDS = tuple((re.compile(pattern), kind) for pattern, kind in _EVENT_PATTERNS)


def classify_event(text: str) -> tuple[EventKind, str | None]:
    """The kind of an event line and the process it is about."""
    for pattern, kind in _EVENT_KINDS:
        match = pattern.search(text)
        if match is None:
            continue
        groups = match.groupdict()
        if groups.get("p"):
            return kind, groups["p"]
        if groups.get("r"):
            return kind, "sim" if groups["r"] == "sim" else f"robot-{groups['i']}"
        return kind, None
    return "info", None


_AT_STEP = re.compile(r"at step (\d+)")


def event_step(text: str) -> int | None:
    """The step an event line names (``... at step 24 ...``), if any."""
    match = _AT_STEP.search(text)
    return None if match is None else int(match.group(1))


_STARTED = re.compile(r"^started (.*); router ")
_PID = re.compile(r"([\w-]+) \(pid (\d+)\)")
_RESTARTED = re.compile(r"^restarted (robot-\d+|sim) \(pid (\d+)\)")


def started_pids(text: str) -> dict[str, int]:
    """The processes and pids a ``started sim (pid N), robot-0 (pid M), ...`` line names, or
    a ``restarted robot-2 (pid N)`` line (empty: neither)."""
    match = _STARTED.search(text)
    if match is not None:
        return {name: int(pid) for name, pid in _PID.findall(match.group(1))}
    again = _RESTARTED.search(text)
    return {} if again is None else {again.group(1): int(again.group(2))}
