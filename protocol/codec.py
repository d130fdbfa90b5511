"""The envelope codec: every payload on the wire is one msgpack map

    {v: 2, kind, sender, seq, t_send_ns, body, mac}

``body`` is a bin: the msgpack of the message model's ``model_dump()`` (a map; packed float
vectors in it are float64 LE bytes). ``mac`` is HMAC-SHA256, when the run has a key, over the
msgpack array ``[v, kind, sender, seq, t_send_ns]`` followed by ``body``'s bytes exactly as
they travel; without a key it is the plain SHA-256 digest of the same bytes. The array is
packed in msgpack's shortest forms (integers in their shortest encoding, strings as str), so
a peer written in another language computes the same bytes from the fields; the body is
signed as it is, so nobody has to reproduce anybody's map order, and the receiver never
rebuilds or repacks it. (Version 1 signed a canonical form of the unpacked body, re-sorted
and re-packed on every send and receive: ~15 us a message, half of a decode. A version-1
payload is rejected ``wrong_version`` with a detail that says so.)

What is protected. With a run key: authenticity and integrity (nobody without the key can
make a payload any receiver accepts) and, with ``ReplayGuard``, no replays. Without a key the
digest catches corruption (a bit flipped on the way or in a copy: rejected ``bad_mac``, so it
cannot move a receiver's replay window), but it is no defence against forgery: anyone on the
router can compute it, and a well-formed forged message is accepted like a genuine one. What
still holds without a key is that forged input cannot crash a receiver, put a non-finite
number into its math (``non_finite``), or push a sender's replay window more than
``MAX_SEQ_LEAD_US`` beyond the receiver's clock. Without a key no HMAC is computed.

Pure: no IO. ``decode`` never raises; it returns an ``Envelope`` or a ``Rejection`` naming the
first check that failed, in this order: size, msgpack, version, envelope fields, mac, kind,
expected kind, body msgpack, body, finite. The mac is checked before the body is even
unpacked, so an unauthenticated sender never reaches the body's parser or pydantic.

The body of a kind whose model ``protocol.fastbody`` can express (every hot kind: ticks, ADMM
messages, controls, telemetry) is checked on the unpacked map by a function generated from the
model and built as ``model_construct`` builds it; whatever fails that check is validated in
full by pydantic, so a rejection has the same reason and text either way. Such a body is also
dumped for sending by a generated ``model_dump`` (the same map, so the same bytes).
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import math
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from enum import StrEnum
from functools import lru_cache
from typing import Any, Final

import msgpack
from pydantic import BaseModel, ValidationError

from protocol.fastbody import BodyCheck, BodyDump, compile_body, compile_dump
from protocol.messages import MESSAGE_TYPES, Message

VERSION: Final = 2
DEFAULT_MAX_BYTES: Final = 1 << 20
MAC_BYTES: Final = hashlib.sha256().digest_size
UINT64_MAX: Final = (1 << 64) - 1

_REQUIRED_FIELDS: Final = ("v", "kind", "sender", "seq", "t_send_ns", "body")
_REQUIRED_SET: Final = frozenset(_REQUIRED_FIELDS)
_ALL_FIELDS: Final = frozenset((*_REQUIRED_FIELDS, "mac"))
_DETAIL_CHARS: Final = 200  # details may quote attacker-chosen text: keep log lines short
# Real bodies nest 3 levels at most (body, history, entry); the limit keeps pydantic and
# ``first_non_finite`` far from Python's recursion limit. The envelope itself holds only
# scalars and bins (checked field by field), so only the body is measured.
MAX_NESTING: Final = 32
# ``Outbound`` starts a sender's seq at its wall clock in microseconds and counts one per
# message, so no sender sending fewer than a million messages a second is ahead of its clock.
# A seq more than this ahead of the receiver's clock (10 s of clock skew between machines) was
# not sent by a genuine sender: taking it as the newest would put every genuine message after
# it "out of order" for as long as the lead lasts.
MAX_SEQ_LEAD_US: Final = 10_000_000

logger = logging.getLogger("safeform.codec")


class RejectReason(StrEnum):
    too_large = "too_large"
    malformed = "malformed"  # not msgpack, not a map, trailing bytes, truncated (or its body)
    wrong_version = "wrong_version"
    unknown_kind = "unknown_kind"
    bad_field = "bad_field"  # an envelope field is missing, unexpected or of the wrong type
    invalid_body = "invalid_body"  # the body failed its model's validation
    missing_mac = "missing_mac"
    bad_mac = "bad_mac"
    replayed = "replayed"
    out_of_order = "out_of_order"  # older than the replay window
    unknown_sender = "unknown_sender"
    wrong_kind = "wrong_kind"  # valid, but not the kind the caller expected on this key
    non_finite = "non_finite"  # a float of the body is NaN or infinite
    seq_ahead = "seq_ahead"  # seq further ahead of the receiver's clock than any sender gets
    overflow = "overflow"  # dropped unread: more arrived than the receiver's queue holds


@dataclass(frozen=True, slots=True)
class Rejection:
    """Why a payload was dropped. For a body that failed its checks (``invalid_body``,
    ``non_finite``) after the envelope passed its own (and its mac, with a key), ``sender``
    and the body's ``step`` (when it has an integer one) say whose message for which step it
    was: a lock-step sim brakes that robot instead of waiting for a control that will not
    come. Without a run key they are only what the payload claims."""

    reason: RejectReason
    detail: str
    sender: str | None = None
    step: int | None = None


@dataclass(frozen=True, slots=True)
class Envelope:
    version: int
    kind: str
    sender: str
    seq: int
    t_send_ns: int
    body: Message
    mac: bytes | None


# --------------------------------------------------------------------------- encode


_packers = threading.local()


def _packb(obj: object) -> bytes:
    """``msgpack.packb`` with one reused ``Packer`` per thread: building a Packer is most of
    packing a small object (0.55 of 0.8 us for a header). A Packer is not safe to share
    between threads, hence one each."""
    packer = getattr(_packers, "packer", None)
    if packer is None:
        packer = _packers.packer = msgpack.Packer(use_bin_type=True)
    packed: bytes = packer.pack(obj)
    return packed


def encode(
    message: Message,
    sender: str,
    seq: int,
    *,
    key: bytes | None = None,
    t_send_ns: int | None = None,
) -> bytes:
    """One message as an envelope payload; ``t_send_ns`` defaults to ``time.time_ns()``.

    Raises ValueError for a message type that is not in ``MESSAGE_TYPES`` or a ``seq`` /
    ``t_send_ns`` outside 0..2^64-1 (programming errors, not wire input).
    """
    kind = message.KIND
    model = type(message)
    if MESSAGE_TYPES.get(kind) is not model:
        raise ValueError(f"{model.__name__} is not a registered message type")
    return seal(kind, sender, seq, _packb(body_dump(model)(message)), key=key,
                t_send_ns=t_send_ns)


def seal(kind: str, sender: str, seq: int, body: bytes, *, key: bytes | None = None,
         t_send_ns: int | None = None, version: int = VERSION) -> bytes:
    """An envelope around ``body``, packed bytes taken as they are (not checked against any
    model), with its mac: ``encode`` after the body is packed, and what tests and tools use
    to make a payload with any body a sender could sign. Raises ValueError for an empty
    ``sender`` or a ``seq`` / ``t_send_ns`` outside 0..2^64-1."""
    if not sender:
        raise ValueError("sender must be a non-empty string")
    t_ns = time.time_ns() if t_send_ns is None else t_send_ns
    for name, value in (("seq", seq), ("t_send_ns", t_ns)):
        if not 0 <= value <= UINT64_MAX:
            raise ValueError(f"{name} = {value} is outside 0..2^64-1")
    return _packb({
        "v": version,
        "kind": kind,
        "sender": sender,
        "seq": seq,
        "t_send_ns": t_ns,
        "body": body,
        "mac": _mac(key, version, kind, sender, seq, t_ns, body),
    })


@lru_cache(maxsize=8)
def _keyed(key: bytes) -> Any:
    """HMAC-SHA256 with ``key`` and no message yet: the key's inner and outer pads hashed once
    per key, then ``copy()`` per message (1 us less than ``hmac.new`` each time). The cached
    object is never updated itself, so copying it from any thread is safe."""
    return hmac.new(key, digestmod=hashlib.sha256)


def _mac(key: bytes | None, version: int, kind: str, sender: str, seq: int, t_send_ns: int,
         body: bytes) -> bytes:
    """HMAC-SHA256 with ``key``; without a key the plain SHA-256 digest (integrity only) and
    no HMAC work. Over the header array, then the body's bytes as they are (no copy)."""
    header = _packb([version, kind, sender, seq, t_send_ns])
    h = hashlib.sha256(header) if key is None else _keyed(key).copy()
    if key is not None:
        h.update(header)
    h.update(body)
    digest: bytes = h.digest()
    return digest


