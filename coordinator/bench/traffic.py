"""Counting a run's payloads per robot from the bench's own Zenoh session."""

from __future__ import annotations

import math
import threading
from typing import Any

import numpy as np
import zenoh

from agent.hearing import Hearing
from coordinator.bench.results import Traffic
from protocol import keys
from protocol.arrays import FloatArray
from protocol.codec import Rejection, decode
from protocol.messages import RobotState


class TrafficCounter:
    """Counts payloads and payload bytes per robot on the Zenoh threads of the bench's own
    session: nothing is decoded or handed over, so the run is not slowed down by it.

    An ADMM bundle's key names its destinations (``robot/<src>/admm/to-<d1>-<d2>-``): the
    router delivers it to each of them once. A key without destinations (``robot/<src>/admm``,
    an older layout) reaches every other robot. A robot's state goes where the run's grid
    sends it (``hearing``, ``agent.hearing``): on ``any`` to every robot, to the sender's
    formation neighbours, and on its cell to every robot subscribed to that cell, which is
    every robot whose own state of the step before wanted it (the state is decoded for that;
    without ``hearing``, to every other robot: the layout before the grid). Each robot gets
    its own sensor sample of a tick (``sim/sensor/<i>``). "Delivered" follows the routing.
    Counting only starts once ``start`` is called and stops at ``stop``.
    """

    def __init__(self, n_robots: int, hearing: Hearing | None = None) -> None:
        n = n_robots
        self.n = n
        self.hearing = hearing
        # Per state seen (with ``hearing``): (src, step, cell chunk, bytes), and each robot's
        # own states by step, for whom its cells reached.
        self._states: list[tuple[int, int, str, int]] = []
        self._own: dict[tuple[int, int], tuple[tuple[float, ...], tuple[float, ...]]] = {}
        self._lock = threading.Lock()
        self._on = False
        self.admm_out = np.zeros((n, 2))  # msgs, bytes published by robot i
        self.admm_to = np.zeros((n, 2))  # msgs, bytes addressed (by key) to robot i
        self.admm_unaddressed = np.zeros((n, 2))  # published without a destination in the key
        self.other_out = np.zeros((n, 2))  # states, controls and telemetry
        self.states_out = np.zeros((n, 2))  # msgs, bytes of robot i's states (to every robot)
        self.ticks = np.zeros(2)
        self.sensor = np.zeros((n, 2))  # msgs, bytes of robot i's sensor samples

    def start(self) -> None:
        with self._lock:
            self._on = True

    def stop(self) -> None:
        with self._lock:
            self._on = False

    def _add(self, table: FloatArray, row: int, size: int) -> None:
        with self._lock:
            if self._on and 0 <= row < self.n:
                table[row, 0] += 1
                table[row, 1] += size

    def count_robot_key(self, tail: str, size: int, payload: bytes | None = None) -> None:
        """One payload of ``size`` bytes on ``robot/<i>/<leaf>[/<dsts or cell>]`` (the key
        below the run's root); a state's ``payload``, for the grid's routing."""
        parts = tail.split("/")
        if len(parts) < 3 or parts[0] != "robot" or not parts[1].isdigit():
            return
        src = int(parts[1])
        if parts[2] == "admm":
            self._add(self.admm_out, src, size)
            dsts = keys.admm_destinations(parts[3]) if len(parts) == 4 else None
            if dsts is None:
                self._add(self.admm_unaddressed, src, size)
            for dst in dsts or ():
                self._add(self.admm_to, dst, size)
        else:
            self._add(self.other_out, src, size)
            if parts[2] == "state":
                self._add(self.states_out, src, size)
                if self.hearing is not None and payload is not None and len(parts) == 4:
                    self._note_state(src, parts[3], size, payload)

    def _note_state(self, src: int, chunk: str, size: int, payload: bytes) -> None:
        env = decode(payload, expect_kind=RobotState.KIND)
        if isinstance(env, Rejection) or not isinstance(env.body, RobotState) \
                or env.body.robot != src:
            return
        state = env.body
        with self._lock:
            self._own[(src, state.step)] = (state.p, state.v)
            if self._on:
                self._states.append((src, state.step, chunk, size))

    def _states_in(self) -> FloatArray:
        """(n, 2): states and their bytes the router delivered to each robot (with the grid;
        call with the lock held)."""
        grid = self.hearing
        assert grid is not None
        out = np.zeros((self.n, 2))
        wanted: dict[tuple[int, int], frozenset[str]] = {}
        for src, step, chunk, size in self._states:
            for dst in range(self.n):
                if dst == src:
                    continue
                if chunk != keys.STATE_ANY and src not in grid.formation[dst]:
                    cells = wanted.get((dst, step))
                    if cells is None:
                        own = self._own.get((dst, step - 1))
                        cells = frozenset() if own is None else frozenset(
                            keys.state_cell(c) for c in grid.wanted(*own))
                        wanted[(dst, step)] = cells
                    if chunk not in cells:
                        continue
                out[dst, 0] += 1
                out[dst, 1] += size
        return out

    def count_sensor_key(self, key: str, size: int) -> None:
        """One sensor sample of ``size`` bytes on ``sim/sensor/<i>``."""
        robot = key.rsplit("/", 1)[-1]
        if robot.isdigit():
            self._add(self.sensor, int(robot), size)

    def declare(self, session: zenoh.Session, run: str) -> list[Any]:
        root = keys.run_root(run)

        def on_robot(sample: zenoh.Sample) -> None:
            tail = str(sample.key_expr)[len(root) + 1:]
            state = self.hearing is not None and "/state/" in tail
            self.count_robot_key(tail, len(sample.payload),
                                 sample.payload.to_bytes() if state else None)

        def on_tick(sample: zenoh.Sample) -> None:
            with self._lock:
                if self._on:
                    self.ticks[0] += 1
                    self.ticks[1] += len(sample.payload)

        def on_sensor(sample: zenoh.Sample) -> None:
            self.count_sensor_key(str(sample.key_expr), len(sample.payload))

        return [session.declare_subscriber(f"{root}/robot/**", on_robot),
                session.declare_subscriber(keys.sim_tick(run), on_tick),
                session.declare_subscriber(keys.sim_sensor(run, 0).rsplit("/", 1)[0] + "/*",
                                           on_sensor)]

    def per_robot(self, steps: int) -> Traffic:
        """Median over robots, per step."""
        if steps <= 0:
            nan = math.nan
            return Traffic(nan, nan, nan, nan, nan, nan, nan)
        with self._lock:
            unaddressed = self.admm_unaddressed.sum(axis=0)
            # Without a destination in the key the router delivers every other robot's
            # ADMM payloads to each robot (its subscriber then drops the ones not for it).
            admm_in = self.admm_to + (unaddressed[None, :] - self.admm_unaddressed)
            msgs_out = self.admm_out[:, 0] + self.other_out[:, 0]
            bytes_out = self.admm_out[:, 1] + self.other_out[:, 1]
            states_in = self.states_out.sum(axis=0)[None, :] - self.states_out \
                if self.hearing is None else self._states_in()
            msgs_in = admm_in[:, 0] + self.sensor[:, 0] + states_in[:, 0]
            bytes_in = admm_in[:, 1] + self.sensor[:, 1] + states_in[:, 1]
            return Traffic(
                msgs_out=float(np.median(msgs_out)) / steps,
                msgs_in=float(np.median(msgs_in)) / steps,
                bytes_out=float(np.median(bytes_out)) / steps,
                bytes_in=float(np.median(bytes_in)) / steps,
                admm_msgs_out=float(np.median(self.admm_out[:, 0])) / steps,
                admm_bytes_out=float(np.median(self.admm_out[:, 1])) / steps,
                states_in=float(np.median(states_in[:, 0])) / steps,
            )
