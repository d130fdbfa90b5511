"""A rogue on the run's router (issue 4): a Zenoh session in this test process, client to the
run's router, without the run key. Every run here is signed (``--key-file``).

- Targeted: forged states, controls and ticks (unsigned or signed with a wrong key, under the
  owners' names) and replayed ADMM messages and controls (captured, re-published as they are,
  or on another robot's key). In lock-step with no faults the run must come out exactly as
  the in-memory reference, which the unsigned, rogue-free distributed run reproduces to 1e-9
  (``test_distributed_run``): the rogue changed nothing.
- Fuzzed: seeded random and mutated payloads (truncated and bit-flipped captures, edited
  envelopes, wrong versions, random bytes, deep nesting, wrong kinds, forged senders, replays)
  on every key of a real-time run. The processes keep running, the coordinator rejects and
  counts exactly what the rogue sent to the keys it reads (what it records), the robots and
  the sim count theirs, and the run completes collision-free.
"""

from __future__ import annotations

import asyncio
import json
import secrets
from collections.abc import Callable
from pathlib import Path

import pytest

from coordinator.record.reader import load_run
from protocol import keys
from protocol.scenario import load_scenario
from protocol.scenario_toml import with_duration
from tests.integration import harness
from tests.integration.harness import SCENARIOS, CoordinatorProcess, Launcher, group_alive
from tests.integration.rogue import Rogue

pytestmark = [pytest.mark.integration, pytest.mark.asyncio(loop_scope="module")]

RUN_TIMEOUT_S = 120.0
ROGUE_PERIOD_S = 0.004  # about 250 payloads a second
QUIET_FROM = 0.8  # of the run's steps: the attack stops at the tick of this step
MAX_IN_FLIGHT = 50  # payloads put and not yet passed on by the router
# The targeted and fuzzed runs: example 3 with its morph, where collision rows bind, at 0.5 s
# instead of 3 s, cut at 1 s: the rows bind (steps 11-14) as in the file's 4 s cut (61-64),
# without 3 s of plain travel. The rogue starts as the processes do.
MORPH_START_S = 0.5
DURATION_S = 1.0


def _key_file(tmp_path: Path) -> Path:
    path = tmp_path / "run.key"
    path.write_text(secrets.token_hex(32) + "\n")
    path.chmod(0o600)
    return path


async def _run_with_rogue(launcher: Launcher, name: str, scenario: Path, key_file: Path,
                          attack: Callable[[Rogue], None], *extra: str
                          ) -> tuple[int, CoordinatorProcess, Rogue]:
    coord = await launcher.start(name, str(scenario), "--key-file", str(key_file),
                                 "--no-report", "--timeout-s", str(RUN_TIMEOUT_S), *extra)
    await coord.read_until(r"started sim \(pid", timeout_s=60)
    sc = load_scenario(scenario)
    rogue = Rogue(coord.router(), keys.check_run_id(coord.out_dir.name), sc.n_robots, sc.dim,
                  seed=11)
    finish = asyncio.create_task(coord.finish(RUN_TIMEOUT_S + 30.0))
    quiet_from = round(QUIET_FROM * sc.steps)
    try:
        # The attack stops a while before the end, so everything it sent is in before the
        # coordinator closes its session, however loaded the machine.
        while rogue.newest_step < quiet_from and not rogue.final_seen.is_set() \
                and not finish.done():
            attack(rogue)
            await asyncio.sleep(ROGUE_PERIOD_S)  # pacing the attack, not synchronisation
            await rogue.paced(MAX_IN_FLIGHT, finish.done)
        await rogue.paced(0, lambda: finish.done() or rogue.final_seen.is_set())
        code = await finish
    finally:
        rogue.close()
    assert not group_alive(coord.pgid), f"processes left behind:\n{coord.output}"
    return code, coord, rogue


def _targeted(rogue: Rogue) -> None:
    rng, run, n = rogue.rng, rogue.run, rogue.n
    i = rng.randrange(n)
    choice = rng.randrange(5)
    if choice == 0:
        key = keys.robot_state(run, i)
        rogue.put(key, rogue.forged(key, f"robot/{i}", bad_mac=rng.random() < 0.5), "forged_state")
    elif choice == 1:
        key = keys.robot_control(run, i)
        rogue.put(key, rogue.forged(key, f"robot/{i}", bad_mac=rng.random() < 0.5),
                  "forged_control")
    elif choice == 2:
        key = keys.sim_tick(run)
        rogue.put(key, rogue.forged(key, "sim", bad_mac=rng.random() < 0.5), "forged_tick")
    elif choice == 3:
        captured = rogue.sample_captured(keys.run_root(run) + "/robot/")
        if captured is not None and "/admm/" in captured.key:
            rogue.put(captured.key, captured.payload, "replayed_admm")
    else:
        captured = rogue.sample_captured(keys.robot_control(run, i))
        if captured is not None:  # a valid, signed control of robot i on robot j's key
            j = (i + 1 + rng.randrange(n - 1)) % n
            rogue.put(keys.robot_control(run, j), captured.payload, "moved_control")


