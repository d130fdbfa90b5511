"""A run across network namespaces as data, without making any: the plan, the ``ip``
commands, the fault specs, the options handed to the coordinator inside its namespace, what
a fault did (read off a presence log), and the command line's refusals."""

from __future__ import annotations

import dataclasses
import ipaddress
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from coordinator.cli import app
from coordinator.run.hosts import (
    options_from_json,
    options_to_json,
    stale_namespaces,
)
from coordinator.run.launcher import LaunchOptions
from coordinator.run.netfaults import partition_outcome, restart_outcome
from coordinator.run.netplan import (
    IFNAMSIZ,
    SUBNET,
    Partition,
    link_command,
    owner_of,
    parse_netns_list,
    parse_partition,
    parse_router_restart,
    plan_hosts,
    setup_commands,
)

REPO = Path(__file__).resolve().parents[4]
EX3 = REPO / "scenarios" / "paper_ex3_circle_to_triangle.toml"
runner = CliRunner()


def test_every_process_has_its_own_namespace_address_and_port() -> None:
    plan = plan_hosts(50, owner_pid=4242)
    names = [h.name for h in plan.hosts]
    assert names == ["coordinator", "sim", *(f"robot-{i}" for i in range(50))]
    everyone = [plan.router, *plan.hosts]
    assert len({h.netns for h in everyone}) == len(everyone) == 53
    assert len({h.address for h in everyone}) == 53
    assert all(ipaddress.IPv4Address(h.address) in SUBNET for h in everyone)
    assert all(owner_of(h.netns) == 4242 for h in everyone)
    ports = [h.port for h in plan.hosts]
    assert len(set(ports)) == len(ports) and all(0 < len(p) <= IFNAMSIZ for p in ports)
    assert plan.router_endpoint == f"tcp/{plan.router.address}:7447"
    assert plan.exec_prefix("robot-7") == ["ip", "netns", "exec", "sf4242-robot-7"]
    with pytest.raises(KeyError):
        plan.host("robot-50")


def test_the_topology_never_touches_the_callers_namespace() -> None:
    """Every link is made with both ends already in run namespaces, and every other command
    names its namespace: nothing appears beside the caller's own interfaces."""
    plan = plan_hosts(3, owner_pid=7)
    ours = set(plan.namespaces())
    commands = setup_commands(plan)
    assert [c[3] for c in commands if c[:3] == ["ip", "netns", "add"]] == plan.namespaces()
    for argv in commands:
        if argv[:3] == ["ip", "netns", "add"]:
            continue
        if argv[1] == "-n":
            assert argv[2] in ours, argv
            continue
        assert argv[1:3] == ["link", "add"] and "veth" in argv, argv
        spots = [argv[k + 1] for k, word in enumerate(argv) if word == "netns"]
        assert len(spots) == 2 and set(spots) <= ours, argv
    # Addresses on the hosts and the bridge, all on the run's subnet.
    addrs = [c for c in commands if "addr" in c]
    assert len(addrs) == 1 + len(plan.hosts)
    assert link_command(plan, "robot-2", up=False) == [
        "ip", "-n", "sf7-router", "link", "set", "to-robot-2", "down"]


def test_stale_namespaces_are_those_whose_owner_is_gone() -> None:
    listing = "sf12-router (id: 0)\nsf12-robot-0 (id: 1)\nsf99-sim\nother-ns\nsfx-router\n"
    names = parse_netns_list(listing)
    assert names == ["sf12-router", "sf12-robot-0", "sf99-sim", "other-ns", "sfx-router"]
    assert stale_namespaces(names, alive=lambda pid: pid == 99) == ["sf12-router",
                                                                     "sf12-robot-0"]
    assert stale_namespaces(names, alive=lambda pid: True) == []


@pytest.mark.parametrize(("text", "expected"), [
    ("2@3:1", Partition(2, 3.0, 1.0)),
    (" 0@0.5:0.25", Partition(0, 0.5, 0.25)),
    ("4@10:2.5", Partition(4, 10.0, 2.5)),
])
def test_a_partition_spec_reads_robot_time_and_duration(text: str, expected: Partition) -> None:
    assert parse_partition(text, n_robots=5) == expected
    assert parse_partition(expected.spec, n_robots=5) == expected


@pytest.mark.parametrize(("text", "needle"), [
    ("2", "ROBOT@T:DURATION"),
    ("2@3", "ROBOT@T:DURATION"),
    ("x@3:1", "ROBOT@T:DURATION"),
    ("5@3:1", "no robot 5"),
    ("2@-1:1", "T must be a non-negative"),
    ("2@3:0", "DURATION must be a positive"),
    ("2@3:inf", "DURATION must be a positive"),
    ("2@soon:1", "T must be a number"),
])
def test_a_bad_partition_spec_says_what_is_wrong(text: str, needle: str) -> None:
    with pytest.raises(ValueError, match="--partition") as err:
        parse_partition(text, n_robots=5)
    assert needle in str(err.value)


def test_a_router_restart_is_a_time() -> None:
    assert parse_router_restart("2.5") == 2.5
    with pytest.raises(ValueError, match="--router-restart"):
        parse_router_restart("nan")


