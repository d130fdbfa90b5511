"""The link between ``coordinator.api`` and the coordinator of its ``--hosts`` run.

The API runs a ``--hosts`` run through ``python -m coordinator.run.hosts`` (the namespaces
must outlive the coordinator); the coordinator inside its namespace is then this module's
``main``: the launcher of ``safeform run`` with a link back to the API. The link is one end
of a stream socket pair the API made, inherited through ``coordinator.run.hosts`` and ``ip
netns exec`` (a socket pair has no address, so it needs no route between the namespaces),
carrying msgpack maps, each with its kind in ``k``:

- coordinator to API: ``tick``, ``control``, ``telemetry`` (the message, ``m``, and when the
  coordinator received it, ``t``) and ``event`` (``text``, ``level``, ``t``): what the
  recorder is handed, as it is handed it (``LinkedRecorder``), so the API's steps and events
  of a ``--hosts`` run are the record's, live, as for a run in the caller's own loop;
  ``started`` once every process is (their ``pids``); ``reply`` to each request (its ``id``,
  and ``step`` or ``error``).
- API to coordinator: requests, each with an ``id``; ``partition`` (``robot``,
  ``duration_s``): that robot's link down now, played by
  ``coordinator.run.netfaults.NetworkControl.partition_now``, the code that plays a planned
  partition, so the hang watch excuses the robot and the summary's ``faults.partitions``
  lists it (``planned`` false). Requests are answered one at a time, in order.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
import sys
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any

import msgpack

from coordinator.run.launcher import LaunchOptions, StartedRun, launch_run, signals_handled
from coordinator.run.monitor import EventLevel, ForwardingRecorder, Recorder
from protocol.messages import Control, Message, Telemetry, Tick

logger = logging.getLogger("safeform.apilink")

READ_CHUNK = 1 << 16
_MESSAGES: dict[str, type[Message]] = {"tick": Tick, "control": Control,
                                       "telemetry": Telemetry}


def encode(item: dict[str, Any]) -> bytes:
    packed: bytes = msgpack.packb(item, use_bin_type=True)
    return packed


def message_of(item: dict[str, Any]) -> Tick | Control | Telemetry:
    """The message a ``tick``, ``control`` or ``telemetry`` item carries."""
    model = _MESSAGES[item["k"]]
    message = model.model_validate(item["m"])
    assert isinstance(message, Tick | Control | Telemetry)
    return message


async def read_items(reader: asyncio.StreamReader) -> AsyncIterator[dict[str, Any]]:
    """Every map the other end sends, until it closes its end."""
    unpacker = msgpack.Unpacker(raw=False)
    while True:
        data = await reader.read(READ_CHUNK)
        if not data:
            return
        unpacker.feed(data)
        for item in unpacker:
            if isinstance(item, dict):
                yield item


class LinkSender:
    """The coordinator's end: every ``send`` is buffered by the transport (never blocks the
    run); once the API's end is gone, sending is a no-op."""

    def __init__(self, writer: asyncio.StreamWriter) -> None:
        self.writer = writer

    def send(self, item: dict[str, Any]) -> None:
        if not self.writer.is_closing():
            self.writer.write(encode(item))

    async def close(self, timeout_s: float = 5.0) -> None:
        with contextlib.suppress(OSError, TimeoutError):
            await asyncio.wait_for(self.writer.drain(), timeout_s)
        self.writer.close()
        with contextlib.suppress(OSError, TimeoutError):
            await asyncio.wait_for(self.writer.wait_closed(), timeout_s)


