"""Where a running coordinator can be reached: one small JSON file per live run.

``safeform cmd --run RUN ...`` must find the run's router without the user copying a port
number; the launcher advertises ``{run, connect, out_dir, pid}`` in a per-user directory
(``$SAFEFORM_RUNS_DIR``, default ``<tmp>/safeform-<uid>``) and in ``out_dir/router.json``, and
withdraws the first when the run ends, unless a later run of the same id has replaced it. A
coordinator inside a network namespace (``safeform run --hosts``) adds ``netns``: the router
is reachable from there only.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any


def registry_dir() -> Path:
    base = os.environ.get("SAFEFORM_RUNS_DIR")
    return Path(base) if base else Path(tempfile.gettempdir()) / f"safeform-{os.getuid()}"


def advertise_run(run: str, connect: str, out_dir: Path, *,
                  netns: str | None = None) -> dict[str, Any] | None:
    """Advertise this process's run; returns the entry of another live run of the same id it
    replaced (``safeform cmd --run`` reaches this run from now on), or None."""
    replaced = lookup_run(run)
    entry: dict[str, object] = {"run": run, "connect": connect, "out_dir": str(out_dir),
                                "pid": os.getpid()}
    if netns is not None:
        entry["netns"] = netns
    text = json.dumps(entry, indent=2)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "router.json").write_text(text)
    reg = registry_dir()
    reg.mkdir(parents=True, exist_ok=True)
    (reg / f"{run}.json").write_text(text)
    return replaced if replaced is not None and replaced["pid"] != os.getpid() else None


def withdraw_run(run: str) -> None:
    """Remove this process's entry for ``run``. An entry another process advertised over it
    (a later run of the same id) stays: that run is still live, and ``safeform cmd`` must
    still find it."""
    advertised = _advertiser(run)
    if advertised is not None and advertised[1] == os.getpid():
        (registry_dir() / f"{run}.json").unlink(missing_ok=True)


def lookup_run(run: str) -> dict[str, Any] | None:
    """The advertised entry of a live run, or None (no entry, or its coordinator is gone)."""
    advertised = _advertiser(run)
    if advertised is None:
        return None
    entry, pid = advertised
    try:
        os.kill(pid, 0)
    except OSError:
        return None  # a stale entry of a coordinator that died
    return entry


def _advertiser(run: str) -> tuple[dict[str, Any], int] | None:
    """The per-user entry for ``run`` and the pid that advertised it, or None (no entry, or
    not one ``advertise_run`` wrote)."""
    try:
        entry: dict[str, Any] = json.loads((registry_dir() / f"{run}.json").read_text())
        return entry, int(entry["pid"])
    except (OSError, ValueError, KeyError, TypeError):
        return None
