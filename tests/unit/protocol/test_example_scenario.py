"""``scenarios/example_all_fields.toml`` documents every scenario field and runs."""

from __future__ import annotations

import re
from pathlib import Path

from pydantic import BaseModel

from coordinator.reference.inmemory import run_inmemory
from protocol.scenario import Scenario, load_scenario
from tests.support import models_in

EXAMPLE = Path(__file__).resolve().parents[3] / "scenarios" / "example_all_fields.toml"


def _all_fields(model: type[BaseModel], seen: set[type[BaseModel]]) -> set[str]:
    if model in seen:
        return set()
    seen.add(model)
    names = set(model.model_fields)
    for field in model.model_fields.values():
        for sub in models_in(field.annotation):
            names |= _all_fields(sub, seen)
    return names


def test_every_field_is_in_the_example() -> None:
    text = EXAMPLE.read_text()
    missing = sorted(name for name in _all_fields(Scenario, set())
                     if not re.search(rf"(^|[\s\[{{.,]){name}\s*[=\].]", text, re.M))
    assert not missing, f"fields not documented in {EXAMPLE.name}: {missing}"


def test_the_example_loads_and_runs() -> None:
    sc = load_scenario(EXAMPLE)
    rec = run_inmemory(sc, steps=40)
    assert rec.min_pair_distance.min() >= sc.safety.d_min_m
