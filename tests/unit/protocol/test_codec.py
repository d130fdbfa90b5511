from __future__ import annotations

import logging
import random
import time
from typing import Any

import msgpack
import numpy as np
import pytest

from protocol.codec import (
    MAC_BYTES,
    MAX_NESTING,
    VERSION,
    Envelope,
    Rejection,
    RejectionCounter,
    RejectReason,
    ReplayGuard,
    decode,
    encode,
    seal,
)
from protocol.messages import (
    MESSAGE_TYPES,
    Command,
    Control,
    Message,
    RobotState,
    ShareBundle,
    ShareEntry,
    Telemetry,
    Tick,
    pack,
)
from tests.support import OTHER_RUN_KEY, RUN_KEY

KEY = RUN_KEY.encode()
T_NS = 1_700_000_000_123_456_789


def _rng_array(shape: tuple[int, ...], seed: int) -> np.ndarray[Any, np.dtype[np.float64]]:
    return np.random.default_rng(seed).normal(size=shape)


def examples() -> list[Message]:
    """One instance of every message type, with numpy-packed vectors where the type has them."""
    p = _rng_array((5, 2), 1)
    v = _rng_array((5, 2), 2)
    return [
        Tick(step=7, t_s=0.35, n_robots=5, dim=2, p=pack(p), v=pack(v),
             u_applied=pack(_rng_array((5, 2), 11)), final=False),
        RobotState(step=7, t_s=0.35, robot=3, p=pack(_rng_array((3,), 3)),
                   v=pack(_rng_array((3,), 4))),
        ShareBundle(step=7, src=1, entries=(
            ShareEntry(dst=4, history=((3, pack(_rng_array((2,), 5))),
                                       (4, pack(_rng_array((2,), 6)))),
                       ack=3, converged=(True, False), done=False, stamps=(7, 7)),
            ShareEntry(dst=0, history=((4, pack(_rng_array((1,), 9))),), ack=4,
                       converged=(True,), settled=True)), state_step=7,
                    p=pack(_rng_array((2,), 10)), v=pack(_rng_array((2,), 11))),
        Control(step=7, robot=2, u=pack(_rng_array((2,), 7)), u_des=pack(_rng_array((2,), 8)),
                status="fallback"),
        Telemetry(step=7, robot=2, rounds=12, primal_residual_mps2=1e-6, dual_residual_mps2=2e-6,
                  solve_time_s=0.001, step_time_s=0.02, active_collision_rows=1,
                  messages_sent=40, messages_received=38, messages_dropped_injected=2),
        Command(name="goal", args={"x_m": 3.5, "label": "west", "point_m": [1.0, -2.0], "n": 2}),
        Tick(step=7, t_s=0.35, n_robots=5, dim=2, p=pack(p[3]), v=pack(v[3]),
             view_of=3, robots=(3,)),
        # A sample of a robot with a sensing range: the obstacles its sensor detected.
        Tick(step=7, t_s=0.35, n_robots=5, dim=2, p=pack(p[3]), v=pack(v[3]),
             view_of=3, robots=(3,), seen=(0, 2), seen_p=pack(_rng_array((2, 2), 12)),
             seen_v=pack(_rng_array((2, 2), 13))),
    ]


def _raw(payload: bytes) -> dict[str, Any]:
    obj = msgpack.unpackb(payload, raw=False)
    assert isinstance(obj, dict)
    return obj


def _repack(obj: object) -> bytes:
    packed: bytes = msgpack.packb(obj, use_bin_type=True)
    return packed


def _body_of(raw: dict[str, Any]) -> dict[str, Any]:
    """The body map of an unpacked envelope (it travels as its own msgpack bytes)."""
    assert isinstance(raw["body"], bytes)
    body = msgpack.unpackb(raw["body"], raw=False)
    assert isinstance(body, dict)
    return body


def _with_body(raw: dict[str, Any], body: object) -> dict[str, Any]:
    return raw | {"body": _repack(body)}


def _signed(body: object, key: bytes | None, *, kind: str = "tick", sender: str = "sim",
            seq: int = 11) -> bytes:
    """An envelope around any body, with a right mac (a digest without ``key``): what a
    sender that signs whatever it has can make."""
    return seal(kind, sender, seq, _repack(body), key=key, t_send_ns=T_NS)


