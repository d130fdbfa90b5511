"""Assertions on a finished run (``coordinator.api.RunResult`` or a ``LoadedRun``), each
failing with one sentence that says what went wrong, where and when:

    pair (2, 4) came within 0.48 m of d_min 0.50 m at step 212 (t 10.60 s)
    robot 3 never returned after its partition at step 60: no control of it after step 59

They read the record (``run.mcap``, what the coordinator received) and the summary, so they
hold for a run of processes and an in-memory one alike.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from coordinator.run.events import LOSS_KINDS, classify_event, event_step
from protocol.dynamics import segment_min_distance

if TYPE_CHECKING:
    from coordinator.api import RunResult
    from coordinator.record.reader import LoadedRun
    from protocol.arrays import FloatArray, IntArray

__all__ = [
    "assert_command_applied",
    "assert_completed",
    "assert_formation_kept",
    "assert_rejoined",
    "assert_reproduces",
    "assert_safe",
]


def _record(run: RunResult | LoadedRun) -> LoadedRun:
    record = getattr(run, "record", None)
    return run if record is None else record  # type: ignore[return-value]


def _summary(run: RunResult | LoadedRun) -> dict[str, Any]:
    return dict(_record(run).summary or {})


def _m(value: float, against: float) -> str:
    """``value`` in metres with as many decimals as it takes to tell it from ``against``."""
    for digits in (2, 3, 4, 6):
        if f"{value:.{digits}f}" != f"{against:.{digits}f}":
            return f"{value:.{digits}f}"
    return f"{value:.6g}"


def assert_completed(run: RunResult | LoadedRun) -> None:
    """The run reached its final tick."""
    record = _record(run)
    summary = _summary(run)
    exit_reason = summary.get("exit", "no summary")
    if exit_reason != "completed":
        last = int(np.flatnonzero(record.tick_received)[-1]) if record.tick_received.any() \
            else -1
        raise AssertionError(f"run {record.run_id} did not complete: {exit_reason} (last "
                             f"tick received: step {last} of {record.scenario.steps})")


def assert_safe(run: RunResult | LoadedRun, *, d_min_m: float | None = None) -> None:
    """No pair of robots came closer than ``d_min_m`` (default: the scenario's) over any
    recorded step (the exact zero-order-hold segment between two ticks, as the summary
    measures it), and no robot touched an obstacle."""
    record = _record(run)
    d_min = record.scenario.safety.d_min_m if d_min_m is None else d_min_m
    dt = record.scenario.dt_s
    n = record.scenario.n_robots
    below: list[int] = []
    for k in range(record.n_ticks):
        p, v = record.p[k], record.v[k]
        u = record.u[k] if k < len(record.u) and np.all(np.isfinite(record.u[k])) \
            else np.zeros_like(p)
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(v))):
            continue
        step_dt = dt if k + 1 < record.n_ticks else 0.0
        if segment_min_distance(p, v, u, step_dt) < d_min:
            below.append(k)
    if below:
        k = below[0]
        p, v = record.p[k], record.v[k]
        u = record.u[k] if k < len(record.u) and np.all(np.isfinite(record.u[k])) \
            else np.zeros_like(p)
        step_dt = dt if k + 1 < record.n_ticks else 0.0
        worst = min((segment_min_distance(p[[i, j]], v[[i, j]], u[[i, j]], step_dt), i, j)
                     for i in range(n) for j in range(i + 1, n))
        distance, i, j = worst
        more = f"; {len(below)} steps in all under d_min" if len(below) > 1 else ""
        raise AssertionError(f"pair ({i}, {j}) came within {_m(distance, d_min)} m of d_min "
                             f"{d_min:.2f} m at step {k} (t {record.t[k]:.2f} s){more}")
    contacts = _summary(run).get("obstacle_contacts", 0)
    if isinstance(contacts, int) and contacts > 0:
        raise AssertionError(f"{contacts} steps with a robot inside an obstacle (min "
                             f"clearance {_summary(run).get('min_obstacle_clearance_m')} m)")


def assert_formation_kept(run: RunResult | LoadedRun, *, tolerance_m: float,
                          from_s: float = 0.0) -> None:
    """From ``from_s`` of sim time on, every robot stayed within ``tolerance_m`` of its place
    in the formation (the summary's formation error: the reference shape about the
    centroid, runtime commands applied)."""
    from coordinator.analysis.summary import formation_errors_m  # scipy: only when asked

    record = _record(run)
    errors = formation_errors_m(record.scenario, record.t, record.p, record.commands)
    over = [k for k in range(len(errors)) if record.t[k] >= from_s - 1e-9
            and math.isfinite(errors[k]) and errors[k] > tolerance_m]
    if over:
        k = over[0]
        worst = int(np.nanargmax(np.where(record.t >= from_s - 1e-9, errors, np.nan)))
        raise AssertionError(
            f"formation error {_m(float(errors[k]), tolerance_m)} m over the tolerance "
            f"{tolerance_m:.2f} m at step {k} (t {record.t[k]:.2f} s); worst "
            f"{errors[worst]:.2f} m at step {worst}; {len(over)} steps over")


def assert_rejoined(run: RunResult | LoadedRun, robot: int) -> None:
    """Robot ``robot`` was lost during the run (a crash, a hang, a partition, a lost token)
    and came back: it committed controls again after its last loss, up to the end, and the
    summary does not have it down."""
    record = _record(run)
    name = f"robot-{robot}"
    losses = []
    for _, _, text in record.events:
        kind, process = classify_event(text)
        if process == name and kind in LOSS_KINDS:
            losses.append((kind, event_step(text), text))
    if not losses:
        raise AssertionError(f"robot {robot} was never lost: nothing to return from "
                             f"(events: {len(record.events)})")
    kind, step, _ = losses[-1]
    cause = LOSS_KINDS[kind]
    # A partition names the robot's own loss of its token as a separate event: the return
    # is from whichever came last.
    at = "" if step is None else f" at step {step}"
    after = 0 if step is None else step + 1
    received = [k for k in range(after, record.n_steps) if record.status[k, robot] != "missing"]
    if not received:
        raise AssertionError(f"robot {robot} never returned after its {cause}{at}: no "
                             f"control of it after step {max(after - 1, 0)}")
    down = (_summary(run).get("faults") or {}).get("down") or []
    if name in down:
        raise AssertionError(f"robot {robot} returned after its {cause}{at} (a control at "
                             f"step {received[0]}) but is down at the end")
    missing = [k for k in range(received[0], record.n_steps)
               if record.status[k, robot] == "missing"]
    if missing:
        raise AssertionError(f"robot {robot} returned after its {cause}{at} at step "
                             f"{received[0]} but its controls stopped again at step "
                             f"{missing[0]}")


def assert_command_applied(run: RunResult | LoadedRun, name: str, **args: object) -> None:
    """A runtime command ``name`` (with ``args``, those given) is in the record, its
    ``at_step`` falls inside the run, and every robot committed a control at that step
    (so each had it when it took effect)."""
    record = _record(run)
    seen = [c for c in record.commands if c.name == name
            and all(c.args.get(k) == v for k, v in args.items())]
    if not seen:
        listed = ", ".join(f"{c.name} {dict(c.args)}" for c in record.commands) or "none"
        raise AssertionError(f"command {name} {args or ''} was never recorded (commands: "
                             f"{listed})".replace("  ", " "))
    command = seen[0]
    at_step = command.args.get("at_step")
    if name == "stop":
        return
    if not isinstance(at_step, int) or at_step >= record.n_steps:
        raise AssertionError(f"command {name} takes effect at step {at_step}, after the "
                             f"run's last step {record.n_steps - 1}")
    absent = [i for i in range(record.scenario.n_robots)
              if record.status[at_step, i] == "missing"]
    if absent:
        raise AssertionError(f"command {name} took effect at step {at_step}, but robots "
                             f"{absent} committed no control then")


class ReferenceArrays(Protocol):
    """What a reproduction is compared with: an in-memory run's states (T + 1), applied
    accelerations and ADMM rounds (T) (``RunRecord``, or the plugin's ``ReferencePrefix``)."""

    @property
    def p(self) -> FloatArray: ...
    @property
    def u_applied(self) -> FloatArray: ...
    @property
    def rounds(self) -> IntArray: ...


def assert_reproduces(run: RunResult | LoadedRun, reference: ReferenceArrays, *,
                      tolerance_m: float = 1e-9, rounds: bool = True,
                      steps: Sequence[int] | None = None) -> None:
    """The run's positions and applied accelerations equal the in-memory ``reference`` to
    ``tolerance_m`` at every tick (``steps``: those only), and with ``rounds`` every
    robot's ADMM round count: what a lock-step run over a perfect channel must do."""
    record = _record(run)
    n_steps = len(reference.p) - 1
    if record.p.shape != reference.p.shape:
        raise AssertionError(f"the run has {record.p.shape[0]} ticks of {record.p.shape[1:]} "
                             f"states, the reference {reference.p.shape[0]} of "
                             f"{reference.p.shape[1:]}")
    ticks = list(range(n_steps + 1)) if steps is None else list(steps)
    # A missing tick (NaN) is a difference, not something to skip.
    diff = np.nan_to_num(np.abs(record.p[ticks] - reference.p[ticks]), nan=np.inf)
    worst = float(np.max(diff)) if diff.size else 0.0
    if not worst <= tolerance_m:
        k, i, _ = np.unravel_index(int(np.argmax(diff)), diff.shape)
        raise AssertionError(f"positions differ from the in-memory reference by up to "
                             f"{worst:.3g} m (robot {i} at step {ticks[k]}), over "
                             f"{tolerance_m:g} m")
    udiff = np.nan_to_num(np.abs(record.u[:-1] - reference.u_applied), nan=np.inf)
    if udiff.size and not float(np.max(udiff)) <= tolerance_m:
        k, i, _ = np.unravel_index(int(np.argmax(udiff)), udiff.shape)
        raise AssertionError(f"applied accelerations differ from the in-memory reference by "
                             f"up to {float(np.max(udiff)):.3g} m/s^2 (robot {i} at step "
                             f"{k})")
    if rounds and not np.array_equal(record.rounds[:-1], reference.rounds):
        k, i = np.argwhere(record.rounds[:-1] != reference.rounds)[0]
        raise AssertionError(f"ADMM round counts differ from the in-memory reference: robot "
                             f"{i} at step {k} took {record.rounds[k, i]:g}, the reference "
                             f"{reference.rounds[k, i]}")