def test_the_options_reach_the_coordinator_in_its_namespace_unchanged() -> None:
    """Every field set away from its default survives the job file."""
    options = LaunchOptions(
        scenario_path=Path("/s/ex3.toml"), out_dir=Path("/runs/x"), run_id="x", seed=4,
        mode="realtime", drop=0.1, latency_ms="5-20", router=None, timeout_s=30.0,
        launch=True, restart_crashed=True, key_file=Path("/k"), zenoh_config=Path("/z.json5"),
        unsafe_start=("too close",), summary_gaps=False, central_steps="all",
        record_admm=True, scene_hz=5.0, hosts=plan_hosts(5, 11),
        partitions=(Partition(2, 3.0, 1.0), Partition(0, 1.0, 0.5)), router_restarts=(2.5,))
    defaults = LaunchOptions(scenario_path=Path("."), out_dir=Path("."), run_id="d")
    untouched = [f.name for f in dataclasses.fields(options)
                 if getattr(options, f.name) == getattr(defaults, f.name)]
    # --hosts takes none of them (a robot's namespace is one robot's process).
    assert untouched == ["router", "launch", "robots_per_process"], untouched
    assert options_from_json(json.loads(json.dumps(options_to_json(options)))) == options


S = 1_000_000_000  # ns


def test_a_partition_whose_lease_runs_out_after_it_ended_still_lost_the_session() -> None:
    """Link down at 10 s, up at 11 s; the router dropped the session at 11.25 s (the held-back
    keep-alives came too late) and it was back at 11.3 s."""
    robot = ("robot", "2")
    log = [(1 * S, robot, True), (1 * S, ("robot", "1"), True),
           (int(11.25 * S), robot, False), (int(11.3 * S), robot, True)]
    out = partition_outcome(log, robot, 10 * S, 11 * S, grace_ns=10 * S)
    assert out["session_lost"] is True and out["rejoined"] is True
    assert out["lost_after_down_s"] == pytest.approx(1.25)
    assert out["rejoined_after_up_s"] == pytest.approx(0.3)


def test_a_partition_that_never_cost_the_session_and_one_that_never_came_back() -> None:
    robot = ("robot", "2")
    assert partition_outcome([(1 * S, robot, True)], robot, 10 * S, 11 * S, 10 * S) == {
        "session_lost": False, "rejoined": True}
    gone = [(1 * S, robot, True), (int(10.9 * S), robot, False)]
    out = partition_outcome(gone, robot, 10 * S, 11 * S, 10 * S)
    assert out["session_lost"] is True and out["rejoined"] is False
    # A loss long after the grace is not the partition's, nor one after it rejoined (a robot
    # that leaves at its final tick before the coordinator saw that tick).
    late = [(1 * S, robot, True), (30 * S, robot, False)]
    assert partition_outcome(late, robot, 10 * S, 11 * S, 10 * S)["session_lost"] is False
    again = [(1 * S, robot, True), (int(11.2 * S), robot, False), (int(11.3 * S), robot, True),
             (15 * S, robot, False)]
    out = partition_outcome(again, robot, 10 * S, 11 * S, 10 * S)
    assert out["session_lost"] is True and out["rejoined"] is True
    assert out["rejoined_after_up_s"] == pytest.approx(0.3)


def test_a_router_restart_reports_when_the_last_session_was_back() -> None:
    a, b = ("robot", "0"), ("sim", "0")
    log = [(1 * S, a, True), (1 * S, b, True), (5 * S, a, False), (5 * S, b, False),
           (int(5.4 * S), a, True), (int(6.1 * S), b, True)]
    out = restart_outcome(log, 5 * S)
    assert out == {"sessions_lost": 2, "all_back": True,
                   "all_back_after_s": pytest.approx(1.1)}
    assert restart_outcome(log[:5], 5 * S)["all_back"] is False


@pytest.mark.parametrize(("args", "needle"), [
    (["--partition", "2@1:1"], "act on the links of a --hosts run"),
    (["--router-restart", "1"], "act on the links of a --hosts run"),
    (["--hosts", "--router", "tcp/10.0.0.1:7447"], "takes none of"),
    (["--hosts", "--no-launch"], "takes none of"),
    (["--hosts", "--in-memory"], "takes none of"),
    (["--hosts", "--partition", "9@1:1"], "no robot 9"),
    (["--hosts", "--router-restart=-1"], "--router-restart '-1' must be a non-negative"),
])
def test_the_command_line_refuses_what_a_hosts_run_cannot_do(
        args: list[str], needle: str, tmp_path: Path) -> None:
    result = runner.invoke(app, ["run", str(EX3), "--out", str(tmp_path / "out"), *args])
    assert result.exit_code == 2, result.output
    assert needle in result.output


def test_without_namespaces_it_says_so_in_one_line_and_exits_2(tmp_path: Path) -> None:
    """No ``ip`` on PATH stands for any machine that cannot make namespaces."""
    env = {**os.environ, "PATH": str(tmp_path / "empty")}
    done = subprocess.run([sys.executable, "-m", "coordinator", "run", str(EX3), "--hosts",
                           "--out", str(tmp_path / "out")], env=env, capture_output=True,
                          text=True, timeout=120, cwd=REPO)
    assert done.returncode == 2, done.stdout + done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "network namespaces unavailable" in lines[0], done.stderr
    assert "ip command" in lines[0]
    assert not (tmp_path / "out").exists()
