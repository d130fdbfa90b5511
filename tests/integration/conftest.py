"""Fixtures of the integration tests (the harness is in ``harness.py``)."""

from __future__ import annotations

from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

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
