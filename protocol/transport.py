"""Zenoh plumbing shared by every process: session configs, the bridge from Zenoh's threads to
asyncio, the inbound check (decode, replay, count) and an owner that closes what it declared.

This is the only module in ``protocol`` that touches the network, and it does so only in
``ZenohEndpoint``; the rest (configs, ``Inbound``, ``Outbound``) is plain data handling.

Rules it enforces (DESIGN.md §5): Zenoh callbacks run on Zenoh's threads and only copy the
payload and hand it to the loop with ``call_soon_threadsafe``; they never call Zenoh, block or
raise. Sessions listen on loopback only and multicast scouting is off. ``close`` undeclares
everything and always closes the session (a callback subscriber left open hangs the
interpreter at exit).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import signal
import socket
import time
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import zenoh

from protocol.codec import Envelope, Rejection, RejectionCounter, ReplayGuard, decode, encode
from protocol.messages import Message

ENV_CONNECT = "SAFEFORM_ZENOH_CONNECT"
ENV_RUN_KEY = "SAFEFORM_RUN_KEY"
DEFAULT_CONNECT = "tcp/127.0.0.1:7447"
CONNECT_TIMEOUT_MS = 10_000

logger = logging.getLogger("safeform.transport")

PayloadHandler = Callable[[bytes], None]
TimedPayloadHandler = Callable[[bytes, int], None]
LivelinessHandler = Callable[[str, bool], None]


# --------------------------------------------------------------------------- configs


def _config(mode: str, connect: Sequence[str], listen: Sequence[str]) -> zenoh.Config:
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    # Scouting by multicast would find (and be found by) anything on the LAN.
    config.insert_json5("scouting/multicast/enabled", "false")
    return config


def client_config(connect: str | Sequence[str]) -> zenoh.Config:
    """A client session that connects to ``connect`` and listens nowhere; opening it fails
    after ``CONNECT_TIMEOUT_MS`` if no router answers (instead of waiting forever)."""
    endpoints = [connect] if isinstance(connect, str) else list(connect)
    config = _config("client", endpoints, [])
    config.insert_json5("connect/timeout_ms", str(CONNECT_TIMEOUT_MS))
    config.insert_json5("connect/exit_on_failure", "true")
    return config


def router_config(listen: str | Sequence[str]) -> zenoh.Config:
    """A router session (it relays between client sessions, no zenohd needed) listening on
    ``listen`` only."""
    endpoints = [listen] if isinstance(listen, str) else list(listen)
    return _config("router", [], endpoints)


def resolve_connect(cli_value: str | None) -> str:
    """The endpoint to connect to: the CLI value, else ``$SAFEFORM_ZENOH_CONNECT``, else the
    default router address."""
    if cli_value:
        return cli_value
    return os.environ.get(ENV_CONNECT) or DEFAULT_CONNECT


def run_key_from_env() -> bytes | None:
    """The run's HMAC key (``$SAFEFORM_RUN_KEY``, UTF-8), or None: payloads are then unsigned."""
    text = os.environ.get(ENV_RUN_KEY)
    return text.encode() if text else None


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago on ``host`` (the caller retries if it is taken)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        port: int = sock.getsockname()[1]
        return port


def dst_tag(robot: int) -> bytes:
    """The attachment a robot's ADMM messages carry: the destination robot.

    Every robot's ADMM key carries its messages to all its neighbours, and each receiver keeps
    only its own. The tag lets a subscriber skip the others on the Zenoh thread, before any
    hand-over or decoding (three quarters of the traffic with five robots). It is a routing
    hint, not authenticated: receivers still check ``dst`` in the decoded body.
    """
    return b"dst/%d" % robot


# --------------------------------------------------------------------------- message checks


class Inbound:
    """Decode, authenticate and replay-check payloads; count every rejection, never raise.

    ``accept`` returns the envelope or None; ``rejections`` counts per reason (logged once
    per reason). A payload that decodes but fails a caller's own check goes to ``reject``.
    """

    def __init__(self, label: str, *, key: bytes | None, senders: Iterable[str] | None = None,
                 window: int = 256) -> None:
        self.key = key
        self.guard = ReplayGuard(window, senders=senders)
        self.rejections = RejectionCounter(label)

    def accept(self, payload: bytes, kind: str) -> Envelope | None:
        result = decode(payload, key=self.key, expect_kind=kind)
        if isinstance(result, Rejection):
            self.rejections.add(result)
            return None
        replay = self.guard.check(result)
        if replay is not None:
            self.rejections.add(replay)
            return None
        return result

    def reject(self, rejection: Rejection) -> None:
        self.rejections.add(rejection)

    @property
    def rejected(self) -> int:
        return self.rejections.total


