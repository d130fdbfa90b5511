"""safeform's pytest plugin, loaded by pytest wherever safeform is installed (the ``pytest11``
entry point ``safeform``).

Fixtures:

- ``safeform_runs``: a ``RunFactory`` for the test, its run directories under the test's
  ``tmp_path``. ``async with safeform_runs.start(scenario, **options) as run`` starts a run
  (``coordinator.api.start_run``) to follow and act on; ``await safeform_runs.run(...)``
  runs one to its end; ``safeform_runs.complete(...)`` does the same from sync code (a
  fixture of any scope).
- ``safeform_module_runs``: the same for a module, so several tests read one run.
- ``safeform_reference``: the in-memory reference (``run_inmemory``), computed once per
  session for each scenario and command list.

Runs are deterministic unless a test asks otherwise: lock-step (whatever the scenario
says) unless the test passes ``mode="realtime"``, which a run of processes takes only in a
test marked ``@pytest.mark.safeform_realtime``; such tests are slow and run only with
``--safeform-realtime`` (or ``SAFEFORM_REALTIME=1``). An in-memory run in real time needs no
marker: its clock is virtual. Faults are seeded by the scenario or
``seed=``. Every run's processes are started by the launcher on a loopback endpoint of its
own, multicast scouting off (with ``hosts=True``, as root, across network namespaces of
their own instead).

The plugin is imported by every pytest process where safeform is installed, so this module
imports nothing of Zenoh, OSQP or numpy: the API is imported when a fixture is first used.
"""

from __future__ import annotations

import asyncio
import itertools
import os
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

if TYPE_CHECKING:
    from coordinator.api import RunResult, SafeformRun
    from coordinator.reference.inmemory import RunRecord
    from protocol.arrays import FloatArray, IntArray
    from protocol.messages import Command
    from protocol.scenario import Scenario

REALTIME_MARKER = "safeform_realtime"
REALTIME_OPTION = "--safeform-realtime"
REALTIME_ENV = "SAFEFORM_REALTIME"


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("safeform")
    group.addoption(REALTIME_OPTION, action="store_true", default=False,
                    help="also run the tests marked safeform_realtime (real-time runs: slow, "
                    "timed by the wall clock)")


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers", f"{REALTIME_MARKER}: a safeform run in real time (slow, timed by the wall "
        f"clock); runs only with {REALTIME_OPTION} or {REALTIME_ENV}=1")


def _realtime_enabled(config: pytest.Config) -> bool:
    return bool(config.getoption(REALTIME_OPTION)) or os.environ.get(REALTIME_ENV) == "1"


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if _realtime_enabled(config):
        return
    skip = pytest.mark.skip(reason=f"a real-time run: pass {REALTIME_OPTION} to run it")
    for item in items:
        if item.get_closest_marker(REALTIME_MARKER) is not None:
            item.add_marker(skip)


class RunFactory:
    """Runs for one test (or module): each in a directory of its own under ``base_dir``,
    deterministic by default (see the module docstring). Every run it started has ended
    when the fixture is torn down; one left going fails the test there."""

    def __init__(self, base_dir: Path, *, allow_realtime: bool, owner: str) -> None:
        self.base_dir = base_dir
        self.allow_realtime = allow_realtime
        self.owner = owner
        self.started: list[SafeformRun] = []
        self._count = itertools.count(1)

    def _options(self, scenario: Path | str | Scenario | None, name: str | None,
                 options: dict[str, Any]) -> dict[str, Any]:
        if options.get("mode") is None:  # not the scenario's: lock-step unless asked
            options["mode"] = "lockstep"
        mode = options["mode"]
        # In memory, real time runs on a virtual clock: as deterministic as lock-step.
        if mode == "realtime" and not options.get("in_memory") and not self.allow_realtime:
            pytest.fail(f"{self.owner}: a real-time run is slow and timed by the wall clock: "
                        f"mark the test @pytest.mark.{REALTIME_MARKER}", pytrace=False)
        if name is None:
            stem = Path(str(scenario or "run")).stem if isinstance(scenario, str | Path) \
                or scenario is None else scenario.name
            name = f"{stem}-{next(self._count)}"
        slug = re.sub(r"[^A-Za-z0-9_-]+", "-", name).strip("-") or "run"
        options.setdefault("out", self.base_dir / slug)
        # Unique on this machine: the run registry is shared by every run here.
        options.setdefault("run_id", f"{slug[:40]}-{os.getpid()}")
        options.setdefault("central_steps", 0)
        return options

    def start(self, scenario: Path | str | Scenario | None = None, *,
              name: str | None = None, **options: Any) -> SafeformRun:
        """A run to follow and act on: ``async with factory.start(...) as run``. Options as
        ``coordinator.api.start_run`` takes them; by default lock-step, no central
        comparison in the summary (``central_steps=0``; pass it to have one)."""
        from coordinator.api import start_run

        run = start_run(scenario, **self._options(scenario, name, options))
        self.started.append(run)
        return run

    async def run(self, scenario: Path | str | Scenario | None = None, *,
                  name: str | None = None, timeout_s: float | None = None,
                  **options: Any) -> RunResult:
        """Run to the end and return the result (``finished(timeout_s=)``)."""
        async with self.start(scenario, name=name, **options) as run:
            return await run.finished(timeout_s=timeout_s)

    def complete(self, scenario: Path | str | Scenario | None = None, *,
                 name: str | None = None, timeout_s: float | None = None,
                 **options: Any) -> RunResult:
        """``run`` from sync code (a sync test or fixture, of any scope), in an event loop
        of its own."""
        try:
            asyncio.get_running_loop()
        except RuntimeError:
            return asyncio.run(self.run(scenario, name=name, timeout_s=timeout_s, **options))
        raise RuntimeError("complete() runs its own event loop: in async code, await "
                           "run(...) instead")

    def left_going(self) -> list[SafeformRun]:
        return [run for run in self.started if run.going]

    def close(self) -> None:
        """Kill what a run left going (a run not used with ``async with``), then fail."""
        going = self.left_going()
        for run in going:
            run.kill_processes()
        if going:
            pytest.fail(f"{self.owner}: runs left going ({', '.join(r.run_id for r in going)})"
                        ": start a run with async with factory.start(...)", pytrace=False)


