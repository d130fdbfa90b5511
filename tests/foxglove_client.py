"""A minimal client of the Foxglove WebSocket protocol for tests, on ``websockets``: what a
Foxglove app does when it connects to ``safeform run --live``: read the server's info and
advertisements, subscribe to topics, receive message data, ask for the parameters.

Every wait is bounded and says what it waited for.
"""

from __future__ import annotations

import asyncio
import json
import struct
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import websockets

from coordinator.record.live import SUBPROTOCOL

_MESSAGE_DATA = 0x01  # binary opcode: subscription id u32, log time u64, payload (little end.)
# Service call request (client) and response (server): service id u32, call id u32, encoding
# length u32, encoding, payload.
_SERVICE_CALL_REQUEST = 0x02
_SERVICE_CALL_RESPONSE = 0x03


@dataclass
class Received:
    topic: str
    log_time_ns: int
    data: bytes


@dataclass
class FoxgloveClient:
    ws: Any
    server_info: dict[str, Any]
    channels: dict[str, dict[str, Any]] = field(default_factory=dict)  # by topic
    received: list[Received] = field(default_factory=list)
    parameters: list[dict[str, Any]] | None = None
    services: dict[str, dict[str, Any]] = field(default_factory=dict)  # by name
    # Per call id: the response payload, or the failure's message.
    responses: dict[int, bytes | str] = field(default_factory=dict)
    _subscriptions: dict[int, str] = field(default_factory=dict)
    _next_id: int = 1

    @classmethod
    async def connect(cls, url: str, timeout_s: float) -> FoxgloveClient:
        """Connect (retrying while the server is not up yet) and read its server info."""
        async def attempt() -> FoxgloveClient:
            while True:
                try:
                    ws = await websockets.connect(url, subprotocols=[SUBPROTOCOL],
                                                  open_timeout=timeout_s)
                    break
                except (OSError, websockets.InvalidHandshake, websockets.ConnectionClosed):
                    # Not up yet (a --hosts forwarder closes what it cannot pass on).
                    await asyncio.sleep(0.05)
            info = json.loads(await ws.recv())
            assert info["op"] == "serverInfo", info
            return cls(ws, info)

        try:
            return await asyncio.wait_for(attempt(), timeout_s)
        except TimeoutError:
            raise AssertionError(f"no Foxglove server answered on {url} within "
                                 f"{timeout_s} s") from None

    async def _handle(self, raw: str | bytes) -> None:
        if isinstance(raw, bytes):
            if raw[0] == _MESSAGE_DATA:
                sub_id, log_time = struct.unpack_from("<IQ", raw, 1)
                self.received.append(Received(self._subscriptions[sub_id], log_time, raw[13:]))
            elif raw[0] == _SERVICE_CALL_RESPONSE:
                _, call_id, n = struct.unpack_from("<III", raw, 1)
                self.responses[call_id] = raw[13 + n:]
            return
        msg = json.loads(raw)
        if msg["op"] == "advertise":
            for channel in msg["channels"]:
                self.channels[channel["topic"]] = channel
        elif msg["op"] == "unadvertise":
            gone = set(msg["channelIds"])
            self.channels = {t: c for t, c in self.channels.items() if c["id"] not in gone}
        elif msg["op"] == "parameterValues":
            self.parameters = msg["parameters"]
        elif msg["op"] == "advertiseServices":
            for service in msg["services"]:
                self.services[service["name"]] = service
        elif msg["op"] == "serviceCallFailure":
            self.responses[msg["callId"]] = msg["message"]

    async def pump(self, timeout_s: float) -> None:
        """Handle what arrives for up to ``timeout_s`` (or until the server closes)."""
        try:
            async with asyncio.timeout(timeout_s):
                async for raw in self.ws:
                    await self._handle(raw)
        except (TimeoutError, websockets.ConnectionClosed):
            pass

    async def wait_for(self, what: str, done: Any, timeout_s: float) -> None:
        """Handle messages until ``done()`` holds; fail naming ``what`` after ``timeout_s``."""
        async def loop() -> None:
            while not done():
                await self._handle(await self.ws.recv())

        try:
            await asyncio.wait_for(loop(), timeout_s)
        except TimeoutError:
            raise AssertionError(f"waited {timeout_s} s for {what}") from None

    async def subscribe(self, topics: Iterable[str], timeout_s: float) -> None:
        """Subscribe to ``topics`` once the server has advertised them all."""
        topics = list(topics)
        await self.wait_for(f"the server to advertise {topics}",
                            lambda: all(t in self.channels for t in topics), timeout_s)
        subscriptions = []
        for topic in topics:
            self._subscriptions[self._next_id] = topic
            subscriptions.append({"id": self._next_id, "channelId": self.channels[topic]["id"]})
            self._next_id += 1
        await self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))

    async def get_parameters(self, timeout_s: float) -> list[dict[str, Any]]:
        await self.ws.send(json.dumps({"op": "getParameters", "parameterNames": [],
                                       "id": "all"}))
        await self.wait_for("the parameter values", lambda: self.parameters is not None,
                            timeout_s)
        assert self.parameters is not None
        return self.parameters

    async def call(self, service: str, request: dict[str, Any], timeout_s: float
                   ) -> bytes | str:
        """Call ``service`` with a JSON request: the response's payload (bytes), or the
        failure's message (str)."""
        await self.wait_for(f"the server to advertise the service {service!r}",
                            lambda: service in self.services, timeout_s)
        call_id = self._next_id
        self._next_id += 1
        encoding = b"json"
        await self.ws.send(struct.pack("<BIII", _SERVICE_CALL_REQUEST,
                                       self.services[service]["id"], call_id, len(encoding))
                           + encoding + json.dumps(request).encode())
        await self.wait_for(f"the answer to the {service!r} call",
                            lambda: call_id in self.responses, timeout_s)
        return self.responses[call_id]

    def of(self, topic: str) -> list[Received]:
        return [r for r in self.received if r.topic == topic]

    async def close(self) -> None:
        await self.ws.close()
