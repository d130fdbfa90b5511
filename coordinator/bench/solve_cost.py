"""What one of a robot's OSQP solves costs, and how accurate it is, for candidate settings.

A robot solves tiny QPs (``agent.local_qp``: 2-3 control variables, a share per slot, a slack
per formation row) thousands of times a run, so OSQP's settings are worth measuring on the
real problems rather than guessed. ``capture`` runs the in-memory runner
(``coordinator.reference.inmemory.run_inmemory``) with every OSQP solver ``agent.local_qp``
creates replaced by a recording proxy, so each solver's whole life is kept as a trace: its
setup ``(P, q, A, l, u)``, then every ``update`` and ``solve`` in order, with the problem as
it stood at each solve. ``replay`` plays every trace again, one fresh solver per candidate
setting, the candidates interleaved solve by solve (so a load swing on this shared machine
hits them all alike), and times the native ``solve()`` call alone, as ``LocalQP.solve_round``
calls it. Warm starts therefore see the same sequence of problems they see in a run.

``solve_active_set`` is a plain dense primal active-set method written for this comparison
(not for the robots): exact up to round-off on these sizes, it gives every captured problem's
optimum, against which each setting's error is measured on the strictly convex part of the
variables (controls and shares: unique; a formation slack with a linear cost need not be).

Run it with ``safeform bench --solve-cost`` (or ``python -m coordinator.bench.solve_cost``).
"""

from __future__ import annotations

import argparse
import datetime as dt_mod
import inspect
import json
import math
import sys
import time
import types
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import osqp
import scipy.linalg
import scipy.optimize
import scipy.sparse as sp

import agent.local_qp as local_qp
from coordinator.analysis.summary import json_safe
from coordinator.bench.machine import load_average, machine_info
from protocol.arrays import FloatArray
from protocol.scenario import load_scenario

DEFAULT_SCENARIO = Path(__file__).resolve().parents[2] / "scenarios" / \
    "paper_ex3_circle_to_triangle.toml"
# The first 200 steps of example 3 are its hard part (the morph, the crossing): the issue's
# profile covers the same window.
DEFAULT_STEPS = 200

# Candidate settings: overrides of ``agent.local_qp.OSQP_SETTINGS``. One knob at a time
# from the robots' setting, then combinations of the ones that help.
CANDIDATES: dict[str, dict[str, object]] = {
    "robots' setting": {},
    # The same again: the spread between the two is the timing noise of this replay.
    "robots' setting (again)": {},
    "eps 1e-8": {"eps_abs": 1e-8, "eps_rel": 1e-8},
    "eps 1e-7": {"eps_abs": 1e-7, "eps_rel": 1e-7},
    "eps 1e-6": {"eps_abs": 1e-6, "eps_rel": 1e-6},
    "check_termination 1": {"check_termination": 1},
    "check_termination 5": {"check_termination": 5},
    "check_termination 25": {"check_termination": 25},
    "check_dualgap off": {"check_dualgap": False},
    "scaling off": {"scaling": 0},
    "adaptive_rho off": {"adaptive_rho": 0},
    "adaptive_rho_interval 25": {"adaptive_rho_interval": 25},
    "adaptive_rho_interval 50 (osqp's)": {"adaptive_rho_interval": 50},
    "adaptive_rho_interval 100": {"adaptive_rho_interval": 100},
    "adaptive_rho_interval 120": {"adaptive_rho_interval": 120},
    "adaptive_rho_interval 150": {"adaptive_rho_interval": 150},
    "adaptive_rho_tolerance 2": {"adaptive_rho_tolerance": 2.0},
    "rho 1.0": {"rho": 1.0},
    "sigma 1e-4": {"sigma": 1e-4},
    "alpha 1.0": {"alpha": 1.0},
    "alpha 1.8": {"alpha": 1.8},
    "warm start off": {"warm_starting": False},
    "check_termination 5, adaptive_rho off": {"check_termination": 5, "adaptive_rho": 0},
}

# A solve's error is "adequate" when the controls and shares are within this of the exact
# optimum (m/s^2): a hundredth of the ADMM rounds' own tolerance (1e-5 m/s^2) and of the
# order of the commit's share tightening (``COMMIT_TIGHTENING_MPS2``).
ADEQUATE_ERROR_MPS2 = 1e-7
REFERENCE_NAME = "active-set reference (numpy)"


