"""``safeform bench`` end to end on a tiny case: the router, the ping-pong probe, a run of
three robot processes, the analysis and the JSON / markdown outputs (no timing asserted)."""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from coordinator.bench.targets import TARGETS
from tests.integration.harness import REPO, group_alive

pytestmark = pytest.mark.integration

TIMEOUT_S = 120.0


def test_bench_runs_end_to_end_and_writes_its_outputs(tmp_path: Path) -> None:
    out = tmp_path / "bench"
    env = {**os.environ, "CI": "1", "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "coordinator", "bench", "--robots", "3", "--steps", "20",
         "--out", str(out), "--no-paper"], cwd=REPO, env=env, stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        output, _ = proc.communicate(timeout=TIMEOUT_S)
    finally:
        with contextlib.suppress(ProcessLookupError):
            if proc.poll() is None or group_alive(proc.pid):
                os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    text = output.decode(errors="replace")
    assert proc.returncode == 0, text
    assert not group_alive(proc.pid), "bench left processes behind"

    report = json.loads((out / "bench.json").read_text())
    assert report["pingpong"]["samples"] == 1000
    assert report["pingpong"]["payload_bytes"] == 200
    assert report["pingpong"]["one_hop_ms"]["median"] > 0.0
    assert report["machine"]["nproc"] >= 1
    sizes = report["sizes"]
    assert sizes and all(s["n_robots"] == 3 for s in sizes)
    first = sizes[0]
    assert first["mode"] == "realtime"  # the default; lock-step follows only if it fell behind
    assert first["completed"] and first["collisions"] == 0
    assert first["measured_steps"] > 0
    assert first["rounds"]["median"] >= 1
    assert first["cpu_ms_per_robot_step"]["n"] == 3  # every robot's /proc was read
    assert first["peak_rss_mib_robot"]["median"] > 10.0
    assert first["traffic"]["msgs_out"] > 0 and first["traffic"]["bytes_in"] > 0
    # The router is a process of its own (coordinator.bench.router), measured apart from the
    # coordinator, whose main thread is part of its CPU.
    assert first["router_cpu_ms_per_step"] > 0.0
    # /proc counts CPU in clock ticks (10 ms at the usual 100 Hz), the process's and its main
    # thread's in two files read one after the other: each of the window's two readings may
    # put a tick on the thread's side, so over a short window the thread may show up to two
    # ticks more than its process (one did here: 3.40 against 2.69 ms a step).
    tick_ms = 1e3 / os.sysconf("SC_CLK_TCK")
    quantum_ms = 2.0 * tick_ms / max(first["measured_steps"] - 1, 1)
    assert 0.0 < first["coordinator_main_cpu_ms_per_step"] \
        <= first["coordinator_cpu_ms_per_step"] + quantum_ms
    assert first["central_total_ms"]["n"] > 0
    assert (Path(first["run_dir"]) / "run.mcap").exists()
    # The load around the bench and around every run, for judging the numbers under load.
    assert all(math.isfinite(x) and x >= 0.0 for x in report["load_before"] + report["load_after"])
    for size in sizes:
        assert math.isfinite(size["load_1min_start"]) and size["load_1min_start"] >= 0.0
        assert math.isfinite(size["load_1min_end"]) and size["load_1min_end"] >= 0.0
    # The in-memory runner on the same scenario, mode and steps: the IO overhead's denominator.
    inmemory = first["inmemory"]
    assert inmemory["mode"] == first["mode"]
    assert inmemory["measured_steps"] == first["measured_steps"]
    assert inmemory["cpu_ms_per_robot_step"] > 0.0
    assert inmemory["rounds_mean"] >= 1.0
    # Its time inside OSQP's compiled calls: some, and less than the whole.
    assert 0.0 < inmemory["solver_cpu_ms_per_robot_step"] < inmemory["cpu_ms_per_robot_step"]
    ratios = report["ratios"]
    assert len(ratios) == len(sizes)
    for name in ("io_overhead", "coordinator_cpu_in_robot_steps", "step_over_floor"):
        value = ratios[0][name]
        assert value is not None and math.isfinite(value) and value > 0.0, (name, value)
    assert ratios[0]["missed_percent"] is not None and ratios[0]["missed_percent"] >= 0.0
    # No 5-robot ring in a 3-robot bench: the N-vs-5 ratios are not available, not guessed.
    assert ratios[0]["cpu_per_robot_vs_5"] is None
    assert ratios[0]["bytes_in_per_robot_vs_5"] is None
    targets = {t["figure"]: t for t in report["targets"]}
    assert len(targets) == len(TARGETS)
    # Targets at a given N have nothing to read in a 3-robot bench (the coordinator's is
    # over every lock-step run, which a 3-robot real time run that falls behind adds).
    for figure in ("IO overhead, 5 robots lock-step",
                   "per-robot CPU per step, 50 vs 5 (ring, lock-step)",
                   "real time, controls missed (held or braked), 5 robots"):
        assert targets[figure]["met"] is None and targets[figure]["measured"] is None, figure

    md = (out / "bench.md").read_text()
    assert "| 3 | real time" in md or "| 3 | real time, **cannot keep up**" in md
    assert "One-hop latency (median)" in md
    assert "## Targets (ratios within this run)" in md
    assert "| IO overhead, 5 robots lock-step | not available" in md
    assert "| 3 | real time" in md.split("## Runs")[0]  # the ratio table's row
    assert "| 3 |" in text  # the table is printed too