def _valid_payload(key: bytes | None = None) -> bytes:
    """A tick envelope; without ``key`` one with a nil mac (no digest), so tests can change
    its fields and still reach the check they are about."""
    payload = encode(examples()[0], "sim", 11, key=key, t_send_ns=T_NS)
    if key is not None:
        return payload
    return _repack(_raw(payload) | {"mac": None})


def _rejected(result: Envelope | Rejection, reason: RejectReason) -> Rejection:
    assert isinstance(result, Rejection), result
    assert result.reason == reason, result
    assert result.detail
    return result


# --------------------------------------------------------------------------- round trips


def test_examples_cover_every_message_type() -> None:
    assert {m.KIND for m in examples()} == set(MESSAGE_TYPES)


@pytest.mark.parametrize("key", [None, KEY], ids=["no-key", "key"])
@pytest.mark.parametrize("message", examples(), ids=lambda m: m.KIND)
def test_round_trip(message: Message, key: bytes | None) -> None:
    payload = encode(message, "robot/3", 42, key=key, t_send_ns=T_NS)
    env = decode(payload, key=key, expect_kind=message.KIND)
    assert isinstance(env, Envelope), env
    assert (env.version, env.kind, env.sender, env.seq, env.t_send_ns) == (
        VERSION, message.KIND, "robot/3", 42, T_NS
    )
    assert type(env.body) is type(message)
    assert env.body == message
    # Without a key the mac field carries the plain SHA-256 digest (integrity, not origin).
    assert env.mac is not None and len(env.mac) == MAC_BYTES


def test_packed_arrays_are_bit_exact() -> None:
    p = _rng_array((4, 3), 9)
    # NaN and inf are rejected (non_finite); every finite float64 travels bit for bit.
    p.flat[:6] = [-0.0, 0.0, -np.finfo(np.float64).max, 2.2250738585072014e-308, 5e-324,
                  np.finfo(np.float64).max]
    v = np.nextafter(_rng_array((4, 3), 10), np.inf)  # last-bit neighbours of random values
    tick = Tick(step=0, t_s=0.0, n_robots=4, dim=3, p=pack(p), v=pack(v))
    env = decode(encode(tick, "sim", 0, key=KEY), key=KEY)
    assert isinstance(env, Envelope) and isinstance(env.body, Tick)
    assert env.body.positions().tobytes() == p.tobytes()
    assert env.body.velocities().tobytes() == v.tobytes()


def test_packed_floats_travel_as_float64_le_bytes() -> None:
    p = _rng_array((5, 2), 1)
    body = _body_of(_raw(_valid_payload()))
    assert isinstance(body["p"], bytes)
    assert body["p"] == p.astype("<f8").tobytes()


def test_plain_float_lists_are_accepted_in_bodies() -> None:
    raw = _raw(_valid_payload())
    body = _body_of(raw) | {"p": [float(x) for x in _rng_array((5, 2), 1).ravel()]}
    env = decode(_repack(_with_body(raw, body)))
    assert isinstance(env, Envelope) and isinstance(env.body, Tick)
    np.testing.assert_array_equal(env.body.positions(), _rng_array((5, 2), 1))


def test_t_send_ns_defaults_to_now() -> None:
    before = time.time_ns()
    env = decode(encode(examples()[0], "sim", 1))
    after = time.time_ns()
    assert isinstance(env, Envelope)
    assert before <= env.t_send_ns <= after


def test_a_keyed_mac_is_a_bad_digest_without_a_key() -> None:
    # A receiver without the key checks the mac as a digest; an HMAC is not one.
    _rejected(decode(_valid_payload(KEY)), RejectReason.bad_mac)


def test_mac_does_not_depend_on_map_order() -> None:
    # Another implementation may write the envelope's and the body's keys in any order: the
    # header is signed as a fixed array of its fields, the body as the bytes that travel.
    tick = examples()[0]
    body = dict(reversed(list(tick.model_dump().items())))
    raw = dict(reversed(list(_raw(_signed(body, KEY)).items())))
    env = decode(_repack(raw), key=KEY)
    assert isinstance(env, Envelope)
    assert env.body == tick


