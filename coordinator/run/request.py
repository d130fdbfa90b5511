"""What ``safeform run`` is asked to do, as one model shared by the command line and the
Python API (``coordinator.api``), and the checks that turn it into a run that can start.

``RunRequest`` holds every choice of ``safeform run`` (the scenario, the mode and faults, the
key, the router, in memory or ``--hosts``, ...). ``prepare_run`` checks it before anything
starts and raises ``RunRequestError`` with the one line the command line prints after
``error:`` (it exits 2 on it; the API raises it). What is prepared: the scenario file and its
model, the run directory and id, the start check's findings, and the ``LaunchOptions`` of a
run of processes.
"""

from __future__ import annotations

import math
import re
import time
from dataclasses import dataclass, replace
from pathlib import Path

from agent.start_check import describe, start_violations
from coordinator.analysis.sampling import DEFAULT_CENTRAL_STEPS, CentralSteps, parse_central_steps
from coordinator.reference.compute import ComputeCost
from coordinator.run.launcher import LaunchOptions
from coordinator.run.netplan import (
    Partition,
    parse_partition,
    parse_router_restart,
    plan_hosts,
)
from protocol import keys
from protocol.channel import parse_latency_spec
from protocol.run_options import Mode, effective_scenario
from protocol.scenario import Scenario, ScenarioError, load_scenario
from protocol.scenario_catalog import DEFAULT_SCENARIO_NAME, find_scenario
from protocol.scenario_toml import write_scenario
from protocol.transport import resolve_run_key
from protocol.zconfig import load_user_config

SCENARIO_FILE = "scenario.toml"  # a scenario built in Python, written into its run directory


class RunRequestError(ValueError):
    """A request that cannot run: the message is the one line ``safeform run`` prints after
    ``error:`` (a bad scenario, option, key or Zenoh config, or options that do not go
    together)."""


@dataclass(frozen=True, slots=True)
class RunRequest:
    """Every choice of ``safeform run``; ``None`` leaves it to the scenario or the default.

    ``scenario``: a TOML file, a shipped scenario's name, or a model built in Python (written
    to ``<out>/scenario.toml``: every process reads the same file)."""

    scenario: Path | str | Scenario = DEFAULT_SCENARIO_NAME
    out: Path | None = None  # default: runs/<scenario>-<timestamp>
    seed: int | None = None
    mode: Mode | None = None
    drop: float | None = None
    latency_ms: str | None = None
    router: str | None = None
    run_id: str | None = None  # default: from the run directory's name
    timeout_s: float | None = None  # default: a bound from the scenario
    no_launch: bool = False
    restart_crashed: bool = False
    key_file: Path | None = None  # default: $SAFEFORM_KEY, or unsigned
    zenoh_config: Path | None = None
    in_memory: bool = False
    # In memory: what a robot's computing costs in virtual time ("none", "measured", or ms
    # per ADMM round: ``coordinator.reference.compute.ComputeCost``); None: nothing.
    compute_cost: str | None = None
    allow_unsafe_start: bool = False
    central_steps: CentralSteps = DEFAULT_CENTRAL_STEPS
    record_admm: bool = False
    scene_hz: float | None = None
    hosts: bool = False
    partition: tuple[str, ...] = ()  # ROBOT@T:DURATION, with hosts
    router_restart: tuple[str, ...] = ()  # T, with hosts
    # Robots hosted by one robot process (``protocol.run_options.robot_groups``); 1, the
    # default, is one process per robot.
    robots_per_process: int = 1


@dataclass(frozen=True, slots=True)
class PreparedRun:
    """A checked request: everything a run needs before it starts."""

    request: RunRequest
    path: Path  # the scenario file every process reads
    scenario: Scenario  # as loaded from ``path`` (the request's overrides not applied)
    effective: Scenario  # with the request's seed, mode and faults
    out_dir: Path
    run_id: str
    unsafe_start: tuple[str, ...]  # what the start check found and the request let through
    partitions: tuple[Partition, ...]
    router_restarts: tuple[float, ...]

    def launch_options(self) -> LaunchOptions:
        """The launcher's options of a run of processes (``--hosts`` adds its plan)."""
        r = self.request
        return LaunchOptions(
            scenario_path=self.path, out_dir=self.out_dir, run_id=self.run_id, seed=r.seed,
            mode=r.mode, drop=r.drop, latency_ms=r.latency_ms, router=r.router,
            timeout_s=r.timeout_s or None, launch=not r.no_launch,
            restart_crashed=r.restart_crashed, key_file=r.key_file,
            zenoh_config=r.zenoh_config, unsafe_start=self.unsafe_start,
            central_steps=r.central_steps, record_admm=r.record_admm, scene_hz=r.scene_hz,
            robots_per_process=r.robots_per_process)

    def hosts_options(self, owner_pid: int) -> LaunchOptions:
        """The launcher's options of a ``--hosts`` run whose namespaces ``owner_pid`` makes
        and removes: every path absolute (the coordinator runs in another process, from its
        job file), the plan, the partitions and router restarts."""
        options = self.launch_options()
        return replace(
            options, scenario_path=options.scenario_path.resolve(),
            out_dir=options.out_dir.resolve(),
            key_file=None if options.key_file is None else options.key_file.resolve(),
            zenoh_config=None if options.zenoh_config is None
            else options.zenoh_config.resolve(),
            hosts=plan_hosts(self.scenario.n_robots, owner_pid), partitions=self.partitions,
            router_restarts=self.router_restarts)


