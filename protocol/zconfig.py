"""Zenoh session settings as plain data: safeform's defaults, a user's JSON5 file merged on
top, and what the process's role and command line fix (docs/ARCHITECTURE.md, "The wire" and
"Scale"). Pure: no IO except ``load_user_config``, which only reads the file.

Precedence, lowest first:

1. safeform's defaults: multicast scouting off, a 1 s lease with a keep-alive every 250 ms
   (``LEASE_MS`` / ``KEEP_ALIVE``; a hung process, whose keep-alives stop, drops out of the
   run within about a second), a congested link closed after half a lease
   (``BLOCKED_CLOSE_US``), for clients a connect timeout, and for routers no scouting delay
   before their session is open (``defaults``).
2. the user's file (``--zenoh-config FILE``): anything in it wins over the defaults, e.g. TLS
   certificates, user/password authentication, another lease, or multicast scouting back on.
3. what the role fixes: ``mode`` (client or router) and the endpoints the command line chose
   (``--router`` / ``--connect``). A router's listen endpoints come from the file when it
   names any, so an embedded router can listen on ``tls/...``.

Zenoh itself validates the merged settings when the session config is built from them
(unknown keys are errors), so this module only has to read JSON5 faithfully.

The JSON5 reader covers what Zenoh config files use: ``//`` and ``/* */`` comments, unquoted
keys, single- or double-quoted strings, trailing commas, hexadecimal integers, a leading ``+``,
and ``Infinity`` / ``NaN``.
"""

from __future__ import annotations

import copy
import json
import math
import re
from pathlib import Path
from typing import Any, Final

LEASE_MS: Final = 1000
KEEP_ALIVE: Final = 4  # keep-alives per lease period
# How long (us) a session's link may stay full before Zenoh closes it, for messages sent with
# blocking congestion control (every safeform publisher); Zenoh's own default is 5 s. A
# router forwarding to a peer whose link went dead (a partition) blocks the sessions whose
# messages it forwards: their keep-alives go unread, and their leases can run out before the
# dead one's, so one partitioned robot would take every session down. Closing the full link
# after half a lease ends the block first.
BLOCKED_CLOSE_US: Final = LEASE_MS * 1000 // 2
CONNECT_TIMEOUT_MS: Final = 10_000

JsonDict = dict[str, Any]

# The help text of every process's ``--zenoh-config`` option, the one place it is written.
OPTION_HELP: Final = ("JSON5 Zenoh settings (TLS, user/password, lease) merged over "
                      "safeform's defaults, in every Zenoh session")


class ConfigError(ValueError):
    """A Zenoh config file that is not valid JSON5 (or not an object)."""


# --------------------------------------------------------------------------- JSON5 reader

_NUMBER: Final = re.compile(
    r"[+-]?(?:0[xX][0-9a-fA-F]+|(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?|Infinity|NaN)")
_IDENT: Final = re.compile(r"[A-Za-z_$][A-Za-z0-9_$]*")
_ESCAPES: Final = {"n": "\n", "t": "\t", "r": "\r", "b": "\b", "f": "\f", "v": "\v",
                   "0": "\0", "/": "/", "\\": "\\", "'": "'", '"': '"', "\n": ""}


class _Reader:
    def __init__(self, text: str) -> None:
        self.text = text
        self.pos = 0

    def fail(self, what: str) -> ConfigError:
        line = self.text.count("\n", 0, self.pos) + 1
        return ConfigError(f"JSON5 line {line}: {what}")

    def skip(self) -> None:
        """Whitespace and comments."""
        text = self.text
        while self.pos < len(text):
            ch = text[self.pos]
            if ch.isspace():
                self.pos += 1
            elif text.startswith("//", self.pos):
                end = text.find("\n", self.pos)
                self.pos = len(text) if end < 0 else end + 1
            elif text.startswith("/*", self.pos):
                end = text.find("*/", self.pos + 2)
                if end < 0:
                    raise self.fail("unterminated comment")
                self.pos = end + 2
            else:
                return

    def peek(self) -> str:
        self.skip()
        return self.text[self.pos] if self.pos < len(self.text) else ""

    def value(self) -> Any:
        ch = self.peek()
        if ch == "{":
            return self.object()
        if ch == "[":
            return self.array()
        if ch in "\"'":
            return self.string()
        for word, val in (("true", True), ("false", False), ("null", None)):
            if self.text.startswith(word, self.pos) and not _IDENT.match(
                    self.text, self.pos + len(word)):
                self.pos += len(word)
                return val
        match = _NUMBER.match(self.text, self.pos)
        if match is None:
            raise self.fail(f"unexpected {ch!r}" if ch else "unexpected end of input")
        self.pos = match.end()
        return _number(match.group())

    def string(self) -> str:
        quote = self.text[self.pos]
        self.pos += 1
        out: list[str] = []
        text = self.text
        while self.pos < len(text):
            ch = text[self.pos]
            self.pos += 1
            if ch == quote:
                return "".join(out)
            if ch == "\\":
                if self.pos >= len(text):
                    break
                esc = text[self.pos]
                self.pos += 1
                if esc == "u":
                    code = text[self.pos:self.pos + 4]
                    if not re.fullmatch(r"[0-9a-fA-F]{4}", code):
                        raise self.fail("bad \\u escape")
                    out.append(chr(int(code, 16)))
                    self.pos += 4
                else:
                    out.append(_ESCAPES.get(esc, esc))
            elif ch == "\n":
                raise self.fail("newline in a string")
            else:
                out.append(ch)
        raise self.fail("unterminated string")

    def key(self) -> str:
        ch = self.peek()
        if ch in "\"'":
            return self.string()
        match = _IDENT.match(self.text, self.pos)
        if match is None:
            raise self.fail(f"expected a key, got {ch!r}")
        self.pos = match.end()
        return match.group()

    def object(self) -> JsonDict:
        self.pos += 1  # {
        out: JsonDict = {}
        while True:
            if self.peek() == "}":
                self.pos += 1
                return out
            name = self.key()
            if self.peek() != ":":
                raise self.fail(f"expected ':' after key {name!r}")
            self.pos += 1
            out[name] = self.value()
            ch = self.peek()
            if ch == ",":
                self.pos += 1
            elif ch != "}":
                raise self.fail("expected ',' or '}'")

    def array(self) -> list[Any]:
        self.pos += 1  # [
        out: list[Any] = []
        while True:
            if self.peek() == "]":
                self.pos += 1
                return out
            out.append(self.value())
            ch = self.peek()
            if ch == ",":
                self.pos += 1
            elif ch != "]":
                raise self.fail("expected ',' or ']'")


