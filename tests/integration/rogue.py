"""A rogue Zenoh session for integration tests: a client of a run's router, in the test
process, that listens to everything the run publishes and injects forged, replayed, mutated
and random payloads on the run's keys. It does not know the run key.

Zenoh callbacks only copy the sample into a thread-safe deque (no Zenoh calls, no blocking);
publishing happens on the test's event loop. ``close`` undeclares and closes the session.
"""

from __future__ import annotations

import asyncio
import collections
import math
import random
import struct
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import msgpack
import zenoh

from coordinator.run.launcher import Intake
from protocol import codec, keys
from protocol.codec import Rejection, decode
from protocol.messages import (
    Command,
    Control,
    RobotState,
    ShareBundle,
    ShareRound,
    Telemetry,
    Tick,
)
from protocol.transport import Outbound, client_config


@dataclass
class Captured:
    key: str
    payload: bytes


@dataclass
class RogueCounts:
    """What the rogue published on the run's keys, per kind of attack."""

    by_kind: collections.Counter[str] = field(default_factory=collections.Counter)
    by_key: collections.Counter[str] = field(default_factory=collections.Counter)

    @property
    def total(self) -> int:
        return sum(self.by_kind.values())


def coordinator_reads(run: str, key: str) -> bool:
    """Whether the coordinator subscribes to ``key``: it subscribes to what it records
    (``coordinator.run.launcher.Intake.subscriptions``), matched as Zenoh matches them."""
    exprs = [e for _, group in Intake.subscriptions_of(run) for e in group]
    return any(zenoh.KeyExpr(e).intersects(zenoh.KeyExpr(key)) for e in exprs)


