"""Robots that differ in the scenario (``protocol.fleet``, ``Robots``): per-robot lists and
named classes, the errors that name the field, and the homogeneous defaults that keep
``d_min_m`` as every pair's barrier distance to the bit."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from protocol.scenario import ScenarioError, parse_scenario
from tests.support import scenario_dict


def _data(**over: Any) -> dict[str, Any]:
    return scenario_dict(4, 2, None, **over)


def test_a_scenario_naming_no_size_keeps_d_min_and_the_half_split_exactly() -> None:
    sc = parse_scenario(_data(**{"safety.d_min_m": 0.37, "safety.u_max_mps2": 1.3}))
    fleet = sc.fleet()
    assert fleet.keeps_d_min(0.37) and fleet.homogeneous
    for i in range(4):
        for j in range(4):
            if i != j:
                pair = fleet.pair(i, j)
                assert pair.barrier_m == 0.37  # bit for bit, not approximately
                assert pair.closing_accel_mps2 == 2.0 * 1.3
                assert pair.authority_i == 0.5
    assert np.array_equal(fleet.barrier_to_m(0, [1, 2, 3]), np.full(3, 0.37))


def test_classes_number_robots_in_order_and_default_what_they_leave_out() -> None:
    sc = parse_scenario(_data(**{"robots.classes": [
        {"name": "carrier", "count": 1, "radius_m": 0.6, "u_max_mps2": 0.5},
        {"name": "scout", "count": 3, "u_max_mps2": 3.0}], "safety.clearance_m": 0.1}))
    fleet = sc.fleet()
    assert fleet.radius_m.tolist() == [0.6, 0.25, 0.25, 0.25]  # scouts: d_min / 2
    assert fleet.u_max_mps2.tolist() == [0.5, 3.0, 3.0, 3.0]
    pair = fleet.pair(0, 2)
    assert pair.barrier_m == pytest.approx(0.6 + 0.25 + 0.1)
    assert pair.closing_accel_mps2 == pytest.approx(3.5)
    assert pair.authority_i == pytest.approx(0.5 / 3.5)  # the weak carrier takes little
    assert fleet.pair(2, 0).authority_i == pytest.approx(3.0 / 3.5)
    assert [sc.robot_class(i) for i in range(4)] == ["carrier", "scout", "scout", "scout"]
    assert not fleet.keeps_d_min(0.5)


def test_per_robot_lists_give_each_robot_its_own() -> None:
    sc = parse_scenario(_data(**{"robots.radius_m": [0.1, 0.2, 0.3, 0.4],
                                 "robots.u_max_mps2": [1.0, 2.0, 3.0, 4.0]}))
    fleet = sc.fleet()
    assert fleet.pair(1, 3).barrier_m == pytest.approx(0.6)
    assert fleet.pair(1, 3).closing_accel_mps2 == pytest.approx(6.0)
    assert sc.robot_class(0) is None


@pytest.mark.parametrize(("over", "names"), [
    ({"robots.radius_m": [0.2, 0.2, 0.2]}, ["robots.radius_m has 3 values",
                                            "robots.count is 4"]),
    ({"robots.u_max_mps2": [1.0] * 5}, ["robots.u_max_mps2 has 5 values"]),
    ({"robots.classes": [{"name": "a", "count": 1}, {"name": "b", "count": 2}]},
     ["robots.classes count 1 (a) + 2 (b) = 3 robots", "robots.count is 4"]),
    ({"robots.classes": [{"name": "a", "count": 2}, {"name": "a", "count": 2}]},
     ["robots.classes names repeat"]),
    ({"robots.classes": [{"name": "a", "count": 4}], "robots.radius_m": [0.2] * 4},
     ["robots.classes or per-robot robots.radius_m"]),
    ({"robots.radius_m": [0.2, -0.1, 0.2, 0.2]}, ["robots.radius_m.1", "greater than 0"]),
    ({"robots.classes": [{"name": "a", "count": 4, "u_max_mps2": 0.0}]},
     ["robots.classes.0.u_max_mps2", "greater than 0"]),
    ({"safety.clearance_m": -0.1}, ["safety.clearance_m"]),
])
def test_counts_or_lengths_that_disagree_are_refused_naming_the_field(
        over: dict[str, Any], names: list[str]) -> None:
    with pytest.raises(ScenarioError) as err:
        parse_scenario(_data(**over), "fleet.toml")
    text = str(err.value)
    assert text.startswith("fleet.toml: ")
    for name in names:
        assert name in text, text


def test_a_dt_too_long_for_the_closest_fastest_pair_names_it() -> None:
    # Two tiny strong robots: 0.5 (4 + 4) 0.05^2 = 0.01 m of sampling margin against a
    # quarter of their 0.03 m barrier distance.
    with pytest.raises(ScenarioError) as err:
        parse_scenario(_data(**{"robots.radius_m": [0.015, 0.015, 0.3, 0.3],
                                "robots.u_max_mps2": [4.0, 4.0, 1.0, 1.0]}))
    text = str(err.value)
    assert "robots 0 and 1" in text and "barrier distance 0.030 m" in text
    assert "use dt_s <= 0.043 s" in text