def default_out_dir(scenario: Scenario, now: float | None = None) -> Path:
    """``runs/<scenario-name>-<timestamp>``, with a counter if that exists already."""
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(now))
    base = Path("runs") / f"{scenario.name}-{stamp}"
    candidate, k = base, 2
    while candidate.exists():
        candidate, k = base.with_name(f"{base.name}-{k}"), k + 1
    return candidate


def run_id_for(out_dir: Path) -> str:
    """A valid run id (letters, digits, '-', '_') from the run directory's name."""
    text = re.sub(r"[^A-Za-z0-9_-]+", "-", out_dir.resolve().name).strip("-") or "run"
    return text[-64:]


def check_run_inputs(key_file: Path | None, zenoh_config: Path | None) -> None:
    """Fail early (ValueError) on a bad key or Zenoh config, before any process starts."""
    resolve_run_key(key_file)
    if zenoh_config is not None:
        load_user_config(zenoh_config)


def start_check(scenario: Scenario, path: Path | str, *, allow_unsafe: bool) -> list[str]:
    """Refuse (ScenarioError, one line naming the file) a start outside a barrier's safe set;
    with ``allow_unsafe``, return what was found instead (empty: the start is safe).

    ``scenario`` has the request's seed applied: it places random starts."""
    found = start_violations(scenario)
    if found and not allow_unsafe:
        raise ScenarioError(f"{path}: unsafe start: {describe(found)}; fix the scenario, or "
                            "pass --allow-unsafe-start to study recovery")
    return [v.text for v in found]


def _check_options(r: RunRequest) -> None:
    """Options that do not go together, and numbers out of range (the command line's own
    parser bounds some of them too)."""
    if r.drop is not None and not (0.0 <= r.drop <= 1.0):
        raise RunRequestError(f"--drop must be a probability in [0, 1], not {r.drop}")
    if r.timeout_s is not None and not r.timeout_s >= 0.0:
        raise RunRequestError(f"--timeout-s must be a number of seconds >= 0, not "
                              f"{r.timeout_s}")
    if r.mode is not None and r.mode not in ("lockstep", "realtime"):
        raise RunRequestError(f"--mode must be lockstep or realtime, not {r.mode!r}")
    if (r.partition or r.router_restart) and not r.hosts:
        raise RunRequestError("--partition and --router-restart act on the links of a "
                              "--hosts run")
    if r.hosts and (r.in_memory or r.router is not None or r.no_launch):
        raise RunRequestError("--hosts starts its own router and every process: it takes "
                              "none of --in-memory, --router, --no-launch")
    if r.robots_per_process < 1:
        raise RunRequestError(f"--robots-per-process must be at least 1, not "
                              f"{r.robots_per_process}")
    if r.robots_per_process > 1 and (r.hosts or r.in_memory or r.no_launch
                                     or r.restart_crashed):
        # A host process is several robots: it cannot be one robot's namespace, nor be
        # restarted or found hung for one robot's token.
        raise RunRequestError("--robots-per-process hosts several robots in each robot "
                              "process this run launches: it takes none of --hosts, "
                              "--in-memory, --no-launch, --restart-crashed")
    if r.compute_cost is not None:
        if not r.in_memory:
            raise RunRequestError("--compute-cost charges the robots' computing in an "
                                  "--in-memory run: a run of processes pays its own")
        try:
            ComputeCost.parse(r.compute_cost)
        except ValueError as err:
            raise RunRequestError(f"--compute-cost: {err}") from None
    if r.in_memory and (r.router is not None or r.no_launch or r.restart_crashed
                        or r.key_file is not None or r.zenoh_config is not None
                        or r.record_admm):
        raise RunRequestError("--in-memory runs no processes: it takes none of --router, "
                              "--no-launch, --restart-crashed, --key-file, --zenoh-config, "
                              "--record-admm")


def prepare_run(request: RunRequest) -> PreparedRun:
    """Check ``request`` as ``safeform run`` does, in its order, before anything starts;
    RunRequestError on the first problem. A scenario model is written into the run
    directory (the only thing written)."""
    r = request
    try:
        parse_central_steps(r.central_steps)
        if isinstance(r.scenario, Scenario):
            loaded, path = r.scenario, None
        else:
            path = find_scenario(r.scenario)
            loaded = load_scenario(path)
        if r.latency_ms is not None:
            parse_latency_spec(r.latency_ms)
        # The seed also moves random placements: check the start the sim will use.
        unsafe = start_check(effective_scenario(loaded, seed=r.seed),
                             path if path is not None else loaded.name,
                             allow_unsafe=r.allow_unsafe_start)
        if r.scene_hz is not None and not (math.isfinite(r.scene_hz) and r.scene_hz > 0.0):
            raise ValueError(f"--scene-hz must be a positive number of Hz, not {r.scene_hz}")
        out_dir = r.out if r.out is not None else default_out_dir(loaded)
        run_id = keys.check_run_id(r.run_id if r.run_id is not None else run_id_for(out_dir))
        check_run_inputs(r.key_file, r.zenoh_config)
        _check_options(r)
        partitions = tuple(parse_partition(p, loaded.n_robots) for p in r.partition)
        restarts = tuple(parse_router_restart(t) for t in r.router_restart)
        effective = effective_scenario(loaded, seed=r.seed, mode=r.mode, drop=r.drop,
                                       latency_ms=r.latency_ms)
    except RunRequestError:
        raise
    except (ScenarioError, ValueError) as exc:
        raise RunRequestError(str(exc)) from None
    if path is None:
        path = write_scenario(loaded, out_dir / SCENARIO_FILE)
    return PreparedRun(request=r, path=path, scenario=loaded, effective=effective,
                       out_dir=out_dir, run_id=run_id, unsafe_start=tuple(unsafe),
                       partitions=partitions, router_restarts=restarts)
