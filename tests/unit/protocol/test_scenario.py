from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from protocol.scenario import Scenario, ScenarioError, load_scenario, parse_scenario

MINIMAL_TOML = """
name = "minimal"
dt_s = 0.05
duration_s = 10.0

[robots]
count = 3
initial = { shape = { kind = "polygon", radius_m = 2.0 }, centre_m = [0.0, 0.0] }

[formation]
initial_shape = "tri"
trajectory = { start_m = [0.0, 0.0], goal_m = [5.0, 0.0] }

[formation.shapes.tri]
shape = { kind = "polygon", radius_m = 1.0 }

[safety]
d_min_m = 0.5
u_max_mps2 = 2.0
"""


def minimal() -> dict[str, Any]:
    """The same scenario as MINIMAL_TOML, as the dict tomllib would give."""
    return {
        "name": "minimal",
        "dt_s": 0.05,
        "duration_s": 10.0,
        "robots": {
            "count": 3,
            "initial": {"shape": {"kind": "polygon", "radius_m": 2.0}, "centre_m": [0.0, 0.0]},
        },
        "formation": {
            "initial_shape": "tri",
            "trajectory": {"start_m": [0.0, 0.0], "goal_m": [5.0, 0.0]},
            "shapes": {"tri": {"shape": {"kind": "polygon", "radius_m": 1.0}}},
        },
        "safety": {"d_min_m": 0.5, "u_max_mps2": 2.0},
    }


def _with(path: str, value: Any) -> dict[str, Any]:
    """``minimal()`` with the dotted ``path`` set to ``value``."""
    data = copy.deepcopy(minimal())
    *parents, leaf = path.split(".")
    node = data
    for part in parents:
        node = node.setdefault(part, {})
    node[leaf] = value
    return data


def _error(data: dict[str, Any]) -> str:
    with pytest.raises(ScenarioError) as info:
        parse_scenario(data, "test.toml")
    message = str(info.value)
    assert message.startswith("test.toml: ")
    return message


# --------------------------------------------------------------------------- valid


def test_minimal_scenario_parses_with_defaults() -> None:
    sc = parse_scenario(minimal())
    assert isinstance(sc, Scenario)
    assert (sc.dim, sc.n_robots, sc.steps, sc.mode) == (2, 3, 200, "lockstep")
    assert sc.formation_edges() == [(0, 1), (0, 2), (1, 2)]
    offsets = sc.shape_offsets("tri")
    assert offsets.shape == (3, 2)
    np.testing.assert_allclose(offsets.mean(axis=0), 0.0, atol=1e-12)
    p, v = sc.initial_state()
    assert p.shape == v.shape == (3, 2)
    np.testing.assert_allclose(np.linalg.norm(p, axis=1), 2.0)
    assert sc.network.all_links.drop_probability == 0.0


def test_load_scenario_from_toml(tmp_path: Path) -> None:
    path = tmp_path / "minimal.toml"
    path.write_text(MINIMAL_TOML)
    assert load_scenario(path) == parse_scenario(minimal())
    assert load_scenario(str(path)).name == "minimal"


def test_assignment_permutes_the_offsets() -> None:
    sc = parse_scenario(_with("formation.shapes.tri.assignment", [2, 0, 1]))
    plain = parse_scenario(minimal()).shape_offsets("tri")
    np.testing.assert_allclose(sc.shape_offsets("tri"), plain[[2, 0, 1]])


# --------------------------------------------------------------------------- invalid


@pytest.mark.parametrize(
    ("path", "where"),
    [
        ("colour", "colour"),
        ("robots.colour", "robots.colour"),
        ("safety.dmin_m", "safety.dmin_m"),
        ("formation.trajectory.speed", "formation.trajectory.speed"),
    ],
)
def test_unknown_field_is_rejected_with_its_path(path: str, where: str) -> None:
    message = _error(_with(path, 1.0))
    assert f"{where}: Extra inputs are not permitted" in message


@pytest.mark.parametrize(
    ("path", "value", "where"),
    [
        ("dt_s", "fast", "dt_s"),
        ("robots.count", 2.5, "robots.count"),
        ("robots.count", "three", "robots.count"),
        ("dim", 4, "dim"),
        ("safety.u_max_mps2", [1.0], "safety.u_max_mps2"),
        ("mode", "sometimes", "mode"),
    ],
)
def test_wrong_types_are_rejected(path: str, value: Any, where: str) -> None:
    assert f"{where}: " in _error(_with(path, value))


def test_out_of_range_values_are_rejected() -> None:
    assert "safety.d_min_m" in _error(_with("safety.d_min_m", 0.0))
    assert "dt_s" in _error(_with("dt_s", 2.0))


@pytest.mark.parametrize(
    ("path", "value", "needle"),
    [
        ("formation.trajectory.start_m", [0.0, 0.0, 0.0],
         "formation.trajectory.start_m has 3 coordinates, dim is 2"),
        ("formation.trajectory.goal_m", [1.0], "formation.trajectory.goal_m has 1 coordinates"),
        ("robots.initial.centre_m", [0.0, 0.0, 1.0], "robots.initial.centre_m has 3 coordinates"),
        ("dim", 3, "has 2 coordinates, dim is 3"),
    ],
)
def test_vector_dim_mismatch(path: str, value: Any, needle: str) -> None:
    assert needle in _error(_with(path, value))


