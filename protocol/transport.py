"""Zenoh plumbing shared by every process: session configs, the bridge from Zenoh's threads to
asyncio, the inbound check (decode, replay, count) and an owner that closes what it declared.

This is the only module in ``protocol`` that touches the network, and it does so only in
``ZenohEndpoint``; the rest (configs, ``Inbound``, ``Outbound``) is plain data handling.

Rules it enforces (docs/ARCHITECTURE.md): Zenoh callbacks run on Zenoh's threads and only copy the
payload and hand it to the loop (``LoopFeed``: one ``call_soon_threadsafe`` per burst, not
per sample); they never call Zenoh, block or raise. Sessions listen on loopback only and
multicast scouting is off, unless a ``--zenoh-config`` file says otherwise
(``protocol.zconfig``: settings and their precedence, including the 1 s lease that drops a
hung process). ``close`` undeclares everything and always closes the session (a callback
subscriber left open hangs the interpreter at exit).

The run key (HMAC-SHA256, ``protocol.codec``) comes from ``--key-file`` or ``$SAFEFORM_KEY``
and reaches child processes through their environment only (``child_environment``).
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import collections
import contextlib
import logging
import os
import signal
import socket
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import zenoh

from protocol import zconfig
from protocol.codec import Envelope, Rejection, RejectionCounter, ReplayGuard, decode, encode
from protocol.messages import Message

ENV_CONNECT = "SAFEFORM_ZENOH_CONNECT"
ENV_RUN_KEY = "SAFEFORM_KEY"
DEFAULT_CONNECT = "tcp/127.0.0.1:7447"
CONNECT_TIMEOUT_MS = zconfig.CONNECT_TIMEOUT_MS
# A run key is random bytes written as hex or base64, at least as long as HMAC-SHA256's
# output: below that a key is easier to guess than the MAC it makes.
MIN_KEY_BYTES = 32
# 32 random bytes have fewer than 16 distinct values with a probability below 1e-14; a key
# that does is a pattern ("ffff...", "0123...cdef" repeated), not a random one.
MIN_DISTINCT_KEY_BYTES = 16
MAKE_KEY_HINT = "make one with: python -c 'import secrets; print(secrets.token_hex(32))'"
_HEX_DIGITS = frozenset("0123456789abcdefABCDEF")

logger = logging.getLogger("safeform.transport")

PayloadHandler = Callable[[bytes], None]
TimedPayloadHandler = Callable[[bytes, int], None]
KeyedPayloadHandler = Callable[[str, bytes, int], None]
LivelinessHandler = Callable[[str, bool], None]
TimedLivelinessHandler = Callable[[str, bool, int], None]
# What a session declared and can undeclare (a subscriber, a publisher, a token).
Declared = Any


# --------------------------------------------------------------------------- configs


def _config(mode: str, connect: Sequence[str], listen: Sequence[str],
            user: zconfig.JsonDict | None) -> zenoh.Config:
    settings = zconfig.session_settings(mode, connect=list(connect), listen=list(listen),
                                        user=user)
    return zenoh.Config.from_json5(zconfig.to_json5(settings))


def client_config(connect: str | Sequence[str],
                  user: zconfig.JsonDict | None = None) -> zenoh.Config:
    """A client session that connects to ``connect`` and listens nowhere; opening it fails
    after ``CONNECT_TIMEOUT_MS`` if no router answers (instead of waiting forever). ``user``:
    the settings of a ``--zenoh-config`` file (see ``protocol.zconfig``)."""
    endpoints = [connect] if isinstance(connect, str) else list(connect)
    return _config("client", endpoints, [], user)


def router_config(listen: str | Sequence[str],
                  user: zconfig.JsonDict | None = None) -> zenoh.Config:
    """A router session (it relays between client sessions, no zenohd needed) listening on
    ``listen`` only (an empty ``listen``: the endpoints ``user`` names)."""
    endpoints = [listen] if isinstance(listen, str) else list(listen)
    return _config("router", [], endpoints, user)


def resolve_connect(cli_value: str | None) -> str:
    """The endpoint to connect to: the CLI value, else ``$SAFEFORM_ZENOH_CONNECT``, else the
    default router address."""
    if cli_value:
        return cli_value
    return os.environ.get(ENV_CONNECT) or DEFAULT_CONNECT


# --------------------------------------------------------------------------- run key


def key_entropy_bytes(text: str) -> bytes | None:
    """The random bytes a key's text writes: hex digits (an even number), or base64 (standard
    or URL-safe alphabet, padding optional); None when it is neither."""
    if text and len(text) % 2 == 0 and set(text) <= _HEX_DIGITS:
        return bytes.fromhex(text)
    body = text.rstrip("=")
    if not body or len(text) - len(body) > 2:
        return None
    standard = body.replace("-", "+").replace("_", "/")
    if ("+" in body and "-" in body) or ("/" in body and "_" in body):
        return None  # one alphabet or the other, not both
    try:
        return base64.b64decode(standard + "=" * (-len(standard) % 4), validate=True)
    except binascii.Error:
        return None


def parse_run_key(text: str, source: str) -> bytes:
    """The run's HMAC key from its text form (surrounding whitespace, e.g. the newline at the
    end of a key file, is not part of it). The key is the text's bytes as written; the text
    must write at least ``MIN_KEY_BYTES`` random bytes as hex (64 digits or more) or base64.
    Raises ValueError (one line, never the key itself) otherwise; ``source`` names where it
    came from."""
    key = text.strip()
    decoded = key_entropy_bytes(key)
    if decoded is None:
        problem = "is neither hex nor base64"
    elif len(decoded) < MIN_KEY_BYTES:
        problem = f"writes {len(decoded)} bytes"
    elif len(set(decoded)) < MIN_DISTINCT_KEY_BYTES:
        problem = f"is a pattern, not random ({len(set(decoded))} distinct byte values)"
    else:
        return key.encode()
    raise ValueError(f"the run key from {source} ({len(key)} characters) {problem}: it needs "
                     f"at least {MIN_KEY_BYTES} random bytes as hex ({2 * MIN_KEY_BYTES} "
                     f"digits or more) or base64; {MAKE_KEY_HINT}")


def run_key_from_env(environ: Mapping[str, str] | None = None) -> bytes | None:
    """The run's HMAC key (``$SAFEFORM_KEY``, UTF-8 text), or None: payloads are then
    unsigned. Raises ValueError for a key that is set but weak (``parse_run_key``)."""
    text = (os.environ if environ is None else environ).get(ENV_RUN_KEY)
    return parse_run_key(text, f"${ENV_RUN_KEY}") if text else None


def load_key_file(path: Path) -> bytes:
    """The run key from a key file (UTF-8 text). Raises ValueError for an unreadable file or
    a weak key (``parse_run_key``); logs a warning when others may read the file."""
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise ValueError(f"cannot read key file {path}: {err}") from None
    with contextlib.suppress(OSError):
        if path.stat().st_mode & 0o077:
            logger.warning("key file %s is readable by other users (chmod 600 it)", path)
    return parse_run_key(text, str(path))


def resolve_run_key(key_file: Path | None,
                    environ: Mapping[str, str] | None = None) -> bytes | None:
    """``--key-file`` if given, else ``$SAFEFORM_KEY``, else None (unsigned)."""
    if key_file is not None:
        return load_key_file(key_file)
    return run_key_from_env(environ)


def child_environment(base: Mapping[str, str], key: bytes | None) -> dict[str, str]:
    """The environment of a child process: ``base`` with ``$SAFEFORM_KEY`` set to the run key,
    or removed when the run is unsigned. The key travels in the environment only, never on a
    command line (which every user of the machine can read in ``ps``)."""
    env = dict(base)
    env.pop(ENV_RUN_KEY, None)
    if key is not None:
        env[ENV_RUN_KEY] = key.decode()
    return env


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


EnvelopeCheck = Callable[[Envelope], Rejection | None]


class Inbound:
    """Decode, authenticate and replay-check payloads; count every rejection, never raise.

    ``accept`` returns the envelope or None; ``rejections`` counts per reason (logged once
    per reason). ``check`` is the caller's own test of a decoded envelope (the sender owns the
    key, the body's shape fits the run): it runs after the replay window was consulted and
    before it records the envelope, so a message that fails any check never moves the window.
    A payload that fails a check made later goes to ``reject`` (and has moved the window:
    prefer ``check``).
    """

    def __init__(self, label: str, *, key: bytes | None, senders: Iterable[str] | None = None,
                 window: int = 256) -> None:
        self.key = key
        self.guard = ReplayGuard(window, senders=senders)
        self.rejections = RejectionCounter(label)
        self.last_rejection: Rejection | None = None  # of the latest ``accept`` that said no

    def accept(self, payload: bytes, kind: str,
               check: EnvelopeCheck | None = None) -> Envelope | None:
        result = decode(payload, key=self.key, expect_kind=kind)
        if isinstance(result, Rejection):
            self.last_rejection = result
            self.rejections.add(result)
            return None
        replay = self.guard.check(result, commit=False)
        if replay is None and check is not None:
            replay = check(result)
        if replay is None:
            replay = self.guard.check(result)
        if replay is not None:
            self.last_rejection = replay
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


# --------------------------------------------------------------------------- bounded intake


KeyedSample = tuple[str, bytes, int]  # key, payload, receive time (ns, on the Zenoh thread)


class SampleQueue:
    """Samples handed from Zenoh's threads to the loop through a bounded buffer, for a
    receiver that must keep up with whatever arrives (the coordinator reads every robot).

    ``put`` (Zenoh thread) appends, or counts the sample in ``overflow`` when ``capacity``
    samples wait already, and wakes the loop only when the buffer was empty: one loop
    callback per burst, not one per sample. ``drain`` (loop) hands out at most ``batch``
    samples at a time and yields between batches, so a flood costs bounded work per loop
    iteration and everything else on the loop (the final tick, timers, shutdown) goes on.
    """

    def __init__(self, loop: asyncio.AbstractEventLoop, *, capacity: int = 20_000) -> None:
        self._loop = loop
        self.capacity = capacity
        self._items: collections.deque[KeyedSample] = collections.deque()
        self._lock = threading.Lock()
        self._ready = asyncio.Event()
        self._signalled = False
        self.overflow = 0
        self.closed = False

    def put(self, sample: KeyedSample) -> None:
        with self._lock:
            if self.closed:
                return
            if len(self._items) >= self.capacity:
                self.overflow += 1
                return
            self._items.append(sample)
            wake, self._signalled = not self._signalled, True
        if wake:
            with contextlib.suppress(RuntimeError):  # the loop closed during shutdown
                self._loop.call_soon_threadsafe(self._ready.set)

    def take(self, limit: int) -> list[KeyedSample]:
        """Up to ``limit`` samples, oldest first (loop thread)."""
        with self._lock:
            out = [self._items.popleft() for _ in range(min(limit, len(self._items)))]
            if not self._items:
                self._signalled = False
                self._ready.clear()
            return out

    def __len__(self) -> int:
        with self._lock:
            return len(self._items)

    def close(self) -> int:
        """Stop taking samples; returns how many were left unread (also added to
        ``overflow``)."""
        with self._lock:
            self.closed = True
            left = len(self._items)
            self._items.clear()
            self.overflow += left
        return left

    async def drain(self, handler: Callable[[str, bytes, int], None], *,
                    batch: int = 256) -> None:
        """``handler(key, payload, t_recv_ns)`` for every sample, ``batch`` at a time, until
        cancelled."""
        while True:
            await self._ready.wait()
            for key, payload, t_ns in self.take(batch):
                handler(key, payload, t_ns)
            await asyncio.sleep(0)  # one batch per loop iteration: the loop stays live


# --------------------------------------------------------------------------- hand-over


Call = tuple[Callable[..., None], tuple[object, ...]]


class LoopFeed:
    """Calls handed from Zenoh's threads to one asyncio loop, one loop wake-up per burst.

    ``push`` (any thread) appends ``handler(*args)`` to a deque and wakes the loop with
    ``call_soon_threadsafe`` only when no drain is pending: the samples of a burst cost one
    wake-up (one self-pipe write on the Zenoh thread, one read and one loop pass on the loop)
    instead of one each. The drain runs, in arrival order, the calls queued when it starts;
    if more came meanwhile it schedules itself again with ``call_soon``, so timers and IO
    still run between bursts as they did between one-per-sample callbacks, and a flood cannot
    hold the loop. A handler that raises is reported to the loop's exception handler and the
    others still run, as with one callback each.

    No lock: ``deque.append`` and ``popleft`` are atomic, and the flag is cleared before the
    drain looks at the deque a last time, so a call pushed while a drain ends is either seen
    by that drain or wakes a new one (at worst two drains are scheduled; the second finds
    what is left, still in order, or nothing). After ``close`` nothing is queued and what is
    queued is dropped: the session is going."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop
        self._calls: collections.deque[Call] = collections.deque()
        self._pending = False  # a drain is scheduled or running
        self.closed = False

    def push(self, handler: Callable[..., None], *args: object) -> None:
        """Queue ``handler(*args)`` on the loop (any thread; never blocks on the loop)."""
        if self.closed:
            return
        self._calls.append((handler, args))
        if not self._pending:
            self._pending = True
            try:
                self._loop.call_soon_threadsafe(self._drain)
            except RuntimeError:  # the loop closed under us during shutdown: nobody to deliver to
                self._calls.clear()

    def _drain(self) -> None:
        calls = self._calls
        for _ in range(len(calls)):  # what is queued now; later arrivals wait one loop pass
            if self.closed:
                calls.clear()
                break
            handler, args = calls.popleft()
            try:
                handler(*args)
            except (SystemExit, KeyboardInterrupt):
                self._loop.call_soon(self._drain)  # what is left still runs
                raise
            except BaseException as err:  # as asyncio's own callback handles do
                self._loop.call_exception_handler({
                    "message": f"exception in a Zenoh hand-over to {handler!r}",
                    "exception": err,
                })
        self._pending = False
        if calls and not self.closed:  # pushed before the flag cleared: it saw a drain pending
            self._pending = True
            self._loop.call_soon(self._drain)

    def close(self) -> None:
        self.closed = True
        self._calls.clear()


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
        self._feed = LoopFeed(loop)

    @classmethod
    def open(cls, config: zenoh.Config, loop: asyncio.AbstractEventLoop) -> ZenohEndpoint:
        """Open a session (blocks until connected or the connect timeout; raises ZError)."""
        return cls(zenoh.open(config), loop)

    def _hand_over(self, handler: Callable[..., None], *args: object) -> None:
        """On a Zenoh thread: queue ``handler(*args)`` on the loop; drop it once closing."""
        if not self._closing:
            self._feed.push(handler, *args)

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

    def subscribe_keyed(self, key_expr: str, handler: KeyedPayloadHandler) -> Declared:
        """``handler(key, payload, t_recv_ns)`` for every sample on ``key_expr``: with the key
        the sample was published on, so a wildcard subscriber can check that a message came
        on its sender's own key, and the receive time taken on the Zenoh thread. Returns the
        subscriber, for ``undeclare``."""
        def on_sample(sample: zenoh.Sample) -> None:
            self._hand_over(handler, str(sample.key_expr), sample.payload.to_bytes(),
                            time.time_ns())

        sub = self.session.declare_subscriber(key_expr, on_sample)
        self._declared.append(sub)
        return sub

    def undeclare(self, entity: Declared) -> None:
        """Undeclare one subscriber or publisher before the session closes (a robot's
        subscriptions follow it across the grid, ``agent.hearing``)."""
        self._declared.remove(entity)
        entity.undeclare()

    def subscribe_queued(self, key_expr: str, queue: SampleQueue) -> None:
        """Like ``subscribe_keyed``, through ``queue``: the Zenoh thread only appends to it
        (bounded), the loop drains it in batches (``SampleQueue.drain``)."""
        def on_sample(sample: zenoh.Sample) -> None:
            if not self._closing:
                queue.put((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))

        self._declared.append(self.session.declare_subscriber(key_expr, on_sample))

    def watch_liveliness_timed(self, key_expr: str, handler: TimedLivelinessHandler) -> None:
        """Like ``watch_liveliness``, with the time (``time.time_ns()``) the change reached
        this process's Zenoh thread, before any queueing on the loop: a loss is dated when it
        was detected, not when a busy loop got round to it."""
        def on_sample(sample: zenoh.Sample) -> None:
            self._hand_over(handler, str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT,
                            time.time_ns())

        self._declared.append(
            self.session.liveliness().declare_subscriber(key_expr, on_sample, history=True))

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

    def declare_token(self, key_expr: str) -> Declared:
        """A liveliness token, held until ``undeclare`` or the session's end."""
        token = self.session.liveliness().declare_token(key_expr)
        self._declared.append(token)
        return token

    def close(self) -> None:
        """Undeclare everything (newest first) and close the session; safe to call twice."""
        self._closing = True
        self._feed.close()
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