async def test_forged_and_replayed_messages_are_rejected_and_change_nothing(
        launcher: Launcher, tmp_path: Path) -> None:
    scenario = harness.ex3_morph_early(MORPH_START_S, DURATION_S,
                                       tmp_path / "ex3_early_morph.toml")
    code, coord, rogue = await _run_with_rogue(launcher, "forged", scenario,
                                               _key_file(tmp_path), _targeted)
    summary = coord.summary()
    assert code == 0, coord.output
    assert summary["signed"] is True and summary["exit"] == "completed"
    for kind in ("forged_state", "forged_control", "forged_tick", "replayed_admm",
                 "moved_control"):
        assert rogue.counts.by_kind[kind] > 0, f"the rogue sent no {kind}: {rogue.counts}"
    reasons = summary["rejections"]["coordinator"]
    # The coordinator reads what it records; forged states go to the robots only.
    assert sum(reasons.values()) == rogue.sent_to_coordinator(), (reasons, rogue.counts)
    assert {"missing_mac", "bad_mac", "replayed"} <= set(reasons)
    robots = summary["rejections"]["robots"]
    assert sum(robots.values()) > 0  # forged ticks and replayed ADMM messages reached them
    stats = json.loads((coord.out_dir / "logs" / "sim-stats.json").read_text())
    assert stats["rejected"] > 0 and stats["held"] == 0 and stats["braked"] == 0
    run = load_run(coord.out_dir)
    harness.assert_reproduces_reference(run)
    assert summary["active_collision_steps"] > 0, "no collision row bound: too short a run"


def _opening(rogue: Rogue) -> bool:
    """The fuzz's first puts: every kind of bad payload the test asserts a rejection of, on
    the tick key (the coordinator reads it), twice, so the coverage does not hang on how many
    puts a busy machine leaves time for. Whether it put one. It counts its own puts, so the
    random puts made while no tick has been captured yet (start-up) do not take its turns:
    when it counted every put, a slow start ran through the opening before the first tick and
    never put its mutated ticks, and the run once had no ``wrong_version`` rejection."""
    kinds = Rogue.MUTATIONS + 3
    if rogue.scripted >= 2 * kinds:
        return False
    tick = keys.sim_tick(rogue.run)
    which = rogue.scripted % kinds
    if which < Rogue.MUTATIONS:
        captured = rogue.sample_captured(tick)
        if captured is None:
            return False  # no tick to mutate yet: a random put, and this turn again next
        payload, kind = rogue.mutated(captured.payload, which)
        rogue.put(tick, payload, kind)
    elif which == Rogue.MUTATIONS:
        payload, kind = rogue.random_payload()
        rogue.put(tick, payload, kind)
    else:  # unsigned (missing mac), then signed with a wrong key by someone unknown
        unsigned = which == Rogue.MUTATIONS + 1
        rogue.put(tick, rogue.forged(tick, "sim" if unsigned else "mallory",
                                     bad_mac=not unsigned), "forged")
    rogue.scripted += 1
    return True


def _fuzz(rogue: Rogue) -> None:
    if _opening(rogue):
        return
    rng = rogue.rng
    run_keys = rogue.run_keys()
    key = rng.choice(run_keys)
    choice = rng.randrange(6)
    if choice == 0:
        payload, kind = rogue.random_payload()
        rogue.put(key, payload, kind)
    elif choice in (1, 2):
        captured = rogue.sample_captured()
        if captured is not None:
            payload, kind = rogue.mutated(captured.payload)
            rogue.put(captured.key if choice == 1 else key, payload, kind)
    elif choice == 3:
        captured = rogue.sample_captured()
        if captured is not None:  # as is: a replay on its key, or a wrong kind or owner
            rogue.put(captured.key if rng.random() < 0.5 else key, captured.payload,
                      "replay_or_moved")
    elif choice == 4:
        owners = keys.owners_of(rogue.run, key)
        sender = rng.choice([*owners, "robot/99", "mallory", "sim", "coordinator"])
        rogue.put(key, rogue.forged(key, sender, bad_mac=rng.random() < 0.5), "forged")
    else:
        junk = keys.run_root(rogue.run) + rng.choice(["/robot/1", "/robot/x/control",
                                                      "/sim/tock", "/cmd/a/b", "/zzz"])
        payload, kind = rogue.random_payload()
        rogue.put(junk, payload, "junk_key_" + kind)


