"""How the suite runs: what docs/ARCHITECTURE.md ("Tests") says is what pyproject.toml and
tests/conftest.py do."""

from __future__ import annotations

import shlex
import tomllib
from pathlib import Path

import pytest

from tests import conftest

ROOT = Path(__file__).resolve().parents[2]


def _addopts() -> list[str]:
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())
    return shlex.split(config["tool"]["pytest"]["ini_options"]["addopts"])


def test_the_suite_runs_on_the_two_workers_the_architecture_names() -> None:
    opts = _addopts()
    assert opts[opts.index("-n") + 1] == "2"
    assert opts[opts.index("--dist") + 1] == "loadgroup"
    text = (ROOT / "docs" / "ARCHITECTURE.md").read_text()
    assert "`-n 2 --dist loadgroup` in\n`pyproject.toml`" in text


class _Item:
    """What the grouping hook reads of a collected test."""

    def __init__(self, nodeid: str) -> None:
        self.nodeid = nodeid
        self.path = ROOT / nodeid.split("::")[0]
        self.markers: list[pytest.Mark] = []

    def add_marker(self, marker: pytest.MarkDecorator) -> None:
        self.markers.append(marker.mark)


def test_integration_tests_share_one_worker_and_a_module_stays_on_one() -> None:
    items = [_Item(n) for n in (
        "tests/integration/test_faults.py::test_a", "tests/unit/agent/test_step.py::test_b",
        "tests/integration/test_hosts.py::test_c", "tests/unit/agent/test_step.py::test_d",
        "tests/property/test_silence.py::test_e")]
    conftest.pytest_collection_modifyitems(items)  # type: ignore[arg-type]
    group = {item.nodeid: item.markers[-1].args[0] for item in items
             if item.markers and item.markers[-1].name == "xdist_group"}
    assert len(group) == len(items)
    assert group["tests/integration/test_faults.py::test_a"] == \
        group["tests/integration/test_hosts.py::test_c"]
    assert group["tests/unit/agent/test_step.py::test_b"] == \
        group["tests/unit/agent/test_step.py::test_d"]
    assert len(set(group.values())) == 3
    assert [item.nodeid.split("/")[1] for item in items] == \
        ["unit", "unit", "property", "integration", "integration"]
