"""The fast body check (``protocol.fastbody``) and full validation agree: on accept or reject,
on the decoded model, and on every rejection's reason and text, for valid and mutated bodies
of every message type (and of a nested-model kind like the per-robot ADMM message to come)."""

from __future__ import annotations

import math
import struct
import typing
from typing import Any, ClassVar, Literal

import annotated_types
import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import BaseModel, ConfigDict, Field, field_serializer, field_validator

from protocol import codec
from protocol.codec import Envelope, Rejection, body_message, fast_check, validated_body
from protocol.fastbody import compile_body, compile_dump
from protocol.messages import MESSAGE_TYPES, Message, PackedFloats
from tests.support import one_of_each_message

SETTINGS = settings(max_examples=300, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow])
HOT_KINDS = ("tick", "admm", "control", "telemetry")


class PairShare(BaseModel):
    """A nested model of the kind a per-robot ADMM message carries (one entry per pair)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    dst: int = Field(ge=0)
    history: tuple[tuple[int, PackedFloats], ...]
    ack: int = Field(ge=-1)
    weight: float | None = None


class RoundShares(Message):
    """Not on the wire: a stand-in for a new kind made of nested models, with length limits
    (the shape of the per-robot ADMM bundle)."""

    KIND: ClassVar[str] = "test_round_shares"
    step: int = Field(ge=0)
    src: int = Field(ge=0)
    shares: tuple[PairShare, ...] = Field(min_length=1)
    robots: tuple[int, ...] = ()
    offsets: PackedFloats = Field(default=(), max_length=3)
    mode: Literal["run", "done"] = "run"
    scale: float = Field(default=1.0, gt=0, le=10)
    done: bool = False


MODELS: list[type[Message]] = [*MESSAGE_TYPES.values(), RoundShares]


# --------------------------------------------------------------------------- valid bodies


def _wire(annotation: Any, metadata: list[Any]) -> st.SearchStrategy[Any]:
    """Values of one annotation as msgpack hands them to the codec (packed floats as bytes)."""
    if typing.get_origin(annotation) is typing.Annotated:
        base, *extra = typing.get_args(annotation)
        return _wire(base, [*extra, *metadata])
    low = max([m.min_length for m in metadata if isinstance(m, annotated_types.MinLen)],
              default=0)
    high = min([m.max_length for m in metadata if isinstance(m, annotated_types.MaxLen)],
               default=4)
    packed = typing.get_args(PackedFloats)
    if annotation == packed[0] and tuple(metadata[:2]) == packed[1:]:
        return st.lists(st.floats(allow_nan=False, allow_infinity=False, width=64),
                        min_size=low, max_size=min(high, 8)).map(
            lambda xs: struct.pack(f"<{len(xs)}d", *xs))
    lo: float | None = None
    hi: float | None = None
    for item in metadata:  # the models' bounds are numbers
        if isinstance(item, annotated_types.Ge):
            lo = float(typing.cast(float, item.ge))
        elif isinstance(item, annotated_types.Gt):
            lo = float(typing.cast(float, item.gt)) + (1 if annotation is int else 1e-9)
        elif isinstance(item, annotated_types.Le):
            hi = float(typing.cast(float, item.le))
    if annotation is int:
        return st.integers(int(lo) if lo is not None else -(2**63), 2**64 - 1)
    if annotation is float:
        return st.floats(lo, hi, allow_nan=False, allow_infinity=False)
    if annotation is bool:
        return st.booleans()
    if annotation is str:
        return st.text(max_size=8)
    origin = typing.get_origin(annotation)
    if origin is Literal:
        return st.sampled_from(typing.get_args(annotation))
    if origin is typing.Union or str(origin) == "<class 'types.UnionType'>":
        (member,) = [a for a in typing.get_args(annotation) if a is not type(None)]
        return st.none() | _wire(member, [])
    if origin is tuple:
        args = typing.get_args(annotation)
        if len(args) == 2 and args[1] is Ellipsis:
            return st.lists(_wire(args[0], []), min_size=low, max_size=max(high, low))
        return st.tuples(*(_wire(a, []) for a in args)).map(list)
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return _bodies(annotation)
    if origin is dict:  # Command.args: what a command carries
        return st.dictionaries(st.text(max_size=6), st.integers(-5, 5) | st.text(max_size=4)
                               | st.lists(st.floats(-9, 9), max_size=3), max_size=3)
    raise AssertionError(f"no strategy for {annotation!r}")


def _bodies(model: type[BaseModel]) -> st.SearchStrategy[dict[str, Any]]:
    """Valid bodies of ``model``: every required field, each optional one or not."""
    required = {n: _wire(f.annotation, list(f.metadata)) for n, f in model.model_fields.items()
                if f.is_required()}
    optional = {n: _wire(f.annotation, list(f.metadata)) for n, f in model.model_fields.items()
                if not f.is_required()}
    return st.fixed_dictionaries(required, optional=optional)


# --------------------------------------------------------------------------- mutations


_junk = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1)
    | st.floats(allow_nan=True, width=64) | st.text(max_size=6) | st.binary(max_size=24)
    | st.sampled_from([math.nan, math.inf, -math.inf, -0.0, 2**64, 1.0, 0, -1, True]),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=4), inner,
                                                                max_size=3),
    max_leaves=8,
)


def _poisoned(value: Any, draw: st.DrawFn) -> Any:
    """``value`` with one element deep inside replaced (lists, packed floats, nested maps)."""
    if isinstance(value, bytes) and value and len(value) % 8 == 0:
        at = draw(st.integers(0, len(value) // 8 - 1))
        bad = draw(st.sampled_from([math.nan, math.inf, -math.inf, 1e308]))
        return value[: 8 * at] + struct.pack("<d", bad) + value[8 * at + 8:]
    if isinstance(value, list) and value:
        at = draw(st.integers(0, len(value) - 1))
        copy = list(value)
        copy[at] = _poisoned(value[at], draw) if draw(st.booleans()) else draw(_junk)
        return copy
    if isinstance(value, dict) and value:
        name = draw(st.sampled_from(sorted(value)))
        return value | {name: _poisoned(value[name], draw)}
    if isinstance(value, float):
        return draw(st.sampled_from([int(value) if math.isfinite(value) else 0, math.nan,
                                     -math.inf, str(value)]))
    if isinstance(value, bool):
        return int(value)
    if isinstance(value, int):
        return draw(st.sampled_from([float(value), -1, -(2**70), str(value), value != 0]))
    return draw(_junk)


@st.composite
def mutated(draw: st.DrawFn, model: type[BaseModel]) -> dict[Any, Any]:
    body = dict(draw(_bodies(model)))
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["replace", "poison", "delete", "extra", "retype"]))
        if op == "extra" or not body:
            body[draw(st.sampled_from(["colour", "step", "p", "x"]))] = draw(_junk)
            continue
        name = draw(st.sampled_from(sorted(body)))
        if op == "replace":
            body[name] = draw(_junk)
        elif op == "poison":
            body[name] = _poisoned(body[name], draw)
        elif op == "delete":
            del body[name]
        else:
            value = body[name]
            body[name] = draw(st.sampled_from([[value], {"v": value}, value if not isinstance(
                value, list) else tuple(value)]))
    return body


# --------------------------------------------------------------------------- the properties


def _same(a: Message | Rejection, b: Message | Rejection) -> None:
    if isinstance(a, Rejection) or isinstance(b, Rejection):
        assert a == b  # reason, detail, sender and step alike
        return
    assert type(a) is type(b)
    assert a == b
    assert repr(a) == repr(b)  # the same types too: 1 is not 1.0, -0.0 is not 0.0
    assert a.model_fields_set == b.model_fields_set


def _agree(model: type[Message], body: dict[Any, Any]) -> Message | None:
    """Check the property on one body; returns what the fast check made of it."""
    check = compile_body(model, max_depth=codec.MAX_NESTING)
    assert check is not None
    full = validated_body(model, body, "robot/1")
    fast = check(body)
    if fast is not None:
        assert isinstance(fast, model)
        _same(fast, full)
    if model in MESSAGE_TYPES.values():
        _same(body_message(model, body, "robot/1"), full)
    return fast if isinstance(fast, Message) else None


FAST_MODELS = [m for m in MODELS if m.KIND != "cmd"]


@pytest.mark.parametrize("model", FAST_MODELS, ids=lambda m: m.KIND)
@SETTINGS
@given(data=st.data())
def test_valid_bodies_take_the_fast_path_and_agree(model: type[Message],
                                                   data: st.DataObject) -> None:
    body = data.draw(_bodies(model))
    fast = _agree(model, body)
    if isinstance(validated_body(model, body), Message) and _plain_sums(body):
        assert fast is not None, body  # what a sender sends never needs pydantic


def _plain_sums(body: Any) -> bool:
    """No packed vector whose float sum overflows (those go the slow way, correctly)."""
    if isinstance(body, bytes):
        values = struct.unpack(f"<{len(body) // 8}d", body)
        return math.isfinite(sum(values))
    if isinstance(body, dict):
        return all(_plain_sums(v) for v in body.values())
    if isinstance(body, list):
        return all(_plain_sums(v) for v in body) and (
            not body or not all(isinstance(x, float) for x in body)
            or math.isfinite(sum(body)))
    return True


@pytest.mark.parametrize("model", FAST_MODELS, ids=lambda m: m.KIND)
@SETTINGS
@given(data=st.data())
def test_mutated_bodies_agree(model: type[Message], data: st.DataObject) -> None:
    _agree(model, data.draw(mutated(model)))


@pytest.mark.parametrize("message", one_of_each_message(), ids=lambda m: m.KIND)
def test_every_example_decodes_alike_both_ways(message: Message) -> None:
    body = msgpack.unpackb(msgpack.packb(message.model_dump(), use_bin_type=True), raw=False)
    model = type(message)
    _same(body_message(model, body), validated_body(model, body))
    assert body_message(model, body) == message
    env = codec.decode(codec.encode(message, "robot/1", 1))
    assert isinstance(env, Envelope) and env.body == message


def test_the_hot_kinds_have_a_fast_check_and_a_dict_field_has_none() -> None:
    for kind in HOT_KINDS:
        assert fast_check(MESSAGE_TYPES[kind]) is not None, kind
    assert fast_check(MESSAGE_TYPES["cmd"]) is None  # dict[str, float | int | str | ...]


def test_what_the_fast_check_cannot_reproduce_gets_no_fast_check() -> None:
    class Validated(Message):
        KIND: ClassVar[str] = "test_validated"
        step: int

        @field_validator("step")
        @classmethod
        def _even(cls, v: int) -> int:
            if v % 2:
                raise ValueError("odd")
            return v

    class Aliased(Message):
        KIND: ClassVar[str] = "test_aliased"
        step: int = Field(alias="k")

    class Strict(Message):
        KIND: ClassVar[str] = "test_strict"
        values: tuple[int, ...] = Field(strict=True)

    class Stripped(Message):
        model_config = ConfigDict(extra="forbid", frozen=True, str_strip_whitespace=True)
        KIND: ClassVar[str] = "test_stripped"
        name: str

    class Union(Message):
        KIND: ClassVar[str] = "test_union"
        x: int | float

    class Deep(Message):
        KIND: ClassVar[str] = "test_deep"
        x: tuple[tuple[tuple[int, ...], ...], ...]

    for model in (Validated, Aliased, Strict, Stripped, Union):
        assert compile_body(model, max_depth=codec.MAX_NESTING) is None, model.__name__
    assert compile_body(Deep, max_depth=3) is None  # body + 3 tuples: deeper than the limit
    assert compile_body(Deep, max_depth=4) is not None


@pytest.mark.parametrize("model", FAST_MODELS, ids=lambda m: m.KIND)
@SETTINGS
@given(data=st.data())
def test_the_generated_dump_is_model_dump(model: type[Message], data: st.DataObject) -> None:
    message = validated_body(model, data.draw(_bodies(model)))
    if isinstance(message, Rejection):
        return  # a body pydantic refuses is no message to send
    dump = compile_dump(model)
    assert dump is not None
    ours, theirs = dump(message), message.model_dump()
    assert ours == theirs
    assert msgpack.packb(ours, use_bin_type=True) == msgpack.packb(theirs, use_bin_type=True)


def test_a_model_that_serialises_its_own_way_keeps_pydantic_dump() -> None:
    class Serialised(Message):
        KIND: ClassVar[str] = "test_serialised"
        step: int

        @field_serializer("step")
        def _twice(self, v: int) -> int:
            return 2 * v

    class Excluded(Message):
        KIND: ClassVar[str] = "test_excluded"
        step: int = Field(exclude=True)

    for model in (Serialised, Excluded):
        assert compile_dump(model) is None, model.__name__
    assert compile_dump(MESSAGE_TYPES["cmd"]) is None  # a dict field