async def test_a_fuzzed_realtime_run_rejects_everything_and_stays_safe(
        launcher: Launcher, tmp_path: Path) -> None:
    scenario = harness.ex3_morph_early(MORPH_START_S, DURATION_S,
                                       tmp_path / "ex3_early_morph.toml")
    code, coord, rogue = await _run_with_rogue(launcher, "fuzzed", scenario,
                                               _key_file(tmp_path), _fuzz, "--mode", "realtime")
    summary = coord.summary()
    assert code == 0, coord.output
    assert summary["exit"] == "completed" and summary["collisions"] == 0
    assert summary["min_pair_distance_m"] >= summary["d_min_m"]
    assert summary["faults"]["crashed"] == [], "a process died under fuzzing"
    assert rogue.counts.total > 200, rogue.counts
    reasons = summary["rejections"]["coordinator"]
    assert sum(reasons.values()) == rogue.sent_to_coordinator(), (reasons, rogue.counts)
    assert summary["messages"]["rejected"] > rogue.sent_to_coordinator()  # the others too
    for reason in ("malformed", "bad_mac", "missing_mac", "unknown_sender", "wrong_version"):
        assert reasons.get(reason, 0) > 0, f"no {reason} rejection: {reasons}"
    assert min(summary["rejections"]["robots"].values()) > 0  # every robot was attacked
    run = load_run(coord.out_dir)
    assert bool(run.tick_received.all())


async def test_zenoh_user_password_from_a_config_file_keeps_a_wrong_password_out(
        tmp_path: Path) -> None:
    """``--zenoh-config`` reaches Zenoh's own authentication: a router that requires a
    user/password takes a client that has them and refuses one that does not."""
    import zenoh

    from protocol import zconfig
    from protocol.transport import client_config, free_tcp_port, router_config

    users = tmp_path / "users.txt"
    users.write_text("robot:change-me\n")
    good = tmp_path / "zenoh.json5"
    good.write_text('{transport: {auth: {usrpwd: {user: "robot", password: "change-me", '
                    f'dictionary_file: "{users}"}}}}}}}}\n')
    wrong = {"transport": {"auth": {"usrpwd": {"user": "robot", "password": "wrong"}}},
             "connect": {"timeout_ms": 1500}}
    settings = zconfig.load_user_config(good)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = zenoh.open(router_config(endpoint, settings))
    try:
        client = zenoh.open(client_config(endpoint, settings))
        client.close()  # type: ignore[no-untyped-call]
        with pytest.raises(zenoh.ZError):
            intruder = zenoh.open(client_config(endpoint, wrong))
            intruder.close()  # type: ignore[no-untyped-call]
    finally:
        router.close()  # type: ignore[no-untyped-call]


def _tls_material(tmp_path: Path) -> Path:
    """A throw-away CA and a router certificate for localhost (openssl), in ``tmp_path``."""
    import subprocess

    def openssl(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=tmp_path, check=True, capture_output=True,
                       timeout=60)

    openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out",
            "ca.pem", "-days", "1", "-subj", "/CN=safeform-test-ca")
    openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "router.key", "-out",
            "router.csr", "-subj", "/CN=localhost")
    (tmp_path / "ext.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    openssl("x509", "-req", "-in", "router.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
            "-CAcreateserial", "-out", "router.pem", "-days", "1", "-extfile", "ext.cnf")
    return tmp_path


@pytest.mark.skipif(__import__("shutil").which("openssl") is None, reason="needs openssl")
async def test_a_run_over_tls_from_a_zenoh_config_file(launcher: Launcher,
                                                       tmp_path: Path) -> None:
    """The README's TLS example end to end: the coordinator's embedded router listens on the
    file's ``tls/`` endpoint and every child connects to it with the file's CA."""
    from protocol.transport import free_tcp_port

    certs = _tls_material(tmp_path)
    endpoint = f"tls/localhost:{free_tcp_port()}"
    config = tmp_path / "zenoh.json5"
    config.write_text(f"""{{
      listen: {{ endpoints: ["{endpoint}"] }},
      transport: {{ link: {{ tls: {{
        root_ca_certificate: "{certs / 'ca.pem'}",
        listen_certificate: "{certs / 'router.pem'}",
        listen_private_key: "{certs / 'router.key'}",
      }} }} }},
    }}""")
    scenario = with_duration(SCENARIOS / "paper_ex1_rigid.toml", 1.0, tmp_path / "ex1_1s.toml")
    code, coord = await launcher.run("tls", str(scenario), "--zenoh-config", str(config),
                                     "--key-file", str(_key_file(tmp_path)), "--no-report",
                                     timeout_s=90.0)
    assert code == 0, coord.output
    assert coord.router() == endpoint
    summary = coord.summary()
    assert summary["exit"] == "completed" and summary["steps"] == 20
    assert summary["messages"]["rejected"] == 0
