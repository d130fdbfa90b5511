"""Scenarios back to TOML: the inverse of ``protocol.scenario.load_scenario``.

A program that derives a scenario from another (the bench's rings, a short sweep, a test's
short cut of a paper scenario) changes the model with ``revised`` and writes it with
``write_scenario``; the child processes then load that file like any other. Editing the TOML
text instead (by regular expression) would silently miss a field that moved or appears twice.
Every shipped scenario round-trips exactly (tests/unit/protocol/test_scenario_toml.py).
"""

from __future__ import annotations

from pathlib import Path

import tomli_w

from protocol.scenario import Scenario, load_scenario, parse_scenario


def scenario_toml(scenario: Scenario) -> str:
    """The scenario as TOML text that loads back to an equal model. Unset optional fields
    (``None``) are left out: TOML has no null, and leaving them out means the same."""
    text: str = tomli_w.dumps(scenario.model_dump(mode="python", exclude_none=True))
    return text


def revised(scenario: Scenario, **changes: object) -> Scenario:
    """``scenario`` with top-level fields replaced (nested ones through their own model's
    ``model_copy``), then validated again as a whole: ``model_copy`` alone skips validation,
    so a duration that is not a whole number of steps, or a robot count the shapes do not
    fit, would pass unnoticed. Raises ``ScenarioError`` naming the field."""
    data = scenario.model_copy(update=changes).model_dump(mode="python", exclude_none=True)
    return parse_scenario(data, f"{scenario.name} (revised)")


def write_scenario(scenario: Scenario, path: Path) -> Path:
    """Write ``scenario`` as TOML to ``path`` (directories made as needed); return ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(scenario_toml(scenario))
    return path


def with_duration(scenario_path: Path, duration_s: float, out_path: Path) -> Path:
    """A copy of a scenario file, as long as ``duration_s`` (short sweeps and tests: every
    other field, a morph's or a ramp's own duration included, stays as it is)."""
    return write_scenario(revised(load_scenario(scenario_path), duration_s=duration_s),
                          out_path)
