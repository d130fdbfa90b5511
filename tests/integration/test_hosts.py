"""``safeform run --hosts`` for real: every process in its own network namespace, linked to
the router's by a veth, faults on those links (issue 15).

- A lock-step paper scenario across namespaces equals the in-memory reference to 1e-9, as the
  loopback run does: the namespaces change nothing.
- A 1 s partition of a robot in a real-time run: zero collisions, the robot's controls stop
  reaching the sim and come back, the summary's ``faults`` lists it.
- A router restart (killed and started again on the same address): the run completes.
- Ctrl-C, and a crash of the coordinator: the namespaces go all the same.
- The Python API's ``hosts=True``: steps and events live over the coordinator's link, a
  partition asked for while the run goes (lock-step; and, marked ``safeform_realtime``, in
  real time), a restart, the block left with nothing behind.

After every run: no namespace of it is left (``ip netns list``), no veth appeared in this
namespace, no process is left. Skipped, with the reason, where namespaces cannot be made
(not root, no ``ip``).
"""

from __future__ import annotations

import asyncio
import functools
import json
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from coordinator.api import RunActionError, RunEvent, SafeformRun, Step, load
from coordinator.record.reader import load_run
from coordinator.run.hosts import (
    HostsUnavailable,
    check_available,
    list_namespaces,
    run_ip,
    sweep_stale,
)
from coordinator.run.netplan import owner_of
from coordinator.testing.asserts import assert_completed, assert_safe
from coordinator.testing.plugin import RunFactory
from protocol.scenario_toml import with_duration
from tests.integration.harness import (
    SCENARIOS,
    CoordinatorProcess,
    Launcher,
    assert_reproduces_reference,
    ex3_morph_early,
    group_alive,
    pid_alive,
)
from tests.support import make_scenario

RUN_TIMEOUT_S = 150.0
EX3 = SCENARIOS / "paper_ex3_circle_to_triangle.toml"


@functools.cache
def namespaces_unavailable() -> str | None:
    """Why the topology cannot be made here, or None (a namespace with a bridge and a veth
    made and removed to be sure)."""
    try:
        check_available()
        probe = f"sfprobe{os.getpid()}"
        run_ip(["ip", "netns", "add", probe])
        try:
            run_ip(["ip", "-n", probe, "link", "add", "br0", "type", "bridge"])
            run_ip(["ip", "-n", probe, "link", "add", "probe0", "type", "veth", "peer", "name",
                    "probe1"])
        finally:
            run_ip(["ip", "netns", "del", probe], check=False)
    except HostsUnavailable as err:
        return f"network namespaces unavailable: {err}"
    return None


pytestmark = [
    pytest.mark.integration,
    pytest.mark.asyncio(loop_scope="module"),
    pytest.mark.skipif(namespaces_unavailable() is not None,
                       reason=str(namespaces_unavailable())),
]


def _veths() -> set[str]:
    out = run_ip(["ip", "-o", "link", "show", "type", "veth"], check=False).stdout
    return {line.split(":")[1].strip() for line in out.splitlines() if ":" in line}


def _namespaces_of(pid: int) -> list[str]:
    return [n for n in list_namespaces() if owner_of(n) == pid]


def _assert_nothing_left(coord: CoordinatorProcess, veths_before: set[str]) -> None:
    assert _namespaces_of(coord.pgid) == [], f"namespaces left:\n{coord.output}"
    assert _veths() <= veths_before, "a veth appeared in the caller's namespace"
    assert not group_alive(coord.pgid), f"processes left behind:\n{coord.output}"


def _short(tmp_path: Path, duration_s: float) -> Path:
    return with_duration(EX3, duration_s, tmp_path / f"ex3_{duration_s:g}s.toml")


def _morph_at_1s(tmp_path: Path) -> Path:
    """Example 3 with its morph (where collision rows bind) from 1 s, cut at 5 s: a fault at
    1 s cuts a robot off while its rows bind, with 3 s after it to rejoin in (its session
    comes back about 1 s after its link does; with 2 s, at load 13 it once came back after
    the run had ended)."""
    return ex3_morph_early(1.0, 5.0, tmp_path / "ex3_morph_1s.toml")


async def _hosts_run(launcher: Launcher, name: str, scenario: Path,
                     *args: str) -> tuple[int, CoordinatorProcess]:
    before = _veths()
    code, coord = await launcher.run(name, str(scenario), "--hosts", "--no-report", *args,
                                     timeout_s=RUN_TIMEOUT_S)
    _assert_nothing_left(coord, before)
    assert "each in its own network namespace" in coord.output
    return code, coord


