"""Suite-wide collection: two workers (pyproject's ``addopts``: ``-n 2 --dist loadgroup``),
each module's tests on one worker and every integration test (real processes over Zenoh) on
the same one, so no two runs of real processes share the cores at once.

Within a worker the unit tests come first, then the property tests, then the integration
tests, so the cheap tests fail first; an in-memory reference a worker computed (the
full-length runs of the scenario files, ``tests.support.reference_run``) serves an
integration test on that worker that compares a distributed short cut of the same file with
its reference: it takes their first steps instead of running the cut again.
"""

from __future__ import annotations

import compileall
import sys
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent
ORDER = ("unit", "property", "integration")
PACKAGES = ("agent", "coordinator", "protocol", "sim")


def pytest_sessionstart(session: pytest.Session) -> None:
    # The integration tests start hundreds of Python processes from this checkout. Where
    # bytecode is not written (PYTHONDONTWRITEBYTECODE, as on this CI machine) each of them
    # would compile every module it imports from source again: compiled once here, they read
    # the cache (Python reads it whatever that setting), which checks itself against the
    # source's mtime. A checkout that is not writable just goes without.
    if sys.dont_write_bytecode:
        for package in PACKAGES:
            compileall.compile_dir(TESTS.parent / package, quiet=2)


def _rank(item: pytest.Item) -> int:
    try:
        top = Path(str(item.path)).resolve().relative_to(TESTS).parts[0]
    except ValueError:
        return len(ORDER)
    return ORDER.index(top) if top in ORDER else len(ORDER)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    # A stable sort: every module's tests stay together and in their order.
    items.sort(key=_rank)
    # With two workers (pyproject's addopts, ``--dist loadgroup``) a module's tests run on
    # one worker, so its module fixtures are built once, and every integration test on the
    # same worker, so no two runs of real processes share the cores at once.
    for item in items:
        group = "integration" if _rank(item) == ORDER.index("integration") else \
            item.nodeid.split("::")[0]
        item.add_marker(pytest.mark.xdist_group(group))
