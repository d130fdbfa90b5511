"""Zenoh key expressions: one function per key, all under ``safeform/v1/<run>/``.

Keys are built here and nowhere else, so a process can only talk about another robot through
these functions and a rename is one edit.

The version chunk is ``v1``, not ``@v1``: in Zenoh 1.x a chunk that starts with ``@`` is
verbatim and no wildcard matches it, so ``safeform/**`` saw nothing of a run. With ``v1`` the
ways a user subscribes with Zenoh's own tools all work: ``safeform/**`` (every run),
``safeform/v1/<run>/**`` (one run), ``safeform/v1/*/sim/tick`` (every run's ticks),
``safeform/v1/<run>/robot/*/state/*`` (every robot's states: a state's last chunk is the grid
cell it was published in, ``robot_state``). Liveliness
tokens stay under verbatim chunks, ``@alive`` (``alive``: a process is up) and ``@near``
(``presence``: the grid cell a robot is in): a liveliness subscriber names them
(``safeform/v1/<run>/@alive/**``), so data subscribers on ``**`` never see tokens.
"""

from __future__ import annotations

import functools
import re
from collections.abc import Iterable

PREFIX = "safeform/v1"
_RUN_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
_STATE_CELL = re.compile(r"^(any|c(0|-?[1-9][0-9]*)(_(0|-?[1-9][0-9]*))*)$")


def check_run_id(run: str) -> str:
    """Validate a run id: letters, digits, '-' and '_' only (no Zenoh wildcards or '/')."""
    if not _RUN_ID.match(run):
        raise ValueError(f"run id {run!r} must match {_RUN_ID.pattern}")
    return run


@functools.lru_cache(maxsize=64)
def run_root(run: str) -> str:
    # Cached: receivers rebuild or parse keys for every message, and the regex check of the
    # run id was a visible share of each ADMM message's handling (a failed check raises, and
    # lru_cache stores no exceptions, so a bad id is still refused every time).
    return f"{PREFIX}/{check_run_id(run)}"


STATE_ANY = "any"  # the cell chunk of a state heard by every robot (``agent.hearing``)


def state_cell(cell: tuple[int, ...] | None) -> str:
    """The chunk naming a grid cell (``c3_-2``, ``c0_1_4`` in 3D), or ``any`` (None)."""
    return STATE_ANY if cell is None else "c" + "_".join(str(int(c)) for c in cell)


def robot_state(run: str, robot: int, cell: tuple[int, ...] | None = None) -> str:
    """Robot ``robot``'s state, published on the chunk of the grid cell it is in
    (``state_cell``; None: ``any``, heard by every robot). The robot's id stays in the key, so
    only it may publish there (``owners_of``)."""
    return f"{robot_state_root(run, robot)}/{state_cell(cell)}"


def robot_state_root(run: str, robot: int) -> str:
    return f"{run_root(run)}/robot/{robot}/state"


def states_of(run: str, robot: int) -> str:
    """Every state of one robot, in whatever cell (a formation neighbour's: heard anywhere)."""
    return f"{robot_state_root(run, robot)}/*"


def states_in(run: str, cell: tuple[int, ...] | None) -> str:
    """Every robot's states published on one cell (None: on ``any``)."""
    return f"{run_root(run)}/robot/*/state/{state_cell(cell)}"


def robot_admm(run: str, robot: int) -> str:
    """Root of the ADMM messages *sent by* ``robot``; each goes to ``robot_admm_to``."""
    return f"{run_root(run)}/robot/{robot}/admm"


def robot_admm_to(run: str, src: int, dsts: Iterable[int]) -> str:
    """The key of one ``ShareBundle`` from ``src`` to every robot in ``dsts``: one chunk
    ``to-<d1>-<d2>-...-`` (ascending), so a single put reaches exactly those robots, each
    subscribed with ``admm_inbox``. One key per destination cost a put per partner per round;
    one key per sender delivered every bundle to every robot, O(N) per robot."""
    targets = sorted(set(dsts))
    if not targets:
        raise ValueError("an ADMM key names at least one destination")
    return f"{robot_admm(run, src)}/to-{'-'.join(str(d) for d in targets)}-"


def admm_inbox(run: str, dst: int) -> str:
    """Every ADMM bundle that names ``dst`` among its destinations (``$*`` matches within one
    chunk: ``to$*-3-$*`` matches ``to-3-`` and ``to-1-3-4-``, not ``to-13-``)."""
    return f"{run_root(run)}/robot/*/admm/to$*-{dst}-$*"


# Parsed keys are cached: a receiver parses the key of every sample, and a run's keys repeat
# (bounded, so a flood of made-up keys cannot grow it).
_PARSED_KEYS_CACHED = 4096


@functools.lru_cache(maxsize=_PARSED_KEYS_CACHED)
def admm_destinations(key: str) -> tuple[int, ...] | None:
    """The destinations a ``robot_admm_to`` key names, or None if it names none properly."""
    chunk = key.rsplit("/", 1)[-1]
    if not (chunk.startswith("to-") and chunk.endswith("-")) or len(chunk) < 5:
        return None
    parts = chunk[3:-1].split("-")
    if not all(x.isdigit() and x == str(int(x)) for x in parts):
        return None
    dsts = tuple(int(x) for x in parts)
    return dsts if list(dsts) == sorted(set(dsts)) else None


