"""The machine a bench ran on: cores, CPU model, memory, packages, load, and the commit."""

from __future__ import annotations

import contextlib
import math
import os
import platform
import subprocess
from importlib import metadata
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve()


def load_average() -> tuple[float, float, float]:
    try:
        return os.getloadavg()
    except OSError:
        return (math.nan, math.nan, math.nan)


def machine_info() -> dict[str, Any]:
    cpu_model = "unknown"
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu_model = line.split(":", 1)[1].strip()
                break
    ram_gib = math.nan
    with contextlib.suppress(OSError, ValueError, IndexError):
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                ram_gib = float(line.split()[1]) / 1024.0 ** 2
    packages: dict[str, str] = {}
    for dist in ("eclipse-zenoh", "osqp", "daqp", "numpy", "scipy", "msgpack", "pydantic"):
        with contextlib.suppress(metadata.PackageNotFoundError):
            packages[dist] = metadata.version(dist)
    return {"nproc": os.cpu_count(), "cpu_model": cpu_model, "ram_gib": ram_gib,
            "python": platform.python_version(), "os": platform.platform(),
            "packages": packages, "commit": git_commit()}


def git_commit() -> str:
    """The commit of the checkout this code runs from (read only); "unknown" for an installed
    wheel. Git is asked about this very file, so a wheel installed into a venv that happens
    to sit inside some git repository does not report that repository's commit."""
    def git(*args: str) -> str:
        return subprocess.run(["git", "-C", str(HERE.parent), *args], capture_output=True,
                              text=True, check=True).stdout.strip()

    try:
        git("ls-files", "--error-unmatch", HERE.name)
        return git("rev-parse", "--short", "HEAD")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