# --- the reference: a dense primal active-set method ---------------------------------------

@dataclass(frozen=True, slots=True)
class ReferenceResult:
    """The reference's answer: ``status`` is "solved", "infeasible", "unbounded" or
    "max_iter"; ``x`` is the optimum (NaN unless solved); ``active`` the rows of the
    ``G x >= h`` form (see ``solve_active_set``) held at equality at the end."""

    x: FloatArray
    status: str
    iterations: int
    active: tuple[int, ...]


def _inequality_form(a: FloatArray, lo: FloatArray, up: FloatArray
                     ) -> tuple[FloatArray, FloatArray, np.ndarray, bool]:
    """``l <= A x <= u`` as ``G x >= h`` (a row per finite bound; ``l == u`` an equality,
    flagged in the returned mask), dropping all-zero rows; the bool says whether a dropped
    row was itself infeasible."""
    rows: list[FloatArray] = []
    rhs: list[float] = []
    eq: list[bool] = []
    bad = False
    for i in range(a.shape[0]):
        ai = a[i]
        if not np.any(ai):
            bad = bad or lo[i] > 0.0 or up[i] < 0.0
            continue
        if np.isfinite(lo[i]) and np.isfinite(up[i]) and lo[i] == up[i]:
            rows.append(ai)
            rhs.append(float(lo[i]))
            eq.append(True)
            continue
        if np.isfinite(lo[i]):
            rows.append(ai)
            rhs.append(float(lo[i]))
            eq.append(False)
        if np.isfinite(up[i]):
            rows.append(-ai)
            rhs.append(-float(up[i]))
            eq.append(False)
    n = a.shape[1]
    g = np.asarray(rows, dtype=np.float64).reshape(len(rows), n)
    return g, np.asarray(rhs, dtype=np.float64), np.asarray(eq, dtype=bool), bad


def _independent(g: FloatArray, candidates: list[int], tol: float) -> list[int]:
    """A subset of ``candidates`` whose rows of ``g`` are linearly independent (greedy)."""
    chosen: list[int] = []
    for i in candidates:
        trial = g[[*chosen, i]]
        if np.linalg.matrix_rank(trial, tol=tol) == len(chosen) + 1:
            chosen.append(i)
    return chosen


