"""A message body checked without pydantic, wherever that gives pydantic's answer.

``compile_body(model)`` turns a message model's fields into a plain-Python check of the body as
msgpack unpacked it: exact types (``int``, ``float``, ``bool``, ``str``, ``None``, ``Literal``,
tuples, ``PackedFloats``, nested models, ``X | None``), the ``ge``/``gt``/``le``/``lt`` bounds
of ``Field`` and its ``min_length``/``max_length`` on tuples and packed vectors, and every
float finite (packed float64 vectors included). The check of each model is generated Python
source, compiled once (``_Generator``). A body that passes is built as ``model_construct``
builds it and is equal, field for field and in ``model_fields_set``, to what
``model_validate`` returns for it.

A body that fails, or that takes anything other than the plain way (a lax conversion such as
an int for a float, a missing required field, an extra one, a non-finite float, a float sum
that overflows), gets ``None``: the codec then validates it in full, so every rejection keeps
pydantic's reason and text, and what pydantic accepts through a conversion is still accepted.
A model the check cannot express exactly (a dict or a union field, a validator, an alias, a
config that changes parsing, a nested ``Field``) gets no check at all (``compile_body`` returns
None) and always goes through pydantic. A new message kind made of the types above gets the
fast check with no code here.

``compile_dump(model)`` is the other direction: ``model_dump()`` as generated source, for the
same field types (pydantic's serializer, which called back into Python for every packed
vector, was most of an encode).

Why: validating through pydantic and then walking the model for non-finite floats was ~24 us
of a ~30 us ADMM message decode. A check made of one closure per value, with
``model_construct`` per entry, still took about 12 us per entry of a bundle (four entries in
example 3); the generated one takes about 3 (BENCHMARKS.md, "Per-message cost").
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

from protocol.messages import PackedFloats, trusted

BodyCheck = Callable[[dict[Any, Any]], BaseModel | None]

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
        return _Generator().model_check(model, max_depth, frozenset())
    except _Unsupported:
        return None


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


def _bounds(metadata: list[Any]) -> list[tuple[str, Any]]:
    """The numeric bounds of a field's metadata (as comparison operators); anything else in
    it is unsupported."""
    out: list[tuple[str, Any]] = []
    for item in metadata:
        if isinstance(item, annotated_types.Ge):
            out.append((">=", item.ge))
        elif isinstance(item, annotated_types.Gt):
            out.append((">", item.gt))
        elif isinstance(item, annotated_types.Le):
            out.append(("<=", item.le))
        elif isinstance(item, annotated_types.Lt):
            out.append(("<", item.lt))
        else:
            raise _Unsupported(f"metadata {item!r}")
    return out


# Unpackers of packed vectors by their length in bytes (a multiple of 8).
_STRUCTS: dict[int, struct.Struct] = {}


def _le_float64(size: int) -> struct.Struct:
    unpacker = _STRUCTS.get(size)
    if unpacker is None:
        unpacker = struct.Struct(f"<{size >> 3}d")
        if len(_STRUCTS) < 256:  # the lengths a run uses; anything else is made each time
            _STRUCTS[size] = unpacker
    return unpacker


class _Generator:
    """Writes each model's check as the source of one plain function (straight-line type
    tests, a loop per variable-length tuple, a call per nested model) and compiles it: a
    chain of one closure per value cost a call each, most of a bundle's check.

    Every value is tested the one plain way: ``type(v) is int`` (bool is an int to Python,
    and an int for a float field is converted by pydantic: both go the slow way), a float
    ``v - v == 0.0`` (false exactly for NaN and +-inf), a float vector by its sum (a NaN or
    an infinity anywhere makes it non-finite; a sum that overflows only sends the body the
    slow way). A failed test returns None from the whole check. The model is built by
    ``protocol.messages.trusted``, as ``model_construct`` builds it without its per-field
    bookkeeping; a body that leaves out a field with a default goes through
    ``model_construct`` itself."""

    def __init__(self) -> None:
        self.namespace: dict[str, Any] = {
            "_structs": _STRUCTS, "_le_float64": _le_float64, "_trusted": trusted,
            "_dict": dict, "_list": list, "_bytes": bytes,
            "_float": float, "_int": int, "_bool": bool, "_str": str, "_tuple": tuple,
            "_len": len, "_sum": sum, "_type": type, "_absent": object(),
        }
        self._names = 0

    def name(self, hint: str, value: Any = None) -> str:
        """A fresh name in the generated code (bound to ``value`` when given)."""
        self._names += 1
        name = f"_{hint}{self._names}"
        if value is not None:
            self.namespace[name] = value
        return name

    def model_check(self, model: type[BaseModel], depth: int,
                    inside: frozenset[type]) -> BodyCheck:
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
        fields = model.model_fields
        names = self.name("names", frozenset(fields))
        required = self.name("required", frozenset(n for n, f in fields.items()
                                                   if f.is_required()))
        cls = self.name("cls", model)
        construct = self.name("construct", model.model_construct)
        # What ``model_construct`` keeps of extra input: an empty dict when extra is allowed.
        extra = f"{self.name('extra', {})}.copy()" \
            if model.model_config.get("extra") == "allow" else "None"
        func = self.name("check")
        lines = [f"def {func}(body):",
                 "    keys = body.keys()",
                 f"    if not keys <= {names} or not keys >= {required}:",
                 "        return None",
                 "    values = {}"]
        for name, info in fields.items():
            _plain_field(info)
            value, out = self.name("v"), self.name("x")
            indent = "    "
            if info.is_required():
                lines.append(f"{indent}{value} = body[{name!r}]")
            else:  # one lookup, not two
                lines += [f"{indent}{value} = body.get({name!r}, _absent)",
                          f"{indent}if {value} is not _absent:"]
                indent = "        "
            self.value(info.annotation, list(info.metadata), depth - 1, inside, value, out,
                       lines, indent)
            lines.append(f"{indent}values[{name!r}] = {out}")
        lines += [f"    if _len(values) != {len(fields)}:",
                  f"        return {construct}(**values)",
                  f"    return _trusted({cls}, values, {extra})"]
        exec("\n".join(lines), self.namespace)  # our own code, from the model
        check: BodyCheck = self.namespace[func]
        return check

    def value(self, annotation: Any, metadata: list[Any], depth: int, inside: frozenset[type],
              src: str, dst: str, lines: list[str], indent: str) -> None:
        """Append the lines that test ``src`` and set ``dst`` to the value as the model holds
        it (or return None from the check)."""
        fail = f"{indent}    return None"
        origin = typing.get_origin(annotation)
        if origin is typing.Annotated:
            base, *extra = typing.get_args(annotation)
            self.value(base, [*extra, *metadata], depth, inside, src, dst, lines, indent)
            return
        if annotation == _FLOAT_TUPLE and all(m in metadata for m in _PACKED_METADATA):
            # A ``Field``'s limits may come before or after the alias's own metadata.
            rest, low, high = _lengths([m for m in metadata if m not in _PACKED_METADATA])
            if _bounds(rest):
                raise _Unsupported("bounds on a packed vector")
            unpacker, total = self.name("u"), self.name("s")
            lines += [f"{indent}if _type({src}) is _bytes:",
                      f"{indent}    {unpacker} = _structs.get(_len({src}))",
                      f"{indent}    if {unpacker} is None:",
                      f"{indent}        if _len({src}) & 7:",
                      f"{indent}            return None",
                      f"{indent}        {unpacker} = _le_float64(_len({src}))",
                      f"{indent}    {dst} = {unpacker}.unpack({src})",
                      f"{indent}elif _type({src}) is _list:",
                      *self._all_of(src, "_float", indent + "    "),
                      f"{indent}    {dst} = _tuple({src})",
                      f"{indent}else:",
                      fail,
                      f"{indent}{total} = _sum({dst})",
                      f"{indent}if not {total} - {total} == 0.0:",
                      fail]
            self._sized(dst, low, high, lines, indent)
            return
        if origin is tuple:
            rest, low, high = _lengths(metadata)
            if _bounds(rest):
                raise _Unsupported(f"bounds on {annotation!r}")
            self._tuple(typing.get_args(annotation), depth, inside, src, dst, lines, indent)
            self._sized(dst, low, high, lines, indent)
            return
        bounds = _bounds(metadata)
        if annotation is int or annotation is float:
            test = f"_type({src}) is not _int" if annotation is int else \
                f"_type({src}) is not _float or not {src} - {src} == 0.0"
            for op, limit in bounds:
                test += f" or not {src} {op} {self.name('limit', limit)}"
            lines += [f"{indent}if {test}:", fail, f"{indent}{dst} = {src}"]
            return
        if bounds:
            raise _Unsupported(f"bounds on {annotation!r}")
        if annotation is bool or annotation is str:
            kind = "_bool" if annotation is bool else "_str"
            lines += [f"{indent}if _type({src}) is not {kind}:", fail, f"{indent}{dst} = {src}"]
            return
        if annotation is None or annotation is type(None):
            lines += [f"{indent}if {src} is not None:", fail, f"{indent}{dst} = None"]
            return
        if origin is Literal:
            allowed = frozenset((type(x), x) for x in typing.get_args(annotation))
            kinds = frozenset(kind for kind, _ in allowed)
            if not kinds <= {int, str, bool}:
                raise _Unsupported(f"{annotation!r}")
            kind = self.name("kind")
            lines += [f"{indent}{kind} = _type({src})",
                      f"{indent}if {kind} not in {self.name('kinds', kinds)} "
                      f"or ({kind}, {src}) not in {self.name('allowed', allowed)}:",
                      fail, f"{indent}{dst} = {src}"]
            return
        if origin is Union or origin is types.UnionType:
            members = [a for a in typing.get_args(annotation) if a is not type(None)]
            if len(members) != 1 or len(typing.get_args(annotation)) != 2:
                raise _Unsupported(f"{annotation!r}: only X | None")
            lines += [f"{indent}if {src} is None:", f"{indent}    {dst} = None",
                      f"{indent}else:"]
            self.value(members[0], [], depth, inside, src, dst, lines, indent + "    ")
            return
        if isinstance(annotation, type) and issubclass(annotation, BaseModel):
            check = self.name("model", self.model_check(annotation, depth, inside))
            lines += [f"{indent}if _type({src}) is not _dict:", fail,
                      f"{indent}{dst} = {check}({src})",
                      f"{indent}if {dst} is None:", fail]
            return
        raise _Unsupported(f"{annotation!r}")

    @staticmethod
    def _all_of(src: str, kind: str, indent: str) -> list[str]:
        """Lines that return None unless every item of the list ``src`` is exactly ``kind``."""
        return [f"{indent}for _item in {src}:",
                f"{indent}    if _type(_item) is not {kind}:",
                f"{indent}        return None"]

    @staticmethod
    def _sized(dst: str, low: int, high: int | None, lines: list[str], indent: str) -> None:
        tests = ([f"_len({dst}) < {low}"] if low else []) \
            + ([f"_len({dst}) > {high}"] if high is not None else [])
        if tests:
            lines += [f"{indent}if {' or '.join(tests)}:", f"{indent}    return None"]

    def _tuple(self, args: tuple[Any, ...], depth: int, inside: frozenset[type], src: str,
               dst: str, lines: list[str], indent: str) -> None:
        if depth < 1:
            raise _Unsupported("too deep")
        fail = f"{indent}    return None"
        if len(args) == 2 and args[1] is Ellipsis:
            item = args[0]
            lines += [f"{indent}if _type({src}) is not _list:", fail]
            if item is bool or item is int or item is float:
                # Flags, robot ids, plain floats: one type test per item, no call.
                lines += self._all_of(src, {bool: "_bool", int: "_int", float: "_float"}[item],
                                      indent)
                lines.append(f"{indent}{dst} = _tuple({src})")
                if item is float:
                    total = self.name("s")
                    lines += [f"{indent}{total} = _sum({dst})",
                              f"{indent}if not {total} - {total} == 0.0:", fail]
                return
            out, each, conv = self.name("out"), self.name("e"), self.name("c")
            lines += [f"{indent}{out} = []", f"{indent}for {each} in {src}:"]
            self.value(item, [], depth - 1, inside, each, conv, lines, indent + "    ")
            lines += [f"{indent}    {out}.append({conv})", f"{indent}{dst} = _tuple({out})"]
            return
        if not args or Ellipsis in args:
            raise _Unsupported(f"tuple{list(args)}")
        lines += [f"{indent}if _type({src}) is not _list or _len({src}) != {len(args)}:", fail]
        parts = []
        for k, arg in enumerate(args):
            each, conv = self.name("e"), self.name("c")
            lines.append(f"{indent}{each} = {src}[{k}]")
            self.value(arg, [], depth - 1, inside, each, conv, lines, indent)
            parts.append(conv)
        lines.append(f"{indent}{dst} = ({', '.join(parts)},)")


# --------------------------------------------------------------------------- dump

BodyDump = Callable[[BaseModel], dict[str, Any]]


def compile_dump(model: type[BaseModel]) -> BodyDump | None:
    """``model``'s ``model_dump()`` as generated source, or None when the model has a field
    it does not reproduce (a dict, a union, anything ``compile_body`` would not take).

    The dump is the same map with the same values in the same order (packed vectors as
    float64 LE bytes, nested models as maps, tuples as tuples), so its msgpack is the same
    bytes; it reads the model's attributes directly instead of running pydantic's
    serializer, which called back into Python for every packed vector (a bundle's dump was
    most of its 16 us encode)."""
    if compile_body(model, max_depth=1 << 10) is None:  # the same field types, any depth
        return None
    try:
        return _Dumper().model_dump(model)
    except _Unsupported:
        return None


def _float64_le(values: tuple[float, ...]) -> bytes:
    """A float vector as ``PackedFloats`` serialises it."""
    packed: bytes = _le_float64(len(values) << 3).pack(*values)
    return packed


class _Dumper:
    """Writes each model's dump as one function returning a dict display."""

    def __init__(self) -> None:
        self.namespace: dict[str, Any] = {"_pack": _float64_le, "_tuple": tuple}
        self._names = 0
        self._done: dict[type, str] = {}

    def name(self, hint: str) -> str:
        self._names += 1
        return f"_{hint}{self._names}"

    def model_dump(self, model: type[BaseModel]) -> BodyDump:
        func = self._model(model)
        dump: BodyDump = self.namespace[func]
        return dump

    def _model(self, model: type[BaseModel]) -> str:
        done = self._done.get(model)
        if done is not None:
            return done
        decorators = model.__pydantic_decorators__
        if decorators.field_serializers or decorators.model_serializers \
                or model.model_computed_fields:
            raise _Unsupported(f"{model.__name__} serialises its own way")
        func = self._done[model] = self.name("dump")
        items = []
        for name, info in model.model_fields.items():
            if info.exclude is not None:
                raise _Unsupported(f"{model.__name__}.{name} is excluded")
            value = f"d[{name!r}]"
            items.append(f"{name!r}: {self.value(info.annotation, list(info.metadata), value)}")
        source = f"def {func}(m):\n    d = m.__dict__\n    return {{{', '.join(items)}}}"
        exec(source, self.namespace)  # our own code, from the model
        return func

    def value(self, annotation: Any, metadata: list[Any], src: str) -> str:
        """The expression of ``src``'s dumped value."""
        origin = typing.get_origin(annotation)
        if origin is typing.Annotated:
            base, *extra = typing.get_args(annotation)
            return self.value(base, [*extra, *metadata], src)
        if annotation == _FLOAT_TUPLE and all(m in metadata for m in _PACKED_METADATA):
            return f"_pack({src})"
        if origin is tuple:
            args = typing.get_args(annotation)
            if len(args) == 2 and args[1] is Ellipsis:
                item = self.name("e")
                inner = self.value(args[0], [], item)
                return src if inner == item else \
                    f"_tuple([{inner} for {item} in {src}])"
            parts = [self.value(arg, [], f"{src}[{k}]") for k, arg in enumerate(args)]
            if all(part == f"{src}[{k}]" for k, part in enumerate(parts)):
                return src
            return f"({', '.join(parts)},)"
        if origin is Union or origin is types.UnionType:
            members = [a for a in typing.get_args(annotation) if a is not type(None)]
            inner = self.value(members[0], [], src)
            return src if inner == src else f"(None if {src} is None else {inner})"
        if isinstance(annotation, type) and issubclass(annotation, BaseModel):
            return f"{self._model(annotation)}({src})"
        if annotation in (int, float, bool, str, None, type(None)) or origin is Literal:
            return src
        raise _Unsupported(f"{annotation!r}")