async def test_a_lockstep_run_across_namespaces_equals_the_loopback_run(
        launcher: Launcher, tmp_path: Path) -> None:
    """Compared with the in-memory reference, which every lock-step loopback run reproduces
    to the same tolerance (test_distributed_run; test_security and test_flood on this very
    cut): equal to it, the run across namespaces equals the loopback run, without starting
    a loopback run of its own for it."""
    # The morph from 0.5 s, cut at 1 s: collision rows bind at steps 11-14.
    scenario = ex3_morph_early(0.5, 1.0, tmp_path / "ex3_morph_0.5s.toml")
    code, coord = await _hosts_run(launcher, "hosts", scenario)
    assert code == 0, coord.output
    router_log = (coord.out_dir / "logs" / "router.log").read_text()
    assert "router listening on tcp/10.77.0.1:7447" in router_log
    across = load_run(coord.out_dir)
    assert across.n_steps == 20
    assert bool(across.tick_received.all())
    assert_reproduces_reference(across)  # positions, accelerations and round counts
    assert int(np.nanmax(across.rounds[:-1])) > 2, "no hard step: the test proves little"


async def _completed_realtime_run(launcher: Launcher, name: str, tmp_path: Path,
                                  *fault: str) -> tuple[CoordinatorProcess, dict[str, Any]]:
    """``_morph_at_1s`` in real time across namespaces, with ``fault`` at 1 s; it must
    complete with no collision."""
    code, coord = await _hosts_run(launcher, name, _morph_at_1s(tmp_path), "--mode",
                                   "realtime", *fault)
    summary = coord.summary()
    assert code == 0, coord.output
    assert summary["exit"] == "completed" and summary["collisions"] == 0
    return coord, summary


async def test_a_partitioned_robot_is_braked_avoided_and_rejoins(
        launcher: Launcher, tmp_path: Path) -> None:
    coord, summary = await _completed_realtime_run(launcher, "partition", tmp_path,
                                                   "--partition", "2@1:1")
    [part] = summary["faults"]["partitions"]
    assert part["robot"] == 2 and part["played"] is True and part["rejoined"] is True, part
    assert part["down_for_s"] >= 1.0
    down, up = int(part["down_step"]), int(part["up_step"])
    assert up > down
    run = load_run(coord.out_dir)
    # While its link was down, robot 2's controls reached nobody, and the sim braked it.
    assert "missing" in run.status[down + 1: up + 1, 2], run.status[:, 2]
    stats = json.loads((coord.out_dir / "logs" / "sim-stats.json").read_text())
    assert stats["braked"] > 0
    # It rejoined: its controls (its brake to rest first) arrive again. How soon is the
    # network's doing (its session reconnects in 0.03 to 2 s) and how many after that a
    # loaded machine's doing (a real-time robot may miss a tick anywhere): that they come back
    # is what the design guarantees.
    after = run.status[up + 1: run.n_steps - 1, 2]
    assert np.any(after != "missing"), run.status[:, 2]
    assert summary["min_pair_distance_m"] >= run.scenario.safety.d_min_m
    if part["session_lost"]:  # the usual case: the 1 s lease ran out
        logs = [(coord.out_dir / "logs" / f"robot-{i}.log").read_text() for i in (0, 1, 3, 4)]
        assert all("robot 2 left the run: its rows are taken whole" in log for log in logs)
    assert "partition: robot-2's link is down" in coord.output
    assert "partition: robot-2's link is up again" in coord.output


async def test_a_router_restart_is_survived_by_every_process(
        launcher: Launcher, tmp_path: Path) -> None:
    coord, summary = await _completed_realtime_run(launcher, "router-restart", tmp_path,
                                                   "--router-restart", "1")
    [restart] = summary["faults"]["router_restarts"]
    assert restart["played"] is True and restart["all_back"] is True, restart
    assert restart["sessions_lost"] == 6  # the sim and the five robots
    assert summary["faults"]["router_crashes"] == []
    router_log = (coord.out_dir / "logs" / "router.log").read_text()
    assert router_log.count("router listening on") == 2
    run = load_run(coord.out_dir)
    # The coordinator reconnected too: it recorded the run to its end, every robot's
    # controls included.
    assert bool(run.tick_received[-20:].all())
    last = run.status[run.n_steps - 21: run.n_steps - 1]
    assert all(np.any(last[:, i] != "missing") for i in range(run.scenario.n_robots)), last


