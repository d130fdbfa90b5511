"""``protocol.messages.trusted`` builds what validation builds: the same fields, the same
equality, hash and dump, the same fields set, and a frozen model still."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from protocol.codec import Envelope, decode, encode
from protocol.messages import RobotState, ShareBundle, ShareEntry, ShareRound, trusted

ROUND = {"dst": 2, "history": ((0, (0.5, -1.25)), (1, (0.75, -1.0))), "ack": 0,
         "ack_step": -1, "converged": (True, False), "settled": False, "done": True,
         "stamps": (7, 7),
         "holds": (5, 6, 7), "age_s": 0.05, "since": 3, "step": 7, "src": 1}


def test_a_trusted_round_is_the_validated_one() -> None:
    made, checked = trusted(ShareRound, dict(ROUND)), ShareRound.model_validate(ROUND)
    assert made == checked and hash(made) == hash(checked)
    assert made.model_dump() == checked.model_dump()
    assert made.model_fields_set == checked.model_fields_set == set(ShareRound.model_fields)
    assert made.round == 1
    with pytest.raises(ValidationError):
        made.dst = 3  # type: ignore[misc]


def test_a_bundle_built_from_rounds_survives_the_wire_as_it_is() -> None:
    rounds = [trusted(ShareRound, dict(ROUND)), trusted(ShareRound, {**ROUND, "dst": 4})]
    state = RobotState(robot=1, step=7, t_s=0.35, p=(1.0, 2.0), v=(0.0, -0.5))
    for bundle in (ShareBundle.of(rounds), ShareBundle.of(rounds, state)):
        assert bundle == ShareBundle.model_validate(bundle.model_dump())
        assert all(type(e) is ShareEntry for e in bundle.entries)
        envelope = decode(encode(bundle, "robot/1", 3))
        assert isinstance(envelope, Envelope) and envelope.body == bundle
        assert bundle.rounds() == rounds
