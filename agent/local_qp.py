"""A robot's OSQP problems with fixed sparsity (the share split: ``agent.admm``), and a commit's
least-violation QP, solved by DAQP (``CommitQP._least_violation``).

Share slots are padded to the maximum neighbour count, so the sparsity pattern of ``P`` and
``A`` never changes: a step only updates ``Ax`` (one refactorisation) and the bounds, and an
ADMM round only updates ``q`` (no refactorisation). Unused slots keep a structural zero row
with a finite lower bound, so no row ever changes type (one-sided rows stay one-sided, which
would otherwise make OSQP recompute its rho vector).

Share row in slot k, for a robot that is the ``sign = +1`` (lower id) or ``-1`` end:
``sign (g . u - t_k) [+ sigma_k] >= lower_k``; ``lower = 0`` for the first end and ``b`` for
the second, so that together ``g . (u_i - u_j) >= b``.

Soft (formation) rows carry a slack with a linear cost ``W sigma`` (an exact penalty): the
row holds as long as its price stays below ``W`` and yields beyond. A quadratic slack cost
``W/2 sigma^2`` with a large W was tried first: when a formation row is far out of reach its
dual ``W sigma`` runs into the thousands, and consensus ADMM with rho near 1 needs hundreds of
rounds to build that dual up (measured: w grew by 2.2 a round on a two-robot case). With the
linear cost the dual is bounded by W.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import daqp
import numpy as np
import osqp
import scipy.sparse as sp

from protocol.arrays import FloatArray

# Lower bound of an unused slot: finite so the row stays a one-sided inequality, far enough
# that it never binds.
UNUSED_LOWER = -1e9
# Hard commit rows are tightened by this much (m/s^2) so solver round-off cannot eat the
# share the other end relies on.
COMMIT_TIGHTENING_MPS2 = 1e-7
# A share missed by less than this (m/s^2) is the ADMM residual or round-off at a polytope
# vertex, not a conflict (over dt = 0.05 s it moves a robot 1.3e-7 m):
# the sampling margin of the barrier absorbs it many times over.
COMMIT_FEASIBILITY_TOL_MPS2 = 1e-4
# Weight of the hard-row slack in the least-violation fallback.
_VIOLATION_WEIGHT = 1e8
_DAQP_INF = 1e30  # DAQP reads a bound of this size as none
# DAQP counts a row met within this (its default, 1e-6, is ten times the commit tightening).
_DAQP_PRIMAL_TOL_MPS2 = 1e-11

OSQP_SETTINGS: dict[str, object] = {
    "verbose": False,
    "eps_abs": 1e-9,
    "eps_rel": 1e-9,
    "eps_prim_inf": 1e-7,
    "eps_dual_inf": 1e-7,
    "max_iter": 20000,
    # Polishing stays off: OSQP 1.x prints "Polishing not needed" to stdout on every solve
    # with an empty active set, whatever `verbose` says (osqp/osqp#785), and polish can accept
    # a worse point (osqp/osqp#790). Tight tolerances plus the commit tightening do the job.
    "polishing": False,
    "warm_starting": True,
    "check_termination": 10,
    # adaptive_rho_interval stays osqp's 50. 120 took 20-35 % less time inside OSQP on the
    # lock-step captures of `safeform bench --solve-cost` (BENCHMARKS.md, "What a solve
    # costs"), but in real time under loss its slightly different iterates ended example 3
    # further from its goal in every cell tried (20 ms, 30 % loss, seed 0: 2.25 m against
    # 0.005 m; 50 % loss, seeds 0 and 1: 0.033 and 0.314 m against 0.019 and 0.135 m).
}


@dataclass(frozen=True, slots=True)
class SlotRow:
    """One share row as the local QP sees it."""

    g: FloatArray
    sign: float
    lower: float


@dataclass(slots=True)
class SolveStats:
    """Per solver: solves, wall time inside ``solve``, iterations, failures, statuses, and
    ``native_cpu_s``: this thread's CPU time inside OSQP's compiled update and solve calls
    (the yardstick of what a robot-step costs beyond its solves: ``safeform bench``)."""

    solves: int = 0
    total_time_s: float = 0.0
    iterations: int = 0
    failures: int = 0
    statuses: dict[str, int] = field(default_factory=dict)
    native_cpu_s: float = 0.0

    def add(self, status: str, iters: int, seconds: float) -> None:
        self.solves += 1
        self.iterations += iters
        self.total_time_s += seconds
        self.statuses[status] = self.statuses.get(status, 0) + 1


def _build_csc(n_rows: int, columns: list[list[tuple[int, float]]]) -> sp.csc_matrix:
    """CSC matrix from per-column (row, value) lists, keeping explicit zeros in the pattern."""
    indptr = [0]
    indices: list[int] = []
    data: list[float] = []
    for col in columns:
        for r, val in sorted(col):
            indices.append(r)
            data.append(val)
        indptr.append(len(indices))
    return sp.csc_matrix(
        (np.asarray(data, dtype=np.float64), np.asarray(indices, dtype=np.int64),
         np.asarray(indptr, dtype=np.int64)),
        shape=(n_rows, len(columns)),
    )


def _extension_solver(solver: osqp.OSQP) -> Any | None:
    """The compiled solver behind ``osqp.OSQP`` (osqp 1.x keeps it in ``_solver``), if it has
    the calls a step's update and a round's solve make; None (use the public wrapper)
    otherwise."""
    raw = getattr(solver, "_solver", None)
    needed = ("update_data_vec", "update_data_mat", "solve", "info", "solution")
    return raw if raw is not None and all(hasattr(raw, a) for a in needed) else None


class _SlotProblem:
    """Shared layout: ``Kc`` hard (collision) and ``Kf`` soft (formation) share rows, ``L``
    hard local rows ``g.u >= b`` (obstacles, robots handled alone), one slack per soft row,
    and the input polytope ``C u <= h``."""

    # Set up by each problem: its OSQP solver, OSQP's infinity, and its solve counts.
    _solver: osqp.OSQP
    _infinity: float
    stats: SolveStats

    def __init__(self, dim: int, n_hard: int, n_soft: int, polytope: tuple[FloatArray, FloatArray],
                 with_shares: bool, n_local: int = 0) -> None:
        self.dim, self.kc, self.kf, self.n_local = dim, n_hard, n_soft, n_local
        self.c_in, self.h_in = polytope
        self.n_facets = len(self.h_in)
        self.n_share = n_hard + n_soft
        self.with_shares = with_shares
        # Column layout.
        self.col_u = 0
        self.col_t = dim
        self.col_s = dim + (self.n_share if with_shares else 0)
        self.n_var = self.col_s + n_soft
        # Row layout: shares, local, slack >= 0, input.
        self.row_local = self.n_share
        self.row_slack = self.n_share + n_local
        self.row_in = self.row_slack + n_soft
        self.n_con = self.row_in + self.n_facets

        columns: list[list[tuple[int, float]]] = []
        for d in range(dim):
            col = [(r, 0.0) for r in range(self.n_share + n_local)]
            col += [(self.row_in + f, float(self.c_in[f, d])) for f in range(self.n_facets)]
            columns.append(col)
        if with_shares:
            for k in range(self.n_share):
                columns.append([(k, -1.0)])
        for k in range(n_soft):
            columns.append([(n_hard + k, 1.0), (self.row_slack + k, 1.0)])
        self.a_matrix = _build_csc(self.n_con, columns)
        # Where each coefficient lives in A's data array, to update Ax without rebuilding.
        self._pos_g = np.zeros((self.n_share + n_local, dim), dtype=np.int64)
        for d in range(dim):
            start = self.a_matrix.indptr[d]
            self._pos_g[:, d] = start + np.arange(self.n_share + n_local)
        self._pos_t = np.zeros(self.n_share, dtype=np.int64)
        if with_shares:
            for k in range(self.n_share):
                self._pos_t[k] = self.a_matrix.indptr[self.col_t + k]
        self.ax = self.a_matrix.data.copy()
        self.lower = np.empty(self.n_con)
        self.upper = np.empty(self.n_con)
        self.lower[: self.row_slack] = UNUSED_LOWER
        self.upper[: self.row_slack] = np.inf
        self.lower[self.row_slack : self.row_in] = 0.0
        self.upper[self.row_slack : self.row_in] = np.inf
        self.lower[self.row_in :] = -np.inf
        self.upper[self.row_in :] = self.h_in
        self.signs = np.ones(self.n_share)
        self.share_lower = np.full(self.n_share, UNUSED_LOWER)
        self.used = np.zeros(self.n_share, dtype=bool)
        self._local_rows: list[SlotRow | None] = [None] * n_local
        self._raw_checked: tuple[Any, Any, Any | None] = (None, None, None)

    def _raw(self, solver: osqp.OSQP) -> Any | None:
        """``_extension_solver(solver)``, probed once per pair of objects: looked up at every
        call (tests swap either the wrapper or the compiled solver), but its ``hasattr`` probes
        cost as much as an update of ``q``."""
        inner = getattr(solver, "_solver", None)
        seen_solver, seen_inner, raw = self._raw_checked
        if solver is not seen_solver or inner is not seen_inner:
            raw = _extension_solver(solver)
            self._raw_checked = (solver, inner, raw)
        return raw

    def _update(self, *, q: FloatArray | None = None, lower: FloatArray | None = None,
                upper: FloatArray | None = None, ax: FloatArray | None = None) -> None:
        """What ``OSQP.update(q=, l=, u=, Ax=)`` does with the given data (bounds clipped to
        OSQP's infinity, the vectors, then the matrix: one refactorisation), through the
        compiled solver where it has the calls: without the wrapper's per-call bookkeeping
        (its derivative cache), which cost more than a solve of these tiny problems."""
        raw = self._raw(self._solver)
        if raw is None:
            named = {"q": q, "l": lower, "u": upper, "Ax": ax}
            self._solver.update(**{k: v for k, v in named.items() if v is not None})
            return
        if lower is not None:
            lower = np.maximum(lower, -self._infinity)
        if upper is not None:
            upper = np.minimum(upper, self._infinity)
        if q is not None or lower is not None or upper is not None:
            raw.update_data_vec(q=q, l=lower, u=upper)
        if ax is not None:
            raw.update_data_mat(P_x=None, P_i=None, A_x=ax, A_i=None)

    def _solve(self, *, q: FloatArray | None = None, lower: FloatArray | None = None,
               upper: FloatArray | None = None) -> tuple[FloatArray | None, str]:
        """``_update`` with the given vectors, then solve: ``(x, status)``, counted in
        ``stats`` (the solve's wall time; the thread's CPU time in both calls). Through the
        compiled solver where it has the calls (its ``info`` read directly, not the
        namespace the wrapper builds by reflection)."""
        c0 = time.thread_time()
        self._update(q=q, lower=lower, upper=upper)
        raw = self._raw(self._solver)
        t0 = time.perf_counter()
        if raw is not None:
            raw.solve()
            t1 = time.perf_counter()
            info, x = raw.info, raw.solution.x
        else:
            res = self._solver.solve(raise_error=False)
            t1 = time.perf_counter()
            info, x = res.info, res.x
        self.stats.native_cpu_s += time.thread_time() - c0
        status = str(info.status)
        self.stats.add(status, int(info.iter), t1 - t0)
        return x, status

    def _load_rows(self, hard: list[SlotRow | None], soft: list[SlotRow | None],
                   local: list[SlotRow | None] | None = None) -> None:
        local = [None] * self.n_local if local is None else local
        if len(hard) != self.kc or len(soft) != self.kf or len(local) != self.n_local:
            raise ValueError(f"expected {self.kc} hard, {self.kf} soft and {self.n_local} local "
                             f"slots, got {len(hard)}, {len(soft)} and {len(local)}")
        for k, row in enumerate(local):
            r = self.row_local + k
            if row is None:
                self.ax[self._pos_g[r]] = 0.0
                self.lower[r] = UNUSED_LOWER
            else:
                self.ax[self._pos_g[r]] = row.sign * row.g
                self.lower[r] = row.lower
        self._local_rows = list(local)
        for k, row in enumerate([*hard, *soft]):
            if row is None:
                self.ax[self._pos_g[k]] = 0.0
                sign, lower, used = 1.0, UNUSED_LOWER, False
            else:
                self.ax[self._pos_g[k]] = row.sign * row.g
                sign, lower, used = row.sign, row.lower, True
            if self.with_shares:
                self.ax[self._pos_t[k]] = -sign
            self.signs[k] = sign
            self.share_lower[k] = lower
            self.used[k] = used


class LocalQP(_SlotProblem):
    """ADMM local step: ``min |u - u_des|^2/2 + rho/2 |t - z + w|^2 + W sum(sigma)`` over
    ``x = [u, t, sigma]`` subject to the share rows (``t`` free, so always feasible) and the
    input polytope."""

    def __init__(self, dim: int, n_hard: int, n_soft: int,
                 polytope: tuple[FloatArray, FloatArray], rho: float, slack_weight: float,
                 n_local: int = 0) -> None:
        super().__init__(dim, n_hard, n_soft, polytope, with_shares=True, n_local=n_local)
        self.rho = rho
        diag = np.concatenate([np.ones(dim), np.full(self.n_share, rho), np.zeros(n_soft)])
        self.q = np.zeros(self.n_var)
        self.q[self.col_s :] = slack_weight
        self.stats = SolveStats()
        self._solver = osqp.OSQP()
        self._solver.setup(sp.diags(diag, format="csc"), self.q, self.a_matrix, self.lower,
                           self.upper, **OSQP_SETTINGS)
        self._infinity = float(self._solver.constant("OSQP_INFTY"))

    def load_step(self, u_des: FloatArray, hard: list[SlotRow | None],
                  soft: list[SlotRow | None], local: list[SlotRow | None] | None = None) -> None:
        """New step: new rows (one refactorisation) and new ``u_des``."""
        self._load_rows(hard, soft, local)
        self.lower[: self.n_share] = self.share_lower
        self.q[: self.dim] = -u_des
        c0 = time.thread_time()
        self._update(lower=self.lower, upper=self.upper, ax=self.ax)
        self.stats.native_cpu_s += time.thread_time() - c0

    def solve_round(self, z: FloatArray, w: FloatArray) -> tuple[FloatArray, FloatArray, str]:
        """One ADMM local step: returns ``(u, t, status)``; only ``q`` changes."""
        self.q[self.col_t : self.col_t + self.n_share] = -self.rho * (z - w)
        x, status = self._solve(q=self.q)
        if x is None or not status.startswith("solved") or not np.isfinite(x).all():
            self.stats.failures += 1
            # Keep the round going with the consensus value itself: a safe, neutral answer
            # (the commit step decides what is applied, not this).
            return np.zeros(self.dim), z - w, status
        return x[: self.dim].copy(), x[self.col_t : self.col_t + self.n_share].copy(), status


@dataclass(frozen=True, slots=True)
class CommitResult:
    u: FloatArray
    status: str  # "ok", "infeasible" (shares + input bound conflict: fallback used)
    violation_mps2: float  # worst hard share row violation of the applied u (0 when ok)
    slack_mps2: FloatArray  # formation slacks


class CommitQP(_SlotProblem):
    """Commit: ``min |u - u_des|^2/2 + W sum(sigma)`` with every share fixed.

    ``commit_slack_mps2``: how far a commit may miss a hard row and still be ``ok``
    (``Scenario.commit_slack_mps2``; the rows were built that much harder)."""

    def __init__(self, dim: int, n_hard: int, n_soft: int,
                 polytope: tuple[FloatArray, FloatArray], slack_weight: float,
                 n_local: int = 0, commit_slack_mps2: float = 0.0) -> None:
        super().__init__(dim, n_hard, n_soft, polytope, with_shares=False, n_local=n_local)
        self.slack_weight = slack_weight
        self.commit_slack_mps2 = commit_slack_mps2
        diag = np.concatenate([np.ones(dim), np.zeros(n_soft)])
        self._p = sp.diags(diag, format="csc")
        self.q = np.zeros(self.n_var)
        self.q[self.col_s :] = slack_weight
        self.stats = SolveStats()
        self._solver = osqp.OSQP()
        self._solver.setup(self._p, self.q, self.a_matrix, self.lower, self.upper,
                           **OSQP_SETTINGS)
        self._infinity = float(self._solver.constant("OSQP_INFTY"))
        self._rows_hard: list[SlotRow | None] = []

    def load_step(self, u_des: FloatArray, hard: list[SlotRow | None],
                  soft: list[SlotRow | None], local: list[SlotRow | None] | None = None) -> None:
        self._load_rows(hard, soft, local)
        self._rows_hard = list(hard)
        self.q[: self.dim] = -u_des
        c0 = time.thread_time()
        self._update(q=self.q, ax=self.ax)
        self.stats.native_cpu_s += time.thread_time() - c0

    def solve(self, t: FloatArray, brake_u: FloatArray) -> CommitResult:
        """Apply with shares ``t`` fixed.

        If the shares and the input bound conflict (or the solver fails), minimise the
        violation of the hard rows instead: first leaning towards ``u_des``, ``ok`` when that
        misses no row by more than the commit slack (plus ``COMMIT_FEASIBILITY_TOL_MPS2``,
        round-off at a polytope vertex), and otherwise leaning towards ``brake_u``, reported
        as ``infeasible``.
        """
        tightening = np.zeros(self.n_share)
        tightening[: self.kc] = COMMIT_TIGHTENING_MPS2
        lower = self.lower.copy()
        share_l = self.share_lower + self.signs * t + tightening
        lower[: self.n_share] = np.where(self.used, share_l, UNUSED_LOWER)
        x, status = self._solve_bounds(lower)
        if x is not None and status.startswith("solved") and np.isfinite(x).all():
            u = x[: self.dim].copy()
            if self._hard_violation(u, t) <= 1e-9:
                return CommitResult(u, "ok", 0.0, x[self.col_s :].copy())
        self.stats.failures += 1
        u_des = -self.q[: self.dim]
        u, viol = self._least_violation(t, u_des)
        if viol <= COMMIT_FEASIBILITY_TOL_MPS2 + self.commit_slack_mps2:
            return CommitResult(u, "ok", viol, np.zeros(self.kf))
        u, viol = self._least_violation(t, brake_u)
        return CommitResult(u, "infeasible", viol, np.zeros(self.kf))

    def _solve_bounds(self, lower: FloatArray) -> tuple[FloatArray | None, str]:
        """Solve with the row lower bounds ``lower``: ``(x, status)``."""
        return self._solve(lower=lower, upper=self.upper)

    def _hard_constraints(self, t: FloatArray) -> list[tuple[FloatArray, float]]:
        """Every hard row as ``(a, lo)``: ``a.u >= lo`` (shares with ``t`` fixed, local rows)."""
        out = []
        for k in range(self.kc):
            row = self._rows_hard[k]
            if row is not None:
                out.append((row.sign * row.g, row.lower + row.sign * float(t[k])))
        for row in self._local_rows:
            if row is not None:
                out.append((row.sign * row.g, row.lower))
        return out

    def _hard_violation(self, u: FloatArray, t: FloatArray) -> float:
        worst = 0.0
        for a, lo in self._hard_constraints(t):
            worst = max(worst, lo - float(a @ u))
        return worst

    def _least_violation(self, t: FloatArray, target: FloatArray) -> tuple[FloatArray, float]:
        """``least_violation`` of this commit's hard rows (shares ``t`` fixed) within its input
        polytope, and the violation it leaves (m/s^2)."""
        u = least_violation(self._hard_constraints(t), target, self.c_in, self.h_in)
        return u, self._hard_violation(u, t)


def least_violation(hard: list[tuple[FloatArray, float]], target: FloatArray,
                    c_in: FloatArray, h_in: FloatArray) -> FloatArray:
    """The control that violates the hard rows ``a.u >= lo`` (``hard``) least, nearest
    ``target`` among those, within the input polytope ``c_in u <= h_in``:
    ``min W_v/2 |sigma|^2 + |u - target|^2/2`` over ``a_k.u + sigma_k >= lo_k +
    COMMIT_TIGHTENING_MPS2``, ``sigma >= 0``; always feasible. Formation rows are left out
    here; they are soft anyway.

    Solved by DAQP, a dual active-set method for small dense QPs: exact to round-off in
    about 50 us. OSQP, whose first-order iterations the weight ``W_v`` conditions badly, ran
    into its iteration limit on 87 of the 88 calls of an example-3 run at 50 % loss (10 ms a
    call, two calls an infeasible commit: past a real-time step's budget on a busy machine)
    and left the polytope by a little; its answer, clipped back in, had a higher objective
    than DAQP's on 85 and never a lower one (``safeform bench --least-violation``;
    tests/property/test_least_violation.py holds DAQP's to OSQP's on random rows)."""
    dim, kc, n_facets = len(target), len(hard), len(h_in)
    n = dim + kc
    if kc == 0 and n_facets == 0:
        return np.array(target, dtype=np.float64)
    a_mat = np.zeros((kc + n_facets, n))
    lower = np.full(kc + n_facets, -_DAQP_INF)
    upper = np.full(kc + n_facets, _DAQP_INF)
    for k, (a_u, need) in enumerate(hard):
        a_mat[k, :dim] = a_u
        a_mat[k, dim + k] = 1.0
        lower[k] = need + COMMIT_TIGHTENING_MPS2
    a_mat[kc:, :dim] = c_in
    upper[kc:] = h_in
    # The first n bounds are simple bounds on the variables: u free, sigma >= 0.
    var_lower = np.concatenate([np.full(dim, -_DAQP_INF), np.zeros(kc)])
    var_upper = np.full(n, _DAQP_INF)
    hessian = np.diag(np.concatenate([np.ones(dim), np.full(kc, _VIOLATION_WEIGHT)]))
    x, _, exitflag, _ = daqp.solve(hessian, np.concatenate([-target, np.zeros(kc)]), a_mat,
                                   np.concatenate([var_upper, upper]),
                                   np.concatenate([var_lower, lower]),
                                   primal_tol=_DAQP_PRIMAL_TOL_MPS2)
    solved = exitflag >= 1 and bool(np.all(np.isfinite(x)))
    u = np.array(x[:dim] if solved else target, dtype=np.float64)
    # Never leave the input bound, even if the solver did.
    load = c_in @ u
    over = load > h_in
    if np.any(over):
        u = u * float(np.min(h_in[over] / load[over]))
    return u
