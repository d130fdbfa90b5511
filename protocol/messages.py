"""Frozen pydantic v2 models of every message body on the wire.

Float vectors are ``PackedFloats``: in Python a tuple of floats, on the wire little-endian
float64 bytes (lossless, 8 bytes a value, no per-element msgpack tags). A model's ``KIND`` is
the envelope's ``kind`` field.
"""

from __future__ import annotations

import struct
from typing import Annotated, Any, ClassVar, Literal, get_args

import numpy as np
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, PlainSerializer

from protocol.arrays import FloatArray


def _unpack_floats(value: Any) -> Any:
    if isinstance(value, bytes | bytearray | memoryview):
        raw = bytes(value)
        if len(raw) % 8:
            raise ValueError(f"packed float64 array has {len(raw)} bytes, not a multiple of 8")
        return struct.unpack(f"<{len(raw) // 8}d", raw)
    if isinstance(value, np.ndarray):
        return tuple(float(x) for x in value.ravel())
    return value


def _pack_floats(value: tuple[float, ...]) -> bytes:
    return struct.pack(f"<{len(value)}d", *value)


PackedFloats = Annotated[
    tuple[float, ...],
    BeforeValidator(_unpack_floats),
    PlainSerializer(_pack_floats, return_type=bytes, when_used="always"),
]


def pack(array: FloatArray | list[float] | tuple[float, ...]) -> tuple[float, ...]:
    """A float vector (any shape, flattened row-major) as a message field value."""
    return tuple(float(x) for x in np.asarray(array, dtype=np.float64).ravel())


class Message(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    KIND: ClassVar[str] = ""


class Tick(Message):
    """The sim's clock: step ``step`` at sim time ``t_s`` with every robot's state.

    ``p`` and ``v`` are (n_robots, dim) flattened row-major (m, m/s). ``u_applied`` is the
    control (m/s^2) the sim applied over the step that led here (empty on step 0), which can
    differ from a robot's committed control when it arrived late or not at all.
    ``age_bound_s``: how stale (s) the sim lets the state of this tick be by the time a control
    computed from it is applied (0 in lock-step); every robot inflates its barrier distances by
    the same dynamic margin from it. ``final``: the run is over, this is the last state.
    """

    KIND: ClassVar[str] = "tick"
    step: int = Field(ge=0)
    t_s: float
    n_robots: int = Field(ge=1)
    dim: Literal[2, 3]
    p: PackedFloats
    v: PackedFloats
    u_applied: PackedFloats = ()
    age_bound_s: float = Field(default=0.0, ge=0)
    final: bool = False

    def positions(self) -> FloatArray:
        return np.asarray(self.p, dtype=np.float64).reshape(self.n_robots, self.dim)

    def velocities(self) -> FloatArray:
        return np.asarray(self.v, dtype=np.float64).reshape(self.n_robots, self.dim)


class RobotState(Message):
    """One robot's state (m, m/s) at ``step``."""

    KIND: ClassVar[str] = "state"
    step: int = Field(ge=0)
    t_s: float
    robot: int = Field(ge=0)
    p: PackedFloats
    v: PackedFloats


class ShareRound(Message):
    """One ADMM round's share values from ``src`` to ``dst`` (``agent.admm``).

    ``history`` holds the sender's values ``t + w`` (share plus scaled dual) of the last few
    rounds, newest last, as ``(round, values)``, so one lost message loses no round;
    ``values`` follows the canonical row order of the pair (collision row
    first, then the formation row if the pair has one). ``ack`` is the one round of ``dst``'s
    values ``src`` holds last (-1: none). ``converged[r]`` says row ``r`` had both residuals
    below tolerance at the sender after the round before ``history[-1]``; ``settled`` says that
    of every row the sender has, with every neighbour. ``done``: the sender has stopped its
    rounds for this step and will send no more (this message repeats its last values).
    """

    KIND: ClassVar[str] = "admm"
    step: int = Field(ge=0)
    src: int = Field(ge=0)
    dst: int = Field(ge=0)
    history: tuple[tuple[int, PackedFloats], ...]
    ack: int = Field(ge=-1)
    converged: tuple[bool, ...]
    settled: bool = False
    done: bool = False

    @property
    def round(self) -> int:
        return self.history[-1][0] if self.history else -1


# What a Control's status can say: the robot's ADMM commit (ok, infeasible) or why it is not
# one (fallback, brake). Defined here once; everyone reads it from here.
ControlStatus = Literal["ok", "infeasible", "fallback", "brake"]
CONTROL_STATUSES: tuple[ControlStatus, ...] = get_args(ControlStatus)


class Control(Message):
    """The control a robot committed for ``step`` (m/s^2), plus its nominal ``u_des``."""

    KIND: ClassVar[str] = "control"
    step: int = Field(ge=0)
    robot: int = Field(ge=0)
    u: PackedFloats
    u_des: PackedFloats
    status: ControlStatus = "ok"


class Telemetry(Message):
    """Per-step diagnostics of one robot. ``waiting``: sent once when the robot stops
    hearing ticks (it then waits for the sim and brakes when ticks come back); ``step`` is
    then the last step it ran."""

    KIND: ClassVar[str] = "telemetry"
    step: int = Field(ge=0)
    robot: int = Field(ge=0)
    rounds: int = Field(ge=0)
    primal_residual_mps2: float = Field(ge=0)
    dual_residual_mps2: float = Field(ge=0)
    solve_time_s: float = Field(ge=0)
    step_time_s: float = Field(ge=0)
    active_collision_rows: int = Field(ge=0)
    infeasible: bool = False
    fallback: bool = False
    messages_sent: int = Field(default=0, ge=0)
    messages_received: int = Field(default=0, ge=0)
    messages_dropped_injected: int = Field(default=0, ge=0)
    messages_rejected: int = Field(default=0, ge=0)
    waiting: bool = False  # no ticks: the sim is gone or silent, the robot waits for it


class Command(Message):
    """An operator command: ``stop``, ``formation`` or ``goal`` with its arguments."""

    KIND: ClassVar[str] = "cmd"
    name: Literal["stop", "formation", "goal"]
    args: dict[str, float | int | str | list[float]] = Field(default_factory=dict)


MESSAGE_TYPES: dict[str, type[Message]] = {
    m.KIND: m for m in (Tick, RobotState, ShareRound, Control, Telemetry, Command)
}
