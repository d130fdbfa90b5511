"""A flood on every key of a live lock-step run, with and without a run key (issue 12).

A rogue Zenoh session in the test process sends, as fast as it can pace it (about 2,000 a
second on an idle machine), random bytes, truncated, bit-flipped, replayed and moved copies of
real messages, and copies whose body is NaN-filled or of the wrong shape. Without a key it
sends no well-formed forgeries: nothing tells a forger from a sender without a key (the codec's
module docstring says what is and is not protected then). Everything it sends fails a check,
so nothing it sends may move any receiver's state: the run must come out exactly as the
in-memory reference, with zero collisions, its summary written, and the coordinator's
rejections counted per reason, one for each payload it was sent.
"""

from __future__ import annotations

import asyncio
import json
import secrets
import time
from pathlib import Path

import pytest

from coordinator.record.reader import load_run
from protocol import keys
from protocol.scenario import load_scenario
from tests.integration.harness import (
    Launcher,
    assert_reproduces_reference,
    ex3_morph_early,
    group_alive,
)
from tests.integration.rogue import Rogue

pytestmark = [pytest.mark.integration, pytest.mark.asyncio(loop_scope="module")]

RUN_TIMEOUT_S = 300.0  # a flooded lock-step run on a loaded 2-core machine
BURST = 15  # payloads per burst; bursts are paced below
BURST_PERIOD_S = 0.005  # pacing the attack, not synchronisation
QUIET_FROM = 0.7  # of the run's steps: the flood pauses at the tick of this step
MAX_IN_FLIGHT = 20 * BURST  # payloads put and not yet passed on by the router
# Example 3 with its morph, where collision rows bind, at 0.5 s instead of 3 s, cut at 1 s:
# the rows bind (steps 11-14) as in the file's 4 s cut (61-64), without 3 s of plain travel.
# The flood starts as the processes do, so it still sends thousands of payloads.
MORPH_START_S = 0.5
DURATION_S = 1.0


def _flood(rogue: Rogue) -> None:
    rng = rogue.rng
    run_keys = rogue.run_keys()
    for _ in range(BURST):
        key = rng.choice(run_keys)
        choice = rng.randrange(6)
        captured = rogue.sample_captured()
        if choice == 0 or captured is None:
            payload, kind = rogue.random_payload()
            rogue.put(key, payload, kind)
        elif choice == 1:
            payload, kind = rogue.mutated(captured.payload)  # truncated, bit-flipped, edited
            rogue.put(captured.key, payload, kind)
        elif choice == 2:  # replayed as it is, on its own key or on another one
            rogue.put(captured.key if rng.random() < 0.7 else key, captured.payload,
                      "replayed")
        elif choice == 3:
            nan = rogue.nan_filled(captured.payload)
            if nan is not None:
                rogue.put(captured.key, nan, "nan_filled")
        else:
            wrong = rogue.wrong_shape(captured.payload)
            if wrong is not None:
                rogue.put(captured.key, wrong, "wrong_shape")


@pytest.mark.parametrize("signed", [False, True], ids=["no-key", "key"])
async def test_a_flooded_run_completes_unchanged_and_counts_every_rejection(
        launcher: Launcher, tmp_path: Path, signed: bool) -> None:
    scenario = ex3_morph_early(MORPH_START_S, DURATION_S, tmp_path / "ex3_early_morph.toml")
    extra: list[str] = []
    if signed:
        key_file = tmp_path / "run.key"
        key_file.write_text(secrets.token_hex(32) + "\n")
        key_file.chmod(0o600)
        extra = ["--key-file", str(key_file)]
    coord = await launcher.start("flood", str(scenario), *extra, "--no-report",
                                 "--timeout-s", str(RUN_TIMEOUT_S))
    await coord.read_until(r"started sim \(pid", timeout_s=120)
    sc = load_scenario(scenario)
    rogue = Rogue(coord.router(), keys.check_run_id(coord.out_dir.name), sc.n_robots, sc.dim,
                  seed=12)
    finish = asyncio.create_task(coord.finish(RUN_TIMEOUT_S + 60.0))
    t0 = time.monotonic()
    quiet_from = round(QUIET_FROM * sc.steps)
    try:
        while rogue.newest_step < quiet_from and not rogue.final_seen.is_set() \
                and not finish.done():
            _flood(rogue)
            await asyncio.sleep(BURST_PERIOD_S)
            await rogue.paced(MAX_IN_FLIGHT, finish.done)
        flood_s = time.monotonic() - t0
        # Quiet until the final tick: the last payloads reach the run while it goes on.
        await rogue.paced(0, lambda: finish.done() or rogue.final_seen.is_set())
        sent_in_run = rogue.sent_to_coordinator()
        while not rogue.final_seen.is_set() and not finish.done():
            await asyncio.sleep(BURST_PERIOD_S)
        # The flood goes on past the final tick, while the coordinator shuts the run down and
        # writes its summary: it must end anyway, within its usual bound.
        t_final = time.monotonic()
        while not finish.done() and time.monotonic() - t_final < 60.0:
            _flood(rogue)
            await asyncio.sleep(BURST_PERIOD_S)
        end_s = time.monotonic() - t_final
        code = await finish
    finally:
        rogue.close()
    assert not group_alive(coord.pgid), f"processes left behind:\n{coord.output}"
    assert code == 0, coord.output
    summary = coord.summary()
    assert summary["exit"] == "completed" and summary["collisions"] == 0
    assert summary["signed"] is signed
    print(f"flood: {sent_in_run} payloads to the coordinator's keys in {flood_s:.1f} s "
          f"of run, {rogue.counts.total} in all ({rogue.counts.total / (flood_s + end_s):.0f}"
          f"/s); run ended {end_s:.1f} s after its final tick; {dict(rogue.counts.by_kind)}; "
          f"coordinator rejections {summary['rejections']['coordinator']}; sent per key "
          f"{dict(rogue.counts.by_key)}")
    for kind in ("truncated", "bit_flip", "replayed", "nan_filled", "wrong_shape",
                 "random_bytes"):
        assert rogue.counts.by_kind[kind] > 0, f"the rogue sent no {kind}: {rogue.counts}"
    assert end_s < 60.0, f"the coordinator took {end_s:.0f} s after the final tick"
    reasons = summary["rejections"]["coordinator"]
    # One rejection per payload on the keys the coordinator reads, for everything sent
    # during the run (it reads until its session closes, after the children are gone; what
    # it could not read in time would be counted as overflow). Of the payloads sent after
    # the final tick, those that came before the close are counted too.
    counted = sum(reasons.values())
    assert sent_in_run <= counted <= rogue.sent_to_coordinator(), (reasons, rogue.counts)
    expected = {"malformed", "bad_mac", "replayed"}
    expected |= {"missing_mac"} if signed else {"non_finite", "invalid_body"}
    assert expected <= set(reasons), reasons
    assert min(summary["rejections"]["robots"].values()) > 0  # every robot was flooded
    stats = json.loads((coord.out_dir / "logs" / "sim-stats.json").read_text())
    assert stats["rejected"] > 0 and stats["braked"] == 0 and stats["refused"] == 0
    # Nothing the rogue sent moved anyone: the run is the in-memory reference, exactly.
    assert_reproduces_reference(load_run(coord.out_dir), rounds=False)
