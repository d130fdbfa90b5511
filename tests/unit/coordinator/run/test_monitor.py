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

