"""The envelope codec: every payload on the wire is one msgpack map

    {v: 1, kind, sender, seq, t_send_ns, body, mac}

``body`` is the message model's ``model_dump()`` (packed float vectors are float64 LE bytes).
``mac`` is HMAC-SHA256 over the canonical msgpack of ``[v, kind, sender, seq, t_send_ns,
body]`` when the run has a key, else the plain SHA-256 digest of the same bytes. Canonical
means: maps with their keys sorted by the keys' msgpack bytes, integers in their shortest form,
floats as float64, strings as str and bytes as bin. The receiver recomputes it from what it
unpacked, so a peer written in another language only has to follow that rule, not reproduce
our map order.

What is protected. With a run key: authenticity and integrity (nobody without the key can
make a payload any receiver accepts) and, with ``ReplayGuard``, no replays. Without a key the
digest catches corruption (a bit flipped on the way or in a copy: rejected ``bad_mac``, so it
cannot move a receiver's replay window), but it is no defence against forgery: anyone on the
router can compute it, and a well-formed forged message is accepted like a genuine one. What
still holds without a key is that forged input cannot crash a receiver, put a non-finite
number into its math (``non_finite``), or push a sender's replay window more than
``MAX_SEQ_LEAD_US`` beyond the receiver's clock.

Pure: no IO. ``decode`` never raises; it returns an ``Envelope`` or a ``Rejection`` naming the
first check that failed, in this order: size, msgpack, version, envelope fields, mac, kind,
expected kind, body, finite. The mac is checked before the body is parsed, so an
unauthenticated sender never reaches pydantic.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from enum import StrEnum
from typing import Any, Final

import msgpack
from pydantic import BaseModel, ValidationError

from protocol.messages import MESSAGE_TYPES, Message

VERSION: Final = 1
DEFAULT_MAX_BYTES: Final = 1 << 20
MAC_BYTES: Final = hashlib.sha256().digest_size
UINT64_MAX: Final = (1 << 64) - 1

_REQUIRED_FIELDS: Final = ("v", "kind", "sender", "seq", "t_send_ns", "body")
_REQUIRED_SET: Final = frozenset(_REQUIRED_FIELDS)
_ALL_FIELDS: Final = frozenset((*_REQUIRED_FIELDS, "mac"))
_DETAIL_CHARS: Final = 200  # details may quote attacker-chosen text: keep log lines short
# Real envelopes nest 5 levels at most (envelope, body, history, entry, values); the limit keeps
# the recursive canonical form and pydantic far from Python's recursion limit.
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
    malformed = "malformed"  # not msgpack, not a map, trailing bytes, truncated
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
    if MESSAGE_TYPES.get(kind) is not type(message):
        raise ValueError(f"{type(message).__name__} is not a registered message type")
    if not sender:
        raise ValueError("sender must be a non-empty string")
    t_ns = time.time_ns() if t_send_ns is None else t_send_ns
    for name, value in (("seq", seq), ("t_send_ns", t_ns)):
        if not 0 <= value <= UINT64_MAX:
            raise ValueError(f"{name} = {value} is outside 0..2^64-1")
    body = message.model_dump()
    mac = _mac(key, VERSION, kind, sender, seq, t_ns, body)
    envelope = {
        "v": VERSION,
        "kind": kind,
        "sender": sender,
        "seq": seq,
        "t_send_ns": t_ns,
        "body": body,
        "mac": mac,
    }
    packed: bytes = msgpack.packb(envelope, use_bin_type=True)
    return packed


def _packed_key(key: object) -> bytes:
    packed: bytes = msgpack.packb(key, use_bin_type=True)
    return packed


def _canonical(obj: Any) -> Any:
    """``obj`` with every map rebuilt in sorted key order (msgpack keeps insertion order)."""
    if isinstance(obj, dict):
        return {k: _canonical(obj[k]) for k in sorted(obj, key=_packed_key)}
    if isinstance(obj, list | tuple):
        return [_canonical(x) for x in obj]
    return obj


def _mac(key: bytes | None, version: int, kind: str, sender: str, seq: int, t_send_ns: int,
         body: Any) -> bytes:
    """HMAC-SHA256 with ``key``; without a key the plain SHA-256 digest (integrity only)."""
    signed = msgpack.packb(
        [version, kind, sender, seq, t_send_ns, _canonical(body)], use_bin_type=True
    )
    if key is None:
        return hashlib.sha256(signed).digest()
    return hmac.new(key, signed, hashlib.sha256).digest()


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


def _decode(payload: object, key: bytes | None, expect_kind: str | None,
            max_bytes: int) -> Envelope | Rejection:
    if not isinstance(payload, bytes | bytearray | memoryview):
        return _reject(RejectReason.malformed, f"payload is {type(payload).__name__}, not bytes")
    size = memoryview(payload).nbytes
    if size > max_bytes:
        return _reject(RejectReason.too_large, f"{size} bytes > limit {max_bytes}")
    try:
        obj = _unpack(payload)
    except _Malformed as err:
        return _reject(RejectReason.malformed, str(err))
    if not isinstance(obj, dict):
        return _reject(RejectReason.malformed, f"envelope is a {type(obj).__name__}, not a map")
    if _nesting_exceeds(obj, MAX_NESTING):
        return _reject(RejectReason.malformed, f"nested too deeply (> {MAX_NESTING} levels)")

    # Version first: another version may lay the envelope out differently.
    if "v" not in obj:
        return _reject(RejectReason.bad_field, "missing field 'v'")
    version = obj["v"]
    if not _is_int(version):
        return _reject(RejectReason.bad_field, f"'v' is {type(version).__name__}, not int")
    if version != VERSION:
        return _reject(RejectReason.wrong_version, f"version {version}, expected {VERSION}")

    # Set comparisons first: the lists that name the culprits are only built for a reject.
    if not obj.keys() >= _REQUIRED_SET:
        missing = [f for f in _REQUIRED_FIELDS if f not in obj]
        return _reject(RejectReason.bad_field, f"missing field(s) {', '.join(missing)}")
    if not obj.keys() <= _ALL_FIELDS:
        extra = sorted(repr(k) for k in obj if k not in _ALL_FIELDS)
        return _reject(RejectReason.bad_field, f"unexpected field(s) {', '.join(extra)}")
    kind, sender, seq = obj["kind"], obj["sender"], obj["seq"]
    t_send_ns, body, mac = obj["t_send_ns"], obj["body"], obj.get("mac")
    if not isinstance(kind, str):
        return _reject(RejectReason.bad_field, f"'kind' is {type(kind).__name__}, not str")
    if not isinstance(sender, str) or not sender:
        return _reject(RejectReason.bad_field, "'sender' is not a non-empty str")
    if not _is_int(seq) or not 0 <= seq <= UINT64_MAX:
        return _reject(RejectReason.bad_field, "'seq' is not an int in 0..2^64-1")
    if not _is_int(t_send_ns) or not 0 <= t_send_ns <= UINT64_MAX:
        return _reject(RejectReason.bad_field, "'t_send_ns' is not an int in 0..2^64-1")
    if not isinstance(body, dict):
        return _reject(RejectReason.bad_field, f"'body' is {type(body).__name__}, not a map")
    if mac is not None and not isinstance(mac, bytes):
        return _reject(RejectReason.bad_field, f"'mac' is {type(mac).__name__}, not bin")

    if key is not None and mac is None:
        return _reject(RejectReason.missing_mac, f"no mac from {sender!r}")
    if mac is not None:
        expected = _mac(key, version, kind, sender, seq, t_send_ns, body)
        if not hmac.compare_digest(expected, mac):
            if key is None:
                return _reject(RejectReason.bad_mac, f"digest mismatch from {sender!r}")
            # Only on a reject: tell an unsigned sender (a run started without the key) from
            # a wrong key or a tampered payload.
            if hmac.compare_digest(_mac(None, version, kind, sender, seq, t_send_ns, body), mac):
                return _reject(RejectReason.missing_mac, f"no mac from {sender!r} (unsigned)")
            return _reject(RejectReason.bad_mac, f"mac mismatch from {sender!r}")

    model = MESSAGE_TYPES.get(kind)
    if model is None:
        return _reject(RejectReason.unknown_kind, f"kind {kind!r}")
    if expect_kind is not None and kind != expect_kind:
        return _reject(RejectReason.wrong_kind, f"kind {kind!r}, expected {expect_kind!r}")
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
    return Envelope(version, kind, sender, seq, t_send_ns, message, mac)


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
