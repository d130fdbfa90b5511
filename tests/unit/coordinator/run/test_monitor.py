"""What the coordinator subscribes to and records of the ADMM traffic: nothing by default,
every message with ``record_admm`` (``safeform run --record-admm``). No Zenoh: a fake
endpoint stands in for the session, and samples are handed to the monitor directly."""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from coordinator.record.reader import load_run
from coordinator.record.writer import RunRecorder
from coordinator.run import launcher
from coordinator.run.launcher import Intake, LaunchOptions, launch_run
from coordinator.run.monitor import PlainProgress, RunMonitor
from protocol import keys
from protocol.messages import Control, ShareBundle, ShareRound, Telemetry, Tick, pack
from protocol.scenario import Scenario, load_scenario
from protocol.transport import Inbound, Outbound, SampleQueue

ROOT = Path(__file__).resolve().parents[4]
EX1 = ROOT / "scenarios" / "paper_ex1_rigid.toml"
RUN = "monitor-test"


def _admm_keys(n: int) -> list[str]:
    return [keys.robot_admm_to(RUN, i, [j]) for i in range(n) for j in range(n) if i != j] \
        + [keys.robot_admm_to(RUN, i, [j for j in range(n) if j != i]) for i in range(n)] \
        + [keys.robot_admm(RUN, i) for i in range(n)]


def _reads(exprs: list[str], key: str) -> bool:
    return any(zenoh.KeyExpr(e).intersects(zenoh.KeyExpr(key)) for e in exprs)


@pytest.mark.parametrize("record_admm", [False, True])
def test_admm_keys_are_subscribed_only_with_record_admm(record_admm: bool) -> None:
    exprs = [e for _, group in Intake.subscriptions_of(RUN, record_admm=record_admm)
             for e in group]
    # Either key form, with or without the destination: none by default.
    assert any(_reads(exprs, key) for key in _admm_keys(3)) == record_admm
    # What the summary needs is read either way: ticks, controls, telemetry, commands.
    for key in (keys.sim_tick(RUN), keys.robot_control(RUN, 2), keys.robot_telemetry(RUN, 0),
                keys.command(RUN, "goal")):
        assert _reads(exprs, key), key


class _FakeEndpoint:
    """The part of ``ZenohEndpoint`` the launcher uses, noting what is subscribed."""

    def __init__(self) -> None:
        self.subscribed: list[str] = []

    def subscribe_queued(self, key_expr: str, queue: SampleQueue) -> None:
        self.subscribed.append(key_expr)

    def watch_liveliness_timed(self, key_expr: str, handler: Any) -> None:
        pass

    def publisher(self, key_expr: str) -> Any:
        class _Publisher:
            def put(self, payload: bytes) -> None:
                pass
        return _Publisher()

    def declare_token(self, key_expr: str) -> None:
        pass

    def close(self) -> None:
        pass


@pytest.mark.parametrize("record_admm", [False, True])
def test_launch_run_declares_admm_subscriptions_only_with_the_flag(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, record_admm: bool) -> None:
    endpoint = _FakeEndpoint()
    monkeypatch.setenv("SAFEFORM_RUNS_DIR", str(tmp_path / "registry"))
    monkeypatch.setattr(launcher, "open_coordinator_session",
                        lambda *a, **k: (endpoint, "tcp/127.0.0.1:1"))
    made: list[dict[str, Any]] = []

    def factory(out_dir: Path, scenario: Scenario, **kwargs: Any) -> RunRecorder:
        made.append(kwargs)
        return RunRecorder(out_dir, scenario, **kwargs)

    # Nothing is launched and nothing arrives: the run times out at once, and the record
    # is still summarised and closed.
    options = LaunchOptions(scenario_path=EX1, out_dir=tmp_path / "run", run_id=RUN,
                            launch=False, timeout_s=0.01, summary_gaps=False,
                            record_admm=record_admm, scene_hz=5.0)
    outcome = asyncio.run(launch_run(options, load_scenario(EX1),
                                     PlainProgress(open("/dev/null", "w")),  # noqa: SIM115
                                     recorder_factory=factory, interrupt=asyncio.Event()))
    assert outcome.exit_reason == "timeout"
    assert endpoint.subscribed, "the launcher subscribed to nothing"
    assert any(_reads(endpoint.subscribed, key) for key in _admm_keys(5)) == record_admm
    assert made[0]["record_admm"] is record_admm and made[0]["scene_hz"] == 5.0
    assert load_run(tmp_path / "run").params["record_admm"] is record_admm