def solve_active_set(p_mat: FloatArray, q: FloatArray, a: FloatArray, lo: FloatArray,
                     up: FloatArray, max_iter: int = 500) -> ReferenceResult:
    """``min x'Px/2 + q'x`` subject to ``lo <= A x <= up``, ``P`` symmetric positive
    semidefinite, dense and small (tens of variables).

    A feasible start from a phase-1 LP (HiGHS), then the primal active-set method (Nocedal
    and Wright, algorithm 16.3): on the working set's null space a Newton step where the
    reduced Hessian curves, and a ray along zero curvature (a slack with a linear cost) to the
    first blocking row; a row leaves the set on the most negative multiplier. The last working
    set's KKT system is solved once more from scratch, so the answer holds its active rows to
    round-off rather than to the LP's tolerance."""
    n = len(q)
    nan = np.full(n, np.nan)
    g, h, eq, bad = _inequality_form(np.asarray(a, dtype=np.float64), lo, up)
    if bad:
        return ReferenceResult(nan, "infeasible", 0, ())
    scale = max(1.0, float(np.max(np.abs(g))) if g.size else 1.0)
    tol = 1e-11 * scale
    m = len(h)
    x: FloatArray
    if m == 0:
        x = np.zeros(n)
    else:
        ineq = ~eq
        lp = scipy.optimize.linprog(
            np.zeros(n), A_ub=-g[ineq] if np.any(ineq) else None,
            b_ub=-h[ineq] if np.any(ineq) else None, A_eq=g[eq] if np.any(eq) else None,
            b_eq=h[eq] if np.any(eq) else None, bounds=[(None, None)] * n, method="highs",
            options={"primal_feasibility_tolerance": 1e-10})
        if lp.status == 2:
            return ReferenceResult(nan, "infeasible", 0, ())
        if lp.status != 0 or lp.x is None:
            return ReferenceResult(nan, "max_iter", 0, ())
        x = np.asarray(lp.x, dtype=np.float64)
    slack_tol = 1e-9 * scale
    active = _independent(g, [i for i in range(m) if eq[i] or g[i] @ x - h[i] <= slack_tol],
                          tol)
    eig_tol = 1e-10 * max(1.0, float(np.max(np.abs(p_mat))) if p_mat.size else 1.0)
    for it in range(1, max_iter + 1):
        grad = p_mat @ x + q
        z = scipy.linalg.null_space(g[active]) if active else np.eye(n)
        step = np.zeros(n)
        ray = False
        if z.shape[1] > 0:
            hz = z.T @ p_mat @ z
            gz = z.T @ grad
            evals, evecs = np.linalg.eigh((hz + hz.T) / 2.0)
            flat = evals <= eig_tol
            g_flat = evecs[:, flat].T @ gz
            g_scale = max(1.0, float(np.linalg.norm(gz)))
            if np.any(flat) and np.linalg.norm(g_flat) > 1e-12 * g_scale:
                step = -z @ (evecs[:, flat] @ g_flat)  # a descent ray of zero curvature
                ray = True
            else:
                curved = ~flat
                step = -z @ (evecs[:, curved] @ ((evecs[:, curved].T @ gz) / evals[curved]))
        if not ray and np.linalg.norm(step) <= 1e-13 * max(1.0, float(np.linalg.norm(x))):
            if not active:
                return ReferenceResult(x, "solved", it, ())
            lam, *_ = np.linalg.lstsq(g[active].T, grad, rcond=None)
            ineq_lam = [(float(lam[k]), k) for k, i in enumerate(active) if not eq[i]]
            worst = min(ineq_lam, default=(0.0, -1))
            if worst[0] >= -1e-10 * max(1.0, float(np.max(np.abs(grad)))):
                return ReferenceResult(_polish(p_mat, q, g, h, x, active), "solved", it,
                                       tuple(active))
            active.pop(worst[1])
            continue
        # Step to the first row outside the working set that blocks.
        alpha, block = (math.inf if ray else 1.0), -1
        gp = g @ step
        for i in range(m):
            if i in active or gp[i] >= -1e-14 * scale * np.linalg.norm(step):
                continue
            reach = max(float(g[i] @ x - h[i]), 0.0) / -float(gp[i])
            if reach < alpha:
                alpha, block = reach, i
        if not math.isfinite(alpha):
            return ReferenceResult(nan, "unbounded", it, tuple(active))
        x = x + alpha * step
        if block >= 0:
            active.append(block)
            active = _independent(g, active, tol) if len(active) > n else active
    return ReferenceResult(x, "max_iter", max_iter, tuple(active))


def _polish(p_mat: FloatArray, q: FloatArray, g: FloatArray, h: FloatArray, x: FloatArray,
            active: list[int]) -> FloatArray:
    """The working set's KKT system solved directly; ``x`` is kept if the solution leaves the
    feasible set (a singular system whose least-norm solution is elsewhere)."""
    n, k = len(q), len(active)
    ga = g[active]
    kkt = np.block([[p_mat, -ga.T], [ga, np.zeros((k, k))]])
    sol, *_ = np.linalg.lstsq(kkt, np.concatenate([-q, h[active]]), rcond=None)
    cand = sol[:n]
    scale = max(1.0, float(np.max(np.abs(g))))
    if np.all(g @ cand - h >= -1e-12 * scale) and np.all(np.isfinite(cand)):
        obj = float(0.5 * cand @ p_mat @ cand + q @ cand)
        if obj <= float(0.5 * x @ p_mat @ x + q @ x) + 1e-12 * max(1.0, abs(obj)):
            return np.asarray(cand, dtype=np.float64)
    return x


# --- capture -------------------------------------------------------------------------------

@dataclass(slots=True)
class Snapshot:
    """The problem as it stood at one solve (``P`` and ``A`` data in the trace's pattern)."""

    px: FloatArray
    q: FloatArray
    ax: FloatArray
    lo: FloatArray
    up: FloatArray


@dataclass(slots=True)
class SolveTrace:
    """One solver's life: setup, then ``("update", {name: array})`` and ``("solve", index
    into snapshots)`` events in order. ``kind``: "local" (``LocalQP``), "commit"
    (``CommitQP``) or "fallback" (the least-violation QP built inside a commit)."""

    kind: str
    p_pattern: sp.csc_matrix
    a_pattern: sp.csc_matrix
    setup: Snapshot
    events: list[tuple[str, Any]] = field(default_factory=list)
    snapshots: list[Snapshot] = field(default_factory=list)
    iterations: list[int] = field(default_factory=list)  # OSQP's, in the captured run


