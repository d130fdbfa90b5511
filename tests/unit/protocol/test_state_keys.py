"""The state keys of the grid (``keys.robot_state``, ``agent.hearing``): a state carries its
robot and its cell; a cell's subscription gets the states of that cell only, whatever robot
sent them; every state is still under the run's documented wildcards; and only the robot
named in the key may publish on it."""

from __future__ import annotations

import pytest
import zenoh

from protocol import keys

RUN = "grid"


def _matches(expr: str, key: str) -> bool:
    return zenoh.KeyExpr(expr).intersects(zenoh.KeyExpr(key))


@pytest.mark.parametrize("cell", [(0, 0), (3, -2), (-1, 0, 7), None])
def test_a_state_is_owned_by_its_robot_and_parsed_whatever_its_cell(
        cell: tuple[int, ...] | None) -> None:
    key = keys.robot_state(RUN, 4, cell)
    assert keys.parse_robot_key(RUN, key) == (4, "state")
    assert keys.owners_of(RUN, key) == ("robot/4",)
    assert _matches(keys.states_in(RUN, cell), key)
    assert _matches(keys.states_of(RUN, 4), key) and not _matches(keys.states_of(RUN, 5), key)
    for documented in ("safeform/**", f"safeform/v1/{RUN}/**", keys.all_robots(RUN, "state")):
        assert _matches(documented, key)


def test_a_cell_subscription_gets_no_other_cell() -> None:
    assert not _matches(keys.states_in(RUN, (3, -2)), keys.robot_state(RUN, 1, (3, 2)))
    assert not _matches(keys.states_in(RUN, (3, -2)), keys.robot_state(RUN, 1, (3, -2, 0)))
    assert not _matches(keys.states_in(RUN, (0, 0)), keys.robot_state(RUN, 1, None))
    assert keys.state_cell((3, -2)) == "c3_-2" and keys.state_cell(None) == "any"


@pytest.mark.parametrize("chunk", ["c", "c01_2", "c1_", "c1__2", "c-0", "x1_2", "c1_2/x"])
def test_a_state_key_with_a_malformed_cell_belongs_to_nobody(chunk: str) -> None:
    key = f"{keys.robot_state_root(RUN, 4)}/{chunk}"
    assert keys.parse_robot_key(RUN, key) is None
    assert keys.owners_of(RUN, key) == ()


@pytest.mark.parametrize("cell", [(0, 0), (3, -2), (-1, 0, 7)])
def test_a_presence_token_names_its_robot_cell_and_step_and_no_data_subscriber_sees_it(
        cell: tuple[int, ...]) -> None:
    key = keys.presence(RUN, 4, cell, 17)
    assert keys.parse_presence(RUN, key) == (4, cell, 17)
    assert _matches(keys.all_presence(RUN), key)
    assert not _matches(f"safeform/v1/{RUN}/**", key)  # a verbatim chunk: tokens only
    assert not _matches(keys.all_alive(RUN), key)
    assert keys.owners_of(RUN, key) == ()


@pytest.mark.parametrize("key", [
    "safeform/v1/grid/@near/any/4/17", "safeform/v1/grid/@near/c0_0/04/17",
    "safeform/v1/grid/@near/c0_0/4/-1", "safeform/v1/grid/@near/c0_0/4",
    "safeform/v1/other/@near/c0_0/4/17", "safeform/v1/grid/@alive/robot/4"])
def test_a_malformed_presence_key_is_not_one(key: str) -> None:
    assert keys.parse_presence(RUN, key) is None