# --------------------------------------------------------------------------- decode


def decode(
    payload: bytes | bytearray | memoryview,
    *,
    key: bytes | None = None,
    expect_kind: str | None = None,
    max_bytes: int = DEFAULT_MAX_BYTES,
) -> Envelope | Rejection:
    """Parse and check one payload. Never raises, whatever ``payload`` holds.

    With ``key``, a payload without a mac or with a wrong one is rejected; without a key a
    mac, when present, must be the payload's SHA-256 digest (a payload without one is taken
    unchecked: a peer that does not compute it is no less trusted than a forger). With
    ``expect_kind``, any other (known) kind is ``wrong_kind``. A body with a NaN or infinite
    float anywhere is ``non_finite``.
    """
    try:
        return _decode(payload, key, expect_kind, max_bytes)
    except Exception as err:  # the boundary: nothing may escape into a Zenoh callback
        return _reject(RejectReason.malformed, f"unexpected {type(err).__name__}: {err}")


def _reject(reason: RejectReason, detail: str, *, sender: str | None = None,
            body: dict[Any, Any] | None = None) -> Rejection:
    if len(detail) > _DETAIL_CHARS:
        detail = detail[: _DETAIL_CHARS - 3] + "..."
    step = None if body is None else body.get("step")
    return Rejection(reason, detail, sender, step if _is_int(step) else None)