def _solver_kind() -> str:
    """Which of ``agent.local_qp``'s problems is creating a solver, from the caller's frame."""
    frame = inspect.currentframe()
    try:
        while frame is not None:
            owner = frame.f_locals.get("self")
            if isinstance(owner, local_qp.LocalQP):
                return "local"
            if isinstance(owner, local_qp.CommitQP):
                return "commit" if frame.f_code.co_name == "__init__" else "fallback"
            frame = frame.f_back
        return "other"
    finally:
        del frame


class RecordingOSQP:
    """``osqp.OSQP`` as ``agent.local_qp`` uses it (setup, update, solve), forwarding to a real
    solver and keeping the trace. It has no ``_solver`` attribute, so ``LocalQP`` takes the
    public path through ``update`` and ``solve``, which this records."""

    def __init__(self, traces: list[SolveTrace]) -> None:
        self._traces = traces
        self._real = osqp.OSQP()
        self._trace: SolveTrace | None = None
        self._kind = _solver_kind()

    def setup(self, p_mat: sp.spmatrix, q: FloatArray, a_mat: sp.spmatrix, lo: FloatArray,
              up: FloatArray, **settings: Any) -> None:
        p_csc, a_csc = sp.csc_matrix(sp.triu(p_mat, format="csc")), sp.csc_matrix(a_mat)
        setup = Snapshot(p_csc.data.copy(), np.array(q, dtype=np.float64),
                         a_csc.data.copy(), np.array(lo, dtype=np.float64),
                         np.array(up, dtype=np.float64))
        self._trace = SolveTrace(self._kind, p_csc, a_csc, setup)
        self._now = Snapshot(*(np.array(v, copy=True) for v in
                               (setup.px, setup.q, setup.ax, setup.lo, setup.up)))
        self._traces.append(self._trace)
        self._real.setup(p_mat, q, a_mat, lo, up, **settings)

    def constant(self, name: str) -> Any:
        return self._real.constant(name)

    def update(self, **data: Any) -> None:
        assert self._trace is not None
        kept = {k: np.array(v, dtype=np.float64) for k, v in data.items() if v is not None}
        self._trace.events.append(("update", kept))
        for name, attr in (("Px", "px"), ("q", "q"), ("Ax", "ax"), ("l", "lo"), ("u", "up")):
            if name in kept:
                setattr(self._now, attr, kept[name].copy())
        self._real.update(**data)

    def solve(self, raise_error: bool = False) -> Any:
        assert self._trace is not None
        self._trace.events.append(("solve", len(self._trace.snapshots)))
        self._trace.snapshots.append(Snapshot(*(np.array(v, copy=True) for v in (
            self._now.px, self._now.q, self._now.ax, self._now.lo, self._now.up))))
        res = self._real.solve(raise_error=raise_error)
        self._trace.iterations.append(int(res.info.iter))
        return res


_PATCHED = "osqp"  # the name under which agent.local_qp reaches OSQP


@contextmanager
def recording() -> Iterator[list[SolveTrace]]:
    """While open, every solver ``agent.local_qp`` creates is a ``RecordingOSQP``."""
    traces: list[SolveTrace] = []
    real_module = getattr(local_qp, _PATCHED)
    setattr(local_qp, _PATCHED, types.SimpleNamespace(OSQP=lambda: RecordingOSQP(traces)))
    try:
        yield traces
    finally:
        setattr(local_qp, _PATCHED, real_module)


def capture(scenario_path: Path = DEFAULT_SCENARIO, steps: int = DEFAULT_STEPS
            ) -> list[SolveTrace]:
    """Every OSQP solve of the robots' first ``steps`` steps of an in-memory run, by solver."""
    from coordinator.reference.inmemory import run_inmemory  # heavy; only for a capture

    with recording() as traces:
        run_inmemory(load_scenario(scenario_path), steps=steps)
    return [t for t in traces if t.snapshots]


# --- replay --------------------------------------------------------------------------------

@dataclass(slots=True)
class CallStats:
    """Per solve of every trace, in trace order."""

    time_us: list[float] = field(default_factory=list)
    iterations: list[int] = field(default_factory=list)
    status: list[str] = field(default_factory=list)
    x: list[FloatArray] = field(default_factory=list)