class Outbound:
    """Envelopes from one sender. ``seq`` starts at the wall clock in microseconds, so a
    restarted process counts on above its old numbers and receivers' replay windows accept it
    without having to forget the sender."""

    def __init__(self, sender: str, *, key: bytes | None) -> None:
        self.sender = sender
        self.key = key
        self._seq = time.time_ns() // 1000

    def encode(self, message: Message) -> bytes:
        self._seq += 1
        return encode(message, self.sender, self._seq, key=self.key)


# --------------------------------------------------------------------------- session owner


class ZenohEndpoint:
    """One process's Zenoh session and everything declared on it.

    Callbacks hand payload bytes (or liveliness changes) to ``loop``; handlers then run on
    the loop thread. ``close`` stops the hand-over first, undeclares in reverse order and
    always closes the session.
    """

    def __init__(self, session: zenoh.Session, loop: asyncio.AbstractEventLoop) -> None:
        self.session = session
        self._loop = loop
        self._declared: list[Any] = []  # subscribers, publishers, tokens: all have undeclare()
        self._closing = False

    @classmethod
    def open(cls, config: zenoh.Config, loop: asyncio.AbstractEventLoop) -> ZenohEndpoint:
        """Open a session (blocks until connected or the connect timeout; raises ZError)."""
        return cls(zenoh.open(config), loop)

    def _hand_over(self, handler: Callable[..., None], *args: object) -> None:
        """On a Zenoh thread: queue ``handler(*args)`` on the loop; drop it once closing."""
        if self._closing:
            return
        # RuntimeError: the loop closed under us during shutdown; nothing to deliver to.
        with contextlib.suppress(RuntimeError):
            self._loop.call_soon_threadsafe(handler, *args)

    def subscribe(self, key_expr: str, handler: PayloadHandler, *,
                  only_tag: bytes | None = None) -> None:
        """``handler(payload)`` on the loop for every sample on ``key_expr``. With
        ``only_tag``, samples whose attachment is another tag are skipped on the Zenoh thread
        (see ``dst_tag``); samples without an attachment are handed over."""
        def on_sample(sample: zenoh.Sample) -> None:
            if only_tag is not None:
                tag = sample.attachment
                if tag is not None and tag.to_bytes() != only_tag:
                    return
            self._hand_over(handler, sample.payload.to_bytes())

        self._declared.append(self.session.declare_subscriber(key_expr, on_sample))

    def subscribe_timed(self, key_expr: str, handler: TimedPayloadHandler) -> None:
        """Like ``subscribe``, with the receive time (``time.time_ns()`` on the Zenoh thread,
        before any queueing on the loop) as the second argument."""
        def on_sample(sample: zenoh.Sample) -> None:
            self._hand_over(handler, sample.payload.to_bytes(), time.time_ns())

        self._declared.append(self.session.declare_subscriber(key_expr, on_sample))

    def watch_liveliness(self, key_expr: str, handler: LivelinessHandler) -> None:
        """``handler(key, alive)`` for every token matching ``key_expr``, present ones first."""
        def on_sample(sample: zenoh.Sample) -> None:
            self._hand_over(handler, str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

        self._declared.append(
            self.session.liveliness().declare_subscriber(key_expr, on_sample, history=True))

    def publisher(self, key_expr: str) -> zenoh.Publisher:
        # Block rather than drop under congestion: in lock-step a lost message changes the run.
        pub = self.session.declare_publisher(
            key_expr, congestion_control=zenoh.CongestionControl.BLOCK)
        self._declared.append(pub)
        return pub

    def declare_token(self, key_expr: str) -> None:
        self._declared.append(self.session.liveliness().declare_token(key_expr))

    def close(self) -> None:
        """Undeclare everything (newest first) and close the session; safe to call twice."""
        self._closing = True
        while self._declared:
            entity = self._declared.pop()
            try:
                entity.undeclare()
            except zenoh.ZError as err:  # already gone with a dead router: keep closing
                logger.debug("undeclare failed: %s", err)
        if not self.session.is_closed():
            self.session.close()  # type: ignore[no-untyped-call]  # the zenoh stub lacks "-> None"


class SignalLatch:
    """SIGINT/SIGTERM handlers installed before the session opens, so a signal that comes
    early is remembered and forwarded once there is something to stop."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop
        self._received: list[str] = []
        self._target: Callable[[str], None] | None = None
        for sig in self.SIGNALS:
            loop.add_signal_handler(sig, self._on_signal, sig.name)

    def _on_signal(self, name: str) -> None:
        self._received.append(name)
        if self._target is not None:
            self._target(name)

    def forward_to(self, target: Callable[[str], None]) -> None:
        self._target = target
        if self._received:
            target(self._received[0])

    def restore(self) -> None:
        for sig in self.SIGNALS:
            self._loop.remove_signal_handler(sig)