def _feed_run(monitor: RunMonitor, scenario: Scenario, steps: int) -> None:
    """Ticks, controls, telemetry and ring ADMM traffic of ``steps`` steps, as samples on
    their keys (every robot publishes 2 rounds a step, each one bundle with an entry for each
    of its two ring neighbours)."""
    n, dim = scenario.n_robots, scenario.dim
    p, v = scenario.initial_state()
    sim = Outbound("sim", key=None)
    robots = [Outbound(f"robot/{i}", key=None) for i in range(n)]
    t_ns = 1_000_000

    def sample(key: str, sender: Outbound, body: Any) -> None:
        nonlocal t_ns
        t_ns += 1000
        monitor.on_sample(key, sender.encode(body), t_ns)

    for k in range(steps + 1):
        sample(keys.sim_tick(RUN), sim, Tick(
            step=k, t_s=k * scenario.dt_s, n_robots=n, dim=dim, p=pack(p), v=pack(v),
            u_applied=pack(np.zeros((n, dim))) if k else (), final=k == steps))
        if k == steps:
            break
        for i in range(n):
            partners = ((i + 1) % n, (i - 1) % n)
            for rnd in range(2):
                sample(keys.robot_admm_to(RUN, i, partners), robots[i], ShareBundle.of([
                    ShareRound(step=k, src=i, dst=j, history=((rnd, (0.0,)),), ack=rnd - 1,
                               converged=(False,), done=rnd == 1) for j in partners]))
            sample(keys.robot_control(RUN, i), robots[i],
                   Control(step=k, robot=i, u=pack(np.zeros(dim)), u_des=pack(np.zeros(dim))))
            sample(keys.robot_telemetry(RUN, i), robots[i], Telemetry(
                step=k, robot=i, rounds=2, primal_residual_mps2=0.0, dual_residual_mps2=0.0,
                solve_time_s=0.0, step_time_s=0.0, active_collision_rows=0,
                messages_sent=5 * (k + 1), messages_received=5 * (k + 1)))


@pytest.mark.parametrize("record_admm", [False, True])
def test_record_admm_records_every_admm_message(tmp_path: Path, record_admm: bool) -> None:
    scenario = load_scenario(EX1)
    n, steps = scenario.n_robots, 3
    rec = RunRecorder(tmp_path, scenario, scenario_path=str(EX1), run_id=RUN,
                      mode="lockstep", seed=0, record_admm=record_admm)
    progress = PlainProgress(open("/dev/null", "w"))  # noqa: SIM115
    progress.start(steps, "test")
    monitor = RunMonitor(n, steps, rec, progress, inbound=Inbound("coordinator", key=None),
                         run=RUN)
    _feed_run(monitor, scenario, steps)
    assert monitor.inbound.rejected == 0
    rec.close({})
    run = load_run(tmp_path)
    np.testing.assert_array_equal(run.messages_sent[:-1], np.full((steps, n), 5))
    assert run.admm_recorded == record_admm
    if record_admm:  # 2 rounds to 2 neighbours: 4 entries, last round 1
        np.testing.assert_array_equal(run.admm_messages[:-1], np.full((steps, n), 4))
        np.testing.assert_array_equal(run.admm_max_round[:-1], np.full((steps, n), 1))
        assert rec.counts["admm"] == 4 * n * steps
    else:  # handed to the recorder, which keeps none (the launcher does not subscribe)
        np.testing.assert_array_equal(run.admm_messages[:-1], np.full((steps, n), 5))
        assert rec.counts["admm"] == 0 and rec.counts["admm_ignored"] == 4 * n * steps



def _unlaunched_run(tmp_path: Path, steps: int, *, token_lost: dict[int, int],
                    token_back: dict[int, int], controls_stop: dict[int, int],
                    leave_first: bool = False) -> RunMonitor:
    """A run started elsewhere as the monitor sees it: every token comes up, then ticks and
    controls; robot ``i``'s token goes at step ``token_lost[i]`` (back at ``token_back[i]``),
    its controls stop after step ``controls_stop[i]`` (and resume when its token is back).
    At the end every process leaves, after the coordinator read the final tick or, with
    ``leave_first``, before (the final tick reached them first)."""
    scenario = load_scenario(EX1)
    n, dim = scenario.n_robots, scenario.dim
    rec = RunRecorder(tmp_path, scenario, scenario_path=str(EX1), run_id=RUN,
                      mode="lockstep", seed=0)
    progress = PlainProgress(open("/dev/null", "w"))  # noqa: SIM115
    progress.start(steps, "test")
    monitor = RunMonitor(n, steps, rec, progress, inbound=Inbound("coordinator", key=None),
                         run=RUN)
    sim = Outbound("sim", key=None)
    robots = [Outbound(f"robot/{i}", key=None) for i in range(n)]
    p, v = scenario.initial_state()
    monitor.on_liveliness(keys.alive(RUN, "sim", 0), True, 1)
    for i in range(n):
        monitor.on_liveliness(keys.alive(RUN, "robot", i), True, 1)
    def leave(t_ns: int) -> None:
        for i in range(n):
            monitor.on_liveliness(keys.alive(RUN, "robot", i), False, t_ns)
        monitor.on_liveliness(keys.alive(RUN, "sim", 0), False, t_ns)

    for k in range(steps + 1):
        t_ns = 1_000 * (k + 2)
        if leave_first and k == steps:
            leave(t_ns)
        monitor.on_sample(keys.sim_tick(RUN), sim.encode(Tick(
            step=k, t_s=k * scenario.dt_s, n_robots=n, dim=dim, p=pack(p), v=pack(v),
            u_applied=pack(np.zeros((n, dim))) if k else (), final=k == steps)), t_ns)
        for i in range(n):
            if token_lost.get(i) == k:
                monitor.on_liveliness(keys.alive(RUN, "robot", i), False, t_ns)
            if token_back.get(i) == k:
                monitor.on_liveliness(keys.alive(RUN, "robot", i), True, t_ns)
            sending = k <= controls_stop.get(i, steps) or k >= token_back.get(i, steps + 1)
            if k < steps and sending:
                monitor.on_sample(keys.robot_control(RUN, i), robots[i].encode(Control(
                    step=k, robot=i, u=pack(np.zeros(dim)), u_des=pack(np.zeros(dim)))), t_ns)
    if not leave_first:
        leave(1_000 * (steps + 3))
    return monitor


