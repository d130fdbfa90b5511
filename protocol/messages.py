"""Frozen pydantic v2 models of every message body on the wire.

Float vectors are ``PackedFloats``: in Python a tuple of floats, on the wire little-endian
float64 bytes (lossless, 8 bytes a value, no per-element msgpack tags). A model's ``KIND`` is
the envelope's ``kind`` field.
"""

from __future__ import annotations

import struct
from typing import Annotated, Any, ClassVar, Literal, TypeVar, get_args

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


_M = TypeVar("_M", bound=BaseModel)
_set_attr = object.__setattr__
_new = object.__new__  # what ``model.__new__`` is for a pydantic model, without the lookup


def trusted(model: type[_M], values: dict[str, Any],
            extra: dict[str, Any] | None = None) -> _M:
    """An instance of ``model`` from ``values``: every field, in field order, each already of
    its field's exact type (the machine's own output, or a body ``protocol.fastbody`` has
    checked). What pydantic's ``model_construct`` leaves behind (``extra``: what it keeps of
    extra input, an empty dict for a model that allows extra, else None), without its
    per-field loop: on the hot path, where a round builds one of these per partner, that loop
    cost several times the rest of the construction. The one place that knows how a pydantic
    model is laid out; ``tests/unit/protocol/test_trusted.py`` holds it equal to validation."""
    instance = _new(model)
    _set_attr(instance, "__dict__", values)
    _set_attr(instance, "__pydantic_fields_set__", set(values))
    _set_attr(instance, "__pydantic_extra__", extra)
    _set_attr(instance, "__pydantic_private__", None)
    return instance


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
    """The sim's clock: step ``step`` at sim time ``t_s`` with robots' states.

    ``p`` and ``v`` are flattened row-major (m, m/s). ``u_applied`` is the control (m/s^2) the
    sim applied over the step that led here (empty on step 0), which can differ from a robot's
    committed control when it arrived late or not at all. ``age_bound_s``: how stale (s) the
    sim lets a state of this tick be by the time a control computed from it is applied (0 in
    lock-step); every robot inflates its barrier distances by the dynamic margin of it.
    ``final``: the run is over, this is the last state. ``braked``: the robots the sim gave
    its braking control over the step that led here, for want of a control of their own
    (lost, missing, refused, or none in effect within the age cap: ``sim.latch``), in
    increasing order; empty in a sensor sample.

    Two forms. The *full tick* (``view_of`` = -1, on ``keys.sim_tick``) holds every robot's
    state, for the coordinator's record. A *sensor sample* (``view_of`` = i, on
    ``keys.sim_sensor``) is what robot ``i``'s own sensors measure: ``robots`` = ``(i,)``,
    ``p`` and ``v`` its own state, ``u_applied`` empty. A robot learns the other robots' states
    from the robots themselves (``RobotState``), never from the sim. ``positions()`` and
    ``velocities()`` are (n_robots, dim) either way, NaN for a robot a sample does not hold.
    A robot with a sensing range gets what its sensor detects of the obstacles in its sample
    (``protocol.sensing``): ``seen`` the obstacles' indices, ``seen_p`` and ``seen_v`` their
    centres and velocities (flat, ``dim`` each); empty for a robot without a range.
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
    view_of: int = Field(default=-1, ge=-1)
    robots: tuple[int, ...] = ()
    seen: tuple[int, ...] = ()
    seen_p: PackedFloats = ()
    seen_v: PackedFloats = ()
    braked: tuple[int, ...] = Field(default=(), max_length=1024)

    @property
    def is_view(self) -> bool:
        return self.view_of >= 0

    def positions(self) -> FloatArray:
        return self._per_robot(self.p)

    def velocities(self) -> FloatArray:
        return self._per_robot(self.v)

    def sensor_sample(self, robot: int,
                      sighted: tuple[tuple[int, ...], FloatArray, FloatArray] | None = None
                      ) -> Tick:
        """Robot ``robot``'s sensor sample of this full tick: its own state, and ``sighted``
        (``protocol.sensing.sightings``: the obstacles it detects, their centres and
        velocities) when it has a sensing range."""
        sl = slice(robot * self.dim, (robot + 1) * self.dim)
        seen: tuple[int, ...] = ()
        seen_p: tuple[float, ...] = ()
        seen_v: tuple[float, ...] = ()
        if sighted is not None:
            seen = tuple(int(k) for k in sighted[0])
            seen_p = tuple(float(x) for x in np.ravel(sighted[1]))
            seen_v = tuple(float(x) for x in np.ravel(sighted[2]))
        return Tick.model_construct(
            step=self.step, t_s=self.t_s, n_robots=self.n_robots, dim=self.dim,
            p=self.p[sl], v=self.v[sl], u_applied=(), age_bound_s=self.age_bound_s,
            final=self.final, view_of=robot, robots=(robot,), seen=seen, seen_p=seen_p,
            seen_v=seen_v)

    def sightings(self) -> dict[int, tuple[FloatArray, FloatArray]]:
        """What the sample's sensor detected: obstacle index -> (centre, velocity)."""
        p = np.asarray(self.seen_p, dtype=np.float64).reshape(-1, self.dim)
        v = np.asarray(self.seen_v, dtype=np.float64).reshape(-1, self.dim)
        return {k: (p[m], v[m]) for m, k in enumerate(self.seen)}

    def _per_robot(self, flat: tuple[float, ...]) -> FloatArray:
        values = np.asarray(flat, dtype=np.float64)
        if not self.is_view:
            return values.reshape(self.n_robots, self.dim)
        full = np.full((self.n_robots, self.dim), np.nan)
        full[list(self.robots)] = values.reshape(len(self.robots), self.dim)
        return full