def _factory(request: pytest.FixtureRequest, base_dir: Path) -> Iterator[RunFactory]:
    node = request.node
    factory = RunFactory(base_dir, allow_realtime=node.get_closest_marker(REALTIME_MARKER)
                         is not None, owner=node.nodeid)
    yield factory
    factory.close()


@pytest.fixture
def safeform_runs(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[RunFactory]:
    """Runs for this test, under its ``tmp_path`` (``RunFactory``)."""
    yield from _factory(request, tmp_path)


@pytest.fixture(scope="module")
def safeform_module_runs(request: pytest.FixtureRequest,
                         tmp_path_factory: pytest.TempPathFactory) -> Iterator[RunFactory]:
    """Runs shared by this module's tests (``RunFactory``; real time needs the module's
    ``pytestmark`` to hold the marker)."""
    yield from _factory(request, tmp_path_factory.mktemp("safeform-runs"))


@dataclass(frozen=True)
class ReferencePrefix:
    """The first ``steps`` steps of an in-memory run: states (steps + 1), applied controls and
    ADMM rounds (steps); what ``coordinator.testing.asserts.assert_reproduces`` compares."""

    p: FloatArray
    u_applied: FloatArray
    rounds: IntArray


class ReferenceRuns:
    """In-memory references (``coordinator.reference.inmemory.run_inmemory``) of this
    session, each computed once: a run is a pure function of its scenario (the seed
    included), its commands and its length. A record is shared: read it, never modify it;
    its wall and CPU times are the first computation's."""

    def __init__(self) -> None:
        # By everything that decides a run but its duration: a list of (steps, record).
        self._runs: dict[str, list[tuple[int, RunRecord]]] = {}

    def run(self, scenario: Path | str | Scenario, commands: Sequence[Command] = (), *,
            steps: int | None = None) -> RunRecord:
        """``run_inmemory(scenario, commands=commands, steps=steps)``, computed once."""
        from coordinator.reference.inmemory import run_inmemory

        model = _model(scenario)
        n_steps = model.steps if steps is None else steps
        runs = self._runs.setdefault(_reference_key(model, commands), [])
        for have, record in runs:
            if have == n_steps and record.scenario == model:
                return record
        record = run_inmemory(model, commands=commands, steps=steps)
        runs.append((n_steps, record))
        return record

    def prefix(self, scenario: Path | str | Scenario,
               commands: Sequence[Command] = ()) -> ReferencePrefix:
        """The reference of ``scenario`` with ``commands``, all its steps; in lock-step taken
        from a longer run of the same scenario this session if there is one, else run. A
        lock-step run's first k steps do not depend on its duration: nothing in the robots'
        or the sim's rules reads it before the end (a run compared with the wrong one would
        fail, not pass)."""
        model = _model(scenario)
        n = model.steps
        if model.mode == "lockstep":
            longer = [record for have, record in self._runs.get(
                _reference_key(model, commands), []) if have >= n]
            if longer:
                record = longer[0]
                return ReferencePrefix(record.p[:n + 1], record.u_applied[:n],
                                       record.rounds[:n])
        record = self.run(model, commands)
        return ReferencePrefix(record.p, record.u_applied, record.rounds)


def _model(scenario: Path | str | Scenario) -> Scenario:
    from coordinator.api import load
    from protocol.scenario import Scenario

    return scenario if isinstance(scenario, Scenario) else load(scenario)


def _reference_key(scenario: Scenario, commands: Sequence[Command]) -> str:
    return "\n".join([scenario.model_dump_json(exclude={"duration_s"}),
                      *(c.model_dump_json() for c in commands)])


SESSION_REFERENCES = ReferenceRuns()


@pytest.fixture(scope="session")
def safeform_reference() -> ReferenceRuns:
    """The session's in-memory references (``ReferenceRuns.run``)."""
    return SESSION_REFERENCES