def test_points_shape_must_match_count_and_dim() -> None:
    three_d = {"shape": {"kind": "points", "points_m": [[0, 0, 0], [1, 0, 0], [0, 1, 0]]}}
    assert "points_m[0] has 3 coordinates" in _error(_with("formation.shapes.tri", three_d))
    two_points = {"shape": {"kind": "points", "points_m": [[0, 0], [1, 0]]}}
    assert "has 2 points, count is 3" in _error(_with("formation.shapes.tri", two_points))


@pytest.mark.parametrize("assignment", [[0, 0, 1], [0, 1], [1, 2, 3], [0, 1, 2, 3]])
def test_bad_assignment_permutation(assignment: list[int]) -> None:
    message = _error(_with("formation.shapes.tri.assignment", assignment))
    assert "formation.shapes.tri.assignment must be a permutation of 0..2" in message


def test_unknown_initial_shape() -> None:
    assert "initial_shape 'square' is not in shapes" in _error(
        _with("formation.initial_shape", "square"))


def test_placement_needs_exactly_one_of_initial_or_positions() -> None:
    both = _with("robots.positions_m", [[0, 0], [1, 0], [2, 0]])
    assert "exactly one of" in _error(both)


@pytest.mark.parametrize("scale_to", [0.0, -1.0])
def test_scale_to_must_be_positive(scale_to: float) -> None:
    transition = {"kind": "linear", "start_s": 1.0, "duration_s": 2.0, "scale_to": scale_to}
    data = _with("formation.scale_rotate", {"transitions": [transition]})
    message = _error(data)
    assert "formation.scale_rotate.transitions.0" in message
    assert "scale_to" in message


def test_scale_schedule_through_zero_is_rejected() -> None:
    # Each scale_to is positive, but an early ramp down to 0.01 while a late sigmoid has
    # not yet raised the scale to 10 sums to 1 + 9 * ~0 + (0.01 - 10) < 0.
    transitions = [
        {"kind": "sigmoid", "centre_s": 50.0, "rate_per_s": 1.0, "scale_to": 10.0},
        {"kind": "linear", "start_s": 0.0, "duration_s": 1.0, "scale_to": 0.01},
    ]
    data = _with("formation.scale_rotate", {"transitions": transitions})
    assert "not invertible" in _error(data)


def test_positive_scale_schedule_is_accepted() -> None:
    transitions = [{"kind": "sigmoid", "centre_s": 5.0, "rate_per_s": 2.0, "scale_to": 0.3}]
    sc = parse_scenario(_with("formation.scale_rotate", {"transitions": transitions}))
    assert sc.formation.scale_rotate.transitions[0].scale_to == 0.3


def test_bad_network_values() -> None:
    assert "network.all_links.drop_probability" in _error(
        _with("network", {"all_links": {"drop_probability": 1.5}}))
    latency = {"kind": "uniform", "low_ms": 5, "high_ms": 1}
    assert "high_ms must be >= low_ms" in _error(
        _with("network", {"all_links": {"latency": latency}}))


# --------------------------------------------------------------------------- loading


def test_missing_file_is_a_scenario_error(tmp_path: Path) -> None:
    path = tmp_path / "nope.toml"
    with pytest.raises(ScenarioError, match="cannot read") as info:
        load_scenario(path)
    assert str(path) in str(info.value)


def test_invalid_toml_is_a_scenario_error(tmp_path: Path) -> None:
    path = tmp_path / "broken.toml"
    path.write_text('name = "unterminated\n')
    with pytest.raises(ScenarioError, match="not valid TOML") as info:
        load_scenario(path)
    assert str(path) in str(info.value)


def test_invalid_field_in_a_file_names_the_file(tmp_path: Path) -> None:
    path = tmp_path / "typo.toml"
    path.write_text(MINIMAL_TOML.replace("d_min_m", "dmin_m"))
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert str(path) in str(info.value)
    assert "safety.dmin_m" in str(info.value)


SHIPPED = sorted((Path(__file__).parents[3] / "scenarios").glob("*.toml"))


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_shipped_scenarios_load(path: Path) -> None:
    sc = load_scenario(path)
    p, _ = sc.initial_state()
    assert p.shape == (sc.n_robots, sc.dim)


def test_scenario_error_is_a_value_error() -> None:
    assert issubclass(ScenarioError, ValueError)


def test_a_dt_too_long_for_the_sampling_margin_is_refused_with_the_longest_that_would_do() -> None:
    from tests.support import scenario_dict

    ok = scenario_dict(2, 2, dt_s=0.2)  # u_max dt^2 = 0.08 m <= 0.125 m
    parse_scenario(ok)
    bad = scenario_dict(2, 2, dt_s=0.3)  # 0.18 m > a quarter of d_min = 0.5 m
    with pytest.raises(ValueError, match=r"dt_s = 0.3 s is too long.*use dt_s <= 0.250 s"):
        parse_scenario(bad)