class Rogue:
    def __init__(self, connect: str, run: str, n_robots: int, dim: int, seed: int) -> None:
        self.run = run
        self.n = n_robots
        self.dim = dim
        self.rng = random.Random(seed)
        self.counts = RogueCounts()
        self.captured: collections.deque[Captured] = collections.deque(maxlen=400)
        self.final_seen = threading.Event()
        self.newest_step = -1  # of the run's ticks seen (read on the test's loop; an int write)
        self.scripted = 0  # puts a test's scripted opening has made (it counts its own)
        self._lock = threading.Lock()
        self._own: set[bytes] = set()
        self.routed = 0  # of the rogue's payloads, those the router has passed on
        self.session = zenoh.open(client_config(connect))
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._sub = self.session.declare_subscriber(keys.run_root(run) + "/**", self._on_sample)
        # A second session sees what the router passed on (a session's own puts reach its own
        # subscribers directly): the attack keeps a bounded number in flight, so what it sent
        # is what reached the run, not a backlog the end of the run cuts off.
        self._witness = zenoh.open(client_config(connect))
        self._witness_sub = self._witness.declare_subscriber(keys.run_root(run) + "/**",
                                                             self._on_routed)

    def _on_routed(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        with self._lock:
            if payload in self._own:
                self.routed += 1

    def in_flight(self) -> int:
        """Payloads put that the router has not passed on yet."""
        with self._lock:
            return self.counts.total - self.routed

    async def paced(self, limit: int, give_up: Callable[[], bool]) -> None:
        """Wait until at most ``limit`` payloads are in flight (or ``give_up()``)."""
        while self.in_flight() > limit and not give_up():
            await asyncio.sleep(0.002)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key, payload = str(sample.key_expr), sample.payload.to_bytes()
        with self._lock:
            if payload in self._own:
                return  # our own puts come back to our subscriber: capture the run's only
            self.captured.append(Captured(key, payload))
        if key == keys.sim_tick(self.run) and not self.final_seen.is_set():
            # No key: the rogue cannot check macs (decode without the key takes a signed
            # run's mac for a wrong digest), only read the envelope.
            env = self._unpacked(payload)
            if env is not None and env["kind"] == Tick.KIND:
                step = env["body"].get("step")
                if isinstance(step, int):
                    self.newest_step = max(self.newest_step, step)
                if env["body"].get("final") is True:
                    self.final_seen.set()

    def close(self) -> None:
        try:
            self._sub.undeclare()  # type: ignore[no-untyped-call]  # the zenoh stub lacks it
            self._witness_sub.undeclare()  # type: ignore[no-untyped-call]
            for pub in self._publishers.values():
                pub.undeclare()  # type: ignore[no-untyped-call]
        finally:
            self.session.close()  # type: ignore[no-untyped-call]
            self._witness.close()  # type: ignore[no-untyped-call]

    # ------------------------------------------------------------------ publishing

    def put(self, key: str, payload: bytes, kind: str) -> None:
        pub = self._publishers.get(key)
        if pub is None:
            # Block, not drop: every payload the rogue counts must reach the router.
            pub = self._publishers[key] = self.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK)
        with self._lock:
            self._own.add(payload)
            self.counts.by_kind[kind] += 1
            self.counts.by_key[key] += 1
        pub.put(payload)

    def sent_to_coordinator(self) -> int:
        """How many of the rogue's payloads went to keys the coordinator reads."""
        return sum(n for key, n in self.counts.by_key.items()
                   if coordinator_reads(self.run, key))

    def sample_captured(self, prefix: str = "") -> Captured | None:
        with self._lock:
            pool = [c for c in self.captured if c.key.startswith(prefix)] if prefix \
                else list(self.captured)
        return self.rng.choice(pool) if pool else None

    def run_keys(self) -> list[str]:
        """Every key the run's processes read or write."""
        run, out = self.run, [keys.sim_tick(self.run)]
        for i in range(self.n):
            out += [keys.robot_control(run, i), keys.robot_telemetry(run, i),
                    keys.robot_state(run, i), keys.sim_sensor(run, i)]
            others = [j for j in range(self.n) if j != i]
            out += [keys.robot_admm_to(run, i, [j]) for j in others]
            out.append(keys.robot_admm_to(run, i, others))
        out += [keys.command(run, name) for name in ("stop", "formation", "goal")]
        return out

    # ------------------------------------------------------------------ attacks

    def forged(self, key: str, sender: str, *, bad_mac: bool) -> bytes:
        """A well-formed message of the key's kind from ``sender``, unsigned or signed with
        a wrong key: what someone without the run key can make."""
        n, dim = self.n, self.dim
        robot = keys.parse_robot_key(self.run, key)
        i = robot[0] if robot is not None else 0
        zeros = tuple(0.0 for _ in range(dim))
        if key == keys.sim_tick(self.run) or key.startswith(f"{keys.run_root(self.run)}/sim/"):
            message: Tick | Control | Telemetry | RobotState | ShareBundle | Command = Tick(
                step=self.rng.randrange(0, 1000), t_s=0.0, n_robots=n, dim=dim,
                p=tuple(self.rng.uniform(-5, 5) for _ in range(n * dim)),
                v=tuple(0.0 for _ in range(n * dim)))
        elif robot is not None and robot[1] == "control":
            message = Control(step=self.rng.randrange(0, 1000), robot=i,
                              u=tuple(self.rng.uniform(-9, 9) for _ in range(dim)), u_des=zeros)
        elif robot is not None and robot[1] == "telemetry":
            message = Telemetry(step=1, robot=i, rounds=1, primal_residual_mps2=0.0,
                                dual_residual_mps2=0.0, solve_time_s=0.0, step_time_s=0.0,
                                active_collision_rows=0, waiting=True)
        elif robot is not None and robot[1] == "state":
            message = RobotState(step=1, t_s=0.0, robot=i, p=zeros, v=zeros)
        elif robot is not None and robot[1] == "admm":
            dsts = keys.admm_destinations(key) or (0,)
            step = self.rng.randrange(0, 1000)
            message = ShareBundle.of([ShareRound(
                step=step, src=i, dst=dst, history=((0, (self.rng.uniform(-50, 50),)),), ack=0,
                converged=(True,), settled=True, done=True) for dst in dsts])
        else:
            message = Command(name="stop")
        key_bytes = self.rng.randbytes(32) if bad_mac else None
        return Outbound(sender, key=key_bytes).encode(message)

    MUTATIONS = 4  # truncated, bit_flip, edited_seq (or trailing), wrong_version

    def mutated(self, payload: bytes, choice: int | None = None) -> tuple[bytes, str]:
        """A captured payload truncated, bit-flipped or with its envelope edited (``choice``:
        which of the ``MUTATIONS``, default at random)."""
        if choice is None:
            choice = self.rng.randrange(self.MUTATIONS)
        if choice == 0 and len(payload) > 1:
            return payload[: self.rng.randrange(1, len(payload))], "truncated"
        if choice == 1:
            data = bytearray(payload)
            for _ in range(self.rng.randrange(1, 4)):
                pos = self.rng.randrange(len(data))
                data[pos] ^= 1 << self.rng.randrange(8)
            return bytes(data), "bit_flip"
        try:
            env = msgpack.unpackb(payload, raw=False)
        except ValueError:
            env = None
        if not isinstance(env, dict):
            return payload + b"\x00", "trailing"
        if choice == 2:
            env["seq"] = env.get("seq", 0) + self.rng.randrange(1, 10_000)  # mac now wrong
            return msgpack.packb(env, use_bin_type=True), "edited_seq"
        env["v"] = codec.VERSION + 1
        return msgpack.packb(env, use_bin_type=True), "wrong_version"

    def _resealed(self, env: dict[str, Any]) -> bytes:
        """``env`` (its body a map) packed with a fresh plain digest (what anyone without the
        key can compute): with no run key it passes the integrity check, so the body's own
        checks are what must reject it."""
        body: bytes = msgpack.packb(env["body"], use_bin_type=True)
        return codec.seal(env["kind"], env["sender"], env["seq"], body,
                          t_send_ns=env["t_send_ns"], version=env["v"])

    @staticmethod
    def _unpacked(payload: bytes) -> dict[str, Any] | None:
        """The envelope with its body unpacked into a map, or None."""
        try:
            env = msgpack.unpackb(payload, raw=False)
            needed = ("v", "kind", "sender", "seq", "t_send_ns", "body")
            if not isinstance(env, dict) or not all(k in env for k in needed) \
                    or not isinstance(env["body"], bytes):
                return None
            env["body"] = msgpack.unpackb(env["body"], raw=False)
        except ValueError:
            return None
        return env if isinstance(env["body"], dict) else None

    def nan_filled(self, payload: bytes) -> bytes | None:
        """A captured message with every float of its body NaN or inf (packed vectors
        included), resealed with a digest and a fresh seq: a real sender's math gone bad."""
        env = self._unpacked(payload)
        if env is None:
            return None
        bad = self.rng.choice([math.nan, math.inf, -math.inf])

        def poison(value: Any) -> Any:
            if isinstance(value, float):
                return bad
            if isinstance(value, bytes) and len(value) % 8 == 0 and value:
                return struct.pack(f"<{len(value) // 8}d", *([bad] * (len(value) // 8)))
            if isinstance(value, dict):
                return {k: poison(v) for k, v in value.items()}
            if isinstance(value, list):
                return [poison(v) for v in value]
            return value

        body = poison(env["body"])
        if body == env["body"]:
            return None  # a body without floats (a stop command)
        return self._rejected_only(self._resealed(env | {"body": body,
                                                         "seq": env["seq"] + 1_000}))

    @staticmethod
    def _rejected_only(payload: bytes) -> bytes | None:
        """``payload`` if the codec rejects it, else None. A resealed message that decodes
        (e.g. a deleted field that has a default) is a well-formed forgery, which nothing
        can tell from a real message without a run key: that is not what these attacks
        test, and it would move the receivers' replay windows by design."""
        return payload if isinstance(decode(payload), Rejection) else None

    def wrong_shape(self, payload: bytes) -> bytes | None:
        """A captured message whose body no longer fits its model (a field missing, of the
        wrong type, or a packed vector cut short), resealed with a digest."""
        env = self._unpacked(payload)
        if env is None or not env["body"]:
            return None
        body = dict(env["body"])
        name = self.rng.choice(sorted(body))
        choice = self.rng.randrange(3)
        if choice == 0:
            del body[name]
        elif choice == 1:
            body[name] = {"not": "this"}
        else:
            body[name] = b"\x00" * 7  # not a multiple of 8 bytes, not an int, not a bool
        return self._rejected_only(self._resealed(env | {"body": body,
                                                         "seq": env["seq"] + 2_000}))

    def random_payload(self) -> tuple[bytes, str]:
        choice = self.rng.randrange(4)
        if choice == 0:
            return self.rng.randbytes(self.rng.randrange(0, 300)), "random_bytes"
        if choice == 1:
            nested: object = 1
            for _ in range(40):
                nested = [nested]
            return msgpack.packb(nested), "deep_nesting"
        if choice == 2:
            return msgpack.packb({"v": codec.VERSION,
                                  "kind": self.rng.choice(["tick", "ctl", 7]),
                                  "sender": "robot/99", "seq": -1, "t_send_ns": 0,
                                  "body": {}, "mac": b"\x00"}, use_bin_type=True), "bad_envelope"
        return msgpack.packb(self.rng.random()), "not_a_map"
