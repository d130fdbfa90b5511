"""Reading the record's Foxglove channels back as a Foxglove client would: protobuf bytes
decoded with the schema the channel carries, as plain dicts (timestamps as ``sec``/``nsec``,
enums as ints), so tests compare them with the record's arrays."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

from foxglove.messages import PoseInFrame, SceneUpdate
from mcap.reader import make_reader
from mcap.records import Schema
from mcap_protobuf.decoder import DecoderFactory

from coordinator.record import foxglove

# One decoder factory per schema name: the factory caches its decoders by schema id.
_FACTORIES: dict[str, DecoderFactory] = {}
_WELL_KNOWN_TIMES = ("google.protobuf.Timestamp", "google.protobuf.Duration")


def as_dict(message: Any) -> dict[str, Any]:
    """A decoded protobuf message as a dict of every field (unset ones at their defaults)."""
    if message.DESCRIPTOR.full_name in _WELL_KNOWN_TIMES:
        return {"sec": int(message.seconds), "nsec": int(message.nanos)}
    out: dict[str, Any] = {}
    for field in message.DESCRIPTOR.fields:
        value = getattr(message, field.name)
        if field.message_type is not None:
            if hasattr(value, "add"):  # repeated message
                out[field.name] = [as_dict(v) for v in value]
            else:
                out[field.name] = as_dict(value)
        elif hasattr(value, "extend") and not isinstance(value, str | bytes):
            out[field.name] = list(value)
        else:
            out[field.name] = value
    return out


def decoder(schema_name: str) -> Callable[[bytes], dict[str, Any]]:
    """Decode one message of the Foxglove schema ``schema_name`` (the SDK's descriptor)."""
    sdk = foxglove.SCHEMAS[schema_name]
    schema = Schema(id=1, name=sdk.name, encoding=sdk.encoding, data=sdk.data)
    factory = _FACTORIES.setdefault(schema_name, DecoderFactory())
    decode = factory.decoder_for(foxglove.MESSAGE_ENCODING, schema)
    assert decode is not None, schema_name
    return lambda data: as_dict(decode(data))


def encoded(message: foxglove.FoxgloveMessage) -> dict[str, Any]:
    """An SDK message as a client decodes it (the SDK's messages have no getters)."""
    name = (foxglove.SCENE_SCHEMA if isinstance(message, SceneUpdate) else
            foxglove.POSE_SCHEMA if isinstance(message, PoseInFrame) else foxglove.LOG_SCHEMA)
    return decoder(name)(message.encode())


def record_messages(mcap_path: Path) -> list[tuple[str, str, str, dict[str, Any], int, int]]:
    """Every message of a record as ``(topic, schema name, message encoding, payload,
    log_time_ns, publish_time_ns)``: protobuf ones decoded (``as_dict``), JSON ones parsed."""
    out: list[tuple[str, str, str, dict[str, Any], int, int]] = []
    with open(mcap_path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            assert schema is not None, channel.topic
            if channel.message_encoding == "json":
                payload: dict[str, Any] = json.loads(message.data)
            else:
                payload = decoder(schema.name)(message.data)
            out.append((channel.topic, schema.name, channel.message_encoding, payload,
                        message.log_time, message.publish_time))
    return out
