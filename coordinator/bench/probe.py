"""The measured window of a bench run: ``/proc`` samples and the traffic counter, started and
stopped on the run's own ticks by a recorder that also records the run as usual."""

from __future__ import annotations

import os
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
    the few files of each process it measures)."""

    def __init__(self, first: int, last: int, traffic: CountedWindow,
                 every: int = 10) -> None:
        self.first, self.last, self.every = first, last, every
        self.traffic = traffic
        self.start: dict[str, ProcSample] = {}
        self.latest: dict[str, tuple[int, ProcSample]] = {}
        self._seen: set[int] = set()
        self._pids: dict[str, int] | None = None

    def _sample(self) -> dict[str, ProcSample]:
        if self._pids is None:
            self._pids = {**child_processes(), "coordinator": os.getpid()}
        out: dict[str, ProcSample] = {}
        for name, pid in self._pids.items():
            sample = read_proc_sample(pid)
            if sample is not None:
                out[name] = sample
        return out

    def on_tick(self, step: int) -> None:
        if step in self._seen or step < self.first or step > self.last:
            return  # a re-published tick, or outside the window
        self._seen.add(step)
        if step == self.first:
            self.start = self._sample()
            self.traffic.start()
            return
        if step == self.last:
            self.traffic.stop()
        elif (step - self.first) % self.every:
            return
        for name, sample in self._sample().items():
            self.latest[name] = (step, sample)

    def usage(self) -> dict[str, ProcessUse]:
        """Per process: CPU time per step over its sampled window, and its peak RSS."""
        out: dict[str, ProcessUse] = {}
        for name, (step, end) in self.latest.items():
            start = self.start.get(name)
            if start is not None and step > self.first:
                steps = step - self.first
                out[name] = ProcessUse((end.cpu_s - start.cpu_s) / steps,
                                       (end.main_cpu_s - start.main_cpu_s) / steps,
                                       end.peak_rss_kib / 1024.0)
        return out


class BenchRecorder(RunRecorder):
    """``RunRecorder`` that also drives the window probe from its ticks."""

    probe: WindowProbe | None = None

    def on_tick(self, tick: Tick, t_recv_ns: int) -> None:
        super().on_tick(tick, t_recv_ns)
        if self.probe is not None:
            self.probe.on_tick(tick.step)
