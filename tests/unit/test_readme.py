"""The README's quick start is what CI runs."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _quick_start() -> list[str]:
    text = (ROOT / "README.md").read_text()
    heading = re.search(r"^#+ Quick start\s*$", text, re.M)
    assert heading, "README needs a 'Quick start' heading"
    block = re.search(r"```[a-z]*\n(.*?)```", text[heading.end():], re.S)
    assert block, "the quick start needs a fenced code block"
    return [ln.strip() for ln in block.group(1).splitlines()
            if ln.strip() and not ln.strip().startswith("#")]


def test_quick_start_is_two_commands_install_and_run_then_install_and_test() -> None:
    commands = _quick_start()
    assert len(commands) == 2
    assert "pip install" in commands[0] and "safeform run" in commands[0]
    assert "pip install" in commands[1] and "pytest" in commands[1]


def test_ci_runs_the_readme_test_command_verbatim() -> None:
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert _quick_start()[1] in [ln.strip() for ln in ci]
