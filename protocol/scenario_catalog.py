"""The scenarios safeform ships, found by name wherever safeform is installed.

The checkout's ``scenarios/`` directory is installed as the data package ``safeform_scenarios``
(``setup.py`` maps it), so the same files are read through ``importlib.resources`` from a
wheel, an editable install or an image. A scenario argument is a path when that file exists,
else the name of a shipped scenario (its file name, with or without ``.toml``): a path that
exists always wins, so a user's own ``paper_ex1_rigid.toml`` in the working directory is the
one that runs.
"""

from __future__ import annotations

import atexit
import contextlib
import tomllib
from importlib import resources
from pathlib import Path
from typing import Final

from protocol.scenario import ScenarioError

SCENARIO_PACKAGE: Final = "safeform_scenarios"
DEFAULT_SCENARIO_NAME: Final = "paper_ex3_circle_to_triangle"
SUFFIX: Final = ".toml"

# Files of an installation that is not on disk (a zip) are extracted once and kept until exit:
# child processes are handed the path.
_extracted = contextlib.ExitStack()
atexit.register(_extracted.close)


def shipped_names() -> list[str]:
    """The shipped scenarios' names (file names without ``.toml``), sorted."""
    root = resources.files(SCENARIO_PACKAGE)
    return sorted(entry.name.removesuffix(SUFFIX) for entry in root.iterdir()
                  if entry.is_file() and entry.name.endswith(SUFFIX))


def shipped_path(name: str) -> Path:
    """The file of shipped scenario ``name`` on disk; ScenarioError (naming every shipped
    scenario) when there is none of that name."""
    stem = name.removesuffix(SUFFIX)
    names = shipped_names()
    if stem not in names:
        raise ScenarioError(f"{name}: no such file, and no shipped scenario of that name "
                            f"(shipped: {', '.join(names)})")
    resource = resources.files(SCENARIO_PACKAGE) / f"{stem}{SUFFIX}"
    if isinstance(resource, Path):
        return resource
    return _extracted.enter_context(resources.as_file(resource))


def find_scenario(arg: str | Path) -> Path:
    """The scenario file ``arg`` means: ``arg`` itself when it exists (or names a directory
    part, so a wrong path is reported as the path it is), else the shipped scenario of that
    name."""
    path = Path(arg)
    if path.exists() or len(path.parts) != 1:
        return path
    return shipped_path(str(arg))


def shipped_descriptions() -> dict[str, str]:
    """Each shipped scenario's one-line ``description``, by name (for ``safeform scenarios``).

    Read as plain TOML, not validated: listing must not fail on one broken file (running it
    reports what is wrong)."""
    out: dict[str, str] = {}
    for name in shipped_names():
        try:
            data = tomllib.loads(shipped_path(name).read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
            out[name] = f"(unreadable: {err})"
            continue
        description = data.get("description")
        out[name] = " ".join(description.split()) if isinstance(description, str) else ""
    return out
