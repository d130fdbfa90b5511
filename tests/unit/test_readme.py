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


def _shell_commands() -> list[str]:
    """Every ``safeform ...`` / ``python -m ...`` line in the README's shell blocks."""
    text = (ROOT / "README.md").read_text()
    out = []
    for block in re.findall(r"```(?:bash|console)\n(.*?)```", text, re.S):
        for line in block.splitlines():
            line = line.split("  #")[0].strip().removeprefix("$ ")
            if line.startswith(("safeform ", "python -m agent", "python -m sim")):
                out.append(line)
    return out


def test_every_readme_command_parses_with_the_real_cli() -> None:
    """Each command the README shows is accepted by the parser that will run it (what each
    one does is tested by its own test: run, report, export, cmd, experiment, compose)."""
    import shlex

    import typer
    from typer.core import TyperGroup

    from agent.__main__ import build_parser as agent_parser
    from coordinator.cli import app
    from sim.__main__ import build_parser as sim_parser

    commands = _shell_commands()
    assert len(commands) >= 10
    click_app = typer.main.get_command(app)
    for line in commands:
        argv = shlex.split(line.replace("RUN", "demo").replace("ROUTER_HOST", "10.0.0.1"))
        if argv[0] == "safeform":
            # Parsing only: make_context validates every option and argument, runs nothing.
            command = click_app.commands[argv[1]]  # type: ignore[attr-defined]
            ctx = command.make_context(argv[1], argv[2:])
            if isinstance(command, TyperGroup):
                rest = [*getattr(ctx, "_protected_args", []), *ctx.args]
                command.commands[rest[0]].make_context(rest[0], rest[1:])
        elif argv[2] == "sim":
            sim_parser().parse_args(argv[3:])
        else:
            agent_parser().parse_args(argv[3:])


DOCS = ("README.md", "BENCHMARKS.md", "EXPERIMENTS.md", "docs/ARCHITECTURE.md")
PACKAGES = ("agent", "coordinator", "protocol", "sim")


def test_every_python_import_the_docs_show_imports() -> None:
    """The ``from x import y`` lines of the docs' python blocks name what the code has, so a
    module that moves takes its documentation with it."""
    import importlib

    lines = []
    for doc in DOCS:
        for block in re.findall(r"```python\n(.*?)```", (ROOT / doc).read_text(), re.S):
            lines += re.findall(r"^from ([\w.]+) import ([\w, ]+)", block, re.M)
    assert lines, "the README shows how to load a run from Python"
    for module, names in lines:
        loaded = importlib.import_module(module)
        for name in names.split(","):
            assert hasattr(loaded, name.strip()), f"{module} has no {name.strip()}"


def _mentioned_modules(text: str) -> set[str]:
    """Dotted module paths (``coordinator.record.reader``, possibly with an attribute) and
    file paths (``coordinator/bench/``, ``agent/admm.py``) of our packages in ``text``."""
    # Not inside a longer path or key (tests/unit/agent/..., safeform/v1/<run>/sim/tick).
    start = r"(?<![\w/<>@.-])(?:" + "|".join(PACKAGES) + ")"
    found = {m.group(0) for m in re.finditer(start + r"(?:\.[a-z_][a-z0-9_]*)+", text)}
    found |= {m.group(0) for m in re.finditer(start + r"/[\w/]*(?:\.py)?", text)}
    return found


def _exists(ref: str) -> bool:
    if "/" in ref:
        return (ROOT / ref).exists()
    parts = ref.split(".")
    # The longest prefix that is a module or package; at most one attribute may follow it.
    for cut in range(len(parts), 0, -1):
        path = ROOT.joinpath(*parts[:cut])
        if path.with_suffix(".py").exists() or (path / "__init__.py").exists():
            return len(parts) - cut <= 1
    return False


def test_every_module_the_docs_name_exists() -> None:
    missing = {doc: sorted(r for r in _mentioned_modules((ROOT / doc).read_text())
                           if not _exists(r)) for doc in DOCS}
    assert all(not refs for refs in missing.values()), missing
    assert "coordinator.analysis.summary.summarize" in _mentioned_modules(
        (ROOT / "docs/ARCHITECTURE.md").read_text())  # the check sees dotted names