def test_a_run_not_launched_here_reports_lost_robots_as_a_launched_one(tmp_path: Path) -> None:
    """Robot 2 killed at step 21 (token gone, controls stopped); robot 3 lost at 10 and back
    at 15 (a restart); robot 4 hung with its token up (controls stop after 30)."""
    steps = 60
    monitor = _unlaunched_run(tmp_path, steps, token_lost={2: 21, 3: 10}, token_back={3: 15},
                              controls_stop={2: 20, 3: 9, 4: 30})
    silence = launcher.control_silence_steps(load_scenario(EX1).dt_s)
    assert silence == 20  # one 1 s lease at dt 0.05 s
    faults = launcher.unlaunched_faults(monitor, 5, silence).as_dict()
    assert faults["crashed"] == [{"process": "robot-2", "code": None, "step": 21},
                                 {"process": "robot-3", "code": None, "step": 10}]
    assert faults["restarted"] == ["robot-3"]
    assert faults["down"] == ["robot-2", "robot-4"]
    assert launcher.RunOutcome(
        exit_reason="completed", completed=True, interrupted=False,
        summary={"collisions": 0}, out_dir=tmp_path, wall_time_s=1.0,
        down=tuple(faults["down"])).exit_code == launcher.EXIT_FAILED  # type: ignore[arg-type]


@pytest.mark.parametrize("leave_first", [False, True], ids=["after", "before-final-read"])
def test_a_clean_run_not_launched_here_has_no_faults(tmp_path: Path, leave_first: bool
                                                     ) -> None:
    """Leaving at the end is no fault, also when the final tick reached the processes before
    the coordinator read it (their tokens went while it still saw step 59, the last step):
    no loss is recorded then either."""
    steps = 60
    monitor = _unlaunched_run(tmp_path, steps, token_lost={}, token_back={}, controls_stop={},
                              leave_first=leave_first)
    assert not monitor.loss_steps and not monitor.lost_at_ns
    faults = launcher.unlaunched_faults(monitor, 5, launcher.control_silence_steps(0.05))
    assert faults.as_dict() == {"crashed": [], "restarted": [], "hung": [], "down": []}


def test_a_lost_robot_is_down_also_when_the_others_leave_first(tmp_path: Path) -> None:
    monitor = _unlaunched_run(tmp_path, 60, token_lost={2: 21}, token_back={},
                              controls_stop={2: 20}, leave_first=True)
    faults = launcher.unlaunched_faults(monitor, 5, launcher.control_silence_steps(0.05))
    assert faults.as_dict() == {"crashed": [{"process": "robot-2", "code": None, "step": 21}],
                                "restarted": [], "hung": [], "down": ["robot-2"]}


def test_a_no_launch_run_that_nobody_joined_has_every_process_down(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    endpoint = _FakeEndpoint()
    monkeypatch.setenv("SAFEFORM_RUNS_DIR", str(tmp_path / "registry"))
    monkeypatch.setattr(launcher, "open_coordinator_session",
                        lambda *a, **k: (endpoint, "tcp/127.0.0.1:1"))
    options = LaunchOptions(scenario_path=EX1, out_dir=tmp_path / "run", run_id=RUN,
                            launch=False, timeout_s=0.01, summary_gaps=False)
    outcome = asyncio.run(launch_run(options, load_scenario(EX1),
                                     PlainProgress(open("/dev/null", "w")),  # noqa: SIM115
                                     recorder_factory=RunRecorder, interrupt=asyncio.Event()))
    faults = outcome.summary["faults"]
    assert isinstance(faults, dict)
    assert faults["down"] == ["robot-0", "robot-1", "robot-2", "robot-3", "robot-4", "sim"]
    assert outcome.down == tuple(faults["down"]) and outcome.exit_code == launcher.EXIT_FAILED
    events = [text for _, _, text in load_run(tmp_path / "run").events]
    assert "robot-3 is down at the end: it never joined" in events
