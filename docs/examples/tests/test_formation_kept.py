"""My formation is kept: the rigid pentagon of the paper's example 1 travels with every
robot near its place. One run, read by both tests (a module-scoped fixture), in memory: the
robots' own step machines and the sim's rules on a virtual clock, in a second or two. Drop
``in_memory=True`` to run the same with real processes."""

import pytest

from coordinator.api import shortened
from coordinator.testing.asserts import assert_completed, assert_formation_kept, assert_safe


@pytest.fixture(scope="module")
def result(safeform_module_runs):
    return safeform_module_runs.complete(shortened("paper_ex1_rigid", 4.0), in_memory=True)


def test_the_run_completes_safely(result):
    assert_completed(result)
    assert_safe(result)


def test_the_formation_is_kept(result):
    assert_formation_kept(result, tolerance_m=0.1)
