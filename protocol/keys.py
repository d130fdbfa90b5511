"""Zenoh key expressions: one function per key, all under ``safeform/@v1/<run>/``.

Keys are built here and nowhere else, so a process can only talk about another robot through
these functions and a rename is one edit.
"""

from __future__ import annotations

import re

PREFIX = "safeform/@v1"
_RUN_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


def check_run_id(run: str) -> str:
    """Validate a run id: letters, digits, '-' and '_' only (no Zenoh wildcards or '/')."""
    if not _RUN_ID.match(run):
        raise ValueError(f"run id {run!r} must match {_RUN_ID.pattern}")
    return run


def run_root(run: str) -> str:
    return f"{PREFIX}/{check_run_id(run)}"


def robot_state(run: str, robot: int) -> str:
    return f"{run_root(run)}/robot/{robot}/state"


def robot_admm(run: str, robot: int) -> str:
    """ADMM messages *sent by* ``robot`` (all its neighbours subscribe)."""
    return f"{run_root(run)}/robot/{robot}/admm"


def robot_control(run: str, robot: int) -> str:
    return f"{run_root(run)}/robot/{robot}/control"


def robot_telemetry(run: str, robot: int) -> str:
    return f"{run_root(run)}/robot/{robot}/telemetry"


def all_robots(run: str, leaf: str) -> str:
    """Wildcard over every robot's ``leaf`` (state, admm, control, telemetry)."""
    return f"{run_root(run)}/robot/*/{leaf}"


def sim_tick(run: str) -> str:
    return f"{run_root(run)}/sim/tick"


def command(run: str, name: str) -> str:
    return f"{run_root(run)}/cmd/{name}"


def all_commands(run: str) -> str:
    return f"{run_root(run)}/cmd/*"


def alive(run: str, role: str, ident: int | str) -> str:
    """Liveliness token key for one process (role: robot, sim, coordinator)."""
    return f"{run_root(run)}/@alive/{role}/{ident}"


def all_alive(run: str) -> str:
    return f"{run_root(run)}/@alive/**"


def parse_alive(key: str) -> tuple[str, str] | None:
    """``(role, id)`` of a liveliness key, or None if it is not one."""
    parts = key.split("/")
    if len(parts) >= 2 and "@alive" in parts:
        k = parts.index("@alive")
        if len(parts) == k + 3:
            return parts[k + 1], parts[k + 2]
    return None