def _number(text: str) -> int | float:
    sign = -1 if text.startswith("-") else 1
    body = text.lstrip("+-")
    if body == "Infinity":
        return sign * math.inf
    if body == "NaN":
        return math.nan
    if body[:2] in ("0x", "0X"):
        return sign * int(body, 16)
    if re.fullmatch(r"\d+", body):
        return sign * int(body)
    return sign * float(body)


def parse_json5(text: str) -> JsonDict:
    """A JSON5 document whose top level is an object, as a dict (raises ConfigError)."""
    reader = _Reader(text)
    if reader.peek() != "{":
        raise reader.fail("the top level must be an object")
    out = reader.object()
    if reader.peek():
        raise reader.fail("trailing characters after the object")
    return out


def load_user_config(path: Path) -> JsonDict:
    """Read and parse a ``--zenoh-config`` file (raises ConfigError, also for IO errors)."""
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"cannot read Zenoh config {path}: {err}") from None
    try:
        return parse_json5(text)
    except ConfigError as err:
        raise ConfigError(f"{path}: {err}") from None


# --------------------------------------------------------------------------- merging


def merge(base: JsonDict, override: JsonDict) -> JsonDict:
    """``base`` with ``override`` merged in: objects merge key by key, anything else in
    ``override`` replaces. Neither input is modified."""
    out = copy.deepcopy(base)
    for name, value in override.items():
        if isinstance(value, dict) and isinstance(out.get(name), dict):
            out[name] = merge(out[name], value)
        else:
            out[name] = copy.deepcopy(value)
    return out


def _get(tree: JsonDict, path: str) -> Any:
    node: Any = tree
    for part in path.split("/"):
        if not isinstance(node, dict) or part not in node:
            return None
        node = node[part]
    return node


def defaults(mode: str) -> JsonDict:
    """safeform's defaults for a ``client`` or ``router`` session (level 1 above)."""
    out: JsonDict = {
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tx": {
            "lease": LEASE_MS, "keep_alive": KEEP_ALIVE,
            "queue": {"congestion_control": {"block": {"wait_before_close": BLOCKED_CLOSE_US}}},
        }}},
    }
    if mode == "client":
        out["connect"] = {"timeout_ms": CONNECT_TIMEOUT_MS, "exit_on_failure": True}
    else:
        # Zenoh holds a router's open for this long to scout for peers first (500 ms by
        # default); with multicast off there are none to find, the clients come to it.
        out["scouting"]["delay"] = 0
    return out


def session_settings(mode: str, *, connect: list[str], listen: list[str],
                     user: JsonDict | None = None) -> JsonDict:
    """The merged settings of one session (see the module docstring for the precedence).

    ``connect`` / ``listen`` are the endpoints the role fixes; an empty ``listen`` for a
    router means "the file's, if it names any". A client never listens.
    """
    if mode not in ("client", "router"):
        raise ValueError(f"mode must be 'client' or 'router', got {mode!r}")
    settings = merge(defaults(mode), user or {})
    fixed: JsonDict = {"mode": mode, "connect": {"endpoints": list(connect)}}
    if mode == "client":
        fixed["listen"] = {"endpoints": []}
    elif listen or not _get(settings, "listen/endpoints"):
        fixed["listen"] = {"endpoints": list(listen)}
    return merge(settings, fixed)


def user_listen_endpoints(user: JsonDict | None) -> list[str]:
    """The listen endpoints a user file names (for an embedded router), possibly none."""
    value = _get(user or {}, "listen/endpoints")
    if isinstance(value, list) and all(isinstance(x, str) for x in value):
        return list(value)
    return []


def to_json5(settings: JsonDict) -> str:
    """The settings as text Zenoh's ``Config.from_json5`` reads (JSON is JSON5)."""
    return json.dumps(settings)