async def _started(launcher: Launcher, name: str, scenario: Path,
                   *args: str) -> CoordinatorProcess:
    coord = await launcher.start(name, str(scenario), "--hosts", "--no-report", "--mode",
                                 "realtime", "--timeout-s", str(RUN_TIMEOUT_S), *args)
    await coord.read_until(r"all 5 robots and the sim are up", timeout_s=90)
    assert _namespaces_of(coord.pgid), "no namespaces while the run is on"
    return coord


def _children_of(pid: int) -> list[int]:
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(entry.name))
    return out


async def test_a_command_reaches_the_run_and_ctrl_c_removes_every_namespace(
        launcher: Launcher, tmp_path: Path) -> None:
    before = _veths()
    coord = await _started(launcher, "ctrl-c", _short(tmp_path, 30.0))
    # safeform cmd from this namespace: the run's router is reachable from its own only.
    cmd = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "coordinator", "cmd", "--run", "ctrl-c", "formation", "triangle",
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT)
    said, _ = await asyncio.wait_for(cmd.communicate(), 60.0)
    assert cmd.returncode == 0, said.decode()
    assert "sent formation" in said.decode()
    os.killpg(coord.pgid, signal.SIGINT)  # what a terminal sends to the foreground group
    code = await coord.finish(60.0)
    assert code == 130, coord.output
    assert "hosts: removed the" in coord.output
    _assert_nothing_left(coord, before)
    assert "formation" in [c.name for c in load_run(coord.out_dir).commands]


async def test_a_crashed_coordinator_leaves_nothing_behind(
        launcher: Launcher, tmp_path: Path) -> None:
    before = _veths()
    coord = await _started(launcher, "crash", _short(tmp_path, 30.0))
    [inner] = _children_of(coord.pgid)  # the coordinator inside its namespace
    os.kill(inner, signal.SIGKILL)
    code = await coord.finish(60.0)
    assert code == 1, coord.output
    assert "the coordinator died (SIGKILL)" in coord.output
    _assert_nothing_left(coord, before)


async def test_namespaces_whose_owner_died_are_swept() -> None:
    dead = subprocess.Popen(["true"])
    dead.wait()
    name = f"sf{dead.pid}-robot-0"
    run_ip(["ip", "netns", "add", name])
    try:
        assert name in sweep_stale()
        assert name not in list_namespaces()
    finally:
        run_ip(["ip", "netns", "del", name], check=False)


@pytest.mark.parametrize("restart", [False, True], ids=["alone", "restart-crashed"])
async def test_a_crashed_router_ends_the_run_unless_it_is_restarted(
        launcher: Launcher, tmp_path: Path, restart: bool) -> None:
    before = _veths()
    coord = await _started(launcher, f"router-crash-{restart}", _morph_at_1s(tmp_path),
                           *(["--restart-crashed"] if restart else []))
    os.kill(coord.pids()["router"], signal.SIGKILL)
    code = await coord.finish(RUN_TIMEOUT_S + 30.0)
    _assert_nothing_left(coord, before)
    summary = coord.summary()
    [crash] = summary["faults"]["router_crashes"]
    assert crash["code"] == -signal.SIGKILL
    if restart:
        assert code == 0, coord.output
        assert summary["exit"] == "completed" and summary["collisions"] == 0
        # Every session lost the router: none of them is hung, none is restarted.
        assert summary["faults"]["hung"] == [] and summary["faults"]["crashed"] == []
    else:
        assert code == 1, coord.output
        assert summary["exit"] == "the router exited (code -9) before the end"


# The API's run across namespaces is left (an interrupt) once everything was seen; it must
# still be going then, however fast two lock-step robots step while one of them is cut off.
API_DURATION_S = 600.0
# Past the 1 s lease and the hang watch's 1 s grace on top: a robot cut off this long whose
# partition the hang watch did not know of would be killed as hung.
API_PARTITION_S = 3.0


async def _controls_again(run: SafeformRun, robot: int, after: RunEvent) -> Step:
    """The first step after event ``after`` that holds a control of ``robot``."""
    seen = False
    async for item in run.updates():
        seen = seen or item == after
        if seen and isinstance(item, Step) and robot in item.controls:
            return item
    raise AssertionError(f"the run ended before robot {robot}'s controls came back")


