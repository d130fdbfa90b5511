"""A link cut between two robots, with real processes over Zenoh: the duel of
tests/unit/coordinator/reference/test_cut_links.py cut both ways from the start, in
lock-step. Neither robot ever gets a message of the other; each learns that the other is
near only from its presence token (a Zenoh liveliness token, ``agent.hearing.PresenceToken``)
and brakes once it has gone unheard for ``protocol.reach.SILENT_AFTER_S``. The run must
reproduce the in-memory reference, in which both brake from then on: a robot that missed the
tokens would not. And two robots too far apart to hear each other, by design, on no fault
at all: a token is a reason to brake only in a cell its robot subscribes to, where it would be
heard (a robot at rest counted tokens within what one at the speed bound subscribes to, never
heard them, and braked for good, while the in-memory reference, which delivers every state to
every robot, did not)."""

from __future__ import annotations

import numpy as np
import pytest

from coordinator.record.reader import load_run
from coordinator.reference.inmemory import run_inmemory
from protocol.reach import SILENT_AFTER_S
from protocol.scenario_toml import write_scenario
from tests.integration.harness import Launcher, assert_reproduces_reference
from tests.support import cut_link_duel, pair_beyond_subscriptions

pytestmark = [pytest.mark.integration, pytest.mark.asyncio(loop_scope="module")]

RUN_TIMEOUT_S = 120.0
# 30 steps: the robots brake from step 11 (SILENT_AFTER_S of 0.05 s steps, then one more).
CUT_S = 1.5


async def test_robots_cut_off_from_each_other_brake_on_each_others_tokens(
        module_launcher: Launcher) -> None:
    cut = [{"src": "robot/1", "dst": "robot/0", "drop_probability": 1.0},
           {"src": "robot/0", "dst": "robot/1", "drop_probability": 1.0}]
    scenario = cut_link_duel(cut, duration_s=CUT_S)
    reference = run_inmemory(scenario)
    silent_steps = round(SILENT_AFTER_S / scenario.dt_s)
    braked = np.asarray(reference.status) == "brake"
    assert not braked[:silent_steps + 1].any() and braked[silent_steps + 1:].all()
    path = write_scenario(scenario, module_launcher.base_dir / "duel_cut.toml")
    code, coord = await module_launcher.run("duel_cut", str(path), "--no-report",
                                            timeout_s=RUN_TIMEOUT_S)
    assert code == 0, f"exit {code}\n{coord.output}"
    summary = coord.summary()
    assert summary["exit"] == "completed" and summary["collisions"] == 0
    run = load_run(coord.out_dir)
    assert run.complete and bool(run.tick_received.all())
    assert_reproduces_reference(run, rounds=False)


async def test_robots_too_far_apart_to_hear_each_other_do_not_brake(
        module_launcher: Launcher) -> None:
    scenario = pair_beyond_subscriptions(duration_s=CUT_S)
    reference = run_inmemory(scenario)
    assert (np.asarray(reference.status) == "ok").all()
    path = write_scenario(scenario, module_launcher.base_dir / "apart.toml")
    code, coord = await module_launcher.run("apart", str(path), "--no-report",
                                            timeout_s=RUN_TIMEOUT_S)
    assert code == 0, f"exit {code}\n{coord.output}"
    assert coord.summary()["braked_robot_steps"] == 0
    run = load_run(coord.out_dir)
    assert run.complete and bool(run.tick_received.all())
    assert_reproduces_reference(run, rounds=False)
