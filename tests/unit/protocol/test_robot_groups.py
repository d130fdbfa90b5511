"""The robots a robot process hosts (``safeform run --robots-per-process``): the groups, the
``--id`` value that names them and the process name the launcher gives them, both ways."""

from __future__ import annotations

import pytest

from protocol.run_options import (
    format_robot_ids,
    parse_robot_ids,
    robot_groups,
    robot_process_name,
    robot_process_spec,
)


def test_one_robot_a_process_is_the_default_layout() -> None:
    assert robot_groups(3, 1) == [(0,), (1,), (2,)]
    assert [robot_process_name(format_robot_ids(g)) for g in robot_groups(3, 1)] == [
        "robot-0", "robot-1", "robot-2"]


def test_groups_are_contiguous_and_the_last_takes_the_rest() -> None:
    assert robot_groups(5, 2) == [(0, 1), (2, 3), (4,)]
    assert robot_groups(4, 10) == [(0, 1, 2, 3)]
    groups = robot_groups(23, 5)
    assert [r for g in groups for r in g] == list(range(23))


@pytest.mark.parametrize("ids", [(3,), (0, 1), (5, 6, 7, 8)])
def test_ids_name_and_spec_round_trip(ids: tuple[int, ...]) -> None:
    spec = format_robot_ids(ids)
    assert parse_robot_ids(spec, 10) == ids
    name = robot_process_name(spec)
    assert name.startswith("robots-" if len(ids) > 1 else "robot-")
    assert robot_process_spec(name) == spec


@pytest.mark.parametrize(("text", "says"), [
    ("x", "not a robot id or a range"), ("1-", "not a robot id or a range"),
    ("-1", "not a robot id or a range"), ("5", "not in 0..4"), ("2-7", "not in 0..4"),
    ("3-1", "the range is empty"), ("1,2", "not a robot id or a range")])
def test_a_bad_id_is_refused_with_what_is_wrong(text: str, says: str) -> None:
    with pytest.raises(ValueError, match=says):
        parse_robot_ids(text, 5)


def test_only_contiguous_ascending_ids_have_a_name() -> None:
    with pytest.raises(ValueError, match="contiguous"):
        format_robot_ids((0, 2))
    with pytest.raises(ValueError, match="at least 1"):
        robot_groups(4, 0)
