"""CPU time and peak memory of live processes, from ``/proc`` (Linux): ``/proc/<pid>/stat``
(utime + stime, every thread and the main one) and ``/proc/<pid>/status`` (``VmHWM``)."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

from coordinator.bench.router import ROUTER_MODULE
from protocol.run_options import robot_process_name

CLK_TCK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


@dataclass(frozen=True, slots=True)
class ProcSample:
    cpu_s: float  # user + system, every thread
    main_cpu_s: float  # the main thread only (Python's; the rest is Zenoh's runtime)
    peak_rss_kib: float  # VmHWM


def _stat_cpu_s(stat: str) -> float:
    # Fields after the command name, which is in parentheses and may contain spaces.
    fields = stat[stat.rindex(")") + 2:].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime, stime (fields 14, 15)


def read_proc_sample(pid: int) -> ProcSample | None:
    """CPU time and peak RSS of a live process (None once it is gone)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        main = Path(f"/proc/{pid}/task/{pid}/stat").read_text()
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    hwm = math.nan
    for line in status.splitlines():
        if line.startswith("VmHWM:"):
            hwm = float(line.split()[1])
    return ProcSample(_stat_cpu_s(stat), _stat_cpu_s(main), hwm)


def child_processes(parent: int | None = None) -> dict[str, int]:
    """This process's children by role: ``sim``, ``robot-<i>`` (``robots-<a>-<b>`` hosting
    several), ``router`` (the bench's,
    ``coordinator.bench.router``), from their command lines."""
    parent = os.getpid() if parent is None else parent
    out: dict[str, int] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            argv = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if int(stat[stat.rindex(")") + 2:].split()[1]) != parent:
            continue
        args = [a.decode(errors="replace") for a in argv if a]
        if "-m" in args and "agent" in args and "--id" in args:
            out[robot_process_name(args[args.index("--id") + 1])] = int(entry.name)
        elif "-m" in args and "sim" in args:
            out["sim"] = int(entry.name)
        elif "-m" in args and ROUTER_MODULE in args:
            out["router"] = int(entry.name)
    return out
