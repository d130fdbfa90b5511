"""``safeform run --hosts``: one run across Linux network namespaces, as on several machines.

This process (in the caller's namespace, no Zenoh session of its own) builds the topology of
``coordinator.run.netplan`` with ``ip``, starts the coordinator inside its namespace (``python
-m coordinator run-in-namespace JOB``: the ordinary launcher, which starts the router, the sim
and the robots in theirs, each a Zenoh client of the router's bridge address), waits for it,
and removes every namespace it made, whatever happened: the run completed, failed, was
interrupted (Ctrl-C, SIGTERM: passed on to the coordinator) or the coordinator crashed. A
process still inside a namespace at the end is killed first, so nothing is left behind. A
namespace of an earlier run whose owner died without removing it (SIGKILL) is removed when
the next ``--hosts`` run starts (``sweep_stale``).

Namespaces need root (CAP_SYS_ADMIN) and iproute2's ``ip``; without them ``HostsUnavailable``
says why in one line.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, fields
from pathlib import Path
from typing import Any

from coordinator.run.launcher import LaunchOptions
from coordinator.run.netplan import (
    HostsPlan,
    Partition,
    owner_of,
    parse_netns_list,
    setup_commands,
)

IP_TIMEOUT_S = 20.0  # one ip command; they take milliseconds, a loaded machine more
# After a stop was passed on: time for the coordinator to end its run and write its record.
STOP_GRACE_S = 60.0
JOB_NAME = "hosts-job.json"
EXIT_FAILED = 1
EXIT_INTERRUPTED = 130


class HostsUnavailable(RuntimeError):
    """Network namespaces cannot be made here (the message says why, in one line)."""


def run_ip(argv: Sequence[str], *, check: bool = True) -> subprocess.CompletedProcess[str]:
    """Run one ``ip`` command; with ``check``, a failure raises HostsUnavailable with ip's
    own words."""
    try:
        done = subprocess.run(list(argv), capture_output=True, text=True, timeout=IP_TIMEOUT_S,
                              check=False)
    except (OSError, subprocess.TimeoutExpired) as err:
        raise HostsUnavailable(f"{' '.join(argv)}: {err}") from None
    if check and done.returncode != 0:
        reason = (done.stderr or done.stdout).strip().splitlines()
        raise HostsUnavailable(f"{' '.join(argv)}: {reason[0] if reason else 'failed'}")
    return done


def check_available() -> None:
    """Raise HostsUnavailable unless this process may make network namespaces."""
    if sys.platform != "linux":
        raise HostsUnavailable(f"network namespaces are Linux only (this is {sys.platform})")
    if shutil.which("ip") is None:
        raise HostsUnavailable("the ip command (iproute2) is not on PATH")
    if os.geteuid() != 0:
        raise HostsUnavailable("making network namespaces needs root (CAP_SYS_ADMIN)")


def list_namespaces() -> list[str]:
    done = run_ip(["ip", "netns", "list"], check=False)
    return parse_netns_list(done.stdout) if done.returncode == 0 else []


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def stale_namespaces(names: Sequence[str], alive: Callable[[int], bool]) -> list[str]:
    """The namespaces of this module's naming whose owner is gone."""
    return [n for n in names if (pid := owner_of(n)) is not None and not alive(pid)]


def kill_processes_in(netns: str) -> list[int]:
    """SIGKILL every process inside ``netns``; returns their pids."""
    done = run_ip(["ip", "netns", "pids", netns], check=False)
    pids = [int(p) for p in done.stdout.split() if p.isdigit()] if done.returncode == 0 else []
    for pid in pids:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.kill(pid, signal.SIGKILL)
    return pids


def remove_namespaces(names: Sequence[str]) -> list[str]:
    """Kill what runs inside each namespace, then delete it (its veth ends, and with them
    their peers, and the bridge go with it); returns the ones that could not be deleted."""
    killed = [pid for ns in names for pid in kill_processes_in(ns)]
    deadline = time.monotonic() + 5.0
    while killed and time.monotonic() < deadline and any(_alive(p) for p in killed):
        time.sleep(0.01)  # a killed process leaves its namespace when it is gone
    return [ns for ns in names if run_ip(["ip", "netns", "del", ns], check=False).returncode
            and ns in list_namespaces()]


def sweep_stale() -> list[str]:
    """Remove the namespaces of runs whose owner died; returns their names."""
    stale = stale_namespaces(list_namespaces(), _alive)
    if stale:
        remove_namespaces(stale)
    return stale


class Topology:
    """The namespaces, bridge and veth links of one plan: ``create`` builds them (removing
    what it built if a step fails), ``destroy`` removes them."""

    def __init__(self, plan: HostsPlan) -> None:
        self.plan = plan
        self._made: list[str] = []

    def create(self) -> None:
        try:
            for argv in setup_commands(self.plan):
                run_ip(argv)
                if argv[:3] == ["ip", "netns", "add"]:
                    self._made.append(argv[3])
        except BaseException:
            self.destroy()
            raise

    def destroy(self) -> list[str]:
        """Remove every namespace made; returns those that could not be removed."""
        left = remove_namespaces(self._made)
        self._made = []
        return left

    def __enter__(self) -> Topology:
        self.create()
        return self

    def __exit__(self, *exc: object) -> None:
        self.destroy()


# --------------------------------------------------------------------------- the outer run


_PATH_FIELDS = ("scenario_path", "out_dir", "key_file", "zenoh_config")