def _setup(trace: SolveTrace, settings: Mapping[str, object]) -> Any:
    s = osqp.OSQP()
    p_mat = trace.p_pattern.copy()
    p_mat.data = trace.setup.px.copy()
    a_mat = trace.a_pattern.copy()
    a_mat.data = trace.setup.ax.copy()
    s.setup(p_mat, trace.setup.q, a_mat, trace.setup.lo, trace.setup.up, **settings)
    return s


def _replay_once(traces: list[SolveTrace], candidates: Mapping[str, Mapping[str, object]],
                 base: Mapping[str, object]) -> dict[str, CallStats]:
    out = {name: CallStats() for name in candidates}
    for trace in traces:
        solvers = {name: _setup(trace, {**base, **over}) for name, over in candidates.items()}
        raws = {name: local_qp._extension_solver(s) for name, s in solvers.items()}
        for event, data in trace.events:
            for name, solver in solvers.items():
                if event == "update":
                    solver.update(**data)
                    continue
                raw = raws[name]
                if raw is not None:
                    t0 = time.perf_counter()
                    raw.solve()
                    elapsed = time.perf_counter() - t0
                    info, x = raw.info, raw.solution.x
                else:  # an osqp without the raw extension: the public call
                    t0 = time.perf_counter()
                    res = solver.solve(raise_error=False)
                    elapsed = time.perf_counter() - t0
                    info, x = res.info, res.x
                stats = out[name]
                stats.time_us.append(elapsed * 1e6)
                stats.iterations.append(int(info.iter))
                stats.status.append(str(info.status))
                stats.x.append(np.array(x, dtype=np.float64) if x is not None
                               else np.full(trace.a_pattern.shape[1], np.nan))
    return out


def replay(traces: list[SolveTrace], candidates: Mapping[str, Mapping[str, object]],
           base: Mapping[str, object] | None = None, repeats: int = 3) -> dict[str, CallStats]:
    """Every trace replayed under every candidate (``base`` updated with its overrides), the
    candidates taking turns solve by solve; only the native ``solve()`` is timed. The whole
    replay runs ``repeats`` times and each solve keeps its fastest time: on a shared machine a
    solve's time is its cost plus whatever preempted it, and only the first is of interest.
    (The iterations and answers are the same every time: OSQP is deterministic.)"""
    base = dict(local_qp.OSQP_SETTINGS if base is None else base)
    out = _replay_once(traces, candidates, base)
    for _ in range(repeats - 1):
        again = _replay_once(traces, candidates, base)
        for name, stats in out.items():
            stats.time_us = list(np.minimum(stats.time_us, again[name].time_us))
    return out


# --- accuracy and the table ---------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class Exact:
    """The reference's answer for one captured solve, with what its error is measured on."""

    kind: str
    x: FloatArray
    status: str
    strict: np.ndarray  # columns with positive curvature: the unique part of the optimum
    a: FloatArray
    lo: FloatArray
    up: FloatArray
    time_us: float  # the reference's own time for this problem
    iterations: int


def exact_optima(traces: list[SolveTrace]) -> list[Exact]:
    out: list[Exact] = []
    for trace in traces:
        for snap in trace.snapshots:
            p_up = trace.p_pattern.copy()
            p_up.data = snap.px
            p_full = p_up + sp.triu(p_up, k=1).T
            a_mat = trace.a_pattern.copy()
            a_mat.data = snap.ax
            p_dense, a_dense = p_full.toarray(), a_mat.toarray()
            t0 = time.perf_counter()
            ref = solve_active_set(p_dense, snap.q, a_dense, snap.lo, snap.up)
            elapsed_us = (time.perf_counter() - t0) * 1e6
            out.append(Exact(trace.kind, ref.x, ref.status, np.diag(p_dense) > 0.0, a_dense,
                             snap.lo, snap.up, elapsed_us, ref.iterations))
    return out


def _violation(ex: Exact, x: FloatArray) -> float:
    ax = ex.a @ x
    return float(max(np.max(ex.lo - ax, initial=0.0), np.max(ax - ex.up, initial=0.0)))


@dataclass(frozen=True, slots=True)
class SettingRow:
    """One candidate over one kind of solve (or all)."""

    setting: str
    kind: str
    solves: int
    median_us: float
    p99_us: float
    total_ms: float
    iterations_mean: float
    iterations_p99: float
    max_error: float  # controls and shares vs the exact optimum (m/s^2)
    max_violation: float  # worst row violation of OSQP's x (m/s^2)
    not_solved: int  # OSQP's status other than solved
    inadequate: int  # solved, but off the exact optimum by more than ADEQUATE_ERROR_MPS2