class LinkedRecorder(ForwardingRecorder):
    """The run's recorder, and the link: each tick, control, telemetry message and event
    goes to the link first (so the API is not behind the recording), then to ``inner``."""

    def __init__(self, inner: Recorder, link: LinkSender) -> None:
        super().__init__(inner)
        self.link = link

    def _send(self, kind: str, message: Message, t_recv_ns: int) -> None:
        self.link.send({"k": kind, "t": t_recv_ns, "m": message.model_dump()})

    def on_tick(self, tick: Tick, t_recv_ns: int) -> None:
        self._send("tick", tick, t_recv_ns)
        self.inner.on_tick(tick, t_recv_ns)

    def on_control(self, control: Control, t_recv_ns: int) -> None:
        self._send("control", control, t_recv_ns)
        self.inner.on_control(control, t_recv_ns)

    def on_telemetry(self, telemetry: Telemetry, t_recv_ns: int) -> None:
        self._send("telemetry", telemetry, t_recv_ns)
        self.inner.on_telemetry(telemetry, t_recv_ns)

    def on_event(self, text: str, t_ns: int, level: EventLevel = "info") -> None:
        self.link.send({"k": "event", "t": t_ns, "level": level, "text": text})
        self.inner.on_event(text, t_ns, level)


async def answer_requests(reader: asyncio.StreamReader, link: LinkSender,
                          started: Callable[[], StartedRun | None]) -> None:
    """Answer the API's requests, one at a time, until it closes its end."""
    async for item in read_items(reader):
        reply: dict[str, Any] = {"k": "reply", "id": item.get("id")}
        run = started()
        request = item.get("partition")
        if not isinstance(request, dict):
            reply["error"] = f"unknown request {sorted(item)!r}"
        elif run is None or run.network is None:
            reply["error"] = "this run has no network of its own to partition"
        else:
            try:
                reply["step"] = await run.network.partition_now(
                    int(request["robot"]), float(request["duration_s"]))
            except (ValueError, RuntimeError, KeyError, TypeError) as err:
                reply["error"] = str(err)
        link.send(reply)


class _Lines:
    """The launcher's progress view as plain lines on stdout: the API keeps them for the
    one-line error of a run that could not start."""

    def start(self, total_steps: int, label: str) -> None:
        print(f"{label}: {total_steps} steps", flush=True)

    def advance(self, step: int) -> None:
        pass

    def note(self, text: str) -> None:
        print(text, flush=True)

    def stop(self) -> None:
        pass


async def serve(options: LaunchOptions, link_fd: int) -> int:
    """Run the job's coordinator with its link on ``link_fd``; returns the exit code."""
    import zenoh

    from coordinator.record.writer import RunRecorder  # scipy, OSQP: only for a run
    from protocol.scenario import load_scenario

    scenario = load_scenario(options.scenario_path)
    reader, writer = await asyncio.open_connection(sock=socket.socket(fileno=link_fd))
    link = LinkSender(writer)
    interrupt = asyncio.Event()
    started: list[StartedRun] = []

    def on_started(run: StartedRun) -> None:
        started.append(run)
        link.send({"k": "started", "pids": dict(run.pids), "connect": run.connect})

    def recorder(*args: Any, **kwargs: Any) -> Recorder:
        return LinkedRecorder(RunRecorder(*args, **kwargs), link)

    def on_signal(name: str) -> None:
        if not interrupt.is_set():
            print(f"{name}: stopping the run", flush=True)
            interrupt.set()

    requests = asyncio.create_task(
        answer_requests(reader, link, lambda: started[0] if started else None),
        name="api-requests")
    try:
        with signals_handled(on_signal):
            outcome = await launch_run(options, scenario, _Lines(), recorder_factory=recorder,
                                       interrupt=interrupt, on_started=on_started)
    except zenoh.ZError as exc:
        print(f"error: zenoh: {exc}", flush=True)
        return 1
    finally:
        requests.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await requests
        await link.close()
    return outcome.exit_code


def main(argv: list[str] | None = None) -> int:
    """``python -m coordinator.run.apilink JOB``: the coordinator of an API's ``--hosts``
    run, inside its namespace (started by ``coordinator.run.hosts``, not by hand)."""
    import argparse

    from coordinator.run.hosts import read_job

    parser = argparse.ArgumentParser(prog="python -m coordinator.run.apilink",
                                     description="an API --hosts run's coordinator (internal)")
    parser.add_argument("job", type=Path)
    options, extra = read_job(parser.parse_args(argv).job)
    link_fd = extra.get("link_fd")
    if not isinstance(link_fd, int):
        print("error: the job has no link_fd", file=sys.stderr, flush=True)
        return 2
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    return asyncio.run(serve(options, link_fd))


if __name__ == "__main__":
    sys.exit(main())