def _is_int(value: object) -> bool:
    # bool is an int subclass in Python, but msgpack true/false is not an integer on the wire
    return isinstance(value, int) and not isinstance(value, bool)


def _unpack(payload: bytes | bytearray | memoryview) -> Any:
    try:
        return msgpack.unpackb(payload, raw=False, strict_map_key=True, use_list=True)
    except msgpack.ExtraData as err:
        raise _Malformed(f"trailing bytes after the envelope ({len(err.extra)} bytes)") from None
    except msgpack.StackError:
        raise _Malformed("nested too deeply") from None
    except ValueError as err:
        # msgpack's ValueError covers truncation, bad UTF-8 and non-str map keys;
        # FormatError (a reserved type byte) is also a ValueError subclass.
        text = str(err) or type(err).__name__
        if "incomplete" in text:
            text = f"truncated: {text}"
        raise _Malformed(f"not msgpack: {text}") from None


class _Malformed(Exception):
    pass


def _nesting_exceeds(obj: Any, limit: int) -> bool:
    """Whether containers nest deeper than ``limit`` levels (iterative: no recursion).

    Level by level, queueing containers only: leaves (most of a payload) are looked at once
    and never pushed. The former depth-first walk pushed every value with its depth and was
    a third of each decode (5.4 us of a ShareRound's 16; this: 1.4 us). ``obj`` comes from
    msgpack, so containers are exactly ``dict`` and ``list``."""
    level: list[Any] = [obj] if type(obj) in (dict, list) else []
    depth = 1
    while level:
        if depth > limit:
            return True
        below: list[Any] = []
        for node in level:
            for child in node.values() if type(node) is dict else node:
                kind = type(child)
                if kind is dict or kind is list:
                    below.append(child)
        level = below
        depth += 1
    return False


def _version_detail(version: int) -> str:
    if version == 1:
        return (f"version 1 (an older safeform's envelope, with the body as a map and a mac "
                f"over its canonical form), expected {VERSION}: every process of a run must "
                f"run the same safeform")
    return f"version {version}, expected {VERSION}"


