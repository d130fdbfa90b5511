"""Every float field of every scenario model is finite: a walk over real scenario data, paired
with the models' schema, puts NaN and +-inf into each float field in turn."""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path
from typing import Any

import pytest
from pydantic import BaseModel

from protocol import scenario as scenario_module
from protocol.scenario import Scenario, ScenarioError, load_scenario, parse_scenario
from tests.support import models_in

SCENARIOS = Path(__file__).resolve().parents[3] / "scenarios"
# Together these set every model of the schema at least once (asserted below).
SOURCES = ("example_all_fields.toml", "goal_swap_8.toml", "random_start_proximity.toml",
           "moving_obstacle.toml", "formation_3d.toml", "paper_ex2_scale_rotate.toml")

Slot = tuple[tuple[Any, ...], str, str]  # path in the data, owner model, field


def _pick(models: list[type[BaseModel]], value: dict[str, Any]) -> type[BaseModel] | None:
    """The model a dict is (a discriminated union chooses by ``kind``)."""
    if len(models) == 1:
        return models[0]
    for m in models:
        kind = m.model_fields.get("kind")
        if kind is not None and kind.default == value.get("kind"):
            return m
    return None


def _is_float_field(annotation: Any) -> bool:
    return "float" in str(annotation)


def _walk(model: type[BaseModel], data: dict[str, Any], path: tuple[Any, ...]) -> list[Slot]:
    slots: list[Slot] = []
    for name, value in data.items():
        field = model.model_fields[name]
        slots += _walk_value(field.annotation, value, (*path, name), model.__name__, name)
    return slots


def _walk_value(annotation: Any, value: Any, path: tuple[Any, ...], owner: str,
                field: str) -> list[Slot]:
    models = models_in(annotation)
    if isinstance(value, dict):
        sub = _pick(models, value)
        if sub is not None and set(value) <= set(sub.model_fields):
            return _walk(sub, value, path)
        # a mapping of names to models (formation.shapes)
        return [s for k, v in value.items()
                for s in _walk_value(annotation, v, (*path, k), owner, field)]
    if isinstance(value, list):
        return [s for k, v in enumerate(value)
                for s in _walk_value(annotation, v, (*path, k), owner, field)]
    if isinstance(value, int | float) and not isinstance(value, bool) \
            and _is_float_field(annotation):
        return [(path, owner, field)]
    return []


def _set(data: dict[str, Any], path: tuple[Any, ...], value: float) -> dict[str, Any]:
    out = copy.deepcopy(data)
    node: Any = out
    for part in path[:-1]:
        node = node[part]
    node[path[-1]] = value
    return out


def _sources() -> list[tuple[str, dict[str, Any]]]:
    out = [(name, tomllib.loads((SCENARIOS / name).read_text())) for name in SOURCES]
    # The one latency kind no shipped scenario uses.
    data = copy.deepcopy(out[0][1])
    data["network"]["all_links"]["latency"] = {"kind": "lognormal", "median_ms": 10.0,
                                               "sigma": 0.5}
    out.append(("example_all_fields.toml+lognormal", data))
    # The commit slack, given (its default, None, is no number).
    slack = copy.deepcopy(out[0][1])
    slack["admm"]["commit_slack_mps2"] = 0.05
    out.append(("example_all_fields.toml+commit_slack", slack))
    # Explicit positions, velocities and goals, with every goals field set.
    out.append(("goals_all_fields", {
        "name": "goals_all_fields", "dt_s": 0.05, "duration_s": 5.0,
        "robots": {"count": 2, "positions_m": [[0.0, 0.0], [3.0, 0.0]],
                   "velocities_mps": [[0.0, 0.5], [0.0, -0.5]]},
        "goals": {"positions_m": [[3.0, 3.0], [0.0, 3.0]], "max_speed_mps": 1.0,
                  "max_accel_mps2": 0.5, "start_time_s": 0.0, "tolerance_m": 0.1,
                  "stuck_speed_mps": 0.05, "stuck_after_s": 1.0, "push_mps2": 0.6},
        "safety": {"d_min_m": 0.5, "u_max_mps2": 2.0},
    }))
    # Robots that differ: per-robot lists, and the same by classes.
    lists = copy.deepcopy(out[-1][1])
    lists["name"] = "fleet_lists"
    lists["goals"]["max_speed_mps"] = 0.2  # within what a sensing robot may go
    lists["robots"].update({"radius_m": [0.2, 0.3], "u_max_mps2": [1.0, 2.0],
                            "sensing_range_m": [5.0, 5.0]})
    out.append(("fleet_lists", lists))
    classes = copy.deepcopy(out[-2][1])
    classes["name"] = "fleet_classes"
    classes["goals"]["max_speed_mps"] = 0.2
    classes["robots"]["classes"] = [{"name": "big", "count": 1, "radius_m": 0.4,
                                     "u_max_mps2": 1.0, "sensing_range_m": 5.0},
                                    {"name": "small", "count": 1}]
    out.append(("fleet_classes", classes))
    return out