def summarise(stats: Mapping[str, CallStats], exact: list[Exact],
              kinds: tuple[str, ...] = ("all", "local", "commit", "fallback")
              ) -> list[SettingRow]:
    rows: list[SettingRow] = []
    for name, st in stats.items():
        for kind in kinds:
            idx = [i for i, e in enumerate(exact) if kind in ("all", e.kind)]
            if not idx:
                continue
            times = np.asarray([st.time_us[i] for i in idx])
            iters = np.asarray([st.iterations[i] for i in idx], dtype=np.float64)
            err, viol, not_solved, inadequate = 0.0, 0.0, 0, 0
            for i in idx:
                ex, x = exact[i], st.x[i]
                if not st.status[i].startswith("solved"):
                    not_solved += 1
                    continue
                if ex.status != "solved" or not np.all(np.isfinite(x)):
                    continue
                e = float(np.max(np.abs(x[ex.strict] - ex.x[ex.strict]), initial=0.0))
                err = max(err, e)
                viol = max(viol, _violation(ex, x))
                inadequate += int(e > ADEQUATE_ERROR_MPS2)
            rows.append(SettingRow(
                setting=name, kind=kind, solves=len(idx), median_us=float(np.median(times)),
                p99_us=float(np.percentile(times, 99)), total_ms=float(np.sum(times)) / 1e3,
                iterations_mean=float(np.mean(iters)),
                iterations_p99=float(np.percentile(iters, 99)), max_error=err,
                max_violation=viol, not_solved=not_solved, inadequate=inadequate))
    for kind in kinds:
        sel = [e for e in exact if kind in ("all", e.kind)]
        if not sel:
            continue
        times = np.asarray([e.time_us for e in sel])
        iters = np.asarray([e.iterations for e in sel], dtype=np.float64)
        solved = [e for e in sel if e.status == "solved"]
        rows.append(SettingRow(
            setting=REFERENCE_NAME, kind=kind, solves=len(sel),
            median_us=float(np.median(times)), p99_us=float(np.percentile(times, 99)),
            total_ms=float(np.sum(times)) / 1e3, iterations_mean=float(np.mean(iters)),
            iterations_p99=float(np.percentile(iters, 99)), max_error=0.0,
            max_violation=max((_violation(e, e.x) for e in solved), default=0.0),
            not_solved=len(sel) - len(solved), inadequate=0))
    return rows


def pick(rows: list[SettingRow]) -> SettingRow | None:
    """The OSQP candidate with the least native time over all solves among those that solved
    every problem to within ``ADEQUATE_ERROR_MPS2`` of the exact optimum."""
    fit = [r for r in rows if r.kind == "all" and r.setting != REFERENCE_NAME
           and r.not_solved == 0 and r.inadequate == 0]
    return min(fit, key=lambda r: r.total_ms, default=None)


@dataclass(slots=True)
class SolveCostReport:
    command: str
    date: str
    machine: dict[str, Any]
    load_before: tuple[float, float, float]
    load_after: tuple[float, float, float]
    scenario: str
    steps: int
    solves: dict[str, int]
    reference_status: dict[str, int]
    base_settings: dict[str, object]
    candidates: dict[str, dict[str, object]]
    rows: list[SettingRow]
    # Solves whose iterations under the robots' own setting in the replay equal the captured
    # run's: the replay reproduces the run when this is every solve.
    replay_matches_run: int
    fastest_adequate: str