def test_the_mac_covers_the_body_bytes_and_the_header_fields() -> None:
    # The signed bytes: the msgpack array of the header fields, then the body bytes as sent.
    import hashlib
    import hmac

    payload = _valid_payload(KEY)
    raw = _raw(payload)
    header = _repack([raw["v"], raw["kind"], raw["sender"], raw["seq"], raw["t_send_ns"]])
    assert raw["mac"] == hmac.new(KEY, header + raw["body"], hashlib.sha256).digest()
    unsigned = _raw(encode(examples()[0], "sim", 11, t_send_ns=T_NS))
    assert unsigned["mac"] == hashlib.sha256(header + unsigned["body"]).digest()


def test_bytearray_and_memoryview_payloads() -> None:
    payload = _valid_payload()
    assert isinstance(decode(bytearray(payload)), Envelope)
    assert isinstance(decode(memoryview(payload)), Envelope)


def test_encode_refuses_bad_arguments() -> None:
    tick = examples()[0]
    with pytest.raises(ValueError, match="seq"):
        encode(tick, "sim", -1)
    with pytest.raises(ValueError, match="sender"):
        encode(tick, "", 1)
    with pytest.raises(ValueError, match="registered"):
        encode(Message(), "sim", 1)


# --------------------------------------------------------------------------- rejections


def test_random_bytes_are_rejected() -> None:
    rng = random.Random(1234)
    for _ in range(2000):
        junk = rng.randbytes(rng.randrange(0, 300))
        assert isinstance(decode(junk, key=KEY), Rejection)
        assert isinstance(decode(junk), Rejection)


@pytest.mark.parametrize(
    ("payload", "needle"),
    [
        (b"", "truncated"),
        (b"\xc1", "not msgpack"),  # reserved type byte
        (b"\x93\x01\x02\x03", "not a map"),
        (b"\xa3abc", "not a map"),
        (b"\x81\x01\x02", "not msgpack"),  # int map key
        (b"\x81\xa1\xff\x00", "not msgpack"),  # invalid UTF-8 key
        (b"\x91" * 100_000, "nested too deeply"),
    ],
)
def test_not_an_envelope_is_malformed(payload: bytes, needle: str) -> None:
    assert needle in _rejected(decode(payload), RejectReason.malformed).detail


@pytest.mark.parametrize("key", [None, KEY], ids=["no-key", "key"])
def test_deeply_nested_body_is_malformed(key: bytes | None) -> None:
    # Deep enough to break a recursive walk, well within msgpack's own stack limit.
    nest: Any = 1.0
    for _ in range(600):
        nest = {"a": nest}
    result = decode(_signed({"name": "stop", "args": nest}, key, kind="cmd"), key=key)
    assert "nested too deeply" in _rejected(result, RejectReason.malformed).detail


@pytest.mark.parametrize("key", [None, KEY], ids=["no-key", "key"])
def test_a_body_deeper_than_msgpack_takes_is_malformed(key: bytes | None) -> None:
    body = b"\x82\xa4name\xa4stop\xa4args" + b"\x91" * 100_000 + b"\x01"
    result = decode(seal("cmd", "sim", 1, body, key=key), key=key)
    assert "nested too deeply" in _rejected(result, RejectReason.malformed).detail


def test_nesting_up_to_the_limit_is_not_malformed() -> None:
    def body(levels: int) -> dict[str, Any]:
        nest: Any = 1.0
        for _ in range(levels):
            nest = {"a": nest}
        return {"name": "stop", "args": {"x": nest}}

    at_limit = MAX_NESTING - 2  # the body and args take 2 levels
    _rejected(decode(_signed(body(at_limit), None, kind="cmd")), RejectReason.invalid_body)
    _rejected(decode(_signed(body(at_limit + 1), None, kind="cmd")), RejectReason.malformed)


def test_non_bytes_payload_is_malformed() -> None:
    for payload in (None, "text", 12, [b"x"]):
        _rejected(decode(payload), RejectReason.malformed)  # type: ignore[arg-type]


def test_trailing_bytes_are_malformed() -> None:
    result = decode(_valid_payload() + b"\x00")
    assert "trailing" in _rejected(result, RejectReason.malformed).detail


