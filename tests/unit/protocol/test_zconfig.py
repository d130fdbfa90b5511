"""Zenoh session settings (``protocol.zconfig``): the JSON5 reader, the precedence of
defaults, a user's file and the role, and that Zenoh accepts the result."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import zenoh

from protocol import zconfig
from protocol.transport import client_config, router_config

USER_FILE = """
// TLS and user/password, as the README shows
{
  transport: {
    link: {
      tls: { root_ca_certificate: '/etc/safeform/ca.pem', },  /* trailing comma */
      tx: { lease: 3000 },
    },
    auth: { usrpwd: { user: "robot", password: "s3cr\\"et" } },
  },
  listen: { endpoints: ["tls/127.0.0.1:7448"] },
  scouting: { multicast: { enabled: true } },
  "queries_default_timeout": 0x2710,
}
"""


def test_json5_reader_handles_what_config_files_use() -> None:
    data = zconfig.parse_json5(USER_FILE)
    assert data["transport"]["auth"]["usrpwd"]["password"] == 's3cr"et'
    assert data["transport"]["link"]["tls"]["root_ca_certificate"] == "/etc/safeform/ca.pem"
    assert data["queries_default_timeout"] == 10000
    assert zconfig.parse_json5("{a: +1.5e3, b: -Infinity, c: [1, 2,], d: null}") == {
        "a": 1500.0, "b": -math.inf, "c": [1, 2], "d": None}
    for bad in ("[1]", "{a: }", "{a: 1", "{a: 'x\n'}", "{a: 1} x", "{/* open"):
        with pytest.raises(zconfig.ConfigError):
            zconfig.parse_json5(bad)


def test_user_settings_beat_defaults_and_the_role_beats_both() -> None:
    user = zconfig.parse_json5(USER_FILE)
    client = zconfig.session_settings("client", connect=["tcp/127.0.0.1:7447"], listen=[],
                                      user=user)
    assert client["mode"] == "client"
    assert client["connect"]["endpoints"] == ["tcp/127.0.0.1:7447"]  # the command line's
    assert client["connect"]["timeout_ms"] == zconfig.CONNECT_TIMEOUT_MS  # default kept
    assert client["listen"]["endpoints"] == []  # a client never listens
    tx = client["transport"]["link"]["tx"]
    assert (tx["lease"], tx["keep_alive"]) == (3000, 4)  # merged
    assert client["scouting"]["multicast"]["enabled"] is True  # asked for in the file
    router = zconfig.session_settings("router", connect=[], listen=[], user=user)
    assert router["listen"]["endpoints"] == ["tls/127.0.0.1:7448"]  # the file names them
    plain = zconfig.session_settings("router", connect=[], listen=["tcp/127.0.0.1:9"])
    assert plain["scouting"]["multicast"]["enabled"] is False
    assert plain["scouting"]["delay"] == 0 and "delay" not in client["scouting"]
    assert plain["transport"]["link"]["tx"]["lease"] == zconfig.LEASE_MS
    assert zconfig.user_listen_endpoints(user) == ["tls/127.0.0.1:7448"]
    assert zconfig.user_listen_endpoints(None) == []
    assert user["transport"]["link"]["tx"] == {"lease": 3000}  # inputs untouched


def test_zenoh_accepts_the_merged_settings(tmp_path: Path) -> None:
    path = tmp_path / "zenoh.json5"
    path.write_text(USER_FILE)
    user = zconfig.load_user_config(path)
    config = client_config("tcp/127.0.0.1:7447", user)
    assert config.get_json("transport/link/tx/lease") == "3000"
    assert config.get_json("transport/auth/usrpwd/user") == '"robot"'
    default = router_config("tcp/127.0.0.1:7447")
    assert default.get_json("transport/link/tx/lease") == str(zconfig.LEASE_MS)
    assert default.get_json("scouting/multicast/enabled") == "false"
    assert default.get_json("scouting/delay") == "0"
    # A congested link is closed before the leases of the sessions it blocks run out.
    closed_us = int(default.get_json(
        "transport/link/tx/queue/congestion_control/block/wait_before_close"))
    assert closed_us == zconfig.BLOCKED_CLOSE_US < 1000 * zconfig.LEASE_MS
    with pytest.raises(zenoh.ZError):
        client_config("tcp/127.0.0.1:7447", {"no_such_setting": 1})
    with pytest.raises(zconfig.ConfigError):
        zconfig.load_user_config(tmp_path / "missing.json5")
