"""Run key handling (``protocol.transport``) and who may publish on which key
(``protocol.keys.owners_of``)."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import pytest
import zenoh

from protocol import keys
from protocol.codec import Rejection, RejectReason, encode
from protocol.messages import Control
from protocol.run_options import RunArgs
from protocol.transport import (
    ENV_RUN_KEY,
    MIN_KEY_BYTES,
    Inbound,
    Outbound,
    child_environment,
    load_key_file,
    parse_run_key,
    resolve_run_key,
    run_key_from_env,
)
from tests.support import OTHER_RUN_KEY, RUN_KEY

KEY = RUN_KEY
# 32 random bytes in base64, standard and URL-safe (secrets.token_urlsafe(32)).
BASE64_KEY = "jElxMaoHTeMm0Q0i2ifdTA6beBt/G/AOrBxTUP55+lA="
URLSAFE_KEY = "p_j2mxd2ui9DkInrHpTlsqylzVt52UlkWtTjbw8mVhM"


def test_a_key_is_its_text_without_surrounding_whitespace() -> None:
    assert parse_run_key(f"  {KEY}\n", "test") == KEY.encode()
    assert parse_run_key(KEY.upper(), "test") == KEY.upper().encode()
    assert parse_run_key(BASE64_KEY, "test") == BASE64_KEY.encode()
    assert parse_run_key(URLSAFE_KEY + "\n", "test") == URLSAFE_KEY.encode()


@pytest.mark.parametrize("weak, problem", [
    ("short", "neither hex nor base64"),
    ("${SAFEFORM_KEY:-}", "neither hex nor base64"),  # what podman-compose 1.0.3 passed on
    ("0123456789abcdef0123456789abcdef", "writes 16 bytes"),  # 32 hex digits
    (RUN_KEY[:62], "writes 31 bytes"),
    (URLSAFE_KEY[:40], "writes 30 bytes"),
    ("f" * 64, "a pattern"),
    ("0123456789abcdef" * 4, "a pattern"),
    ("a" * 100, "a pattern"),
    ("correct horse battery staple, correct horse battery staple", "neither hex nor base64"),
])
def test_a_key_without_32_random_bytes_is_refused_in_one_line(weak: str, problem: str) -> None:
    with pytest.raises(ValueError) as err:
        parse_run_key(weak, "$SAFEFORM_KEY")
    text = str(err.value)
    assert problem in text and f"at least {MIN_KEY_BYTES}" in text and "token_hex" in text
    assert "\n" not in text and "$SAFEFORM_KEY" in text
    assert weak not in text  # the key itself is never printed


def test_key_file_wins_over_the_environment(tmp_path: Path,
                                            caplog: pytest.LogCaptureFixture) -> None:
    path = tmp_path / "run.key"
    path.write_text(KEY + "\n")
    path.chmod(0o600)
    env = {ENV_RUN_KEY: OTHER_RUN_KEY}
    assert resolve_run_key(path, env) == KEY.encode()
    assert resolve_run_key(None, env) == OTHER_RUN_KEY.encode()
    assert resolve_run_key(None, {}) is None
    assert run_key_from_env({ENV_RUN_KEY: ""}) is None  # empty: unsigned
    with pytest.raises(ValueError):
        run_key_from_env({ENV_RUN_KEY: "too short"})
    with pytest.raises(ValueError, match="cannot read"):
        load_key_file(tmp_path / "missing.key")
    path.chmod(0o644)
    with caplog.at_level(logging.WARNING, logger="safeform.transport"):
        load_key_file(path)
    assert "readable by other users" in caplog.text


def test_children_get_the_key_in_their_environment_never_on_the_command_line() -> None:
    base = {"PATH": os.environ.get("PATH", ""), ENV_RUN_KEY: OTHER_RUN_KEY}  # the shell's
    env = child_environment(base, KEY.encode())
    assert env[ENV_RUN_KEY] == KEY and env["PATH"] == base["PATH"]
    assert ENV_RUN_KEY not in child_environment(base, None)  # an unsigned run stays unsigned
    argv = RunArgs(scenario_path=Path("s.toml"), run="r", connect="tcp/127.0.0.1:1",
                   zenoh_config=Path("z.json5")).to_argv()
    assert KEY not in " ".join(argv) and "--key-file" not in argv


def test_signed_payloads_pass_and_forged_or_replayed_ones_are_rejected() -> None:
    key = KEY.encode()
    inbound = Inbound("sim", key=key, senders=["robot/1"])
    out = Outbound("robot/1", key=key)
    ctl = Control(step=3, robot=1, u=(0.1, 0.2), u_des=(0.0, 0.0))
    payload = out.encode(ctl)
    assert inbound.accept(payload, Control.KIND) is not None
    assert inbound.accept(payload, Control.KIND) is None  # replayed
    assert inbound.accept(Outbound("robot/1", key=None).encode(ctl), Control.KIND) is None
    other = Outbound("robot/1", key=OTHER_RUN_KEY.encode())
    assert inbound.accept(other.encode(ctl), Control.KIND) is None
    assert inbound.accept(Outbound("robot/7", key=key).encode(ctl), Control.KIND) is None
    assert inbound.rejections.counts == {
        RejectReason.replayed: 1, RejectReason.missing_mac: 1, RejectReason.bad_mac: 1,
        RejectReason.unknown_sender: 1}


def test_every_key_has_its_owners() -> None:
    run = "r1"
    assert keys.owners_of(run, keys.robot_control(run, 3)) == ("robot/3",)
    assert keys.owners_of(run, keys.robot_admm_to(run, 3, [1])) == ("robot/3",)
    assert keys.owners_of(run, keys.robot_admm_to(run, 3, [4, 1, 12])) == ("robot/3",)
    assert keys.owners_of(run, keys.sim_sensor(run, 2)) == ("sim",)
    assert keys.owners_of(run, keys.robot_state(run, 0)) == ("robot/0",)
    assert keys.owners_of(run, keys.sim_tick(run)) == ("sim",)
    assert keys.owners_of(run, keys.command(run, "stop")) == keys.COMMAND_SENDERS
    for foreign in (keys.run_root(run) + "/robot/03/control", keys.run_root(run) + "/cmd/a/b",
                    keys.run_root(run) + "/sim/other", keys.sim_tick("r2"), "x/y",
                    keys.robot_admm(run, 3) + "/1", keys.robot_admm(run, 3) + "/to-2-1-",
                    keys.robot_admm(run, 3) + "/to--", keys.robot_admm(run, 3) + "/to-01-"):
        assert keys.owners_of(run, foreign) == ()


def test_a_message_failing_the_callers_check_never_moves_the_window() -> None:
    # Without a key: a well-formed control on the wrong key (or of the wrong shape) with a
    # seq far above the genuine sender's must not put the genuine messages "out of order".
    inbound = Inbound("sim", key=None, senders=["robot/1"])
    genuine = Outbound("robot/1", key=None)
    ctl = Control(step=3, robot=1, u=(0.1, 0.2), u_des=(0.0, 0.0))
    forged = encode(ctl, "robot/1", genuine._seq + 100_000)

    def refuse(_env: object) -> Rejection:
        return Rejection(RejectReason.invalid_body, "wrong shape for this run")

    assert inbound.accept(forged, Control.KIND, check=refuse) is None
    for _ in range(3):
        assert inbound.accept(genuine.encode(ctl), Control.KIND) is not None
    assert inbound.rejections.counts == {RejectReason.invalid_body: 1}


def test_a_bit_flipped_copy_without_a_key_never_poisons_the_window() -> None:
    # Issue 12: unsigned, one bit-flipped copy of a real message was taken as the newest and
    # every genuine message after it fell "out of order" for good. Flip each bit of the
    # copy's seq in turn (the worst place): every copy is rejected, no genuine one is lost.
    inbound = Inbound("robot/0", key=None, senders=["sim"])
    sim = Outbound("sim", key=None)
    ctl = Control(step=3, robot=1, u=(0.1, 0.2), u_des=(0.0, 0.0))
    for bit in range(64):
        real = sim.encode(ctl)
        raw = bytearray(real)  # a copy of the real message, with one bit of its seq flipped
        where = real.find(sim._seq.to_bytes(8, "big"))  # msgpack uint64: big-endian
        assert where > 0
        raw[where + 7 - bit // 8] ^= 1 << (bit % 8)
        assert inbound.accept(bytes(raw), Control.KIND) is None
        assert inbound.accept(real, Control.KIND) is not None, bit
    assert set(inbound.rejections.counts) <= {RejectReason.bad_mac, RejectReason.bad_field}


def test_an_admm_key_names_its_destinations_once_in_order() -> None:
    run = "r1"
    key = keys.robot_admm_to(run, 3, [12, 1, 4, 1])
    assert key.endswith("/robot/3/admm/to-1-4-12-")
    assert keys.admm_destinations(key) == (1, 4, 12)
    for bad in ("to-", "to-1", "1-2-", "to-2-1-", "to-1-1-", "to-a-", "to-01-", "to--1-"):
        assert keys.admm_destinations(f"{keys.robot_admm(run, 3)}/{bad}") is None
    with pytest.raises(ValueError):
        keys.robot_admm_to(run, 3, [])


def test_an_inbox_matches_exactly_the_bundles_naming_its_robot() -> None:
    """Zenoh's ``$*`` matches within a chunk: robot 1's inbox takes ``to-1-4-``, not
    ``to-12-`` or ``to-21-`` (the dashes delimit ids)."""
    run = "r1"
    inbox = zenoh.KeyExpr(keys.admm_inbox(run, 1))
    for dsts, meant in (([1], True), ([0, 1, 4], True), ([12], False), ([21], False),
                        ([0, 11, 2], False), ([4, 1], True)):
        key = zenoh.KeyExpr(keys.robot_admm_to(run, 7, dsts))
        assert inbox.intersects(key) is meant, dsts
    assert zenoh.KeyExpr(keys.all_robots(run, "admm")).intersects(
        zenoh.KeyExpr(keys.robot_admm_to(run, 7, [3, 5])))