class RobotState(Message):
    """One robot's own state (m, m/s) as its sensor sample of ``step`` measured it, sent to
    the robots that may need it (``keys.robot_state``); a receiver keeps the freshest one of
    every robot and plans with it at its age."""

    KIND: ClassVar[str] = "state"
    step: int = Field(ge=0)
    t_s: float
    robot: int = Field(ge=0)
    p: PackedFloats
    v: PackedFloats
    # The robots the sender brakes for because it cannot hear them (``agent.step``): each
    # one named brakes too, so that a robot nobody near it hears is never left driving.
    unheard: tuple[int, ...] = Field(default=(), max_length=1024)


class ShareEntry(BaseModel):
    """One ADMM round's share values for robot ``dst``: an entry of a ``ShareBundle`` (the
    bundle holds the step and the sender; ``ShareRound`` is the same with them)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    dst: int = Field(ge=0)
    history: tuple[tuple[int, PackedFloats], ...]
    ack: int = Field(ge=-1)
    ack_step: int = Field(default=-1, ge=-1)
    converged: tuple[bool, ...]
    settled: bool = False
    done: bool = False
    stamps: tuple[int, int] = (-1, -1)
    holds: tuple[int, ...] = Field(default=(), max_length=16)
    age_s: float = Field(default=0.0, ge=0.0)
    since: int = Field(default=0, ge=0)

    @property
    def round(self) -> int:
        return self.history[-1][0] if self.history else -1


class ShareRound(ShareEntry):
    """One ADMM round's share values from ``src`` to ``dst`` (``agent.admm``): the unit the
    ADMM machine sends and takes. On the wire a robot sends all of a round's ``ShareRound``
    in one ``ShareBundle``.

    ``history`` holds the sender's values ``t + w`` (share plus scaled dual) of the last few
    rounds, newest last, as ``(round, values)``, so one lost message loses no round;
    ``values`` follows the canonical row order of the pair (collision row
    first, then the formation row if the pair has one). ``ack`` is the one round of ``dst``'s
    values ``src`` holds last (-1: none), of step ``ack_step`` (-1: this step; an earlier step
when ``src`` computed nothing of this one since: rounds whose values arrived a step or more
late). ``converged[r]`` says row ``r`` had both residuals
    below tolerance at the sender after the round before ``history[-1]`` (in round 0: that the
    row's share sits at the warm start); ``settled`` says that
    of every row the sender has, with every neighbour. ``done``: the sender has stopped its
    rounds for this step and will send no more (this message repeats its last values).
    ``stamps``: the steps of the two robots' states (lower id first) the sender built the
    pair's rows from: the ends trade a pair's rows when they report the same stamps and the
    same rows (``agent.admm``). ``holds``: the steps of ``dst``'s own states the sender holds
    as it sends, so ``dst`` knows which of its states the sender can build the pair's rows from
    at a later step (``agent.admm``: rows agreed ahead). ``age_s``: the age (s) the sender's
    rows of the pair were built for (the sample's age bound plus the states' age): the ends
    trade rows only when it is the same too. ``since``: the first step of the sender's ADMM
    machine (a robot that lost the sim, or a restarted one, starts a fresh one): the rounds of
    earlier steps a receiver keeps of the sender are only good while it is the same (a
    withdrawal, which carries no rounds, says 0: no later than any).
    """

    step: int = Field(ge=0)
    src: int = Field(ge=0)


_ENTRY_FIELDS = tuple(ShareEntry.model_fields)  # what a bundle entry and a round share
# A round's fields are an entry's, in the same order, then these.
_ROUND_ONLY = tuple(name for name in ShareRound.model_fields if name not in _ENTRY_FIELDS)
assert tuple(ShareRound.model_fields) == _ENTRY_FIELDS + _ROUND_ONLY


def _entry_values(r: ShareRound) -> dict[str, Any]:
    """``r``'s values as a bundle entry's (field order kept): a copy of its own without the
    fields only a round has, cheaper than a lookup per field on the hot path."""
    values = r.__dict__.copy()
    for name in _ROUND_ONLY:
        del values[name]
    return values


class ShareBundle(Message):
    """Everything robot ``src`` sends its partners at one moment of step ``step``: one
    publication per round instead of one per partner (``keys.robot_admm_to`` names every
    destination, so each partner gets it once and reads its own entries). ``entries`` are in
    the order the sender produced them; a destination may appear more than once (a round and
    the next, when both came out of one event), and a receiver takes its entries in order.

    ``state_step``, ``p``, ``v``: the sender's own latest measured state (its sensor sample of
    ``state_step``; -1 and empty: none), repeated in every bundle, so a lost ``RobotState``
    costs a partner nothing once any bundle of the step reaches it.
    """

    KIND: ClassVar[str] = "admm"
    step: int = Field(ge=0)
    src: int = Field(ge=0)
    entries: tuple[ShareEntry, ...] = Field(min_length=1)
    state_step: int = Field(default=-1, ge=-1)
    p: PackedFloats = ()
    v: PackedFloats = ()

    @staticmethod
    def of(rounds: list[ShareRound], state: RobotState | None = None) -> ShareBundle:
        """The bundle of ``rounds`` (all of one step and one sender, at least one), with the
        sender's own ``state`` when given."""
        step, src = rounds[0].step, rounds[0].src
        # trusted: the rounds are models already; the hot path builds one bundle per round of
        # every step.
        entries = []
        for r in rounds:
            if r.step != step or r.src != src:
                raise ValueError("a bundle holds rounds of one step and one sender")
            entries.append(trusted(ShareEntry, _entry_values(r)))
        if state is None:
            return trusted(ShareBundle, {"step": step, "src": src, "entries": tuple(entries),
                                         "state_step": -1, "p": (), "v": ()})
        return trusted(ShareBundle, {"step": step, "src": src, "entries": tuple(entries),
                                     "state_step": state.step, "p": state.p, "v": state.v})

    def destinations(self) -> tuple[int, ...]:
        """Every robot an entry is for, ascending, once each."""
        return tuple(sorted({e.dst for e in self.entries}))

    def rounds(self) -> list[ShareRound]:
        """Every entry, in order, as the ADMM machine takes it."""
        return [self._round(e) for e in self.entries]

    def rounds_for(self, robot: int) -> list[ShareRound]:
        """The entries for ``robot``, in order."""
        return [self._round(e) for e in self.entries if e.dst == robot]

    def _round(self, e: ShareEntry) -> ShareRound:
        values = {name: getattr(e, name) for name in _ENTRY_FIELDS}
        values["step"], values["src"] = self.step, self.src
        return trusted(ShareRound, values)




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
    m.KIND: m for m in (Tick, RobotState, ShareBundle, Control, Telemetry, Command)
}