def _decode(payload: object, key: bytes | None, expect_kind: str | None,
            max_bytes: int) -> Envelope | Rejection:
    if not isinstance(payload, bytes | bytearray | memoryview):
        return _reject(RejectReason.malformed, f"payload is {type(payload).__name__}, not bytes")
    size = len(payload) if type(payload) is bytes else memoryview(payload).nbytes
    if size > max_bytes:
        return _reject(RejectReason.too_large, f"{size} bytes > limit {max_bytes}")
    try:
        obj = _unpack(payload)
    except _Malformed as err:
        return _reject(RejectReason.malformed, str(err))
    if not isinstance(obj, dict):
        return _reject(RejectReason.malformed, f"envelope is a {type(obj).__name__}, not a map")

    # Version first: another version may lay the envelope out differently.
    if "v" not in obj:
        return _reject(RejectReason.bad_field, "missing field 'v'")
    version = obj["v"]
    if not _is_int(version):
        return _reject(RejectReason.bad_field, f"'v' is {type(version).__name__}, not int")
    if version != VERSION:
        return _reject(RejectReason.wrong_version, _version_detail(version))

    # Set comparisons first: the lists that name the culprits are only built for a reject.
    if not obj.keys() >= _REQUIRED_SET:
        missing = [f for f in _REQUIRED_FIELDS if f not in obj]
        return _reject(RejectReason.bad_field, f"missing field(s) {', '.join(missing)}")
    if not obj.keys() <= _ALL_FIELDS:
        extra = sorted(repr(k) for k in obj if k not in _ALL_FIELDS)
        return _reject(RejectReason.bad_field, f"unexpected field(s) {', '.join(extra)}")
    kind, sender, seq = obj["kind"], obj["sender"], obj["seq"]
    t_send_ns, packed_body, mac = obj["t_send_ns"], obj["body"], obj.get("mac")
    # Exact type tests: msgpack makes exactly str, int, bytes (and bool, which is no int here).
    if type(kind) is not str:
        return _reject(RejectReason.bad_field, f"'kind' is {type(kind).__name__}, not str")
    if type(sender) is not str or not sender:
        return _reject(RejectReason.bad_field, "'sender' is not a non-empty str")
    if type(seq) is not int or not 0 <= seq <= UINT64_MAX:
        return _reject(RejectReason.bad_field, "'seq' is not an int in 0..2^64-1")
    if type(t_send_ns) is not int or not 0 <= t_send_ns <= UINT64_MAX:
        return _reject(RejectReason.bad_field, "'t_send_ns' is not an int in 0..2^64-1")
    if type(packed_body) is not bytes:
        return _reject(RejectReason.bad_field,
                       f"'body' is {type(packed_body).__name__}, not bin (packed msgpack)")
    if mac is not None and type(mac) is not bytes:
        return _reject(RejectReason.bad_field, f"'mac' is {type(mac).__name__}, not bin")

    if key is not None and mac is None:
        return _reject(RejectReason.missing_mac, f"no mac from {sender!r}")
    if mac is not None:
        expected = _mac(key, version, kind, sender, seq, t_send_ns, packed_body)
        if not hmac.compare_digest(expected, mac):
            if key is None:
                return _reject(RejectReason.bad_mac, f"digest mismatch from {sender!r}")
            # Only on a reject: tell an unsigned sender (a run started without the key) from
            # a wrong key or a tampered payload.
            unsigned = _mac(None, version, kind, sender, seq, t_send_ns, packed_body)
            if hmac.compare_digest(unsigned, mac):
                return _reject(RejectReason.missing_mac, f"no mac from {sender!r} (unsigned)")
            return _reject(RejectReason.bad_mac, f"mac mismatch from {sender!r}")

    model = MESSAGE_TYPES.get(kind)
    if model is None:
        return _reject(RejectReason.unknown_kind, f"kind {kind!r}")
    if expect_kind is not None and kind != expect_kind:
        return _reject(RejectReason.wrong_kind, f"kind {kind!r}, expected {expect_kind!r}")
    try:
        body = _unpack(packed_body)
    except _Malformed as err:
        return _reject(RejectReason.malformed, f"{kind} body: {err}", sender=sender)
    if not isinstance(body, dict):
        return _reject(RejectReason.bad_field, f"'body' holds a {type(body).__name__}, not a map",
                       sender=sender)
    message = body_message(model, body, sender)
    if isinstance(message, Rejection):
        return message
    return Envelope(version, kind, sender, seq, t_send_ns, message, mac)