def test_every_truncation_is_malformed() -> None:
    payload = _valid_payload(KEY)
    for cut in range(len(payload)):
        result = decode(payload[:cut], key=KEY)
        _rejected(result, RejectReason.malformed)


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        ({"v": VERSION + 1}, RejectReason.wrong_version),
        ({"v": 1}, RejectReason.wrong_version),
        ({"v": 0}, RejectReason.wrong_version),
        ({"v": "1"}, RejectReason.bad_field),
        ({"v": True}, RejectReason.bad_field),
        ({"v": 1.0}, RejectReason.bad_field),
        ({"kind": "teleport"}, RejectReason.unknown_kind),
        ({"kind": 5}, RejectReason.bad_field),
        ({"sender": b"sim"}, RejectReason.bad_field),
        ({"sender": ""}, RejectReason.bad_field),
        ({"seq": -1}, RejectReason.bad_field),
        ({"seq": 1.5}, RejectReason.bad_field),
        ({"seq": True}, RejectReason.bad_field),
        ({"seq": "11"}, RejectReason.bad_field),
        ({"t_send_ns": "now"}, RejectReason.bad_field),
        ({"t_send_ns": -5}, RejectReason.bad_field),
        ({"body": [1, 2]}, RejectReason.bad_field),
        ({"body": None}, RejectReason.bad_field),
        ({"body": {"step": 1}}, RejectReason.bad_field),  # a map: version 1's body
        ({"body": "text"}, RejectReason.bad_field),
        ({"mac": "not-bytes"}, RejectReason.bad_field),
        ({"extra": 1}, RejectReason.bad_field),
    ],
)
def test_envelope_field_checks(change: dict[str, Any], reason: RejectReason) -> None:
    raw = _raw(_valid_payload()) | change
    _rejected(decode(_repack(raw)), reason)


@pytest.mark.parametrize("field", ["v", "kind", "sender", "seq", "t_send_ns", "body"])
def test_missing_envelope_field(field: str) -> None:
    raw = _raw(_valid_payload())
    del raw[field]
    result = _rejected(decode(_repack(raw)), RejectReason.bad_field)
    assert field in result.detail


def test_mac_field_may_be_absent_without_a_key() -> None:
    raw = _raw(_valid_payload())
    del raw["mac"]
    assert isinstance(decode(_repack(raw)), Envelope)


def test_version_is_checked_before_the_layout() -> None:
    # A future version may have other fields: report the version, not the fields.
    result = decode(_repack({"v": VERSION + 1, "payload": b"..."}))
    _rejected(result, RejectReason.wrong_version)


@pytest.mark.parametrize("key", [None, KEY], ids=["no-key", "key"])
def test_a_version_1_payload_is_rejected_saying_why(key: bytes | None) -> None:
    # What an older safeform sends: the body as a map, a mac over its canonical form.
    old = {"v": 1, "kind": "tick", "sender": "sim", "seq": 11, "t_send_ns": T_NS,
           "body": examples()[0].model_dump(), "mac": b"\x00" * MAC_BYTES}
    result = _rejected(decode(_repack(old), key=key), RejectReason.wrong_version)
    assert "version 1" in result.detail and "older safeform" in result.detail


@pytest.mark.parametrize(
    ("body_change", "where"),
    [
        ({"dim": 4}, "dim"),
        ({"step": -1}, "step"),
        ({"n_robots": "five"}, "n_robots"),
        ({"p": b"\x00" * 7}, "p"),
        ({"colour": "red"}, "colour"),
    ],
)
def test_invalid_body(body_change: dict[str, Any], where: str) -> None:
    raw = _raw(_valid_payload())
    result = _rejected(decode(_repack(_with_body(raw, _body_of(raw) | body_change))),
                       RejectReason.invalid_body)
    assert where in result.detail
    # Whose message for which step: the body's own claim (unchanged or the bad one).
    assert (result.sender, result.step) == ("sim", body_change.get("step", 7))


def test_body_missing_a_required_field() -> None:
    raw = _raw(_valid_payload())
    body = _body_of(raw)
    del body["step"]
    assert "step" in _rejected(decode(_repack(_with_body(raw, body))),
                               RejectReason.invalid_body).detail


