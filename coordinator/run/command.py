"""``safeform cmd``: send a runtime command to a running formation.

The command takes effect at a common future step, ``at_step = current + lead``, so every robot
switches its schedule at the same tick (the robots' rows then agree). The current step comes
from the sim's ticks; the router from the run's advertisement (``coordinator.run.registry``) or
``--router``. Its session takes a ``--zenoh-config`` file's settings (TLS, user/password) as
every process of a run does (``protocol.zconfig``).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import subprocess
import sys

import zenoh

from protocol import keys, zconfig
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
                       list[float]], *, lead_steps: int, wait_s: float = 10.0,
                       key: bytes | None = None, user: zconfig.JsonDict | None = None
                       ) -> Command:
    """Publish ``name`` to run ``run`` via ``connect``, signed with ``key`` (None: the one in
    ``$SAFEFORM_KEY``, if any), from a session with ``user``'s settings (a loaded
    ``--zenoh-config`` file, ``zconfig.load_user_config``); returns the command as sent."""
    loop = asyncio.get_running_loop()
    key = run_key_from_env() if key is None else key
    endpoint = ZenohEndpoint.open(client_config(connect, user), loop)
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


# --------------------------------------------------------------------------- across namespaces


def inside_netns(netns: str) -> bool:
    """Whether this process is in the named network namespace (``ip netns`` names)."""
    try:
        ours = os.stat("/proc/self/ns/net")
        theirs = os.stat(f"/run/netns/{netns}")
    except OSError:
        return False
    return (ours.st_dev, ours.st_ino) == (theirs.st_dev, theirs.st_ino)


def send_from_netns(netns: str, run: str, connect: str, name: str,
                    args: dict[str, float | int | str | list[float]], *,
                    lead_steps: int, user: zconfig.JsonDict | None = None
                    ) -> subprocess.CompletedProcess[str]:
    """``send_command`` from inside ``netns`` (a ``--hosts`` run's router is reachable from
    its namespaces only): the same function in a child process there, which prints the
    command as sent (JSON) on its last line. ``user``'s settings go in the job, as loaded."""
    job = json.dumps({"run": run, "connect": connect, "name": name, "args": args,
                      "lead_steps": lead_steps, "user": user})
    return subprocess.run(["ip", "netns", "exec", netns, sys.executable, "-m",
                           "coordinator.run.command", job], capture_output=True, text=True,
                          timeout=60, check=False)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m coordinator.run.command",
                                     description="send_command from a JSON job (internal)")
    parser.add_argument("job")
    job = json.loads(parser.parse_args(argv).job)
    try:
        sent = asyncio.run(send_command(job["run"], job["connect"], job["name"], job["args"],
                                        lead_steps=job["lead_steps"], user=job.get("user")))
    except (CommandError, zenoh.ZError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(json.dumps({"name": sent.name, "args": dict(sent.args)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
