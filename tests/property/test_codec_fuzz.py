"""decode must never raise: arbitrary bytes, mutated valid payloads, arbitrary msgpack maps."""

from __future__ import annotations

from typing import Any

import msgpack
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocol.codec import VERSION, Envelope, Rejection, decode, encode, seal
from tests.support import one_of_each_message

KEY = b"fuzz-key"
SETTINGS = settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])


MESSAGES = one_of_each_message()
ORIGINALS = [(m, encode(m, f"robot/{k}", 100 + k, key=KEY, t_send_ns=123)) for k, m in
             enumerate(MESSAGES)]


def _check(result: object) -> Envelope | Rejection:
    assert isinstance(result, Envelope | Rejection)
    return result


@SETTINGS
@given(st.binary(max_size=4096))
def test_arbitrary_bytes(payload: bytes) -> None:
    _check(decode(payload))
    assert isinstance(decode(payload, key=KEY), Rejection)


@st.composite
def mutated(draw: st.DrawFn) -> tuple[int, bytes]:
    index = draw(st.integers(0, len(ORIGINALS) - 1))
    data = bytearray(ORIGINALS[index][1])
    for _ in range(draw(st.integers(1, 6))):
        op = draw(st.sampled_from(["flip", "set", "insert", "delete", "truncate"]))
        if not data:
            break
        at = draw(st.integers(0, len(data) - 1))
        if op == "flip":
            data[at] ^= 1 << draw(st.integers(0, 7))
        elif op == "set":
            data[at] = draw(st.integers(0, 255))
        elif op == "insert":
            data[at:at] = draw(st.binary(min_size=1, max_size=8))
        elif op == "delete":
            del data[at : at + draw(st.integers(1, 8))]
        else:
            del data[at:]
    return index, bytes(data)


@SETTINGS
@given(mutated())
def test_mutated_valid_payloads(case: tuple[int, bytes]) -> None:
    index, payload = case
    _check(decode(payload))
    result = _check(decode(payload, key=KEY))
    if isinstance(result, Envelope):
        # With a key, whatever gets through must be what was signed.
        message = ORIGINALS[index][0]
        assert result.body == message
        assert (result.sender, result.seq, result.t_send_ns) == (f"robot/{index}", 100 + index,
                                                                123)


_scalars = (st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1)
            | st.floats(allow_nan=True) | st.text(max_size=12) | st.binary(max_size=24))
_values = st.recursive(
    _scalars,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner,
                                                                max_size=4),
    max_leaves=20,
)
_field_names = st.sampled_from(["v", "kind", "sender", "seq", "t_send_ns", "body", "mac", "x"])
_body_keys = st.sampled_from(["step", "t_s", "p", "v", "robot", "dim", "n_robots", "name",
                              "history", "ack", "converged", "u", "u_des", "args"])
_kinds = st.sampled_from(["tick", "state", "admm", "control", "telemetry", "cmd", "nope"])


def _packed(obj: object) -> bytes:
    packed: bytes = msgpack.packb(obj, use_bin_type=True)
    return packed


@st.composite
def scrambled_body(draw: st.DrawFn) -> tuple[int, dict[str, Any]]:
    """Mostly a real body with a field or two scrambled, or a map of body-like keys."""
    index = draw(st.integers(0, len(MESSAGES) - 1))
    body = MESSAGES[index].model_dump()
    for key in draw(st.lists(st.sampled_from(sorted(body)), max_size=2)):
        body[key] = draw(_values)
    if draw(st.integers(0, 4)) == 0:
        body = draw(st.dictionaries(_body_keys, _values, max_size=8))
    return index, body


@st.composite
def envelope_like(draw: st.DrawFn) -> dict[str, Any]:
    """Maps that look like envelopes: real field names, each value plausible unless (1 in 8)
    replaced by an arbitrary one, so every check of decode gets exercised."""

    def field(plausible: st.SearchStrategy[Any]) -> Any:
        return draw(_values if draw(st.integers(0, 19)) == 0 else plausible)

    index, body = draw(scrambled_body())
    obj: dict[str, Any] = {
        "v": field(st.just(VERSION)),
        "kind": field(st.just(MESSAGES[index].KIND) | _kinds),
        "sender": field(st.sampled_from(["sim", "robot/1"])),
        "seq": field(st.integers(0, 10)),
        "t_send_ns": field(st.integers(0, 2**63)),
        # The body travels as its own msgpack bytes; a map or junk bytes must be refused too.
        "body": field(st.just(_packed(body)) | st.just(body) | st.binary(max_size=40)),
        "mac": field(st.none() | st.binary(min_size=32, max_size=32)),
    }
    if draw(st.integers(0, 9)) == 0:
        obj.pop(draw(_field_names), None)
    return obj


@SETTINGS
@given(envelope_like())
def test_arbitrary_envelope_maps(obj: dict[str, Any]) -> None:
    payload = msgpack.packb(obj, use_bin_type=True)
    _check(decode(payload))
    _check(decode(payload, key=KEY, expect_kind="tick"))


@SETTINGS
@given(scrambled_body(), st.sampled_from([None, KEY]), st.booleans())
def test_signed_scrambled_bodies(case: tuple[int, dict[str, Any]], key: bytes | None,
                                 expect: bool) -> None:
    # The mac is right, so the body's parser and checks are all that stand in the way.
    index, body = case
    kind = MESSAGES[index].KIND
    payload = seal(kind, "robot/1", 7, _packed(body), key=key, t_send_ns=123)
    result = _check(decode(payload, key=key, expect_kind=kind if expect else None))
    if isinstance(result, Envelope):
        # Whatever is taken is what pydantic makes of that body.
        assert result.body == type(MESSAGES[index]).model_validate(body)
