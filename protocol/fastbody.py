"""A message body checked without pydantic, wherever that gives pydantic's answer.

``compile_body(model)`` turns a message model's fields into a plain-Python check of the body as
msgpack unpacked it: exact types (``int``, ``float``, ``bool``, ``str``, ``None``, ``Literal``,
tuples, ``PackedFloats``, nested models, ``X | None``), the ``ge``/``gt``/``le``/``lt`` bounds
of ``Field`` and its ``min_length``/``max_length`` on tuples and packed vectors, and every
float finite (packed float64 vectors included). A body that passes is
built with ``model_construct`` and is equal, field for field and in ``model_fields_set``, to
what ``model_validate`` returns for it.

A body that fails, or that takes anything other than the plain way (a lax conversion such as
an int for a float, a missing required field, an extra one, a non-finite float, a float sum
that overflows), gets ``None``: the codec then validates it in full, so every rejection keeps
pydantic's reason and text, and what pydantic accepts through a conversion is still accepted.
A model the check cannot express exactly (a dict or a union field, a validator, an alias, a
config that changes parsing, a nested ``Field``) gets no check at all (``compile_body`` returns
None) and always goes through pydantic. A new message kind made of the types above gets the
fast check with no code here.

Why: validating through pydantic and then walking the model for non-finite floats was ~24 us
of a ~30 us ADMM message decode; this check and ``model_construct`` take a few.
"""

from __future__ import annotations

import struct
import types
import typing
from collections.abc import Callable
from typing import Any, Final, Literal, Union

import annotated_types
from pydantic import BaseModel
from pydantic.fields import FieldInfo

from protocol.messages import PackedFloats

BodyCheck = Callable[[dict[Any, Any]], BaseModel | None]

# The one value no converter returns for a good input: "not the plain way, ask pydantic".
_NO: Final = object()
Converter = Callable[[Any], Any]

# Settings a model may have and keep the check exact: they do not change how input is parsed.
_NEUTRAL_CONFIG: Final = frozenset({"extra", "frozen", "title", "json_schema_extra",
                                    "use_attribute_docstrings", "defer_build"})
_PACKED_METADATA: Final = typing.get_args(PackedFloats)[1:]
_FLOAT_TUPLE: Final = typing.get_args(PackedFloats)[0]


class _Unsupported(Exception):
    """The annotation or model takes something the check does not reproduce exactly."""


def compile_body(model: type[BaseModel], *, max_depth: int) -> BodyCheck | None:
    """The fast check of ``model``'s bodies, or None when the model needs pydantic.

    ``max_depth``: the deepest body (in nested containers, the body itself counting one) the
    caller lets through; a model that can nest deeper gets no check, so anything the check
    accepts is within the caller's nesting limit."""
    try:
        return _model_check(model, max_depth, frozenset())
    except _Unsupported:
        return None


def _model_check(model: type[BaseModel], depth: int, inside: frozenset[type]) -> BodyCheck:
    if depth < 1 or model in inside:  # too deep, or a recursive model
        raise _Unsupported(model.__name__)
    decorators = model.__pydantic_decorators__
    if (decorators.validators or decorators.field_validators or decorators.root_validators
            or decorators.model_validators):
        raise _Unsupported(f"{model.__name__} has validators")
    if not set(model.model_config) <= _NEUTRAL_CONFIG:
        raise _Unsupported(f"{model.__name__} config {sorted(model.model_config)}")
    if model.__pydantic_post_init__ or model.__private_attributes__ \
            or model.__pydantic_root_model__:
        raise _Unsupported(f"{model.__name__} is not a plain model")
    inside = inside | {model}
    fields: list[tuple[str, Converter, bool]] = []
    for name, info in model.model_fields.items():
        _plain_field(info)
        conv = _converter(info.annotation, list(info.metadata), depth - 1, inside)
        fields.append((name, conv, info.is_required()))
    names = frozenset(name for name, _, _ in fields)
    required = frozenset(name for name, _, req in fields if req)
    construct = model.model_construct

    def check(body: dict[Any, Any]) -> BaseModel | None:
        keys = body.keys()
        if not keys <= names or not keys >= required:
            return None
        values: dict[str, Any] = {}
        for name, conv, _ in fields:
            if name in body:
                value = conv(body[name])
                if value is _NO:
                    return None
                values[name] = value
        return construct(**values)

    return check


