"""The pytest plugin: registered by the package's ``pytest11`` entry point, loaded in this
very suite, cheap to import (no Zenoh, OSQP or numpy), and what a user's test gets from it:
fixtures and the real-time marker (skipped unless asked for, run with --safeform-realtime,
refused to a test without it).
The assertions' messages: test_asserts.py."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from importlib import metadata
from pathlib import Path

import pytest

from coordinator.testing.plugin import ReferenceRuns, RunFactory
from tests.support import make_scenario

HEAVY = ("zenoh", "osqp", "numpy", "scipy", "mcap", "coordinator.api")


def test_the_entry_point_names_the_plugin() -> None:
    (entry,) = [e for e in metadata.entry_points(group="pytest11") if e.name == "safeform"]
    assert entry.value == "coordinator.testing.plugin"


def test_this_suite_has_it_loaded(request: pytest.FixtureRequest,
                                  safeform_reference: ReferenceRuns) -> None:
    assert request.config.pluginmanager.has_plugin("safeform")
    assert isinstance(safeform_reference, ReferenceRuns)


def test_importing_it_imports_nothing_heavy() -> None:
    probe = ("import json, sys, coordinator.testing.plugin; "
             f"print(json.dumps([m for m in {HEAVY!r} if m in sys.modules]))")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                         check=True)
    assert json.loads(out.stdout) == []


def test_real_time_is_refused_to_a_test_without_the_marker(tmp_path: Path) -> None:
    factory = RunFactory(tmp_path, allow_realtime=False, owner="t")
    with pytest.raises(pytest.fail.Exception, match="mark the test "
                       r"@pytest.mark.safeform_realtime"):
        factory.start("paper_ex2_scale_rotate", mode="realtime")
    assert factory.started == []


def test_the_references_are_computed_once(safeform_reference: ReferenceRuns) -> None:
    scenario = make_scenario(2, 2, **{"duration_s": 0.2})
    first = safeform_reference.run(scenario)
    assert safeform_reference.run(scenario) is first
    assert len(first.u) == scenario.steps


USER_TESTS = '''
import pytest


@pytest.mark.safeform_realtime
def test_slow(safeform_runs, pytestconfig):
    if not pytestconfig.getoption("--safeform-realtime"):
        raise AssertionError("a real-time test ran without --safeform-realtime")
    assert safeform_runs.allow_realtime  # its runs may be real-time ones


def test_fixtures(safeform_runs, safeform_module_runs, safeform_reference, tmp_path):
    assert safeform_runs.base_dir == tmp_path and not safeform_runs.allow_realtime
    assert safeform_module_runs.base_dir != tmp_path
'''


def test_a_users_test_gets_the_fixtures_and_the_marker(tmp_path: Path) -> None:
    (tmp_path / "test_user.py").write_text(textwrap.dedent(USER_TESTS))
    env = {k: v for k, v in os.environ.items() if k != "SAFEFORM_REALTIME"}
    out = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                          "-rs", "test_user.py"], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=240, check=False)
    assert "1 passed, 1 skipped" in out.stdout, out.stdout + out.stderr
    assert "pass --safeform-realtime to run it" in out.stdout
    selected = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                               "--safeform-realtime", "test_user.py"], cwd=tmp_path, env=env,
                              capture_output=True, text=True, timeout=240, check=False)
    assert "2 passed" in selected.stdout, selected.stdout + selected.stderr