def options_to_json(options: LaunchOptions) -> dict[str, Any]:
    """``options`` as JSON data (``options_from_json`` reads it back): the coordinator inside
    its namespace is another process, started with the options this one parsed."""
    out: dict[str, Any] = {}
    for f in fields(options):
        value = getattr(options, f.name)
        if f.name in _PATH_FIELDS:
            value = None if value is None else str(value)
        elif f.name == "hosts":
            value = None if value is None else value.to_json()
        elif f.name == "partitions":
            value = [asdict(p) for p in value]
        elif isinstance(value, tuple):
            value = list(value)
        out[f.name] = value
    return out


def options_from_json(data: dict[str, Any]) -> LaunchOptions:
    values = dict(data)
    for name in _PATH_FIELDS:
        if values.get(name) is not None:
            values[name] = Path(values[name])
    if values.get("hosts") is not None:
        values["hosts"] = HostsPlan.from_json(values["hosts"])
    values["partitions"] = tuple(Partition(**p) for p in values.get("partitions", ()))
    for name in ("unsafe_start", "router_restarts"):
        values[name] = tuple(values.get(name, ()))
    return LaunchOptions(**values)


def write_job(path: Path, options: LaunchOptions, **extra: object) -> None:
    """The job of the coordinator inside its namespace: its options and ``extra`` (what the
    command line does after the run, e.g. the report)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"options": options_to_json(options), **extra}, indent=1))


def read_job(path: Path) -> tuple[LaunchOptions, dict[str, Any]]:
    data = json.loads(path.read_text())
    options = options_from_json(data.pop("options"))
    return options, data


# The coordinator inside its namespace: the command line's (``safeform run-in-namespace``),
# or, with a link to ``coordinator.api``, ``coordinator.run.apilink``'s.
CLI_COORDINATOR: tuple[str, ...] = ("-m", "coordinator", "run-in-namespace")
API_COORDINATOR: tuple[str, ...] = ("-m", "coordinator.run.apilink")


def run_across_namespaces(plan: HostsPlan, job_path: Path, say: Callable[[str], None], *,
                          coordinator: Sequence[str] = CLI_COORDINATOR,
                          pass_fds: Sequence[int] = ()) -> int:
    """Build ``plan``'s topology, run the job's coordinator (``python`` + ``coordinator`` +
    the job) in its namespace, remove the topology; returns the coordinator's exit code (1
    if it died of a signal, 130 if it did after a stop was passed on). ``pass_fds`` go to
    the coordinator (and are closed here once it has them). Raises HostsUnavailable if the
    topology cannot be built."""
    stale = sweep_stale()
    if stale:
        say(f"removed {len(stale)} namespaces left by an earlier run: {', '.join(stale)}")
    topology = Topology(plan)
    topology.create()
    stop_sent: list[float] = []
    child: subprocess.Popen[bytes] | None = None

    def on_signal(signum: int, _frame: object) -> None:
        # The coordinator stops on SIGTERM as on Ctrl-C; from a terminal it has the SIGINT
        # already, a second stop does no harm.
        if child is not None and child.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                child.send_signal(signal.SIGTERM)
        if not stop_sent:
            stop_sent.append(time.monotonic())

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        say(f"hosts: {len(plan.namespaces())} network namespaces, router at "
            f"{plan.router_endpoint} in {plan.router.netns}")
        child = subprocess.Popen([*plan.exec_prefix("coordinator"), sys.executable,
                                  *coordinator, str(job_path)], pass_fds=tuple(pass_fds))
        for fd in pass_fds:  # the coordinator's now: its end closes when it exits
            os.close(fd)
        while True:
            try:
                code = child.wait(timeout=0.2)
                break
            except subprocess.TimeoutExpired:
                if stop_sent and time.monotonic() - stop_sent[0] > STOP_GRACE_S:
                    say("the coordinator did not stop: killing it")
                    child.kill()
        if code < 0:
            say(f"the coordinator died ({signal.Signals(-code).name})")
            code = EXIT_INTERRUPTED if stop_sent else EXIT_FAILED
        return code
    finally:
        if child is not None and child.poll() is None:
            child.kill()
            child.wait()
        left = topology.destroy()
        for sig, old in previous.items():
            signal.signal(sig, old)
        if left:
            say(f"could not remove the namespaces {', '.join(left)}")
        else:
            say(f"hosts: removed the {len(plan.namespaces())} network namespaces")


def main(argv: list[str] | None = None) -> int:
    """``python -m coordinator.run.hosts JOB``: ``run_across_namespaces`` for a job whose
    options hold their plan (``coordinator.api``'s ``--hosts`` runs: the namespaces need a
    process that outlives the coordinator, and signal handlers of its own). A job with a
    ``link_fd`` (the API's end of its link, inherited) runs ``coordinator.run.apilink``'s
    coordinator with that descriptor."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m coordinator.run.hosts",
                                     description="a --hosts run from its job file (internal)")
    parser.add_argument("job", type=Path)
    job = parser.parse_args(argv).job
    options, extra = read_job(job)
    link_fd = extra.get("link_fd")

    def say(text: str) -> None:
        print(text, file=sys.stderr, flush=True)

    if options.hosts is None:
        say(f"error: {job}: the job has no hosts plan")
        return 2
    try:
        if isinstance(link_fd, int):
            return run_across_namespaces(options.hosts, job, say, coordinator=API_COORDINATOR,
                                         pass_fds=(link_fd,))
        return run_across_namespaces(options.hosts, job, say)
    except HostsUnavailable as exc:
        say(f"error: --hosts: network namespaces unavailable: {exc}")
        return 2


if __name__ == "__main__":
    sys.exit(main())