def test_the_bench_router_answers_its_commands_and_counts_a_runs_payloads(
        tmp_path: Path) -> None:
    """The router child (``coordinator.bench.router``): it listens, counts a run's payloads
    between ``start`` and ``stop`` (robot 0's states, on ``any``, reach robot 1), reports
    them per step as ``Traffic``, and exits cleanly when its stdin closes."""
    import time

    import zenoh

    from coordinator.bench.router import BenchRouter
    from coordinator.bench.scenarios import write_bench_scenario
    from protocol import keys
    from protocol.messages import RobotState
    from protocol.transport import Outbound, client_config

    heard_enough = 20
    scenario_path = write_bench_scenario(2, 10, tmp_path, ring=True, spacing_m=1.0)
    outbound = Outbound("robot/0", key=None)
    router = BenchRouter.launch(Path(os.devnull))
    try:
        router.count("r1", 2, scenario_path)
        router.start()
        session = zenoh.open(client_config(router.endpoint))
        try:
            heard: list[int] = []
            sub = session.declare_subscriber(keys.robot_state("r1", 0),
                                             lambda s: heard.append(len(s.payload)))
            deadline = time.monotonic() + 30.0
            # Until the client has heard its own states back this often: the router routed
            # them, and the counter (on the router's session) had them too.
            step = 0
            while len(heard) < heard_enough and time.monotonic() < deadline:
                state = RobotState(step=step, t_s=0.05 * step, robot=0, p=(0.0, 0.0),
                                   v=(0.0, 0.0))
                session.put(keys.robot_state("r1", 0), outbound.encode(state))
                step += 1
                time.sleep(0.01)
            router.stop()
            sub.undeclare()
        finally:
            session.close()  # type: ignore[no-untyped-call]
        traffic = router.report(steps=1)
    finally:
        router.close()
    assert router.proc.returncode == 0
    assert len(heard) >= heard_enough
    # Robot 0 sent states and no ADMM payload, robot 1 received them (on ``any``, every robot
    # hears them): the medians over the two robots are half of robot 0's out and of robot
    # 1's in.
    assert traffic.admm_msgs_out == 0.0
    assert traffic.msgs_out >= 0.5
    assert traffic.msgs_in == traffic.msgs_out and traffic.bytes_in == traffic.bytes_out