@pytest.mark.parametrize("key", [None, KEY], ids=["no-key", "key"])
@pytest.mark.parametrize(
    ("body", "reason", "needle"),
    [
        (b"", RejectReason.malformed, "truncated"),
        (b"\xc1", RejectReason.malformed, "not msgpack"),
        (b"\x81\xa4step", RejectReason.malformed, "truncated"),
        (b"\x80\x00", RejectReason.malformed, "trailing"),
        (b"\x81\x01\x02", RejectReason.malformed, "not msgpack"),  # int map key
        (b"\x92\x01\x02", RejectReason.bad_field, "not a map"),
        (b"\xa3abc", RejectReason.bad_field, "not a map"),
    ],
)
def test_a_signed_body_that_is_not_a_msgpack_map(body: bytes, reason: RejectReason,
                                                 needle: str, key: bytes | None) -> None:
    # The mac is right (a sender's bug, or a forger without a key): the body's own bytes are
    # what is wrong, and they are rejected as such.
    result = _rejected(decode(seal("tick", "sim", 11, body, key=key), key=key), reason)
    assert needle in result.detail and "body" in result.detail
    assert result.sender == "sim"


def test_missing_mac_when_a_key_is_set() -> None:
    _rejected(decode(_valid_payload(None), key=KEY), RejectReason.missing_mac)


def test_wrong_key_is_bad_mac() -> None:
    _rejected(decode(_valid_payload(KEY), key=OTHER_RUN_KEY.encode()), RejectReason.bad_mac)


@pytest.mark.parametrize(
    "tamper",
    [
        {"seq": 12},
        {"sender": "robot/0"},
        {"t_send_ns": T_NS + 1},
        {"kind": "state"},
        {"mac": b"\x00" * MAC_BYTES},
        {"mac": b""},
    ],
)
def test_tampered_envelope_is_bad_mac(tamper: dict[str, Any]) -> None:
    raw = _raw(_valid_payload(KEY)) | tamper
    _rejected(decode(_repack(raw), key=KEY), RejectReason.bad_mac)


