"""Suite-wide collection: the unit tests first, then the property tests, then the integration
tests (real processes over Zenoh).

The cheap tests fail first, and the in-memory references the unit tests compute (the
full-length runs of the scenario files, ``tests.support.reference_run``) are there when an
integration test compares a distributed short cut of the same file with its reference: it
takes their first steps instead of running the cut again.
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
