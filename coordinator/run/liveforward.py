"""The live view of a ``--hosts`` run: a TCP forwarder from the caller's loopback into the
coordinator's network namespace.

The coordinator of a ``--hosts`` run lives in a namespace of its own
(``coordinator.run.hosts``), and its live view (``coordinator.record.live``) listens on that
namespace's loopback, which nothing outside it reaches. ``LiveForward`` listens on
``127.0.0.1:PORT`` where ``safeform run --hosts --live PORT`` was started and, for every
connection, opens one to the same port inside the coordinator's namespace and copies bytes
both ways. The socket inside is made by a thread that first enters the namespace
(``setns``): a socket stays in the namespace it was made in, and only that thread moves.

The port is bound when ``LiveForward`` is made, before anything starts, so a port in use is
refused at once. A connection made before the coordinator's view is up is closed (a
Foxglove client connects again by itself).
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import socket
import threading

from coordinator.record.live import LIVE_HOST, LiveUnavailable

_CLONE_NEWNET = 0x40000000
_NETNS_DIR = "/var/run/netns"
_CHUNK_BYTES = 64 * 1024
_CONNECT_TIMEOUT_S = 5.0


def enter_netns(netns: str) -> None:
    """Move the calling thread into the network namespace ``netns`` (``ip netns`` names)."""
    fd = os.open(os.path.join(_NETNS_DIR, netns), os.O_RDONLY)
    try:
        setns = getattr(os, "setns", None)  # Python 3.12+
        if setns is not None:
            setns(fd, _CLONE_NEWNET)
            return
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.setns(fd, _CLONE_NEWNET) != 0:
            err = ctypes.get_errno()
            raise OSError(err, f"setns into {netns}: {os.strerror(err)}")
    finally:
        os.close(fd)


def _copy(src: socket.socket, dst: socket.socket) -> None:
    """Copy until either end closes; then close both (the other direction ends too)."""
    try:
        while data := src.recv(_CHUNK_BYTES):
            dst.sendall(data)
    except OSError:
        pass
    finally:
        for sock in (src, dst):
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
            sock.close()


class LiveForward:
    """Listens on ``127.0.0.1:port`` (0: any free port) and forwards every connection to
    ``127.0.0.1:port`` inside ``netns`` (set with ``target`` once known). ``close`` stops
    accepting; connections already forwarded end with their ends."""

    def __init__(self, port: int) -> None:
        self._listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            self._listener.bind((LIVE_HOST, port))
            self._listener.listen()
        except OSError as err:
            self._listener.close()
            raise LiveUnavailable(f"--live: cannot serve on {LIVE_HOST}:{port}: "
                                  f"{err.strerror or err}") from None
        self.port = int(self._listener.getsockname()[1])
        self._netns: str | None = None
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._accept, name="live-forward",
                                        daemon=True)

    @property
    def url(self) -> str:
        return f"ws://localhost:{self.port}"

    def target(self, netns: str) -> None:
        """Forward into ``netns`` from now on (and start accepting)."""
        self._netns = netns
        self._thread.start()

    def _accept(self) -> None:
        while not self._closed.is_set():
            try:
                outer, _ = self._listener.accept()
            except OSError:
                return  # closed
            threading.Thread(target=self._forward, args=(outer,), name="live-forward-conn",
                             daemon=True).start()

    def _forward(self, outer: socket.socket) -> None:
        """On a thread of its own, which enters the namespace to connect there."""
        assert self._netns is not None
        try:
            enter_netns(self._netns)
            inner = socket.create_connection((LIVE_HOST, self.port), _CONNECT_TIMEOUT_S)
            inner.settimeout(None)
        except OSError:
            outer.close()  # the view inside is not up (yet, or any more)
            return
        threading.Thread(target=_copy, args=(outer, inner), name="live-forward-out",
                         daemon=True).start()
        _copy(inner, outer)

    def close(self) -> None:
        self._closed.set()
        with contextlib.suppress(OSError):
            self._listener.shutdown(socket.SHUT_RDWR)
        self._listener.close()
        if self._thread.is_alive():
            self._thread.join(_CONNECT_TIMEOUT_S)