def test_tampered_body_is_bad_mac() -> None:
    raw = _raw(_valid_payload(KEY))
    body = _body_of(raw)
    p = bytearray(body["p"])
    p[0] ^= 0x01  # one bit of one float
    _rejected(decode(_repack(_with_body(raw, body | {"p": bytes(p)})), key=KEY),
              RejectReason.bad_mac)
    # The same body in another key order is other bytes: not what was signed.
    reordered = dict(reversed(list(body.items())))
    _rejected(decode(_repack(_with_body(raw, reordered)), key=KEY), RejectReason.bad_mac)
    for bit in range(8 * len(raw["body"])):  # any one bit of the body's bytes
        flipped = bytearray(raw["body"])
        flipped[bit // 8] ^= 1 << (bit % 8)
        _rejected(decode(_repack(raw | {"body": bytes(flipped)}), key=KEY),
                  RejectReason.bad_mac)


def test_mac_is_checked_before_the_body() -> None:
    # An unauthenticated payload never reaches the body's parser or validator.
    raw = _raw(_valid_payload(KEY))
    _rejected(decode(_repack(_with_body(raw, _body_of(raw) | {"dim": 4})), key=KEY),
              RejectReason.bad_mac)
    _rejected(decode(_repack(raw | {"body": b"\xc1"}), key=KEY), RejectReason.bad_mac)


def test_an_unsigned_body_is_missing_mac_not_bad_mac_with_a_key() -> None:
    # A run started without the key: its digests are recognised as such.
    payload = encode(examples()[0], "sim", 11, t_send_ns=T_NS)
    assert "unsigned" in _rejected(decode(payload, key=KEY), RejectReason.missing_mac).detail


def test_oversized_payload() -> None:
    payload = _valid_payload()
    assert isinstance(decode(payload, max_bytes=len(payload)), Envelope)
    result = decode(payload, max_bytes=len(payload) - 1)
    assert str(len(payload)) in _rejected(result, RejectReason.too_large).detail
    _rejected(decode(b"\x00" * ((1 << 20) + 1)), RejectReason.too_large)


def test_expect_kind() -> None:
    payload = encode(examples()[3], "robot/2", 1)
    assert isinstance(decode(payload, expect_kind="control"), Envelope)
    _rejected(decode(payload, expect_kind="tick"), RejectReason.wrong_kind)


def test_long_details_are_cut() -> None:
    raw = _raw(_valid_payload()) | {"kind": "k" * 5000}
    assert len(_rejected(decode(_repack(raw)), RejectReason.unknown_kind).detail) <= 200


# --------------------------------------------------------------------------- replay guard


def _env(sender: str, seq: int) -> Envelope:
    return Envelope(VERSION, "cmd", sender, seq, T_NS, Command(name="stop"), None)


def _verdict(guard: ReplayGuard, sender: str, seq: int) -> RejectReason | None:
    result = guard.check(_env(sender, seq))
    return None if result is None else result.reason


def test_replay_guard_in_order_and_duplicates() -> None:
    guard = ReplayGuard(window=8)
    assert [_verdict(guard, "a", s) for s in (0, 1, 2, 5)] == [None] * 4
    assert _verdict(guard, "a", 5) == RejectReason.replayed
    assert _verdict(guard, "a", 1) == RejectReason.replayed


def test_replay_guard_window_edges() -> None:
    guard = ReplayGuard(window=4)
    assert _verdict(guard, "a", 10) is None
    assert _verdict(guard, "a", 7) is None  # 3 behind: inside a window of 4
    assert _verdict(guard, "a", 7) == RejectReason.replayed
    assert _verdict(guard, "a", 6) == RejectReason.out_of_order  # 4 behind
    assert _verdict(guard, "a", 0) == RejectReason.out_of_order
    assert _verdict(guard, "a", 9) is None
    assert _verdict(guard, "a", 8) is None


def test_replay_guard_large_jump_clears_the_window() -> None:
    guard = ReplayGuard(window=4)
    for s in (1, 2, 3):
        assert _verdict(guard, "a", s) is None
    assert _verdict(guard, "a", 100) is None
    assert _verdict(guard, "a", 97) is None
    assert _verdict(guard, "a", 99) is None
    assert _verdict(guard, "a", 96) == RejectReason.out_of_order
    assert _verdict(guard, "a", 3) == RejectReason.out_of_order


def test_replay_guard_senders_are_independent() -> None:
    guard = ReplayGuard(window=4)
    assert _verdict(guard, "robot/1", 50) is None
    assert _verdict(guard, "robot/2", 1) is None
    assert _verdict(guard, "robot/2", 50) is None
    assert _verdict(guard, "robot/1", 50) == RejectReason.replayed


def test_replay_guard_unknown_sender_and_forget() -> None:
    guard = ReplayGuard(senders=["sim", "robot/0"])
    assert _verdict(guard, "robot/9", 0) == RejectReason.unknown_sender
    assert _verdict(guard, "sim", 1000) is None
    assert _verdict(guard, "sim", 0) == RejectReason.out_of_order
    guard.forget("sim")  # the sim restarted and counts from 0 again
    assert _verdict(guard, "sim", 0) is None


def test_replay_guard_matches_a_set_model() -> None:
    # Reference semantics: accept iff never accepted before and newer than top - window.
    rng = random.Random(7)
    window = 16
    guard = ReplayGuard(window=window)
    accepted: set[int] = set()
    top = -1
    for _ in range(5000):
        seq = max(0, top + rng.randint(-24, 6))
        if seq in accepted and seq > top - window:
            expected: RejectReason | None = RejectReason.replayed
        elif top >= 0 and seq <= top - window:
            expected = RejectReason.out_of_order
        else:
            expected = None
            accepted.add(seq)
            top = max(top, seq)
        assert _verdict(guard, "s", seq) == expected, (seq, top)


def test_replay_guard_window_must_be_positive() -> None:
    with pytest.raises(ValueError):
        ReplayGuard(window=0)


# --------------------------------------------------------------------------- counter


def test_rejection_counter_counts_all_and_logs_each_reason_once(
    caplog: pytest.LogCaptureFixture,
) -> None:
    counter = RejectionCounter("robot/1 admm")
    caplog.set_level(logging.DEBUG, logger="safeform.codec")
    for _ in range(3):
        counter.add(Rejection(RejectReason.malformed, "junk"))
    for _ in range(2):
        counter.add(Rejection(RejectReason.bad_mac, "mac mismatch"))
    assert counter.counts == {"malformed": 3, "bad_mac": 2}
    assert counter.total == 5
    records = [r for r in caplog.records if r.name == "safeform.codec"]
    assert len(records) == 2
    assert "robot/1 admm" in records[0].getMessage()
    assert "malformed" in records[0].getMessage()
    assert "bad_mac" in records[1].getMessage()


def test_rejection_counter_starts_empty() -> None:
    counter = RejectionCounter()
    assert counter.counts == {}
    assert counter.total == 0


# --------------------------------------------------------------------------- finite or rejected


def _float_slots(obj: Any, path: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """Every float in a raw body: a path to a float, or to one float64 slot of packed bytes
    (``(..., field, ("packed", k))``); bodies hold no bytes other than packed float vectors."""
    if isinstance(obj, float):
        return [path]
    if isinstance(obj, bytes):
        return [(*path, ("packed", k)) for k in range(len(obj) // 8)]
    if isinstance(obj, dict):
        return [s for k, v in obj.items() for s in _float_slots(v, (*path, k))]
    if isinstance(obj, list):
        return [s for k, v in enumerate(obj) for s in _float_slots(v, (*path, k))]
    return []


def _with_value(obj: Any, path: tuple[Any, ...], value: float) -> Any:
    if not path:
        return value
    head, rest = path[0], path[1:]
    if isinstance(head, tuple):  # one slot of a packed float64 vector
        raw = bytearray(obj)
        raw[8 * head[1]: 8 * head[1] + 8] = np.float64(value).astype("<f8").tobytes()
        return bytes(raw)
    copy = dict(obj) if isinstance(obj, dict) else list(obj)
    copy[head] = _with_value(obj[head], rest, value)
    return copy


def _float_fields(model: type[Message]) -> set[str]:
    return {name for name, f in model.model_fields.items() if "float" in str(f.annotation)}


@pytest.mark.parametrize("key", [None, KEY], ids=["no-key", "key"])
@pytest.mark.parametrize("bad", [float("nan"), float("inf"), float("-inf")],
                         ids=["nan", "inf", "-inf"])
def test_every_float_of_every_message_is_finite_or_rejected(bad: float,
                                                            key: bytes | None) -> None:
    covered: dict[str, set[str]] = {}
    for message in examples():
        body = _body_of(_raw(encode(message, "robot/2", 5, key=key, t_send_ns=T_NS)))
        slots = _float_slots(body)
        assert slots, message.KIND
        for slot in slots:
            raw_body = _with_value(body, slot, bad)
            # A sender that signs the bad body (a robot with a NaN in its math): the mac is
            # right, the numbers are not.
            payload = _signed(raw_body, key, kind=message.KIND, sender="robot/2", seq=5)
            result = _rejected(decode(payload, key=key), RejectReason.non_finite)
            assert str(slot[0]) in result.detail
            covered.setdefault(message.KIND, set()).add(str(slot[0]))
    # The walk reached every field that can hold a float, in every message type.
    for kind, model in MESSAGE_TYPES.items():
        assert _float_fields(model) <= covered.get(kind, set()), kind


def test_finite_extremes_are_accepted() -> None:
    big = np.finfo(np.float64).max
    tick = Tick(step=0, t_s=big, n_robots=1, dim=2, p=(5e-324, -big), v=(-0.0, 0.0))
    assert isinstance(decode(encode(tick, "sim", 1)), Envelope)


def test_a_bit_flipped_copy_fails_its_digest_without_a_key() -> None:
    # Every single-bit flip of an unsigned envelope is rejected: none decodes as a message.
    payload = encode(examples()[3], "robot/2", 1_000, t_send_ns=T_NS)
    for bit in range(8 * len(payload)):
        flipped = bytearray(payload)
        flipped[bit // 8] ^= 1 << (bit % 8)
        assert isinstance(decode(bytes(flipped)), Rejection), bit


def test_seq_far_ahead_of_the_clock_is_rejected_and_moves_nothing() -> None:
    now_us = 1_700_000_000_000_000
    guard = ReplayGuard(window=8, clock_us=lambda: now_us, max_lead_us=1_000)
    assert guard.check(_env("s", now_us - 50)) is None
    ahead = guard.check(_env("s", now_us + 1_001))
    assert isinstance(ahead, Rejection) and ahead.reason == RejectReason.seq_ahead
    # The genuine sender's next messages are still in order: the window did not move.
    assert guard.check(_env("s", now_us - 49)) is None
    assert guard.check(_env("s", now_us + 1_000)) is None  # the lead bound itself is fine


def test_a_look_without_commit_leaves_the_window_unchanged() -> None:
    guard = ReplayGuard(window=4)
    assert guard.check(_env("s", 10), commit=False) is None
    assert guard.check(_env("s", 10), commit=False) is None
    assert guard.check(_env("s", 10)) is None
    assert _verdict(guard, "s", 10) == RejectReason.replayed
    assert guard.check(_env("s", 9), commit=False) is None
    assert guard.check(_env("s", 9)) is None
