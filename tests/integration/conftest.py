"""Fixtures of the integration tests (the harness is in ``harness.py``)."""

from __future__ import annotations

from collections.abc import AsyncIterator, Iterator
from pathlib import Path
from typing import Any

import pytest
import pytest_asyncio

from tests.integration.harness import Launcher


@pytest.fixture(scope="session", autouse=True)
def _own_run_registry(tmp_path_factory: Any) -> Iterator[None]:
    """A live-run registry of this test session's own (``coordinator.run.registry``), which
    every process it starts inherits: ``safeform cmd --run ID`` in a test finds that test's
    run, not a run of the same id another session on the machine has live."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("SAFEFORM_RUNS_DIR", str(tmp_path_factory.mktemp("registry")))
        yield


@pytest_asyncio.fixture(loop_scope="module", scope="module")
async def module_launcher(tmp_path_factory: Any) -> AsyncIterator[Launcher]:
    launcher = Launcher(tmp_path_factory.mktemp("runs"))
    try:
        yield launcher
    finally:
        await launcher.close()


@pytest_asyncio.fixture(loop_scope="module")
async def launcher(tmp_path: Path) -> AsyncIterator[Launcher]:
    launcher = Launcher(tmp_path)
    try:
        yield launcher
    finally:
        await launcher.close()
