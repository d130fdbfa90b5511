"""protocol.startup: a program's imports with the cyclic collector off, then frozen."""

from __future__ import annotations

import gc
from collections.abc import Iterator

import pytest

from protocol.startup import imports_uncollected


@pytest.fixture
def collector() -> Iterator[None]:
    """The test process's collector as it was, whatever the test did to it."""
    enabled = gc.isenabled()
    gc.unfreeze()
    try:
        yield
    finally:
        gc.unfreeze()
        if enabled:
            gc.enable()
        else:
            gc.disable()


def test_a_program_imports_uncollected_then_freezes_and_collects_again(
        collector: None) -> None:
    gc.enable()
    with imports_uncollected():
        assert not gc.isenabled()
        made: list[list[int]] = [[] for _ in range(1000)]  # what an import leaves, alive
    assert gc.isenabled()
    assert gc.get_freeze_count() >= len(made)  # out of every collection from now on


def test_a_disabled_collector_stays_disabled(collector: None) -> None:
    gc.disable()
    with imports_uncollected():
        pass
    assert not gc.isenabled() and gc.get_freeze_count() > 0


def test_a_module_imported_by_another_program_leaves_its_collector_alone(
        collector: None) -> None:
    gc.enable()
    with imports_uncollected(program=False):
        assert gc.isenabled()
    assert gc.isenabled() and gc.get_freeze_count() == 0