def _one_slot_per_field() -> list[tuple[str, dict[str, Any], Slot]]:
    """Every float field of every model once (its first occurrence), with the data it is in."""
    chosen: dict[tuple[str, str], tuple[str, dict[str, Any], Slot]] = {}
    for name, data in _sources():
        parse_scenario(data, name)  # the sources themselves are valid
        for slot in _walk(Scenario, data, ()):
            chosen.setdefault((slot[1], slot[2]), (name, data, slot))
    return list(chosen.values())


def _all_float_fields() -> set[tuple[str, str]]:
    """(model, field) for every float-holding field of every scenario model."""
    seen: set[type[BaseModel]] = set()
    todo: list[type[BaseModel]] = [Scenario]
    out: set[tuple[str, str]] = set()
    while todo:
        model = todo.pop()
        if model in seen:
            continue
        seen.add(model)
        for name, field in model.model_fields.items():
            subs = models_in(field.annotation)
            todo += subs
            if not subs and _is_float_field(field.annotation):
                out.add((model.__name__, name))
    return out


SLOTS = _one_slot_per_field()


def test_the_walk_reaches_every_float_field_of_every_model() -> None:
    reached = {(slot[1], slot[2]) for _, _, slot in SLOTS}
    assert _all_float_fields() - reached == set()


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), float("-inf")],
                         ids=["nan", "inf", "-inf"])
@pytest.mark.parametrize(("source", "data", "slot"), SLOTS,
                         ids=[f"{s[1]}.{s[2]}" for _, _, s in SLOTS])
def test_a_non_finite_value_in_any_float_field_is_refused_with_its_path(
        source: str, data: dict[str, Any], slot: Slot, bad: float) -> None:
    path = slot[0]
    with pytest.raises(ScenarioError) as err:
        parse_scenario(_set(data, path, bad), source)
    # The message names the file and the field (pydantic inserts a union's tag in the path,
    # e.g. robots.initial.shape.polygon.radius_m) and says what is wrong, on one line.
    text = str(err.value)
    assert text.startswith(f"{source}: ") and "\n" not in text, text
    located = text.removeprefix(f"{source}: ").split(":")[0]
    assert located.startswith(str(path[0])) and slot[2] in located.split("."), text
    assert "finite" in text, text


def test_every_model_refuses_non_finite_floats() -> None:
    # A model added later without the shared base would not be covered by the walk above.
    models = [m for m in vars(scenario_module).values()
              if isinstance(m, type) and issubclass(m, BaseModel) and m is not BaseModel]
    assert models
    for model in models:
        assert model.model_config.get("allow_inf_nan") is False, model.__name__


def test_random_bytes_as_a_scenario_name_the_file(tmp_path: Path) -> None:
    path = tmp_path / "garbage.toml"
    path.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(ScenarioError, match=str(path)):
        load_scenario(path)


def test_no_limit_on_the_coupling_radius_is_none() -> None:
    sc = load_scenario(SCENARIOS / "paper_ex1_rigid.toml")
    assert sc.coupling.radius_m is None and sc.coupling.radius_limit_m == float("inf")