def _plain_field(info: FieldInfo) -> None:
    """Refuse the field settings that change what validation does with the input."""
    # (``strict`` is not here: pydantic keeps it in the metadata, which ``_bounds`` refuses.)
    if info.alias is not None or info.validation_alias is not None \
            or info.discriminator is not None or info.validate_default:
        raise _Unsupported("field with an alias, a discriminator or a validated default")


def _lengths(metadata: list[Any]) -> tuple[list[Any], int, int | None]:
    """``metadata`` without its length limits, and the limits (min, max or None)."""
    rest: list[Any] = []
    low, high = 0, None
    for item in metadata:
        if isinstance(item, annotated_types.MinLen):
            low = max(low, item.min_length)
        elif isinstance(item, annotated_types.MaxLen):
            high = item.max_length if high is None else min(high, item.max_length)
        else:
            rest.append(item)
    return rest, low, high


def _sized(conv: Converter, low: int, high: int | None) -> Converter:
    """``conv`` whose result (a tuple) must have ``low`` to ``high`` items."""
    if low == 0 and high is None:
        return conv

    def sized(v: Any) -> Any:
        out = conv(v)
        if out is _NO or len(out) < low or (high is not None and len(out) > high):
            return _NO
        return out

    return sized


def _bounds(metadata: list[Any]) -> list[tuple[str, Any]]:
    """The numeric bounds of a field's metadata; anything else in it is unsupported."""
    out: list[tuple[str, Any]] = []
    for item in metadata:
        if isinstance(item, annotated_types.Ge):
            out.append(("ge", item.ge))
        elif isinstance(item, annotated_types.Gt):
            out.append(("gt", item.gt))
        elif isinstance(item, annotated_types.Le):
            out.append(("le", item.le))
        elif isinstance(item, annotated_types.Lt):
            out.append(("lt", item.lt))
        else:
            raise _Unsupported(f"metadata {item!r}")
    return out


def _within(bounds: list[tuple[str, Any]]) -> Callable[[Any], bool] | None:
    if not bounds:
        return None
    if len(bounds) == 1 and bounds[0][0] == "ge":
        lo = bounds[0][1]
        return lambda v: bool(v >= lo)

    def ok(v: Any) -> bool:
        for op, limit in bounds:
            if (op == "ge" and not v >= limit) or (op == "gt" and not v > limit) \
                    or (op == "le" and not v <= limit) or (op == "lt" and not v < limit):
                return False
        return True

    return ok


def _converter(annotation: Any, metadata: list[Any], depth: int,
               inside: frozenset[type]) -> Converter:
    """The converter of one value: the value as the model holds it, or ``_NO``."""
    origin = typing.get_origin(annotation)
    if origin is typing.Annotated:
        base, *extra = typing.get_args(annotation)
        return _converter(base, [*extra, *metadata], depth, inside)
    if annotation == _FLOAT_TUPLE and all(m in metadata for m in _PACKED_METADATA):
        # A ``Field``'s limits may come before or after the alias's own metadata.
        rest, low, high = _lengths([m for m in metadata if m not in _PACKED_METADATA])
        return _sized(_packed(_bounds(rest)), low, high)
    if origin is tuple:
        rest, low, high = _lengths(metadata)
        if _bounds(rest):
            raise _Unsupported(f"bounds on {annotation!r}")
        return _sized(_tuple(typing.get_args(annotation), depth, inside), low, high)
    bounds = _bounds(metadata)
    if annotation is int or annotation is float:
        return _number(annotation, _within(bounds))
    if bounds:
        raise _Unsupported(f"bounds on {annotation!r}")
    if annotation is bool or annotation is str:
        kind = annotation
        return lambda v: v if type(v) is kind else _NO
    if annotation is None or annotation is type(None):
        return lambda v: v if v is None else _NO
    if origin is Literal:
        allowed = frozenset((type(x), x) for x in typing.get_args(annotation))
        kinds = frozenset(kind for kind, _ in allowed)
        if not kinds <= {int, str, bool}:
            raise _Unsupported(f"{annotation!r}")
        return lambda v: v if type(v) in kinds and (type(v), v) in allowed else _NO
    if origin is Union or origin is types.UnionType:
        members = [a for a in typing.get_args(annotation) if a is not type(None)]
        if len(members) != 1 or len(typing.get_args(annotation)) != 2:
            raise _Unsupported(f"{annotation!r}: only X | None")
        inner = _converter(members[0], [], depth, inside)
        return lambda v: None if v is None else inner(v)
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        check = _model_check(annotation, depth, inside)
        return lambda v: _NO if type(v) is not dict or (m := check(v)) is None else m
    raise _Unsupported(f"{annotation!r}")


