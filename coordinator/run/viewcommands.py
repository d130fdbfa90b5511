"""Runtime commands from the live view: ``formation``, ``goal`` and ``stop`` as services of
the Foxglove WebSocket server (``safeform run --live``), sent as ``safeform cmd`` sends them.

A service call (Foxglove's *Service Call* panel, or any client of the protocol) carries JSON:
``{"shape": "triangle", "over_s": 4}``, ``{"goal_m": [14, 6]}`` or ``{}``, and ``"key"``.
It is authenticated as ``safeform cmd`` is: a signed run (one with a run key) takes a command
only from whoever holds that key, so the request's ``key`` must be the run key's text
(compared in constant time); the command is then signed with it like any other. An unsigned
run takes a command from anyone, as its router does (README, "Authenticity"). The view
listens on loopback only, so the key never leaves the machine.

The command goes out through ``coordinator.run.command.send_command`` (its own Zenoh session,
to the router the run registry names, like ``safeform cmd``), on the command key only: the
robots' keys see nothing new. The response is the command as sent (``at_step`` included); a
refused or undeliverable command fails the call with the reason.
"""

from __future__ import annotations

import asyncio
import hmac
import json
from collections.abc import Callable
from typing import Any

from foxglove import MessageSchema, Schema, Service, ServiceRequest, ServiceSchema

from coordinator.run.command import CommandError, send_command
from coordinator.run.registry import lookup_run
from protocol import zconfig
from protocol.messages import Command
from protocol.transport import parse_run_key

# What safeform cmd applies a command after: the same lead (steps from the current tick).
DEFAULT_LEAD_STEPS = 10
REQUEST_ENCODING = "json"

CommandArgs = dict[str, float | int | str | list[float]]
Sender = Callable[[str, CommandArgs], Command]  # (name, args) -> the command as sent

_KEY_FIELD = {"key": {"type": "string", "description": "the run key (a signed run only)"}}
_REQUESTS: dict[str, dict[str, Any]] = {
    "formation": {"shape": {"type": "string", "description": "a shape the scenario names"},
                  "over_s": {"type": "number", "description": "morph duration (s)"}},
    "goal": {"goal_m": {"type": "array", "items": {"type": "number"},
                        "description": "the formation centre's new goal, x y [z] (m)"}},
    "stop": {},
}
_REQUIRED = {"formation": ["shape"], "goal": ["goal_m"], "stop": []}


class CommandRefused(ValueError):
    """A request the view does not pass on (bad JSON, missing fields, wrong key)."""


def _schema(name: str) -> ServiceSchema:
    request = {"title": f"safeform.cmd.{name}", "type": "object",
               "properties": {**_REQUESTS[name], **_KEY_FIELD},
               "required": _REQUIRED[name], "additionalProperties": False}
    response = {"title": "safeform.Command", "type": "object"}
    return ServiceSchema(
        name=f"safeform.cmd.{name}",
        request=MessageSchema(encoding=REQUEST_ENCODING, schema=Schema(
            name=f"safeform.cmd.{name}", encoding="jsonschema",
            data=json.dumps(request).encode())),
        response=MessageSchema(encoding=REQUEST_ENCODING, schema=Schema(
            name="safeform.Command", encoding="jsonschema", data=json.dumps(response).encode())))


def parse_request(name: str, payload: bytes, run_key: bytes | None) -> CommandArgs:
    """The command's arguments from a service request, once its key checks out."""
    try:
        body = json.loads(payload or b"{}")
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise CommandRefused(f"{name}: the request is not JSON: {err}") from None
    if not isinstance(body, dict):
        raise CommandRefused(f"{name}: the request must be a JSON object")
    given = body.pop("key", None)
    if run_key is not None:
        try:
            ok = isinstance(given, str) and hmac.compare_digest(
                parse_run_key(given, "the request's key"), run_key)
        except ValueError:
            ok = False
        if not ok:
            raise CommandRefused(f"{name}: this run is signed: the request needs its run key")
    unknown = set(body) - set(_REQUESTS[name])
    missing = set(_REQUIRED[name]) - set(body)
    if unknown or missing:
        raise CommandRefused(f"{name}: unknown fields {sorted(unknown)}, missing "
                             f"{sorted(missing)}")
    if name == "formation":
        args: CommandArgs = {"shape": str(body["shape"]),
                             "over_s": float(body.get("over_s", 5.0))}
    elif name == "goal":
        goal = body["goal_m"]
        if not (isinstance(goal, list) and all(isinstance(x, int | float) for x in goal)):
            raise CommandRefused("goal: goal_m must be a list of numbers (m)")
        args = {"goal_m": [float(x) for x in goal]}
    else:
        args = {}
    return args


def command_services(run_key: bytes | None, send: Sender) -> list[Service]:
    """The three services; ``send`` delivers an accepted command (``registry_sender``)."""
    def handler_for(name: str) -> Callable[[ServiceRequest], bytes]:
        def handle(request: ServiceRequest) -> bytes:
            # On one of the SDK's threads; an exception fails the call with its message.
            sent = send(name, parse_request(name, request.payload, run_key))
            return json.dumps(sent.model_dump(mode="json")).encode()
        return handle

    return [Service(name, schema=_schema(name), handler=handler_for(name))
            for name in _REQUESTS]


def registry_sender(run_id: str, run_key: bytes | None, router: str | None,
                    lead_steps: int = DEFAULT_LEAD_STEPS, *,
                    user: zconfig.JsonDict | None = None) -> Sender:
    """Send as ``safeform cmd`` does: to ``router``, else to the router the run registry
    names for ``run_id``; signed with ``run_key``, from a session with ``user``'s settings
    (the run's ``--zenoh-config``)."""
    def send(name: str, args: CommandArgs) -> Command:
        connect = router
        if connect is None:
            entry = lookup_run(run_id)
            if entry is None:
                raise CommandError(f"run {run_id!r} is not in the run registry (yet)")
            connect = str(entry["connect"])
        return asyncio.run(send_command(run_id, connect, name, args, lead_steps=lead_steps,
                                        key=run_key, user=user))
    return send