def render_markdown(report: SolveCostReport, kind: str = "all") -> str:
    m = report.machine
    lines = [
        f"# What a solve costs ({report.date})", "",
        f"- command: `{report.command}`",
        f"- machine: {m.get('nproc')} cores, {m.get('cpu_model')}, python {m.get('python')}, "
        f"osqp {m.get('packages', {}).get('osqp', '?')}, commit {m.get('commit')}",
        f"- load (1/5/15 min): before {'/'.join(f'{v:.2f}' for v in report.load_before)}, "
        f"after {'/'.join(f'{v:.2f}' for v in report.load_after)}",
        f"- captured: {report.scenario}, first {report.steps} steps, in memory: "
        + ", ".join(f"{k} {v}" for k, v in report.solves.items()),
        "- reference (dense active set): "
        + ", ".join(f"{k} {v}" for k, v in report.reference_status.items()),
        f"- the replay under the robots' setting took the captured run's iterations on "
        f"{report.replay_matches_run} of {sum(report.solves.values())} solves",
        f"- error: max |x - x*| over controls and shares (m/s^2); inadequate: solved but off "
        f"by more than {ADEQUATE_ERROR_MPS2:g}; times: native solve() only, each solve's "
        f"fastest of the replay's repeats",
        f"- fastest adequate setting (least total time, every solve solved and adequate): "
        f"{report.fastest_adequate or 'none'}",
        "",
    ]
    for k in ("all", "local", "commit", "fallback"):
        sel = [r for r in report.rows if r.kind == k]
        if not sel or (kind != "all" and k != kind):
            continue
        lines += [f"## {k} solves ({sel[0].solves})", "",
                  "| setting | median us | p99 us | total ms | iters mean | iters p99 | "
                  "max error | max violation | not solved | inadequate |",
                  "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
        for r in sel:
            lines.append(
                f"| {r.setting} | {r.median_us:.1f} | {r.p99_us:.1f} | {r.total_ms:.1f} | "
                f"{r.iterations_mean:.1f} | {r.iterations_p99:.0f} | {r.max_error:.1e} | "
                f"{r.max_violation:.1e} | {r.not_solved} | {r.inadequate} |")
        lines.append("")
    return "\n".join(lines)


def measure(scenario_path: Path = DEFAULT_SCENARIO, steps: int = DEFAULT_STEPS,
            candidates: Mapping[str, dict[str, object]] | None = None,
            command: str = "safeform bench --solve-cost") -> SolveCostReport:
    candidates = dict(CANDIDATES if candidates is None else candidates)
    load_before = load_average()
    traces = capture(scenario_path, steps)
    stats = replay(traces, candidates)
    exact = exact_optima(traces)
    captured = [it for t in traces for it in t.iterations]
    own = next((name for name, over in candidates.items() if not over), None)
    matches = -1 if own is None else sum(
        int(a == b) for a, b in zip(captured, stats[own].iterations, strict=True))
    rows = summarise(stats, exact)
    best = pick(rows)
    kinds: dict[str, int] = {}
    ref_status: dict[str, int] = {}
    for e in exact:
        kinds[e.kind] = kinds.get(e.kind, 0) + 1
        ref_status[e.status] = ref_status.get(e.status, 0) + 1
    return SolveCostReport(
        command=command, date=dt_mod.datetime.now().astimezone().isoformat(timespec="seconds"),
        machine=machine_info(), load_before=load_before, load_after=load_average(),
        scenario=scenario_path.name, steps=steps, solves=kinds, reference_status=ref_status,
        base_settings=dict(local_qp.OSQP_SETTINGS), candidates=candidates, rows=rows,
        replay_matches_run=matches, fastest_adequate="" if best is None else best.setting)


def write_outputs(report: SolveCostReport, out_dir: Path) -> tuple[Path, Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    json_path, md_path = out_dir / "solve_cost.json", out_dir / "solve_cost.md"
    json_path.write_text(json.dumps(json_safe(asdict(report)), indent=1) + "\n")
    md_path.write_text(render_markdown(report))
    return json_path, md_path


def solve_cost_command(out_dir: Path, steps: int = DEFAULT_STEPS,
                       scenario_path: Path = DEFAULT_SCENARIO) -> int:
    """``safeform bench --solve-cost``: writes ``solve_cost.json`` and ``solve_cost.md``."""
    command = f"safeform bench --solve-cost --steps {steps} --out {out_dir}"
    report = measure(scenario_path, steps, command=command)
    json_path, md_path = write_outputs(report, out_dir)
    print(render_markdown(report))
    print(f"wrote {json_path} and {md_path}", file=sys.stderr)
    return 0


def _main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m coordinator.bench.solve_cost")
    parser.add_argument("--steps", type=int, default=DEFAULT_STEPS)
    parser.add_argument("--scenario", type=Path, default=DEFAULT_SCENARIO)
    parser.add_argument("--out", type=Path, default=Path("bench"))
    ns = parser.parse_args(argv)
    return solve_cost_command(ns.out, ns.steps, ns.scenario)


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
