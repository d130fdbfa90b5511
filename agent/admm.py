"""Edge-share consensus ADMM as a sans-IO state machine.

Every coupling row ``g.(u_i - u_j) >= b`` (``i < j``) is split into a share ``t``: ``i``
promises ``g.u_i >= t``, ``j`` promises ``g.u_j <= t - b``. Each end keeps its own estimate of
``t`` and consensus ADMM drives the two together. Messages carry ``t + w`` (the local share plus
the scaled dual), so ``z = ((t_i + w_i) + (t_j + w_j)) / 2`` is the textbook consensus update;
with both values present it also re-centres the duals, which keeps the ends consistent after a
lost message. With over-relaxation (``admm.relaxation`` = alpha) each end sends
``alpha t + (1 - alpha) z + w`` instead: still one value per end, so both compute the same ``z``.

Rounds stop when this robot and every neighbour still in them say "settled" for a round: every
row's residuals below tolerance after the round before (round 0: every share where the warm
start put it, and this robot's round-0 residuals below tolerance too), so a step that barely
moved the rows costs one solve.

The machine takes numbers and messages in and gives messages and a control out; timing (round
timeouts, deadlines) belongs to the caller (``agent.step``), which calls ``on_round_timeout``.

Commit rule (safe at any round count and under any loss, delay, duplication or reordering):
per pair, ``B`` is the latest round whose ``z`` this end computed, ``A`` the latest computed
round the other end has acked (an ack names the one round the acker has *computed* ``z`` for
last, so both ends hold ``z^A``, bit for bit: both add the same two values in the same order).
Candidates ``S = {z^k : A <= k <= B}``, or, with no ``A``, every computed ``z^k`` plus the
initial split (``agent.hocbf.initial_split``: ``b`` in proportion to the two robots' input
bounds, ``b/2`` between robots of one bound). The first end enforces ``max(S)``, the second
``min(S)``.

Invariant: every ack an end ever sends names a round it computed before its commit, so at most
the ``B`` its commit uses. (An early ack may name a round below that end's ``A``; the proof
does not need it.) Proof that the row then holds: say ``A_i >= A_j`` (or only ``A_i``
exists). ``A_i`` is a round ``j`` acked, so ``j`` computed it before its commit and
``A_i <= B_j``; with ``A_j <= A_i`` it lies in ``S_j = [A_j, B_j]`` (or ``S_j`` holds every
computed round). It lies in ``S_i`` by definition. So both sets hold ``z^{A_i}``, the first end
enforces at least it and the second at most it: ``t_first >= t_second``, and the row holds
whatever each end's own slack. With no ``A`` at either end both sets hold the initial split
(both ends compute it from the same row and the same two bounds).

How the invariant is kept. Before a commit, an ack names the latest computed round, which is at
most the ``B`` the commit will use (``computed`` only grows). At ``commit`` the machine freezes
every pair: it computes no further round this step, so every later message (a late round, a
``done``) is answered with an ack of at most that ``B``. That covers every way a step ends:
rounds run out, everyone settled, the closing handshake, a deadline ``abort``, a neighbour's
withdrawal, a lost peer: all of them end in ``commit``, and nothing is computed after it.
Without the freeze, a robot that committed and then took a late round-K message computed
``z^K`` and acked it: the other end took ``A = K``, which was never in the first end's set
(``tests/unit/agent/test_admm_after_commit.py`` has the case: 0.26 m/s^2 of violation, both
ends ``ok``).

Received values must be finite: a non-finite share would make ``max``/``min`` of the
candidates meaningless, so a history entry with a non-finite value is ignored like a lost one
(the codec rejects such messages first; this is the second line).

Who shares rows, decided by the pair alone. Each robot decides its coupling from the states it
holds (``agent.coupling``'s rule over them) and builds a pair's rows from the two robots' states
with their *stamps* (the steps they were measured at, ``agent.peers``). Every message carries
the sender's stamps for the pair. The candidate rule above needs both ends to hold the same row
bit for bit, which they do exactly when both built it from the same states: the pair *agrees*
at an end once that end got a message of the other's with the same stamps, the same age (the
sample's age bound plus the states' age: a robot that missed its sample plans with the last
bound it got) and the same number of rows (the same coupling decision). An end whose pair
agrees commits by the rule above. Any other end (nothing came, other stamps or rows heard, the
other end withdrew) takes every row of the pair whole: the first end enforces ``g.u_i >= b +
u_max_j``, the second ``g.u_j <= -u_max_i - b`` (each assumes the other's own bound,
``protocol.fleet``), which keeps the row against any control of the other within its bound,
whatever the other end enforces. Not even a pair built from both states of the step itself may
keep the initial split without a message: the other end may hold no state
of this robot at all (every one lost), and then it has no row with it to take
(``tests/property/test_interleavings.py`` found that case: 1.07 m/s^2 of violation). An end
that gets older stamps than its own rebuilds the pair from them (``PeerStates`` keeps a few
steps of every robot), so the two usually agree within a message; one that gets newer stamps
waits for the other to do so. A message for a pair this end does not hold (it decided not to
couple) is answered with a withdrawal, so the other end stops waiting for it and takes the row
whole.

Rows agreed ahead. When a message takes a step or more to arrive, no message of a step comes
back within it, and every pair above would be taken whole. So every message also names the
steps of the receiver's own states the sender holds (``ShareEntry.holds``). A robot that does
not hold both states of the step, but heard from the other end (in a message of step
``k - L`` or later, ``L = admm.agreement_lag_steps``) that it holds this robot's state of step
``k - L``, and holds both states of ``k - L`` itself, builds the pair from those and counts it
agreed before any message: it commits by the rule above (with nothing computed, the initial
split). Why that is safe: the other end then holds a state of this robot (it said so, and keeps
``L`` plus a few steps of every robot), so it has a row with it. Either it built the same pair
from the same states (it heard the same of ours: the very same row, both ends commit by the
rule), or it took the row whole against this robot's worst case, or alone (uncoupled), or found
it cannot bind from its own states with their ages: each of those keeps the row whatever this
end does. The one way to have no row, holding no state of this robot, is what the ack rules
out: a robot forgets states only when it loses the sim, which takes far longer than ``L``
steps of silence (``agent.step``) or its token going, and the others then drop what it said.

Rounds of earlier steps. When a message takes a step or more, a step's values reach the other
end in a later step, and rows agreed ahead with nothing else would be held at the initial split
step after step (eight robots swapping places at 50 ms one way stopped for good so). So an end
keeps each pair as it committed it for ``window`` steps (``admm.agreement_lag_steps``), takes
the entries of those steps whenever they come, and computes their rounds: a round is a
``(step, round)`` key, every key of an earlier step ordering before this step's, and the
commit rule above runs over keys. A round ``(s, k)`` is a candidate of step ``m``'s rows when
``m - window <= s < m`` and the rows are of the same kinds, moved on to them as the warm start
moves a consensus (``z + (b_m - b_s) / 2``); both ends compute it bit for bit from the same two
values and the same two rows, and decide whether it is a candidate from the same facts. An ack
names the latest key computed, so a message of step ``m`` can ack a round of step ``s``
(``ack_step``). The proof is the one above over keys: every ack an end sends names a key it
computed before its commit and keeps while it is a candidate. The freeze covers the keys of
earlier steps too: an entry of an earlier step that comes after this step's commit waits
until the next step begins. The newest consensus and its dual update, however late, are the
next step's warm start (online ADMM: the rows change little from step to step). What an end
keeps of a neighbour is of one machine of it: every message names the first step of its
sender's machine (``since``), a later one voids the records (a robot that lost the sim, or a
restarted one, starts a fresh machine), and a robot that leaves the run is forgotten
(``forget``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from agent.coupling import CouplingTracker, formation_neighbours
from agent.fallback import withdrawal
from agent.hocbf import (
    CouplingRow,
    HocbfGains,
    LocalRow,
    initial_split,
    noncooperative_row,
    obstacle_rows,
    pair_rows,
    row_could_bind,
    speed_cap_row,
)
from agent.local_qp import CommitQP, LocalQP, SlotRow
from agent.nominal import nominal_control
from agent.rows import HeldRows, OwnRow, local_row, share_row
from agent.schedules import FormationSchedule
from protocol.arrays import FloatArray
from protocol.dynamics import braking_mps2
from protocol.messages import Command, ShareEntry, ShareRound, Tick, trusted
from protocol.polytope import input_polytope
from protocol.reach import could_bind, pair_distance_m
from protocol.scenario import Scenario

# (lo, hi, step, common step) -> both robots' states of the common step moved on to the step,
# or None when not held: ``agent.peers.PeerStates.common``.
PairStates = Callable[[int, int, int, int],
                      "tuple[FloatArray, FloatArray, FloatArray, FloatArray] | None"]

# Rows taken alone a robot's QPs have room for at first, per coupling neighbour (grown when a
# step needs more: ``RobotAdmm._fit_local_slots``).
NONCOOP_SLOTS_PER_NEIGHBOUR = 2


@dataclass(slots=True)
class _Pair:
    """One neighbour's shared rows during one step."""

    neighbour: int
    first: bool
    rows: list[CouplingRow]
    slots: list[int]  # QP share-slot index of each row
    b: FloatArray
    z: FloatArray
    w: FloatArray
    split: FloatArray  # the initial split of ``b`` by authority (``hocbf.initial_split``)
    other_u_max_mps2: float  # the other robot's own input bound, for a row taken whole
    own_t: dict[int, FloatArray] = field(default_factory=dict)
    own_v: dict[int, FloatArray] = field(default_factory=dict)
    own_flags: dict[int, tuple[bool, ...]] = field(default_factory=dict)
    own_sent: list[tuple[int, tuple[float, ...]]] = field(default_factory=list)  # own_v, sent
    theirs: dict[int, FloatArray] = field(default_factory=dict)
    uncomputed: list[int] = field(default_factory=list)  # rounds of ``theirs`` not computed
    their_settled: dict[int, bool] = field(default_factory=dict)
    computed: dict[int, FloatArray] = field(default_factory=dict)
    acks: set[int] = field(default_factory=set)
    # Per row: both residuals below tolerance after the latest round closed (Python bools:
    # read per message and per round, where a numpy reduction cost more than the rest).
    converged: tuple[bool, ...] = ()
    frozen_at: int | None = None
    peer_done: bool = False
    committed: bool = False  # frozen at commit: no round is computed after it (the invariant)
    stamps: tuple[int, int] = (-1, -1)  # the steps of the states (lower id first) rows use
    # The age the rows' margins are for: the sample's bound + the older state's own age
    # (both ends compare it: rows of other ages are other rows).
    age_s: float = 0.0
    agreed: bool = False  # the other end built the same rows (module docstring)
    disagreed: bool = False  # the other end built other rows, or none: never agrees
    renegotiating: bool = False  # moving to the other end's older states: rounds wait
    newest: int = -1  # the latest round computed (-1: none)
    idx: NDArray[np.intp] = field(default_factory=lambda: np.zeros(0, dtype=np.intp))
    kinds: tuple[str, ...] = ()  # each row's kind, in order (set from ``rows``)

    def __post_init__(self) -> None:
        self.idx = np.asarray(self.slots, dtype=np.intp)  # ``slots`` for indexing
        self.kinds = tuple(r.kind for r in self.rows)

    def whole_share(self) -> FloatArray:
        """The share that keeps every collision row whatever the other end does within its
        own bound; a soft formation row keeps its initial split (it yields anyway, and taken
        whole at both ends it would pull the pair apart with all it has)."""
        hard = np.array([r.kind == "collision" for r in self.rows], dtype=bool)
        u_other = self.other_u_max_mps2
        whole = self.b + u_other if self.first else np.full(len(self.b), -u_other)
        share: FloatArray = np.where(hard, whole, self.split)
        return share

    def latest_computed(self) -> int:
        return self.newest


