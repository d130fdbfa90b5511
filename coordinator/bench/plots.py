"""``bench.png``: step time and per-robot cost against the number of robots."""

from __future__ import annotations

from pathlib import Path

from coordinator.analysis.figures import new_figure, save_png
from coordinator.bench.results import BenchReport

PLOT_SIZE_IN = (11.0, 4.2)
PLOT_DPI = 110


def plot(report: BenchReport, path: Path) -> None:
    """Step time (median, p99) and per-robot cost (CPU, bytes) against N."""
    fig = new_figure(PLOT_DPI, PLOT_SIZE_IN)
    ax_t, ax_c = fig.subplots(1, 2)
    # The 5-robot ring reference is a second point at N=5 of another workload: the lines
    # follow the bench's own workload at every N.
    sizes = [r for r in report.sizes if not r.reference]
    for mode, marker in (("realtime", "o"), ("lockstep", "s")):
        rs = sorted((r for r in sizes if r.mode == mode), key=lambda r: r.n_robots)
        if not rs:
            continue
        ns = [r.n_robots for r in rs]
        label = "real time" if mode == "realtime" else "lock-step"
        ax_t.plot(ns, [r.step_ms.median for r in rs], marker=marker, label=f"{label} median")
        ax_t.plot(ns, [r.step_ms.p99 for r in rs], marker=marker, linestyle="--",
                  label=f"{label} p99")
        ax_t.plot(ns, [r.floor_ms.median for r in rs], marker=marker, linestyle=":",
                  label=f"{label} latency floor (median)")
        ax_t.plot(ns, [r.cpu_floor_ms for r in rs], marker=marker, linestyle="-.",
                  label=f"{label} CPU floor (mean)")
        ax_c.plot(ns, [r.cpu_ms_per_robot_step.median for r in rs], marker=marker,
                  label=f"CPU ms ({label})")
    # Traffic of the mode that runs every round of every step: lock-step when it ran (a real
    # time run that falls behind skips rounds and so sends less).
    traffic_mode = "lockstep" if any(r.mode == "lockstep" for r in sizes) else "realtime"
    rs = sorted((r for r in sizes if r.mode == traffic_mode), key=lambda r: r.n_robots)
    if rs:
        ns = [r.n_robots for r in rs]
        label = "real time" if traffic_mode == "realtime" else "lock-step"
        ax_b = ax_c.twinx()
        ax_b.plot(ns, [r.traffic.bytes_out / 1024.0 for r in rs], marker="^", color="C3",
                  linestyle="--", label=f"KiB out ({label})")
        ax_b.plot(ns, [r.traffic.bytes_in / 1024.0 for r in rs], marker="v", color="C4",
                  linestyle="--", label=f"KiB in ({label})")
        ax_b.set_ylabel("KiB per robot per step (dashed)")
        ax_b.set_ylim(bottom=0)
        ax_b.legend(loc="upper right", fontsize=8)
    ax_t.set_xlabel("robots N")
    ax_t.set_ylabel("step time, ms (tick to last control)")
    ax_t.set_yscale("log")
    ax_t.grid(True, which="both", alpha=0.3)
    ax_t.legend(fontsize=8)
    ax_c.set_xlabel("robots N")
    ax_c.set_ylabel("CPU ms per robot per step")
    ax_c.set_ylim(bottom=0)
    ax_c.grid(True, alpha=0.3)
    ax_c.legend(loc="upper left", fontsize=8)
    fig.suptitle("safeform bench: step time and per-robot cost against N")
    save_png(fig, path, PLOT_DPI)
