"""Fixtures of the integration tests (the harness is in ``harness.py``), and their one
``xdist_group``: under ``pytest -n 2 --dist loadgroup`` they run one at a time on one worker
(each keeps about a core busy with its processes), while the other worker takes the rest."""

from __future__ import annotations

from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import pytest
import pytest_asyncio

from tests.integration.harness import Launcher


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


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    here = Path(__file__).parent
    for item in items:
        if item.path.is_relative_to(here):
            item.add_marker(pytest.mark.xdist_group("processes"))