Key = tuple[int, int]  # (step, round): every round of an earlier step orders before this one's


@dataclass(slots=True)
class _Ledger:
    """One neighbour's rounds of earlier steps (module docstring, "Rounds of earlier steps")."""

    since: int = -1  # the first step of the neighbour's machine these records are from
    past: dict[int, _Pair] = field(default_factory=dict)  # step -> the pair as committed
    acks: set[Key] = field(default_factory=set)  # rounds of earlier steps it acked


def _compute(pair: _Pair) -> list[int]:
    """Compute ``z`` of every round both ends' values of are in; returns the new rounds.
    Only the rounds of the other end's values not computed yet are looked at: a round's own
    value comes before or after its other value, and a step's rounds would otherwise be
    scanned again at every message (quadratic in the rounds)."""
    if not pair.uncomputed:
        return []
    new = []
    waiting = []
    for k in pair.uncomputed:
        mine = pair.own_v.get(k)
        if mine is None:
            waiting.append(k)
            continue
        theirs = pair.theirs[k]
        first, second = (mine, theirs) if pair.first else (theirs, mine)
        pair.computed[k] = 0.5 * (first + second)
        new.append(k)
        if k > pair.newest:
            pair.newest = k
    pair.uncomputed = waiting
    return new


def _same_rows(pair: _Pair, msg: ShareEntry) -> bool:
    """Whether ``msg``'s sender built ``pair``'s very rows: states of one step, the same
    stamps, the same age and as many values as rows."""
    if msg.stamps != pair.stamps or pair.stamps[0] != pair.stamps[1] or msg.age_s != pair.age_s:
        return False
    n_rows = len(pair.rows)
    for _, values in msg.history:  # noqa: SIM110 (a loop, not all(): runs for every entry)
        if len(values) != n_rows:
            return False
    return True


