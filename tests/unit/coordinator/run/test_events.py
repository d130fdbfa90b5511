"""Every event line the launcher, the monitor and the network faults write is read back as
its kind and process (``coordinator.run.events``): the API's events and ``assert_rejoined``
depend on it."""

from __future__ import annotations

import pytest

from coordinator.run.events import classify_event, event_step


@pytest.mark.parametrize(("text", "kind", "process", "step"), [
    ("started sim (pid 10), robot-0 (pid 11); router tcp/127.0.0.1:1", "started", None, None),
    ("robot-2 crashed (killed by SIGKILL) at step 24; restarting it", "crash", "robot-2", 24),
    ("sim crashed (exit code 1) at step 3", "crash", "sim", 3),
    ("robots-0-4 crashed (killed by SIGKILL) at step 9; the run goes on without it", "crash",
     "robots-0-4", 9),
    ("robot-3 is hung (token gone, process running): killing it to restart it", "hang",
     "robot-3", None),
    ("restarted robot-2 (pid 99)", "restart", "robot-2", None),
    ("partition: robot-1's link is down at step 60 for 1 s", "partition", "robot-1", 60),
    ("partition: robot-1's link is up again at step 90", "partition_end", "robot-1", 90),
    ("router killed at step 12 (a planned restart)", "router_restart", None, 12),
    ("robot 4 joined", "joined", "robot-4", None),
    ("robot 2 left at step 24 (liveliness token gone: lost)", "lost", "robot-2", 24),
    ("sim 0 left at step 7 (liveliness token gone: lost)", "lost", "sim", 7),
    ("all 5 robots and the sim are up", "info", None, None),
])
def test_an_event_line_is_read_as_what_it_says(text: str, kind: str, process: str | None,
                                               step: int | None) -> None:
    assert classify_event(text) == (kind, process)
    assert event_step(text) == step
