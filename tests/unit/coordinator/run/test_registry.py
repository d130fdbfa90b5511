"""The live-run registry (``coordinator.run.registry``): what ``safeform cmd --run`` reads."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from coordinator.run.registry import advertise_run, lookup_run, registry_dir, withdraw_run


@pytest.fixture(autouse=True)
def _registry(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SAFEFORM_RUNS_DIR", str(tmp_path / "registry"))


def test_a_run_is_found_while_advertised_and_not_after(tmp_path: Path) -> None:
    advertise_run("duel", "tcp/127.0.0.1:7447", tmp_path / "out")
    entry = lookup_run("duel")
    assert entry is not None and entry["connect"] == "tcp/127.0.0.1:7447"
    assert json.loads((tmp_path / "out" / "router.json").read_text()) == entry
    withdraw_run("duel")
    assert lookup_run("duel") is None


def _entry_of(pid: int, out_dir: Path) -> dict[str, object]:
    """What ``advertise_run`` of process ``pid`` wrote for the run ``ctrl-c``."""
    entry: dict[str, object] = {"run": "ctrl-c", "connect": "tcp/127.0.0.1:7448",
                                "out_dir": str(out_dir), "pid": pid}
    registry_dir().mkdir(parents=True, exist_ok=True)
    (registry_dir() / "ctrl-c.json").write_text(json.dumps(entry))
    return entry


def test_a_run_that_ends_leaves_a_later_run_of_the_same_id_advertised(tmp_path: Path) -> None:
    """Two live runs of one id: the later one advertised over the first, so when the first
    ends, ``safeform cmd`` must still find the later one (it used to find none)."""
    assert advertise_run("ctrl-c", "tcp/127.0.0.1:7447", tmp_path / "first") is None
    later = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        entry = _entry_of(later.pid, tmp_path / "later")
        withdraw_run("ctrl-c")  # the first run ends
        assert lookup_run("ctrl-c") == entry
    finally:
        later.kill()
        later.wait()
    assert lookup_run("ctrl-c") is None  # its process is gone: a stale entry is no run


def test_a_run_that_replaces_a_live_run_of_the_same_id_says_which(tmp_path: Path) -> None:
    """The launcher warns with what ``advertise_run`` returns: the live run it replaced, never
    a stale entry or its own."""
    earlier = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        entry = _entry_of(earlier.pid, tmp_path / "earlier")
        assert advertise_run("ctrl-c", "tcp/127.0.0.1:7447", tmp_path / "later") == entry
        assert advertise_run("ctrl-c", "tcp/127.0.0.1:7447", tmp_path / "later") is None
    finally:
        earlier.kill()
        earlier.wait()
    _entry_of(earlier.pid, tmp_path / "earlier")  # its process is gone
    assert advertise_run("ctrl-c", "tcp/127.0.0.1:7447", tmp_path / "later") is None


def test_a_registry_entry_that_is_not_json_is_no_run_and_is_left_alone() -> None:
    path = registry_dir()
    path.mkdir(parents=True)
    (path / "x.json").write_text("{not json")
    assert lookup_run("x") is None
    withdraw_run("x")
    assert (path / "x.json").exists()