@dataclass(frozen=True, slots=True)
class _StepStates:
    """What a step's pairs are built from (kept for rebuilding one mid-step)."""

    step: int
    p: FloatArray
    v: FloatArray
    stamps: NDArray[np.int64]
    offsets: tuple[FloatArray, FloatArray, FloatArray]
    partners_coupled: list[int]
    age_s: float
    common: PairStates | None


@dataclass(frozen=True, slots=True)
class StepResult:
    """What a robot applies for one step, and how it got there."""

    step: int
    u: FloatArray
    u_des: FloatArray
    status: str  # ok | infeasible
    rounds: int
    primal_residual_mps2: float
    dual_residual_mps2: float
    violation_mps2: float
    solve_time_s: float
    shares: dict[int, FloatArray]  # neighbour -> committed share per row
    messages_sent: int


@dataclass(frozen=True, slots=True)
class _Memory:
    """What a pair's rows ended at last step, for the warm start."""

    z: FloatArray
    w: FloatArray
    b: FloatArray
    key: Key  # the round it is the consensus of


class RobotAdmm:
    """One robot's side of the consensus ADMM."""

    def __init__(self, robot: int, scenario: Scenario, *, max_rounds: int | None = None) -> None:
        self.robot = robot
        self.scenario = scenario
        self.n = scenario.n_robots
        self.dim = scenario.dim
        self.safety = scenario.safety
        self.gains = HocbfGains.from_safety(scenario.safety)
        self.rho = scenario.admm.rho
        self.alpha = scenario.admm.relaxation
        self.tol = scenario.admm.tolerance_mps2
        self.history = scenario.admm.history_rounds
        self.max_rounds = scenario.admm.max_rounds if max_rounds is None else max_rounds
        self.schedule = FormationSchedule(scenario)
        self.formation_adj = formation_neighbours(scenario.formation_edges(), self.n)
        self.f_neighbours = self.formation_adj[robot]
        self.others = [j for j in range(self.n) if j != robot]
        self.fleet = scenario.fleet()
        self.u_max_mps2 = float(self.fleet.u_max_mps2[robot])  # this robot's own bound
        polytope = input_polytope(self.dim, self.safety.input_facets, self.u_max_mps2)
        self.kc, self.kf = scenario.max_neighbours(), len(self.f_neighbours)
        # A robot with a sensing range builds rows only for the obstacles it sensed
        # (``sense``) and keeps its speed cap (one more local row).
        self.sensing = not math.isinf(float(self.fleet.sensing_range_m[robot]))
        self.speed_cap_mps = float(scenario.speed_caps_mps()[robot])
        self._sighted: dict[int, tuple[FloatArray, FloatArray, float]] = {}
        self.n_obstacles = len(scenario.obstacles) + (1 if self.sensing else 0)
        # Robots handled alone (uncoupled but close, or lost): padded like the shares, so the
        # QPs' sparsity stays fixed, and grown (the QPs rebuilt) on the step that needs more
        # (``_fit_local_slots``), so no row that could bind is ever left out. A fixed 2 kc
        # overflowed in dense jams (by 1 row in a 20-robot antipodal swap, by up to 29 at 50
        # robots, kc = 6); one slot per other robot made every QP grow with N (49 empty rows
        # a round at 50 robots). Start there, double when short, never shrink.
        self._polytope = polytope
        self.n_noncoop = min(self.n - 1, NONCOOP_SLOTS_PER_NEIGHBOUR * max(self.kc, 1))
        self.commit_slack_mps2 = scenario.commit_slack_mps2()
        self._build_qps()
        self.coupling = CouplingTracker(scenario.coupling, self.kc)
        self.disturbance_mps2 = scenario.disturbance.max_mps2
        self.row_margin_mps2 = scenario.row_margin_mps2()  # disturbance + commit slack
        self.local_rows: list[LocalRow] = []
        self._stuck_s = 0.0
        self._goal = scenario.goal_positions()[robot]
        self._memory: dict[int, _Memory] = {}
        self._future: list[tuple[int, int, ShareEntry]] = []  # (step, src, entry)
        # Rounds of earlier steps: kept for ``window`` steps, per neighbour; entries of an
        # earlier step that came after this step's commit wait for the next step.
        self.window = scenario.admm.agreement_lag_steps
        self._ledgers: dict[int, _Ledger] = {}
        self._late: list[tuple[int, int, ShareEntry]] = []
        self.since = -1  # the first step of this machine
        self._settled: dict[int, bool] = {}
        self.step = -1
        self.round = -1
        self._solves = 0
        self.finished = True
        self.closing = False
        self.pairs: dict[int, _Pair] = {}
        self._built: _StepStates | None = None
        self._hard: list[SlotRow | None] = []
        self._soft: list[SlotRow | None] = []
        self._local_slots: list[SlotRow | None] = []
        self.u_des = np.zeros(self.dim)
        self.messages_sent = 0
        self._solve_time_s = 0.0
        self._residuals = (0.0, 0.0)
        self._v_self = np.zeros(self.dim)
        # Per robot: how much older than the step its state is, and whether the silence model
        # moved that state on (``agent.peers``).
        self._stale_s = np.zeros(self.n)
        self._modelled = np.zeros(self.n, dtype=bool)
        self._age_bound_s = 0.0  # the sample's bound: the age every state has at least
        self._nominal_failed = False
        self._holds: Callable[[int], tuple[int, ...]] | None = None

    # ------------------------------------------------------------------ step set-up

    def _build_qps(self) -> None:
        n_local = self.n_obstacles + self.n_noncoop
        w_slack = self.safety.formation_slack_weight
        local = LocalQP(self.dim, self.kc, self.kf, self._polytope, self.rho, w_slack, n_local)
        commit_qp = CommitQP(self.dim, self.kc, self.kf, self._polytope, w_slack, n_local,
                             commit_slack_mps2=self.commit_slack_mps2)
        previous: LocalQP | None = getattr(self, "local", None)
        previous_commit: CommitQP | None = getattr(self, "commit_qp", None)
        if previous is not None and previous_commit is not None:  # rebuilt: the counts go on
            local.stats, commit_qp.stats = previous.stats, previous_commit.stats
        self.local: LocalQP = local
        self.commit_qp: CommitQP = commit_qp

    def _fit_local_slots(self, needed: int) -> None:
        """Rebuild the QPs with room for ``needed`` rows taken alone, if they have less."""
        if needed > self.n_noncoop:
            self.n_noncoop = min(self.n - 1, max(needed, 2 * self.n_noncoop))
            self._build_qps()

    def sense(self, sample: Tick) -> None:
        """Remember what the robot's sensor detected in ``sample`` (``protocol.sensing``):
        each obstacle where it was seen, with its velocity then and the time."""
        for k, (centre, velocity) in sample.sightings().items():
            self._sighted[k] = (centre, velocity, float(sample.t_s))

    def begin_step(self, step: int, t_s: float, p: FloatArray, v: FloatArray,
                   uncooperative: Collection[int] = (),
                   u_des: FloatArray | None = None, age_s: float = 0.0, *,
                   visible: Collection[int] | None = None,
                   stamps: NDArray[np.int64] | None = None,
                   staleness_s: FloatArray | None = None,
                   modelled: Collection[int] = (),
                   common: PairStates | None = None,
                   nominal_at: tuple[float, FloatArray, FloatArray] | None = None,
                   holds: Callable[[int], tuple[int, ...]] | None = None,
                   held_by: Mapping[int, Collection[int]] | None = None
                   ) -> list[ShareRound]:
        """Start step ``step`` from the states (N, dim) this robot holds; returns round-0
        messages.

        ``uncooperative``: robots not to share rows with (lost, crashed); their rows are taken
        whole, against their worst case. ``u_des``: the nominal control to filter (default:
        the formation-tracking controller). ``age_s``: the bound on the states' age the sensor
        sample carries (real-time mode), for the dynamic safety margin; the same at every
        robot for one step.

        ``visible``: the robots whose states ``p``, ``v`` hold (None: all). ``stamps``: the
        step each state was measured at (None: all of ``step``); ``staleness_s``: how much
        older than the step each state is (s; None: 0), added to ``age_s`` for the rows built
        from it (``agent.peers``); ``modelled``: the robots whose states the silence model
        moved on (``Assembled.silent``), whose staleness is charged to their own bound
        alone (``protocol.reach.pair_distance_m``'s ``stale_s``; every other state's to the
        pair's, as its age). The coupling is decided here from the states held.
        ``common(lo, hi, step)``: the pair's states of the latest step both robots' states
        are held at (``PeerStates.common``); a pair's rows are built from them, so both ends
        build the same rows when they hold the same freshest states (None: from ``p``, ``v``).
        ``nominal_at``: ``(t, p_own, v_own)``, the time the control will take effect and this
        robot's own state then (real time: a control is applied a latch delay after its
        sample); the nominal control is computed for that moment, the others moved on to it
        at constant velocity, so a delay does not turn the formation's PD into an
        oscillation. The rows stay those of the step's states with the margin of their age,
        which covers the delay. None: the step's time and states.

        ``holds(j)``: the steps of robot ``j``'s states this robot holds, named in every
        message to ``j`` (None: none named). ``held_by[j]``: the steps of this robot's own
        states robot ``j`` said it holds, in a message of step ``step - agreement_lag_steps``
        or later; a pair whose states of this step are not both held is then built from both
        states of that step and is agreed before any message (module docstring). None: no
        pair is agreed ahead (a step planned without its sample: its age bound is not the
        step's).
        """
        self.step = step
        if self.since < 0:
            self.since = step
        self.round = -1
        self._solves = 0
        self.finished = False
        self._take_late()
        self.closing = False
        self.messages_sent = 0
        self._solve_time_s = 0.0
        self._residuals = (0.0, 0.0)
        self._settled = {}
        ref = self.schedule.at(t_s)
        self._v_self = v[self.robot].copy()
        # The robots whose states this robot holds: nothing is built from any other.
        held = set(range(self.n)) if visible is None else set(visible)
        if u_des is None:
            t_nom, p_nom, v_nom, ref_nom = t_s, p, v, ref
            if nominal_at is not None:
                t_nom = nominal_at[0]
                p_nom = p + v * (t_nom - t_s)
                v_nom = v.copy()
                p_nom[self.robot], v_nom[self.robot] = nominal_at[1], nominal_at[2]
                ref_nom = self.schedule.at(t_nom)
            u_des = nominal_control(self.robot, p_nom, v_nom, ref_nom,
                                    [j for j in self.f_neighbours if j in held],
                                    self.scenario.nominal, self.u_max_mps2)
            if self.scenario.goals is not None:
                u_des = u_des + self._deadlock_push(t_nom, p_nom[self.robot],
                                                    v_nom[self.robot])
        self.u_des = np.asarray(u_des, dtype=np.float64).copy()
        # A non-finite nominal (a gain overflow, a broken schedule) must not reach the QP:
        # brake instead and say so at commit.
        self._nominal_failed = not bool(np.isfinite(self.u_des).all())
        if self._nominal_failed:
            self.u_des = braking_mps2(v[self.robot], self.scenario.nominal.kd_per_s,
                                      self.u_max_mps2)
        if stamps is None:
            stamps = np.full(self.n, step, dtype=np.int64)
        if staleness_s is None:
            staleness_s = np.zeros(self.n)
        self._stale_s = np.asarray(staleness_s, dtype=np.float64)
        self._modelled = np.zeros(self.n, dtype=bool)
        self._modelled[list(modelled)] = True
        self._age_bound_s = age_s
        self.coupling.update(p)
        coupled = self.coupling.neighbours_of(self.robot)
        away = set(uncooperative) | (set(range(self.n)) - held)
        partners_coupled = [j for j in sorted(coupled) if j not in away]
        partners = sorted((set(partners_coupled) | set(self.f_neighbours)) - away)
        self.pairs = {}
        self._hard = [None] * self.kc
        self._soft = [None] * self.kf
        self._built = _StepStates(step, p, v, stamps, (ref.offsets, ref.offsets_d1,
                                                        ref.offsets_d2),
                                  partners_coupled, age_s, common)
        self._holds = holds
        ahead = step - self.scenario.admm.agreement_lag_steps
        for j in partners:
            common_step = None
            pair = None
            if common is not None:
                common_step = min(int(stamps[self.robot]), int(stamps[j]))
                if common_step < step and held_by is not None and ahead >= 0 \
                        and ahead in held_by.get(j, ()):
                    pair = self._build_pair(j, ahead)
                    if pair is not None:
                        pair.agreed = True  # agreed ahead: the other end holds these states
            if pair is None:
                pair = self._build_pair(j, common_step)
            if pair is None:
                pair = self._build_pair(j, None)
            assert pair is not None
            if pair.stamps[0] != pair.stamps[1]:
                # Built from states of two steps: the other end cannot have built the same
                # rows; taken whole, and the other end is told at once.
                self._give_up(pair)
            self.pairs[j] = pair
        self._local_slots = self._local_rows(t_s, p, v, set(partners_coupled), visible)
        self._load_qps()
        out = [self._message(pr, -1, done=True) for pr in self.pairs.values() if pr.disagreed]
        if self.max_rounds == 0 or not self.pairs:
            self.finished = True
            return out
        out += self._start_round(0)
        pending, self._future = self._future, []
        for step_src_entry in pending:
            out += self.on_entry(*step_src_entry)
        return out

    def _build_pair(self, j: int, common_step: int | None) -> _Pair | None:
        """Pair ``j``'s rows from this step's states (``common_step`` None) or from both
        robots' states of ``common_step`` (None if they are not held); fills its QP slots."""
        st = self._built
        assert st is not None
        lo, hi = min(self.robot, j), max(self.robot, j)
        pair_p, pair_v = st.p, st.v
        stamps = (int(st.stamps[lo]), int(st.stamps[hi]))
        age_s, stale_s = self._pair_ages(lo, hi)
        if common_step is not None:
            assert st.common is not None
            shared = st.common(lo, hi, st.step, common_step)
            if shared is None:
                return None
            p_lo, v_lo, p_hi, v_hi = shared
            pair_p, pair_v = st.p.copy(), st.v.copy()
            pair_p[lo], pair_v[lo], pair_p[hi], pair_v[hi] = p_lo, v_lo, p_hi, v_hi
            stamps = (common_step, common_step)
            age_s = st.age_s + (st.step - common_step) * self.scenario.dt_s
            stale_s = (0.0, 0.0)
        is_edge = j in self.f_neighbours
        bounds = self.fleet.pair(lo, hi)
        rows = pair_rows(lo, hi, pair_p, pair_v, self.safety, self.gains,
                         st.offsets if is_edge else None,
                         collision=j in st.partners_coupled,
                         disturbance_mps2=self.disturbance_mps2, age_s=age_s,
                         dt_s=self.scenario.dt_s, pair=bounds, stale_s=stale_s,
                         commit_slack_mps2=self.commit_slack_mps2)
        kc = self.kc
        first = self.robot == lo
        sign = 1.0 if first else -1.0
        slots = [st.partners_coupled.index(j) if r.kind == "collision"
                 else kc + self.f_neighbours.index(j) for r in rows]
        for r, slot in zip(rows, slots, strict=True):
            slot_row = SlotRow(r.g, sign, 0.0 if first else r.b)
            if r.kind == "collision":
                self._hard[slot] = slot_row
            else:
                self._soft[slot - kc] = slot_row
        b = np.array([r.b for r in rows])
        split = initial_split(b, bounds)
        mem = self._memory.get(j)
        if mem is not None and len(mem.b) == len(b):
            # Warm start: last step's consensus, shifted by half the change of b.
            # Both halves measured on the paper scenarios: shifting z and keeping w needs
            # the fewest rounds (ex2: mean 4.4 vs 7.1 from a cold half split).
            z0, w0 = mem.z + (b - mem.b) / 2.0, mem.w.copy()
        else:
            z0, w0 = split.copy(), np.zeros(len(b))
        return _Pair(j, first, rows, slots, b, z0, w0, split, float(self.fleet.u_max_mps2[j]),
                     converged=(False,) * len(rows), stamps=stamps,
                     age_s=age_s + max(stale_s))

    def _load_qps(self) -> None:
        self.local.load_step(self.u_des, self._hard, self._soft, self._local_slots)
        self.commit_qp.load_step(self.u_des, self._hard, self._soft, self._local_slots)

    def _give_up(self, pair: _Pair) -> None:
        """No rows to trade with this pair this step: its rows are taken whole."""
        pair.disagreed = True
        pair.agreed = False
        pair.renegotiating = False
        pair.theirs.clear()
        pair.uncomputed.clear()
        pair.computed.clear()
        pair.newest = -1
        if pair.frozen_at is None:
            pair.frozen_at = -1
        pair.z = pair.whole_share()
        pair.w = np.zeros(len(pair.rows))

    def apply_command(self, command: Command) -> str | None:
        """A runtime ``formation``/``goal`` command (see ``FormationSchedule.apply_command``);
        returns why it was refused, or None. Safety never depends on it: the collision rows
        use only states, so robots that apply a command a step apart stay safe."""
        return self.schedule.apply_command(command.name, dict(command.args), self.scenario.dt_s)

    def _deadlock_push(self, t_s: float, p_i: FloatArray, v_i: FloatArray) -> FloatArray:
        """Goal swaps deadlock when robots block each other symmetrically; a robot that has been
        (nearly) still away from its goal for a while pushes sideways, always to the right of
        its goal direction, so the robots circulate instead of waiting forever."""
        goals = self.scenario.goals
        assert goals is not None
        to_goal = self._goal - p_i
        dist = float(np.linalg.norm(to_goal))
        stuck = (t_s > goals.start_time_s and dist > goals.tolerance_m
                 and float(np.linalg.norm(v_i)) < goals.stuck_speed_mps)
        self._stuck_s = self._stuck_s + self.scenario.dt_s if stuck else 0.0
        if self._stuck_s < goals.stuck_after_s or dist == 0.0:
            return np.zeros(self.dim)
        direction = to_goal / dist
        if self.dim == 2:
            right = np.array([direction[1], -direction[0]])
        else:
            right = np.cross(direction, [0.0, 0.0, 1.0])
            if float(np.linalg.norm(right)) < 1e-6:
                right = np.cross(direction, [1.0, 0.0, 0.0])
            right = right / float(np.linalg.norm(right))
        push: FloatArray = goals.push_mps2 * right
        return push

    def _local_rows(self, t_s: float, p: FloatArray, v: FloatArray, coupled: set[int],
                    visible: Collection[int] | None) -> list[SlotRow | None]:
        """Obstacle rows, then the rows of every uncoupled robot that could still collide."""
        i = self.robot
        ages = self._age_bound_s + self._stale_s  # per robot: its state's whole age
        known = None
        if self.sensing:  # what it sensed, moved on from where it was seen at its velocity
            known = {k: (centre + velocity * (t_s - seen_s), velocity)
                     for k, (centre, velocity, seen_s) in self._sighted.items()}
        rows = obstacle_rows(i, t_s, p[i], v[i], self.scenario, self.gains, self.fleet,
                             float(ages[i]), known=known)
        if self.sensing:
            cap = speed_cap_row(v[i], self.speed_cap_mps, self.u_max_mps2, self.scenario.dt_s)
            if cap is not None:
                g_cap, b_cap, h_cap = cap
                rows.append(LocalRow(i, "speed", -1, g_cap, b_cap + self.commit_slack_mps2,
                                     h_cap))
        others = self.others if visible is None else sorted(set(visible) - {i})
        # The one loop over every other robot: a vectorised conservative test first
        # (``protocol.reach.could_bind``), exact rows only for the robots it keeps. It never drops a
        # row that binds, so the rows (and their order) are the ones the full loop builds.
        candidates = self.within_reach(p, v, ages, [j for j in others if j not in coupled])
        alone: list[LocalRow] = []
        for j in candidates:
            bounds = self.fleet.pair(i, j)
            pair_age_s, stale_s = self._pair_ages(i, j)
            d_pair = pair_distance_m(self.safety, v[i] - v[j], pair_age_s, self.scenario.dt_s,
                                     bounds, stale_s)
            # The other robot may also be pushed by the disturbance: its worst is its own
            # u_max + dist. This robot allows itself its disturbance and its commit slack.
            worst_other = bounds.u_max_j_mps2 + self.disturbance_mps2
            g, b, h = noncooperative_row(i, j, p, v, d_pair, self.gains, worst_other)
            b += self.row_margin_mps2
            # b - worst_other + own margin is the shared row's b with its 2 (dist + slack).
            if row_could_bind(b - worst_other + self.row_margin_mps2,
                              bounds.closing_accel_mps2):
                alone.append(LocalRow(i, "noncooperative", j, g, b, h))
        alone.sort(key=lambda r: -r.b)  # most demanding first, as before slots were per robot
        self._fit_local_slots(len(alone))
        self.local_rows = rows + alone
        slots: list[SlotRow | None] = [SlotRow(r.g, 1.0, r.b) for r in rows]
        slots += [SlotRow(r.g, 1.0, r.b) for r in alone]
        slots += [None] * (self.n_obstacles + self.n_noncoop - len(slots))
        return slots

    def _pair_ages(self, i: int, j: int) -> tuple[float, tuple[float, float]]:
        """The age a pair's rows are built for (the sample's bound + the older ordinary
        state's staleness) and each end's staleness charged to its own bound (a modelled
        state's, else 0): ``protocol.reach.pair_distance_m``'s ``age_s`` and ``stale_s``."""
        stale, modelled = self._stale_s, self._modelled
        ordinary = [float(stale[r]) for r in (i, j) if not modelled[r]]
        own = (float(stale[i]) if modelled[i] else 0.0, float(stale[j]) if modelled[j] else 0.0)
        return self._age_bound_s + max(ordinary, default=0.0), own

    def within_reach(self, p: FloatArray, v: FloatArray, ages_s: FloatArray,
                     robots: list[int]) -> list[int]:
        """Of ``robots``, the ones a collision row with this robot could bind for at the states
        ``p, v`` (N, dim) of ages ``ages_s`` (N,): ``protocol.reach.could_bind``, a vectorised
        conservative test that never drops a robot whose row binds."""
        if not robots:
            return []
        i, ids = self.robot, np.asarray(robots)
        # One age for the vectorised test, the oldest: it only ever keeps more robots.
        oldest_s = float(np.max(np.maximum(ages_s[ids], ages_s[i])))
        keep = could_bind(p[i] - p[ids], v[i] - v[ids], self.safety, self.gains.a1,
                          self.gains.a2, self.row_margin_mps2, oldest_s,
                          self.scenario.dt_s, barrier_m=self.fleet.barrier_to_m(i, ids),
                          closing_accel_mps2=self.fleet.closing_to_mps2(i, ids))
        return [int(j) for j in ids[keep]]

    # ------------------------------------------------------------------ rounds

    def _stacked(self) -> tuple[FloatArray, FloatArray]:
        n_share = self.local.n_share
        z, w = np.zeros(n_share), np.zeros(n_share)
        for pair in self.pairs.values():
            z[pair.idx] = pair.z
            w[pair.idx] = pair.w
        return z, w

    def _start_round(self, k: int) -> list[ShareRound]:
        self.round = k
        self._solves = k + 1
        z, w = self._stacked()
        t0 = time.perf_counter()
        _, t, _ = self.local.solve_round(z, w)
        self._solve_time_s += time.perf_counter() - t0
        active = [p for p in self.pairs.values() if p.frozen_at is None]
        if k == 0:
            # Round 0's flags: the share already sits at the warm start (a fixed point of the
            # rounds when both ends say so), so a step that changed little ends after one.
            at_start = np.abs(t - z) < self.tol
            for pair in active:
                pair.converged = tuple(at_start[pair.idx].tolist())
        # Settled: every row of this robot converged after the previous round (round 0: at
        # the warm start).
        self._settled[k] = all(all(p.converged) for p in active)
        # Over-relaxed: the value sent is alpha t + (1 - alpha) z + w; the dual update at
        # close (w <- value - z^k) is then the relaxed one too. Every slot at once: a pair's
        # rows are its slots of these vectors.
        relaxed = t if self.alpha == 1.0 else self.alpha * t + (1.0 - self.alpha) * z
        values = relaxed + w
        out = []
        for pair in active:
            own = values[pair.idx]
            pair.own_t[k] = t[pair.idx]
            pair.own_v[k] = own
            pair.own_sent.append((k, tuple(own.tolist())))
            pair.own_flags[k] = pair.converged
            out.append(self._message(pair, k))
            self._try_compute(pair)
        return out

    def _message(self, pair: _Pair, k: int, done: bool = False) -> ShareRound:
        # Rounds are started in order, so own_sent is sorted: the newest up to k, last.
        sent = pair.own_sent
        upto = sent if not sent or sent[-1][0] <= k else [e for e in sent if e[0] <= k]
        # trusted: every value is already of its field's exact type (ints, a bool tuple,
        # Python floats from tolist()); validation here was pure overhead on the hot path.
        ack_step, ack = self._latest_key(pair)
        msg = trusted(ShareRound, {
            "dst": int(pair.neighbour),
            "history": tuple(upto[-self.history:]),
            "ack": ack, "ack_step": ack_step, "converged": pair.own_flags.get(k, ()),
            "settled": self._settled.get(k, False), "done": done, "stamps": pair.stamps,
            "holds": () if self._holds is None else self._holds(pair.neighbour),
            "age_s": pair.age_s, "since": self.since, "step": int(self.step),
            "src": int(self.robot)})
        self.messages_sent += 1
        return msg

    def _latest_key(self, pair: _Pair) -> Key:
        """The latest round this end computed with ``pair``'s neighbour, of this step or an
        earlier one ((-1, -1): none): what its messages ack."""
        if pair.newest >= 0:
            return self.step, pair.newest
        latest = (-1, -1)
        ledger = self._ledgers.get(pair.neighbour)
        if ledger is not None:
            for s, old in ledger.past.items():
                if old.newest >= 0:
                    latest = max(latest, (s, old.newest))
        return latest

    def _try_compute(self, pair: _Pair) -> None:
        if pair.committed or not pair.uncomputed:
            return  # an ack after the commit must not name a round the commit did not see
        _compute(pair)

    def _ledger(self, src: int, since: int) -> _Ledger | None:
        """The records of ``src``'s earlier rounds, if its messages still come from the machine
        they are of (a fresh machine of ``src`` starts them anew; one of an older machine is
        not taken)."""
        ledger = self._ledgers.get(src)
        if ledger is not None and since == ledger.since:  # the usual case: nothing changes
            return ledger
        if not 0 <= src < self.n or src == self.robot:
            return None
        if ledger is None:
            ledger = self._ledgers[src] = _Ledger()
        if since > ledger.since:
            if ledger.since >= 0:
                ledger.past.clear()
                ledger.acks.clear()
                self._memory.pop(src, None)
            ledger.since = since
        return ledger if since == ledger.since else None

    def forget(self, robot: int) -> None:
        """Drop what earlier steps left of ``robot`` (it left the run: it may come back with
        a fresh machine)."""
        self._ledgers.pop(robot, None)
        self._memory.pop(robot, None)

    def _take_late(self) -> None:
        """Start of a step: prune the records to the window and take the entries of earlier
        steps that came after the last commit."""
        oldest = self.step - self.window
        for ledger in self._ledgers.values():
            for s in [s for s in ledger.past if s < oldest]:
                del ledger.past[s]
            ledger.acks = {key for key in ledger.acks if key[0] >= oldest}
        late, self._late = self._late, []
        for step, src, entry in late:
            self._on_late(step, src, entry)

    def _take_values(self, pair: _Pair, msg: ShareEntry) -> None:
        """Keep the other end's values of every round ``msg`` carries that this end has not
        got yet: one per row, of a round within the budget, all finite."""
        n_rows, theirs = len(pair.rows), pair.theirs
        for k, values in msg.history:
            # Most of a history is rounds already taken: that test first.
            if k not in theirs and len(values) == n_rows and 0 <= k < self.max_rounds \
                    and all(map(math.isfinite, values)):
                theirs[k] = np.array(values, dtype=np.float64)
                pair.uncomputed.append(k)

    def _on_late(self, step: int, src: int, msg: ShareEntry) -> None:
        """An entry of an earlier step: its ack, and its values for that step's pair, whose
        rounds this end computes now (before this step's commit, which counts them)."""
        if step < self.step - self.window:
            return
        ledger = self._ledger(src, msg.since)
        if ledger is None:
            return
        if msg.ack >= 0:
            ledger.acks.add((msg.ack_step if msg.ack_step >= 0 else step, msg.ack))
        past = ledger.past.get(step)
        if past is None or not _same_rows(past, msg):
            return
        self._take_values(past, msg)
        for k in _compute(past):
            mem = self._memory.get(src)
            if mem is None or (step, k) > mem.key:
                # Online ADMM: the newest consensus and the dual update of its round are the
                # next step's warm start, however late they came.
                z = past.computed[k]
                self._memory[src] = _Memory(z.copy(), past.own_v[k] - z, past.b.copy(),
                                            (step, k))

    def on_message(self, msg: ShareRound) -> list[ShareRound]:
        """Take a neighbour's round message; returns whatever this robot sends in response."""
        return self.on_entry(msg.step, msg.src, msg)

    def on_entry(self, step: int, src: int, msg: ShareEntry) -> list[ShareRound]:
        """``on_message`` for one entry of robot ``src``'s bundle of step ``step`` (read in
        place: a bundle's entries need no message of their own)."""
        if msg.dst != self.robot:
            return []
        if step > self.step:
            self._future.append((step, src, msg))
            return []
        if step < self.step:
            if self.finished:  # committed: nothing is computed until the next step begins
                self._late.append((step, src, msg))
            else:
                self._on_late(step, src, msg)
            return []
        self._ledger(src, msg.since)  # a fresh machine there: its earlier records are void
        pair = self.pairs.get(src)
        if pair is None:
            # No pair with ``src`` here (this end decided not to couple, or took it whole as
            # lost): say so, so it takes the rows whole instead of waiting for rounds.
            if msg.done or not 0 <= src < self.n or src == self.robot:
                return []
            self.messages_sent += 1
            return withdrawal(self.robot, self.step, [src])
        if msg.stamps != pair.stamps and not pair.disagreed and not msg.done \
                and msg.stamps[0] == msg.stamps[1] >= 0:
            other = msg.stamps[0]
            if other > pair.stamps[0]:
                # Built from newer states than ours: the other end moves to ours when it
                # reads our messages; wait for its rounds from them.
                pair.renegotiating = True
                return []
            if not pair.committed and not self.finished and not self.closing:
                moved = self._build_pair(src, other)
                if moved is not None:
                    pair = self._move_pair(pair, moved)
        if not _same_rows(pair, msg):
            return self._disagree(pair, msg)
        if msg.history and not pair.committed:  # what the commit used stays what it used
            pair.agreed = True
            pair.renegotiating = False
        self._take_values(pair, msg)
        if msg.history:
            pair.their_settled[msg.history[-1][0]] = msg.settled
        if msg.ack >= 0:
            if msg.ack_step in (-1, step):
                pair.acks.add(msg.ack)
            else:
                ledger = self._ledger(src, msg.since)
                if ledger is not None:
                    ledger.acks.add((msg.ack_step, msg.ack))
        self._try_compute(pair)
        if msg.done:
            pair.peer_done = True
            if pair.frozen_at is None:
                # The neighbour has stopped its rounds: nothing more comes from it this step.
                pair.frozen_at = pair.latest_computed()
                if pair.frozen_at >= 0 and not self.closing:
                    pair.z = pair.computed[pair.frozen_at]
        out: list[ShareRound] = []
        stopped = self.closing or self.finished
        if stopped and not msg.done and pair.own_v:
            # The neighbour is still going: tell it where this end stopped.
            out.append(self._message(pair, max(pair.own_v), done=True))
        if self.closing:
            self._check_closed()
        elif not self.finished:
            out += self._try_advance()
        return out

    def _move_pair(self, old: _Pair, moved: _Pair) -> _Pair:
        """The pair rebuilt from the other end's (older) states: nothing of its rounds so far
        carries over (they were for other rows), the QPs take its new rows, and it takes part
        in the rounds again once a message for the new rows came."""
        moved.renegotiating = True
        moved.peer_done = old.peer_done
        self.pairs[old.neighbour] = moved
        self._load_qps()
        return moved

    def _disagree(self, pair: _Pair, msg: ShareEntry) -> list[ShareRound]:
        """The other end built other rows (or none): take them whole, and tell it once."""
        out: list[ShareRound] = []
        if not pair.disagreed:
            self._give_up(pair)
            if not msg.done and not pair.committed:
                out.append(self._message(pair, max(pair.own_v, default=-1), done=True))
        if msg.done:
            pair.peer_done = True
        if self.closing:
            self._check_closed()
        elif not self.finished:
            out += self._try_advance()
        return out

    def _try_advance(self) -> list[ShareRound]:
        k = self.round
        for pair in self.pairs.values():
            if pair.frozen_at is None and not pair.renegotiating and k not in pair.computed:
                return []
        return self._close_round(k)

    def on_round_timeout(self, k: int) -> list[ShareRound]:
        """Round ``k``'s wait is over: go on with what arrived."""
        if self.finished or k != self.round:
            return []
        if self.closing:
            self.finished = True
            return []
        return self._close_round(k)

    def _close_round(self, k: int) -> list[ShareRound]:
        primal = dual = 0.0
        closed: list[tuple[_Pair, FloatArray]] = []
        for pair in self.pairs.values():
            if pair.frozen_at is not None and pair.frozen_at != k:
                continue
            zk = pair.computed.get(k)
            if zk is None:
                pair.converged = (False,) * len(pair.rows)
                continue
            closed.append((pair, zk))
        if closed:
            # Every closed pair's rows at once (a pair's are a slice of these).
            z_new = np.concatenate([zk for _, zk in closed])
            r_primal = np.abs(np.concatenate([p.own_t[k] for p, _ in closed]) - z_new)
            r_dual = self.rho * np.abs(z_new - np.concatenate([p.z for p, _ in closed]))
            w_new = np.concatenate([p.own_v[k] for p, _ in closed]) - z_new
            converged = ((r_primal < self.tol) & (r_dual < self.tol)).tolist()
            primal, dual = max(primal, float(r_primal.max())), max(dual, float(r_dual.max()))
            start = 0
            for pair, zk in closed:
                end = start + len(zk)
                pair.w = w_new[start:end]
                pair.z = zk
                pair.converged = tuple(converged[start:end])
                start = end
        self._residuals = (primal, dual)
        active = [p for p in self.pairs.values() if p.frozen_at is None]
        # Stop together: this robot and every neighbour still in the rounds said "settled" in
        # round k (with all-to-all coupling that is global convergence). A neighbour that goes
        # on anyway is answered with a "done" message and freezes the pair.
        # After round 0 this robot's own residuals must pass as well: the flags it and its
        # neighbours sent only said each share sat at the warm start.
        own_ok = k > 0 or all(all(p.converged) for p in active)
        everyone_settled = own_ok and self._settled.get(k, False) and all(
            p.their_settled.get(k, False) for p in active)
        if k + 1 >= self.max_rounds or not active or everyone_settled:
            return self._enter_closing(k)
        return self._start_round(k + 1)

    def _enter_closing(self, k: int) -> list[ShareRound]:
        """Rounds are over: tell every neighbour (``done``, acking the last round computed) and
        wait for theirs, so both ends of a pair usually hold ``A = B`` and enforce the very same
        share. The wait is a pseudo-round ``k + 1`` under the same timeout; nothing else
        depends on it, so a lost ``done`` only costs that timeout."""
        self.closing = True
        self.round = k + 1
        out = [self._message(p, max(p.own_v), done=True) for p in self.pairs.values() if p.own_v]
        self._check_closed()
        return out

    def _check_closed(self) -> None:
        if self.closing and all(p.peer_done or p.disagreed for p in self.pairs.values()):
            self.finished = True

    def abort(self) -> None:
        """Deadline: stop the rounds now; ``commit`` uses what is known."""
        self.finished = True

    # ------------------------------------------------------------------ commit

    def committed_share(self, pair: _Pair) -> FloatArray:
        """The share this end enforces for ``pair`` under the anytime-safe rule: the whole
        row where the pair did not agree (module docstring)."""
        if pair.disagreed or not pair.agreed:
            return pair.whole_share()
        step = self.step
        earlier: list[tuple[int, _Pair]] = []
        ledger = self._ledgers.get(pair.neighbour)
        ledger_acks = ledger.acks if ledger is not None else set()
        acked = [(step, k) for k in pair.computed
                 if k in pair.acks or (step, k) in ledger_acks]
        if ledger is not None:
            kinds = pair.kinds
            earlier = [(s, old) for s, old in ledger.past.items()
                       if step - self.window <= s < step and old.computed
                       and old.kinds == kinds]
            acked += [(s, k) for s, old in earlier for k in old.computed
                      if (s, k) in ledger_acks]
        a_key = max(acked) if acked else None
        # The candidates: every computed round from the latest acked one on (all of them and
        # the initial split with none acked). A round of an earlier step is moved on to this
        # step's rows as the warm start moves a consensus: both ends compute it alike.
        cands = [z for k, z in pair.computed.items() if a_key is None or (step, k) >= a_key]
        for s, old in earlier:
            if a_key is not None and (s, old.newest) < a_key:
                continue
            shift = (pair.b - old.b) / 2.0
            cands += [z + shift for k, z in old.computed.items()
                      if a_key is None or (s, k) >= a_key]
        if a_key is None:
            cands.append(pair.split)
        # Row by row the largest (first end) or smallest candidate: a running maximum or
        # minimum, cheaper than stacking a handful of short vectors.
        share: FloatArray = np.array(cands[0], dtype=np.float64)
        extreme = np.maximum if pair.first else np.minimum
        for z in cands[1:]:
            extreme(share, z, out=share)
        return share

    def held_rows(self) -> HeldRows:
        """The rows of this step as its commit held them (``agent.rows``): the pairs that
        agreed as shared rows, every other pair at the share it enforced alone (whole, or a
        formation row at its split), and the local rows."""
        shared: list[CouplingRow] = []
        own: list[OwnRow] = []
        for pair in self.pairs.values():
            if pair.agreed and not pair.disagreed:
                shared += pair.rows
                continue
            own += [share_row(r, pair.first, float(t))
                    for r, t in zip(pair.rows, pair.whole_share(), strict=True)]
        own += [local_row(r) for r in self.local_rows]
        return HeldRows(self.robot, self.u_des.copy(), self.u_max_mps2, tuple(shared),
                        tuple(own))

    def commit(self) -> StepResult:
        """Solve the commit QP with every share fixed; remember the shares for next step."""
        t = np.zeros(self.commit_qp.n_share)
        shares: dict[int, FloatArray] = {}
        for j, pair in self.pairs.items():
            share = self.committed_share(pair)
            pair.committed = True
            shares[j] = share
            t[pair.slots] = share
        brake = -self.scenario.nominal.kd_per_s * self._v_self
        t0 = time.perf_counter()
        res = self.commit_qp.solve(t, brake)
        self._solve_time_s += time.perf_counter() - t0
        u, status = res.u, res.status
        if self._nominal_failed or not np.isfinite(u).all():
            # Never a non-finite control: brake within the input bound, reported infeasible.
            if not np.all(np.isfinite(u)):
                u = braking_mps2(self._v_self, self.scenario.nominal.kd_per_s,
                                 self.u_max_mps2)
                if not np.all(np.isfinite(u)):
                    u = np.zeros(self.dim)
            status = "infeasible"
        for j, pair in self.pairs.items():
            if not pair.disagreed:
                self._ledgers.setdefault(j, _Ledger()).past[self.step] = pair
            if pair.agreed and not pair.disagreed:
                if pair.computed:
                    self._memory[j] = _Memory(shares[j].copy(), pair.w.copy(), pair.b.copy(),
                                              (self.step, max(pair.computed)))
                # else: the newest consensus stays (its round may come yet, late)
            else:
                self._memory.pop(j, None)  # a whole row is no warm start for a shared one
        for j in list(self._memory):
            if j not in self.pairs:
                del self._memory[j]
        self.finished = True
        return StepResult(
            step=self.step, u=u, u_des=self.u_des.copy(), status=status,
            rounds=self._solves, primal_residual_mps2=self._residuals[0],
            dual_residual_mps2=self._residuals[1], violation_mps2=res.violation_mps2,
            solve_time_s=self._solve_time_s, shares=shares, messages_sent=self.messages_sent,
        )