def robot_control(run: str, robot: int) -> str:
    return f"{run_root(run)}/robot/{robot}/control"


def robot_telemetry(run: str, robot: int) -> str:
    return f"{run_root(run)}/robot/{robot}/telemetry"


def all_robots(run: str, leaf: str) -> str:
    """Wildcard over every robot's ``leaf`` (state, admm, control, telemetry); for ``admm``
    over any destinations too (see ``robot_admm_to``), for ``state`` over every cell."""
    tail = "/*" if leaf in ("admm", "state") else ""  # any destinations, any cell
    return f"{run_root(run)}/robot/*/{leaf}{tail}"


def sim_tick(run: str) -> str:
    """The full tick (every robot's state): the coordinator and recorders read it."""
    return f"{run_root(run)}/sim/tick"


def sim_sensor(run: str, robot: int) -> str:
    """Robot ``robot``'s sensor samples: its own state every step (``Tick.sensor_sample``)."""
    return f"{run_root(run)}/sim/sensor/{robot}"


def command(run: str, name: str) -> str:
    return f"{run_root(run)}/cmd/{name}"


def all_commands(run: str) -> str:
    return f"{run_root(run)}/cmd/*"


def alive(run: str, role: str, ident: int | str) -> str:
    """Liveliness token key for one process (role: robot, sim, coordinator)."""
    return f"{run_root(run)}/@alive/{role}/{ident}"


def all_alive(run: str) -> str:
    return f"{run_root(run)}/@alive/**"


def presence(run: str, robot: int, cell: tuple[int, ...], since_step: int) -> str:
    """Liveliness token key of robot ``robot`` being in grid ``cell`` since its step
    ``since_step`` (``agent.hearing.PresenceToken``), under the verbatim ``@near`` chunk."""
    return f"{run_root(run)}/@near/{state_cell(cell)}/{robot}/{since_step}"


def all_presence(run: str) -> str:
    return f"{run_root(run)}/@near/**"


_PRESENCE_CELL = re.compile(r"^c(0|-?[1-9][0-9]*)(_(0|-?[1-9][0-9]*))*$")
_COUNT = re.compile(r"^(0|[1-9][0-9]*)$")


def parse_presence(run: str, key: str) -> tuple[int, tuple[int, ...], int] | None:
    """``(robot, cell, since_step)`` of a ``presence`` key of ``run``, or None if it is not
    one."""
    root = run_root(run) + "/@near/"
    if not key.startswith(root):
        return None
    parts = key[len(root):].split("/")
    if len(parts) != 3 or not _PRESENCE_CELL.match(parts[0]) \
            or not _COUNT.match(parts[1]) or not _COUNT.match(parts[2]):
        return None
    cell = tuple(int(c) for c in parts[0][1:].split("_"))
    return int(parts[1]), cell, int(parts[2])


def parse_alive(key: str) -> tuple[str, str] | None:
    """``(role, id)`` of a liveliness key, or None if it is not one."""
    parts = key.split("/")
    if len(parts) >= 2 and "@alive" in parts:
        k = parts.index("@alive")
        if len(parts) == k + 3:
            return parts[k + 1], parts[k + 2]
    return None


@functools.lru_cache(maxsize=_PARSED_KEYS_CACHED)
def parse_robot_key(run: str, key: str) -> tuple[int, str] | None:
    """``(robot, leaf)`` of a key built by ``robot_<leaf>(run, robot)``, or None."""
    root = run_root(run) + "/robot/"
    if not key.startswith(root):
        return None
    parts = key[len(root):].split("/")
    if len(parts) == 3 and parts[1] == "admm" and admm_destinations(parts[2]) is not None:
        parts = parts[:2]  # robot_admm_to: the sender owns it, whatever the destinations
    elif len(parts) == 3 and parts[1] == "state" and _STATE_CELL.match(parts[2]):
        parts = parts[:2]  # robot_state: the sender owns it, whatever the cell
    if len(parts) != 2 or not parts[0].isdigit() or parts[0] != str(int(parts[0])):
        return None
    return int(parts[0]), parts[1]


COMMAND_SENDERS = ("coordinator", "operator")  # the launcher, and ``safeform cmd``


def owners_of(run: str, key: str) -> tuple[str, ...]:
    """The senders allowed to publish on ``key`` (a robot publishes under its own keys only,
    the sim its ticks, the coordinator and the operator commands); empty for a key outside
    the run's layout. Receivers compare them with the envelope's ``sender``: a message that
    came on someone else's key is rejected, whatever its mac."""
    robot = parse_robot_key(run, key)
    if robot is not None:
        return (f"robot/{robot[0]}",)
    if key == sim_tick(run) or key.startswith(run_root(run) + "/sim/sensor/"):
        return ("sim",)
    if key.startswith(run_root(run) + "/cmd/") and key.count("/") == run_root(run).count("/") + 2:
        return COMMAND_SENDERS
    return ()
