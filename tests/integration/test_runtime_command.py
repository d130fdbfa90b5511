"""A runtime command against a running formation (real processes): the formation morphs.

What only processes show: the command, sent the way ``safeform cmd`` sends it
(``coordinator.run.command.send_command`` over Zenoh, through the API's ``run.formation``),
reaches every robot, they all apply it at the same step, and the record holds it. It is sent
as soon as every process of the run is up. The command line itself is parsed by
tests/unit/test_readme.py. The run is ex3 cut to ``DURATION_S`` and must equal the in-memory
reference given the same command at the same step, tick for tick; what the API showed live
is what the record holds. ``safeform cmd`` itself, with a ``--zenoh-config`` file, is sent
through a router that requires the file's user/password, to a stand-in for the sim.
"""

from __future__ import annotations

import asyncio
import queue
import threading
from pathlib import Path

import numpy as np
import pytest
import zenoh
from typer.testing import CliRunner

from coordinator.api import Step, load
from coordinator.cli import app
from coordinator.testing.asserts import (
    assert_command_applied,
    assert_completed,
    assert_reproduces,
    assert_safe,
)
from coordinator.testing.plugin import ReferenceRuns, RunFactory
from protocol import keys, zconfig
from protocol.codec import Envelope, decode
from protocol.messages import Command, Tick
from protocol.scenario_toml import revised
from protocol.transport import Outbound, client_config, free_tcp_port, router_config
from tests.integration.harness import EX3

pytestmark = [pytest.mark.integration, pytest.mark.asyncio(loop_scope="module")]

# The command lands some steps after every process is up (at step 11 measured on an idle
# machine); the 3 s morph back to the circle must be over and settled before the end, and the
# end late enough that, uncommanded, the formation would be most of the way to the triangle
# (its morph runs from 3 to 11 s). 10 s takes a command as late as step ~120.
DURATION_S = 10.0
LEAD_STEPS = 10  # safeform cmd's default
RUN_TIMEOUT_S = 150.0
CMD_RUN = "cmd-zconfig"  # the run id safeform cmd sends to, with a stand-in for the sim


async def test_formation_command_morphs_a_running_formation(
        safeform_runs: RunFactory, safeform_reference: ReferenceRuns) -> None:
    scenario = revised(load(EX3), duration_s=DURATION_S)
    async with safeform_runs.start(scenario, name="cmd-morph",
                                   timeout_s=RUN_TIMEOUT_S) as run:
        await run.wait_for_step(0, timeout_s=120)  # every process is up: the sim ticks
        # Back to the circle, during the morph to the triangle (from 3 s) or before it.
        sent = await run.formation("circle", over_s=3.0, lead_steps=LEAD_STEPS)
        at_step = sent.args["at_step"]
        assert sent.name == "formation" and isinstance(at_step, int) and at_step >= LEAD_STEPS
        live = [s async for s in run.steps()]
        result = await run.finished()
    assert result.exit_code == 0, result.summary
    assert_completed(result)
    assert_safe(result)
    assert_command_applied(result, "formation", shape="circle")
    record = result.record
    assert [c.name for c in record.commands] == ["formation"]
    # The summary measures the formation against the commanded shape: back in the circle.
    assert result.summary["final_formation_error_m"] <= 0.05
    rel = record.p[-1] - record.p[-1].mean(axis=0)
    np.testing.assert_allclose(rel, record.scenario.shape_offsets("circle"), atol=0.05)
    # Every robot applied it at the recorded step, exactly as the reference does.
    reference = safeform_reference.run(record.scenario, record.commands)
    assert_reproduces(result, reference, rounds=False)
    # The live steps are the record's ticks.
    _same_as_record(live, record.p, record.scenario.steps)


def _same_as_record(live: list[Step], p_m: np.ndarray, steps: int) -> None:
    assert [s.step for s in live] == list(range(steps + 1))
    np.testing.assert_array_equal(np.stack([s.p_m for s in live]), p_m)
    assert live[-1].final


async def test_safeform_cmd_reaches_a_password_protected_router_with_its_zenoh_config(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``safeform cmd --zenoh-config``: the file's user/password gets the command through a
    router that requires them (a ticking stand-in for the sim); a wrong password in the file
    is refused within the file's connect timeout."""
    monkeypatch.delenv("SAFEFORM_KEY", raising=False)  # unsigned, as the stand-in's ticks
    users = tmp_path / "users.txt"
    users.write_text("operator:change-me\n")
    auth = f'dictionary_file: "{users}"'
    good = tmp_path / "zenoh.json5"
    good.write_text(f'{{transport: {{auth: {{usrpwd: {{user: "operator", password: '
                    f'"change-me", {auth}}}}}}}, connect: {{timeout_ms: 5000}}}}\n')
    wrong = tmp_path / "wrong.json5"
    wrong.write_text('{transport: {auth: {usrpwd: {user: "operator", password: "nope"}}}, '
                     'connect: {timeout_ms: 1500}}\n')
    settings = zconfig.load_user_config(good)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    commands: queue.Queue[bytes] = queue.Queue()
    stop = threading.Event()
    router = zenoh.open(router_config(endpoint, settings))
    try:
        sim = zenoh.open(client_config(endpoint, settings))
        try:
            sub = sim.declare_subscriber(keys.command(CMD_RUN, "formation"),
                                         lambda s: commands.put(s.payload.to_bytes()))
            ticks = threading.Thread(target=_tick, args=(sim, stop), daemon=True)
            ticks.start()
            argv = ["cmd", "--run", CMD_RUN, "--router", endpoint, "--zenoh-config"]
            done = await asyncio.to_thread(CliRunner().invoke, app,
                                           [*argv, str(good), "formation", "triangle"])
            assert done.exit_code == 0, done.output
            assert "sent formation {'shape': 'triangle'" in done.output
            env = decode(commands.get(timeout=5.0))
            assert isinstance(env, Envelope) and isinstance(env.body, Command)
            assert env.body.name == "formation" and env.body.args["shape"] == "triangle"
            refused = await asyncio.to_thread(CliRunner().invoke, app,
                                              [*argv, str(wrong), "formation", "triangle"])
            assert refused.exit_code == 1 and "error:" in refused.output, refused.output
            assert commands.empty()
            stop.set()
            ticks.join(timeout=5.0)
            sub.undeclare()  # type: ignore[no-untyped-call]  # the stub lacks -> None
        finally:
            stop.set()
            sim.close()  # type: ignore[no-untyped-call]
    finally:
        router.close()  # type: ignore[no-untyped-call]


def _tick(session: zenoh.Session, stop: threading.Event) -> None:
    """A stand-in for the sim: a tick every 50 ms on the run's tick key until ``stop``."""
    publisher = session.declare_publisher(keys.sim_tick(CMD_RUN))
    out = Outbound("sim", key=None)
    step = 0
    while not stop.wait(0.05):
        publisher.put(out.encode(Tick(step=step, t_s=step * 0.05, n_robots=1, dim=2,
                                      p=(0.0, 0.0), v=(0.0, 0.0))))
        step += 1
    publisher.undeclare()  # type: ignore[no-untyped-call]
