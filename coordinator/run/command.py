"""``safeform cmd``: send a runtime command to a running formation.

The command takes effect at a common future step, ``at_step = current + lead``, so every robot
switches its schedule at the same tick (the robots' rows then agree). The current step comes
from the sim's ticks; the router from the run's advertisement (``coordinator.run.registry``) or
``--router``.
"""

from __future__ import annotations

import asyncio

from protocol import keys
from protocol.messages import Command, Tick
from protocol.transport import (
    Inbound,
    Outbound,
    ZenohEndpoint,
    client_config,
    run_key_from_env,
)

OPERATOR = "operator"  # the sender name of runtime commands


class CommandError(RuntimeError):
    """The command could not be delivered (no such run, no ticks)."""


async def send_command(run: str, connect: str, name: str, args: dict[str, float | int | str |
                       list[float]], *, lead_steps: int, wait_s: float = 10.0) -> Command:
    """Publish ``name`` to run ``run`` via ``connect``; returns the command as sent."""
    loop = asyncio.get_running_loop()
    key = run_key_from_env()
    endpoint = ZenohEndpoint.open(client_config(connect), loop)
    try:
        steps: asyncio.Queue[int] = asyncio.Queue()
        inbound = Inbound(OPERATOR, key=key)

        def on_tick(payload: bytes) -> None:
            env = inbound.accept(payload, Tick.KIND)
            if env is not None and isinstance(env.body, Tick):
                steps.put_nowait(env.body.step)

        full = dict(args)
        if name != "stop":
            endpoint.subscribe(keys.sim_tick(run), on_tick)
            try:
                step = await asyncio.wait_for(steps.get(), wait_s)
            except TimeoutError:
                raise CommandError(f"no tick from run {run!r} within {wait_s:.0f} s: is it "
                                   "running, and is the router right?") from None
            full["at_step"] = step + lead_steps
        command = Command.model_validate({"name": name, "args": full})
        publisher = endpoint.publisher(keys.command(run, name))
        publisher.put(Outbound(OPERATOR, key=key).encode(command))
        # Closing the session at once can cut the put short: give the router a moment.
        await asyncio.sleep(0.2)
        return command
    finally:
        endpoint.close()