async def test_an_api_run_across_namespaces_is_followed_and_partitioned_live(
        safeform_runs: RunFactory) -> None:
    """The API's ``hosts=True``: the namespaces made by a process of its own; the run's
    steps and events live, over its coordinator's link; a partition of robot 0's link asked
    for while it goes, played as a planned one (the hang watch leaves the robot alone, its
    session comes back, the summary lists it); robot 1 restarted by its pid from this
    namespace; when the block is left, every namespace removed and nothing left running."""
    before = _veths()
    scenario = make_scenario(2, 2, **{"duration_s": API_DURATION_S})
    async with safeform_runs.start(scenario, name="api-hosts", hosts=True,
                                   restart_crashed=True) as run:
        assert set(run.pids) == {"router", "sim", "robot-0", "robot-1"}
        early = await run.wait_for_step(5, timeout_s=60)
        assert run.going and early.step >= 5  # live, not from the record at the end
        with pytest.raises(RunActionError, match="positive number of seconds"):
            await run.partition(0, 0.0)
        cut = await run.partition(0, API_PARTITION_S)
        assert cut.kind == "partition" and cut.process == "robot-0"
        with pytest.raises(RunActionError, match="down already"):
            await run.partition(0, 1.0)
        back = await run.wait_for_event("partition_end", process="robot-0", timeout_s=30)
        again = await asyncio.wait_for(_controls_again(run, 0, back), 30)
        old_pid = run.pids["robot-1"]
        restarted = await run.restart_robot(1)
        assert run.pids["robot-1"] != old_pid and str(run.pids["robot-1"]) in restarted.text
        pids = run.pids
    result = await run.finished()
    steps = [s async for s in run.steps()]
    events = [e async for e in run.events()]
    assert _namespaces_of(os.getpid()) == [], "namespaces left"
    assert _veths() <= before, "a veth appeared in the caller's namespace"
    assert not [n for n, pid in pids.items() if pid_alive(pid)], "processes left behind"
    assert result.summary["exit"] == "interrupted"
    assert_safe(result)
    faults = result.summary["faults"]
    [part] = faults["partitions"]
    assert part["robot"] == 0 and part["planned"] is False and part["played"] is True, part
    assert part["down_step"] <= again.step and part["session_lost"] is True, part
    assert part["rejoined"] is True, part
    assert faults["hung"] == [] and faults["restarted"] == ["robot-1"], faults
    # What was shown live is the record: its ticks, and its events in order (but the lines
    # it writes for the commands it received: those are ``record.commands``).
    record = result.record
    assert [s.step for s in steps] == [int(k) for k in np.flatnonzero(record.tick_received)]
    np.testing.assert_array_equal(np.stack([s.p_m for s in steps]),
                                  record.p[[s.step for s in steps]])
    assert [(e.t_ns, e.text) for e in events] == [
        (t, text) for t, _, text in record.events if not text.startswith("command ")]


@pytest.mark.safeform_realtime
async def test_a_live_partition_of_a_realtime_api_run_is_survived(
        safeform_runs: RunFactory, tmp_path: Path) -> None:
    """Real time, where the sim waits for nobody: example 3 with its morph (binding rows)
    from 1 s, cut at 5 s, across namespaces; robot 2's link cut through the API once the
    coordinator has seen 1 s of run time, for 1 s. The run completes with no collision,
    the sim brakes robot 2 while its controls are missing, and they come back; the summary
    lists the partition as played and rejoined."""
    scenario = load(_morph_at_1s(tmp_path))
    async with safeform_runs.start(scenario, name="api-rt-partition", hosts=True,
                                   mode="realtime", timeout_s=RUN_TIMEOUT_S) as run:
        await run.wait_for_step(round(1.0 / scenario.dt_s), timeout_s=90)
        cut = await run.partition(2, 1.0)
        result = await run.finished()
    assert_completed(result)
    assert_safe(result)
    [part] = result.summary["faults"]["partitions"]
    assert part["planned"] is False and part["rejoined"] is True, part
    down, up = int(part["down_step"]), int(part["up_step"])
    assert str(down) in cut.text and up > down
    status = result.record.status
    assert "missing" in status[down + 1: up + 1, 2], status[:, 2]
    # How soon they are back is the network's and the machine's doing; that they are is
    # what the design guarantees.
    assert np.any(status[up + 1: result.record.n_steps - 1, 2] != "missing"), status[:, 2]
