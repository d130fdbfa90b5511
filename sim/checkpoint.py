"""The sim's checkpoint: everything a restarted sim needs to go on from the last tick it
published (``python -m sim ... --resume FILE``).

Written at every tick, before the tick goes out, so the file always holds a tick at least as
new as any the robots saw. JSON: floats are written by ``repr`` and read back exactly, so a
resumed run starts from the very state the crashed sim held. ``to_json`` / ``from_json`` are
pure; ``write_atomic`` replaces the file in one rename, so a sim killed mid-write leaves the
previous checkpoint, never half of one.

What is kept: the run, the step and its time, the states (m, m/s), the accelerations latched
for the step that starts at this tick (real time) and the ones applied over the previous step
(the tick's ``u_applied``), each robot's source step of its latched control, and the message
counters so the resumed sim's totals continue the crashed one's.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np

from protocol.arrays import FloatArray

FORMAT_VERSION: Final = 1


class CheckpointError(ValueError):
    """A checkpoint that cannot be read or does not fit the scenario."""


@dataclass(frozen=True)
class Checkpoint:
    run: str
    scenario: str
    mode: str
    step: int
    t_s: float
    p_m: FloatArray  # (N, dim)
    v_mps: FloatArray  # (N, dim)
    u_latched_mps2: FloatArray  # (N, dim): in effect over [t_step, t_step + dt) (real time)
    u_applied_mps2: FloatArray | None  # (N, dim): over the step before; None at step 0
    source_step: tuple[int, ...]  # per robot, the step of its latched control (-1: none)
    counters: dict[str, int] = field(default_factory=dict)
    braked: tuple[int, ...] = ()  # the robots braked over the step before (its tick's)

    def fits(self, n_robots: int, dim: int) -> bool:
        shape = (n_robots, dim)
        return (self.p_m.shape == shape and self.v_mps.shape == shape
                and self.u_latched_mps2.shape == shape
                and (self.u_applied_mps2 is None or self.u_applied_mps2.shape == shape)
                and len(self.source_step) == n_robots
                and all(0 <= r < n_robots for r in self.braked))


def to_json(cp: Checkpoint) -> str:
    data: dict[str, Any] = {
        "format_version": FORMAT_VERSION, "run": cp.run, "scenario": cp.scenario,
        "mode": cp.mode, "step": cp.step, "t_s": cp.t_s, "p_m": cp.p_m.tolist(),
        "v_mps": cp.v_mps.tolist(), "u_latched_mps2": cp.u_latched_mps2.tolist(),
        "u_applied_mps2": None if cp.u_applied_mps2 is None else cp.u_applied_mps2.tolist(),
        "source_step": list(cp.source_step), "counters": dict(cp.counters),
        "braked": list(cp.braked),
    }
    return json.dumps(data, allow_nan=False) + "\n"


def _array(value: Any, name: str) -> FloatArray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise CheckpointError(f"checkpoint field {name!r} is not a number array") from None
    if arr.ndim != 2 or not np.all(np.isfinite(arr)):
        raise CheckpointError(f"checkpoint field {name!r} is not a finite (N, dim) array")
    return arr


def from_json(text: str) -> Checkpoint:
    """Parse a checkpoint (raises CheckpointError)."""
    try:
        data = json.loads(text)
    except ValueError as err:
        raise CheckpointError(f"checkpoint is not JSON: {err}") from None
    if not isinstance(data, dict) or data.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"not a format-{FORMAT_VERSION} checkpoint")
    try:
        applied = data["u_applied_mps2"]
        step, t_s = data["step"], data["t_s"]
        if not isinstance(step, int) or step < 0 or not isinstance(t_s, int | float):
            raise CheckpointError("checkpoint step / t_s are not a step and a time")
        counters = data.get("counters", {})
        return Checkpoint(
            run=str(data["run"]), scenario=str(data["scenario"]), mode=str(data["mode"]),
            step=step, t_s=float(t_s), p_m=_array(data["p_m"], "p_m"),
            v_mps=_array(data["v_mps"], "v_mps"),
            u_latched_mps2=_array(data["u_latched_mps2"], "u_latched_mps2"),
            u_applied_mps2=None if applied is None else _array(applied, "u_applied_mps2"),
            source_step=tuple(int(s) for s in data["source_step"]),
            counters={str(k): int(v) for k, v in counters.items()},
            # Absent from a checkpoint written before ticks named them: none known.
            braked=tuple(int(r) for r in data.get("braked", [])),
        )
    except (KeyError, TypeError, ValueError) as err:
        if isinstance(err, CheckpointError):
            raise
        raise CheckpointError(f"checkpoint is incomplete: {type(err).__name__}: {err}") from None


def write_atomic(path: Path, text: str) -> None:
    """Replace ``path`` with ``text`` in one rename (readers see the old or the new file)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def read(path: Path) -> Checkpoint:
    try:
        text = path.read_text()
    except OSError as err:
        raise CheckpointError(f"cannot read checkpoint {path}: {err}") from None
    return from_json(text)
