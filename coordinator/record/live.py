"""The live view of a run (``safeform run --live``): the record's Foxglove channels served over
the Foxglove WebSocket protocol while the run goes, by the Foxglove SDK's server.

The recorder (``coordinator.record.writer.RunRecorder``) is its only feed: every message it
writes on a channel the view shows (``shows``: the 3D scene, the robots' poses, the step
metrics, the run's events, the parameters and the summary) is handed over as the very bytes
written to ``run.mcap``, so what a client sees is what the record holds, encoded once. Nothing
here subscribes to Zenoh: the view adds no traffic on the robots' keys.

A channel with no subscribed client is skipped before the SDK is called (``has_sinks``), so
a view nobody watches costs one check per message. Clients come and go on the SDK's threads;
that changes what is sent, never what is recorded. The run's parameters are served through
the protocol's parameters capability too, so a client that connects mid-run (after
``/run/params`` went out) still gets them; the events before it connected it does not get
(the record has them).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol

import foxglove
from foxglove import Channel, Context, Parameter, Schema, Service
from foxglove.websocket import Capability, Client, ServerListener

from coordinator.record.channels import (
    TOPIC_EVENTS,
    TOPIC_METRICS,
    TOPIC_PARAMS,
    TOPIC_SUMMARY,
    VIZ_PREFIX,
)

DEFAULT_LIVE_PORT = 8765  # Foxglove's own default for a WebSocket connection
LIVE_HOST = "127.0.0.1"  # loopback only: the protocol has no authentication
SERVER_NAME = "safeform"
# The subprotocol the SDK's server speaks (0.30): a client must offer it in its handshake.
SUBPROTOCOL = "foxglove.sdk.v1"
# Parameters larger than this are left out of the parameters capability (the scenario's
# TOML text and model): /run/params carries them whole.
_PARAMETER_TEXT_MAX = 4096


class LiveUnavailable(RuntimeError):
    """The live view's server could not start (the message says why, in one line)."""


@dataclass(frozen=True, slots=True)
class ChannelSchema:
    """How a record channel is encoded: its schema (name, schema encoding and schema bytes)
    and its message encoding."""

    name: str
    encoding: str
    data: bytes
    message_encoding: str


class LiveSink(Protocol):
    """What the recorder needs of a live view."""

    def shows(self, topic: str) -> bool: ...
    def advertise(self, topic: str, schema: ChannelSchema) -> None: ...
    def publish(self, topic: str, schema: ChannelSchema, data: bytes,
                log_time_ns: int) -> None: ...
    def set_params(self, params: Mapping[str, Any]) -> None: ...


def shows_topic(topic: str) -> bool:
    """Whether the live view serves ``topic``: the scene and poses, the metrics, the events,
    the parameters and the summary (not the ticks, controls and telemetry: what a viewer
    plots of them is in the metrics)."""
    return topic.startswith(VIZ_PREFIX) or topic in (TOPIC_METRICS, TOPIC_EVENTS, TOPIC_PARAMS,
                                                     TOPIC_SUMMARY)


def _parameters(params: Mapping[str, Any]) -> list[Parameter]:
    """The run's scalar parameters as Foxglove parameters (nested values and long texts
    left out; the scenario is in ``/run/params``)."""
    out: list[Parameter] = []
    for name, value in params.items():
        if isinstance(value, bool | int | str) and not (
                isinstance(value, str) and len(value) > _PARAMETER_TEXT_MAX):
            out.append(Parameter(name, value=value))
        elif isinstance(value, float) and math.isfinite(value):
            out.append(Parameter(name, value=value, type=foxglove.ParameterType.Float64))
    return out


class _Listener(ServerListener):
    """The SDK server's callbacks (on its threads): it serves the run's parameters."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._params: list[Parameter] = []

    def set_params(self, params: list[Parameter]) -> None:
        with self._lock:
            self._params = params

    def on_get_parameters(self, client: Client, param_names: list[str],
                          request_id: str | None = None) -> list[Parameter]:
        with self._lock:
            wanted = set(param_names)
            return [p for p in self._params if not wanted or p.name in wanted]


class LiveView:
    """A Foxglove WebSocket server on ``host:port`` (0: any free port) with a context of its
    own: only what the recorder hands it is served. ``close`` stops it (idempotent).

    ``channels`` (``coordinator.record.writer.live_channels``) are made before the server
    accepts a client, so every client finds them at its connection: a channel made while a
    client is connecting can race the server's own bookkeeping (the SDK then refuses the
    client's subscription as to an unknown channel). ``services``: the server offers
    services (``add_services``: the run's commands, ``coordinator.run.viewcommands``)."""

    def __init__(self, port: int = DEFAULT_LIVE_PORT, *, host: str = LIVE_HOST,
                 channels: Iterable[tuple[str, ChannelSchema]] = (),
                 services: bool = False) -> None:
        self._context = Context()
        self._listener = _Listener()
        self._lock = threading.Lock()
        self._channels: dict[str, Channel] = {}
        self._closed = False
        for topic, schema in channels:
            self.advertise(topic, schema)
        try:
            self._server = foxglove.start_server(
                name=SERVER_NAME, host=host, port=port, context=self._context,
                capabilities=[Capability.Parameters,
                              *([Capability.Services] if services else [])],
                supported_encodings=["json"] if services else None,
                server_listener=self._listener)
        except RuntimeError as err:  # the SDK's FoxgloveError: bind failures and the like
            raise LiveUnavailable(f"--live: cannot serve on {host}:{port}: {err}") from None
        self.host = host
        self.port = int(self._server.port)

    @property
    def url(self) -> str:
        return f"ws://{'localhost' if self.host == LIVE_HOST else self.host}:{self.port}"

    def shows(self, topic: str) -> bool:
        return not self._closed and shows_topic(topic)

    def listened(self, topic: str) -> bool:
        """Whether a client is subscribed to ``topic`` now."""
        channel = self._channels.get(topic)
        return channel is not None and channel.has_sinks()

    def advertise(self, topic: str, schema: ChannelSchema) -> None:
        """Make ``topic``'s channel (once), so clients see it and can subscribe."""
        self._channel(topic, schema)

    def publish(self, topic: str, schema: ChannelSchema, data: bytes, log_time_ns: int) -> None:
        """Send one record message to the clients subscribed to ``topic`` (nothing to do,
        and nothing encoded, without one)."""
        channel = self._channels.get(topic) or self._channel(topic, schema)
        if channel is not None and channel.has_sinks():
            channel.log(data, log_time=max(0, int(log_time_ns)))

    def _channel(self, topic: str, schema: ChannelSchema) -> Channel | None:
        with self._lock:
            if self._closed:
                return None
            channel = self._channels.get(topic)
            if channel is None:
                channel = Channel(topic, schema=Schema(name=schema.name,
                                                       encoding=schema.encoding,
                                                       data=schema.data),
                                  message_encoding=schema.message_encoding,
                                  context=self._context)
                self._channels[topic] = channel
            return channel

    def add_services(self, services: list[Service]) -> None:
        """Offer ``services`` to clients (the view was made with ``services=True``)."""
        self._server.add_services(services)

    def set_params(self, params: Mapping[str, Any]) -> None:
        """The run's parameters, served to clients that ask for them."""
        parameters = _parameters(params)
        self._listener.set_params(parameters)
        if not self._closed:
            self._server.publish_parameter_values(parameters)

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            channels, self._channels = list(self._channels.values()), {}
        for channel in channels:
            channel.close()
        self._server.stop()

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