_FAST: dict[type[Message], BodyCheck | None] = {}
_DUMPS: dict[type[BaseModel], BodyDump] = {}


def body_dump(model: type[Message]) -> BodyDump:
    """``model``'s ``model_dump`` for the wire: the generated one (``protocol.fastbody``,
    the same map) where the model allows it, else pydantic's."""
    try:
        return _DUMPS[model]
    except KeyError:
        dump = _DUMPS[model] = compile_dump(model) or model.model_dump
        return dump


def fast_check(model: type[Message]) -> BodyCheck | None:
    """``model``'s fast body check (``protocol.fastbody``), made on first use (a kind added to
    ``MESSAGE_TYPES`` gets one with no code here), or None: that kind is always validated."""
    try:
        return _FAST[model]
    except KeyError:
        check = _FAST[model] = compile_body(model, max_depth=MAX_NESTING)
        return check


def body_message(model: type[Message], body: dict[Any, Any],
                 sender: str | None = None) -> Message | Rejection:
    """The message of an unpacked body: the fast check, and full validation for whatever it
    does not take (``validated_body``: the same answer, slower)."""
    check = fast_check(model)
    if check is not None:
        message = check(body)
        if message is not None:
            assert isinstance(message, model)
            return message
    return validated_body(model, body, sender)


def validated_body(model: type[Message], body: dict[Any, Any],
                   sender: str | None = None) -> Message | Rejection:
    """The message of an unpacked body through pydantic and ``first_non_finite``: the
    reference the fast check agrees with, and where every rejection's text comes from."""
    kind = model.KIND
    if _nesting_exceeds(body, MAX_NESTING):
        return _reject(RejectReason.malformed, f"{kind} body nested too deeply "
                       f"(> {MAX_NESTING} levels)", sender=sender)
    try:
        message = model.model_validate(body)
    except ValidationError as err:
        # A NaN or inf that also broke a bound (``ge=0``) is reported as what it is.
        for e in err.errors():
            value = e.get("input")
            if isinstance(value, float) and not math.isfinite(value):
                where = ".".join(str(x) for x in e["loc"]) or "<body>"
                return _reject(RejectReason.non_finite, f"{kind}: {where} is not a finite number",
                               sender=sender, body=body)
        problems = "; ".join(
            f"{'.'.join(str(x) for x in e['loc']) or '<body>'}: {e['msg']}"
            for e in err.errors()[:3]
        )
        return _reject(RejectReason.invalid_body, f"{kind}: {problems}", sender=sender,
                       body=body)
    bad_path = first_non_finite(message)
    if bad_path is not None:
        return _reject(RejectReason.non_finite, f"{kind}: {bad_path} is not a finite number",
                       sender=sender, body=body)
    return message


def first_non_finite(message: BaseModel) -> str | None:
    """The path of the first NaN or infinite float in ``message`` (any depth), or None.

    Checked on the validated model, not the raw body, so packed float64 vectors (bytes on the
    wire) are covered too. Iterative, so a deep body costs no recursion."""
    stack: list[tuple[str, object]] = [(name, getattr(message, name))
                                       for name in reversed(type(message).model_fields)]
    while stack:
        path, value = stack.pop()
        if isinstance(value, float):
            if not math.isfinite(value):
                return path
        elif isinstance(value, tuple | list):
            stack.extend((f"{path}.{k}", x) for k, x in reversed(list(enumerate(value))))
        elif isinstance(value, dict):
            stack.extend((f"{path}.{k}", x) for k, x in reversed(list(value.items())))
        elif isinstance(value, BaseModel):
            stack.extend((f"{path}.{name}", getattr(value, name))
                         for name in reversed(type(value).model_fields))
    return None


