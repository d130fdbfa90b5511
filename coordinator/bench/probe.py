"""The measured window of a bench run: ``/proc`` samples and the traffic counter, started and
stopped on the run's own ticks by a recorder that also records the run as usual."""

from __future__ import annotations

import os
import time
from typing import Protocol

from coordinator.bench.proc import ProcSample, child_processes, read_proc_sample
from coordinator.bench.results import ProcessUse
from coordinator.record.writer import RunRecorder
from protocol.messages import Tick


class CountedWindow(Protocol):
    """What counts the window's payloads (``coordinator.bench.router.BenchRouter``, or a
    ``TrafficCounter`` in the same process)."""

    def start(self) -> None: ...
    def stop(self) -> None: ...


class WindowProbe:
    """Marks the measured window on the run's own ticks. At tick ``first`` it samples every
    child's /proc and starts the traffic counter; after that it samples again every
    ``every`` ticks and at tick ``last``, where it stops the counter. Each process's use is
    taken from its last sample: a run that falls behind may see its children leave before
    the coordinator gets round to tick ``last``. The processes are found once, at tick
    ``first`` (a scan of ``/proc``, which costs the coordinator's thread more than reading
    the few files of each process it measures).

    The probe runs on the coordinator's main thread, and reading ``/proc`` is not part of a
    run: the thread time the probe spends between the coordinator's own first and latest
    readings is taken off the coordinator's CPU (all of it and its main thread's)."""

    def __init__(self, first: int, last: int, traffic: CountedWindow,
                 every: int = 10) -> None:
        self.first, self.last, self.every = first, last, every
        self.traffic = traffic
        self.start: dict[str, ProcSample] = {}
        self.latest: dict[str, tuple[int, ProcSample]] = {}
        self._seen: set[int] = set()
        self._children: dict[str, int] | None = None
        # The probe's own thread time so far, and what it was when the coordinator's /proc
        # was read: in the newest sample, in the window's first one, and in the sample
        # ``latest`` keeps for the coordinator.
        self._probe_cpu_s = 0.0
        self._probe_at_read_s = 0.0
        self._probe_at_start_s = 0.0
        self._probe_at_latest_s = 0.0

    def _sample(self) -> dict[str, ProcSample]:
        t0 = time.thread_time()
        if self._children is None:
            self._children = child_processes()
        out: dict[str, ProcSample] = {}
        own = read_proc_sample(os.getpid())
        if own is not None:
            out["coordinator"] = own
        self._probe_at_read_s = self._probe_cpu_s + (time.thread_time() - t0)
        for name, pid in self._children.items():
            sample = read_proc_sample(pid)
            if sample is not None:
                out[name] = sample
        self._probe_cpu_s += time.thread_time() - t0
        return out

    def on_tick(self, step: int) -> None:
        if step in self._seen or step < self.first or step > self.last:
            return  # a re-published tick, or outside the window
        self._seen.add(step)
        if step == self.first:
            self.start = self._sample()
            self._probe_at_start_s = self._probe_at_read_s
            self.traffic.start()
            return
        if step == self.last:
            self.traffic.stop()
        elif (step - self.first) % self.every:
            return
        for name, sample in self._sample().items():
            self.latest[name] = (step, sample)
            if name == "coordinator":
                self._probe_at_latest_s = self._probe_at_read_s

    def usage(self) -> dict[str, ProcessUse]:
        """Per process: CPU time per step over its sampled window, and its peak RSS."""
        out: dict[str, ProcessUse] = {}
        for name, (step, end) in self.latest.items():
            start = self.start.get(name)
            if start is not None and step > self.first:
                steps = step - self.first
                probe_s = self._probe_at_latest_s - self._probe_at_start_s \
                    if name == "coordinator" else 0.0
                out[name] = ProcessUse((end.cpu_s - start.cpu_s - probe_s) / steps,
                                       (end.main_cpu_s - start.main_cpu_s - probe_s) / steps,
                                       end.peak_rss_kib / 1024.0)
        return out


class BenchRecorder(RunRecorder):
    """``RunRecorder`` that also drives the window probe from its ticks."""

    probe: WindowProbe | None = None

    def on_tick(self, tick: Tick, t_recv_ns: int) -> None:
        super().on_tick(tick, t_recv_ns)
        if self.probe is not None:
            self.probe.on_tick(tick.step)