def _number(kind: type, within: Callable[[Any], bool] | None) -> Converter:
    # Exact types only: bool is an int to Python, and an int for a float field is converted by
    # pydantic (both go the slow way). ``v - v == 0.0`` is false exactly for NaN and +-inf.
    if kind is int:
        if within is None:
            return lambda v: v if type(v) is int else _NO
        return lambda v: v if type(v) is int and within(v) else _NO
    if within is None:
        return lambda v: v if type(v) is float and v - v == 0.0 else _NO
    return lambda v: v if type(v) is float and v - v == 0.0 and within(v) else _NO


# Unpackers of packed vectors by their length in bytes (a multiple of 8).
_STRUCTS: dict[int, struct.Struct] = {}


def _le_float64(size: int) -> struct.Struct:
    unpacker = _STRUCTS.get(size)
    if unpacker is None:
        unpacker = struct.Struct(f"<{size >> 3}d")
        if len(_STRUCTS) < 256:  # the lengths a run uses; anything else is made each time
            _STRUCTS[size] = unpacker
    return unpacker


def _all_finite(values: tuple[float, ...]) -> bool:
    # A NaN or an infinity anywhere makes the sum NaN or infinite; a finite sum means every
    # value is finite. (A sum that overflows only sends the body the slow way.)
    total = sum(values)
    return bool(total - total == 0.0)


def _packed(bounds: list[tuple[str, Any]]) -> Converter:
    """``PackedFloats``: little-endian float64 bytes (what we send) or a list of floats."""
    if bounds:
        raise _Unsupported("bounds on a packed vector")
    structs = _STRUCTS

    def conv(v: Any) -> Any:
        if type(v) is bytes:
            n = len(v)
            unpacker = structs.get(n)
            if unpacker is None:
                if n & 7:
                    return _NO
                unpacker = _le_float64(n)
            values = unpacker.unpack(v)
        elif type(v) is list and all(type(x) is float for x in v):
            values = tuple(v)
        else:
            return _NO
        total = sum(values)  # finite iff every value is (see ``_all_finite``)
        return values if total - total == 0.0 else _NO

    return conv


def _tuple(args: tuple[Any, ...], depth: int, inside: frozenset[type]) -> Converter:
    if depth < 1:
        raise _Unsupported("too deep")
    if len(args) == 2 and args[1] is Ellipsis:
        item = args[0]
        if item is bool or item is int:  # flags, robot ids: one type test per item, no call
            return lambda v: tuple(v) if type(v) is list and all(
                type(x) is item for x in v) else _NO
        if item is float:
            return lambda v: t if type(v) is list and all(type(x) is float for x in v) \
                and _all_finite(t := tuple(v)) else _NO
        conv = _converter(item, [], depth - 1, inside)

        def var(v: Any) -> Any:
            if type(v) is not list:
                return _NO
            out = []
            for x in v:
                y = conv(x)
                if y is _NO:
                    return _NO
                out.append(y)
            return tuple(out)

        return var
    if not args or Ellipsis in args:
        raise _Unsupported(f"tuple{list(args)}")
    convs = [_converter(a, [], depth - 1, inside) for a in args]
    if len(convs) == 2:  # a (round, values) pair of an ADMM history: unrolled, no loop
        first, second = convs

        def pair(v: Any) -> Any:
            if type(v) is not list or len(v) != 2:
                return _NO
            a = first(v[0])
            if a is _NO:
                return _NO
            b = second(v[1])
            return _NO if b is _NO else (a, b)

        return pair
    size = len(convs)

    def fixed(v: Any) -> Any:
        if type(v) is not list or len(v) != size:
            return _NO
        out = []
        for c, x in zip(convs, v, strict=True):
            y = c(x)
            if y is _NO:
                return _NO
            out.append(y)
        return tuple(out)

    return fixed