# --------------------------------------------------------------------------- replay


class ReplayGuard:
    """Per-sender anti-replay window on ``seq``, as in IPsec (RFC 4303 §3.4.3).

    For each sender it keeps the highest ``seq`` accepted and a bitmap of the ``window``
    sequence numbers at and below it. A newer ``seq`` slides the window; one inside it is
    accepted once; one below it is ``out_of_order`` (it can no longer be told apart from a
    replay). ``check`` records what it accepts, so call it only after ``decode`` (which
    authenticates the envelope when a key is set).

    A restarted sender that counts from 0 again looks like a replay: ``forget`` it when its
    liveliness token goes away, or let it start above its old ``seq``.

    Input cannot poison the window: only an envelope that passed every other check reaches
    it (``protocol.transport.Inbound`` runs the caller's own checks first, with
    ``commit=False``), and a ``seq`` more than ``max_lead_us`` ahead of the receiver's clock
    (``clock_us``, wall-clock microseconds, the origin of ``Outbound``'s numbers) is rejected
    ``seq_ahead`` without touching it.
    """

    def __init__(self, window: int = 64, *, senders: Iterable[str] | None = None,
                 max_lead_us: int = MAX_SEQ_LEAD_US,
                 clock_us: Callable[[], int] | None = None) -> None:
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        self.window = window
        self.max_lead_us = max_lead_us
        self._clock_us = clock_us or (lambda: time.time_ns() // 1000)
        self._allowed = None if senders is None else frozenset(senders)
        self._top: dict[str, int] = {}
        self._seen: dict[str, int] = {}  # bit k set: seq top - k accepted

    def check(self, env: Envelope, *, commit: bool = True) -> Rejection | None:
        """None if ``env`` is new (and, with ``commit``, record it), else the rejection.
        ``commit=False`` only looks: the window is unchanged whatever the answer."""
        sender, seq = env.sender, env.seq
        if self._allowed is not None and sender not in self._allowed:
            return _reject(RejectReason.unknown_sender, f"sender {sender!r}")
        top = self._top.get(sender)
        if top is None or seq > top:
            lead_us = seq - self._clock_us()
            if lead_us > self.max_lead_us:
                return _reject(RejectReason.seq_ahead,
                               f"seq {seq} from {sender!r} is {lead_us} us ahead of the clock")
            if not commit:
                return None
            shift = 0 if top is None else seq - top
            seen = 0 if top is None or shift >= self.window else self._seen[sender] << shift
            self._top[sender] = seq
            self._seen[sender] = (seen | 1) & ((1 << self.window) - 1)
            return None
        age = top - seq
        if age >= self.window:
            return _reject(
                RejectReason.out_of_order,
                f"seq {seq} from {sender!r} is {age} behind {top}, window {self.window}",
            )
        bit = 1 << age
        if self._seen[sender] & bit:
            return _reject(RejectReason.replayed, f"seq {seq} from {sender!r} already seen")
        if commit:
            self._seen[sender] |= bit
        return None

    def forget(self, sender: str) -> None:
        """Drop a sender's window, e.g. when it restarts and its ``seq`` starts over."""
        self._top.pop(sender, None)
        self._seen.pop(sender, None)


# --------------------------------------------------------------------------- counting


class RejectionCounter:
    """Counts rejections per reason and logs the first of each reason only, so a flood of bad
    payloads costs a counter increment each instead of a log line each."""

    def __init__(self, label: str = "") -> None:
        self.label = label
        self.counts: dict[str, int] = {}

    def add(self, rejection: Rejection, count: int = 1) -> None:
        if count < 1:
            return
        reason = str(rejection.reason)
        n = self.counts.get(reason, 0) + count
        self.counts[reason] = n
        if n == count:
            where = f"{self.label}: " if self.label else ""
            logger.warning(
                "%sdropped a message (%s: %s); further %s rejections are only counted",
                where, reason, rejection.detail, reason,
            )

    @property
    def total(self) -> int:
        return sum(self.counts.values())
