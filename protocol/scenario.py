"""Scenario models: what a run is made of, loaded from TOML and validated.

Every model forbids unknown fields, so a typo in a scenario file is an error that names the
field instead of a setting silently ignored. Physical quantities carry their unit in the
field name (``_m``, ``_s``, ``_mps``, ``_mps2``, ``_rad``, ``_ms``); gains are in SI (1/s or
1/s^2).
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from protocol.arrays import FloatArray
from protocol.fleet import Fleet, authority_closing_mps, range_for_speed_m, speed_cap_mps
from protocol.polytope import inner_accel_mps2
from protocol.profiles import ScaleRotate, formation_goal_positions_m


class ScenarioError(ValueError):
    """A scenario file that cannot be used; the message names the field path and the reason."""


class _Model(BaseModel):
    # allow_inf_nan=False: every float of every model, at any depth (lists of coordinates
    # included), is finite. TOML has ``nan`` and ``inf`` literals; a NaN position crashed the
    # sim mid-run and an infinite gain made every robot publish NaN controls.
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


# --------------------------------------------------------------------------- shapes


class PolygonShape(_Model):
    """``count`` points evenly spaced on a circle (a regular polygon's vertices)."""

    kind: Literal["polygon"] = "polygon"
    radius_m: float = Field(gt=0)
    rotation_rad: float = math.pi / 2  # first point straight "up" (+y)


class TriangleShape(_Model):
    """An equilateral triangle with circumradius ``radius_m``: its 3 corners first, the other
    points spread evenly over the edges (for 5 robots: the corners and two edge midpoints)."""

    kind: Literal["triangle"] = "triangle"
    radius_m: float = Field(gt=0)
    rotation_rad: float = math.pi / 2


class LineShape(_Model):
    """Points evenly spaced on a line segment of length ``length_m`` along ``rotation_rad``."""

    kind: Literal["line"] = "line"
    length_m: float = Field(gt=0)
    rotation_rad: float = 0.0


class PointsShape(_Model):
    """Explicit points, one per robot, in metres (2 or 3 coordinates each)."""

    kind: Literal["points"] = "points"
    points_m: list[list[float]]


ShapeKind = Annotated[
    PolygonShape | TriangleShape | LineShape | PointsShape, Field(discriminator="kind")
]


class FormationShape(_Model):
    """A named shape plus the assignment of robots to its points.

    ``assignment[i]`` is the index of the point robot ``i`` takes; the default is the identity.
    Permuting the assignment between two shapes makes robots cross during a morph.
    """

    shape: ShapeKind
    assignment: list[int] | None = None


# --------------------------------------------------------------------------- schedules


class LinearTransition(_Model):
    """A linear ramp: the paper's ``s = 1 + b1 t, theta = b2 t``, clamped when it reaches its
    final value (unclamped it grows without bound or crosses zero).

    The ramp starts at ``start_s`` and lasts ``duration_s``; over it the scale moves to
    ``scale_to`` and the angle turns by ``rotate_by_rad``. Rates: ``b1 = (scale_to - s_before) /
    duration_s``, ``b2 = rotate_by_rad / duration_s``.
    """

    kind: Literal["linear"] = "linear"
    start_s: float = Field(ge=0)
    duration_s: float = Field(gt=0)
    scale_to: float | None = Field(default=None, gt=0)
    rotate_by_rad: float = 0.0


class SigmoidTransition(_Model):
    """A logistic transition centred at ``centre_s`` with steepness ``rate_per_s`` (the paper's
    ``b``): ``s = s_before + (scale_to - s_before) sigma(b (t - t0))``,
    ``theta = theta_before + rotate_by_rad sigma(b (t - t0))`` (``rotate_by_rad`` is the paper's
    ``gamma``). Written this way the scale starts near ``s_before`` instead of near 0."""

    kind: Literal["sigmoid"] = "sigmoid"
    centre_s: float = Field(ge=0)
    rate_per_s: float = Field(gt=0)
    scale_to: float | None = Field(default=None, gt=0)
    rotate_by_rad: float = 0.0


TransitionKind = Annotated[LinearTransition | SigmoidTransition, Field(discriminator="kind")]


class ScaleRotateSchedule(_Model):
    """``Gamma(t) = s(t) R(theta(t))``: scale and rotation of the formation about its centre.

    With no transitions the formation is rigid. Transitions are summed in the order given; each
    moves the scale from the value the previous one ended at to its own ``scale_to`` (if set).
    """

    initial_scale: float = Field(default=1.0, gt=0)
    initial_rotation_rad: float = 0.0
    transitions: list[TransitionKind] = Field(default_factory=list)


class MorphSchedule(_Model):
    """Morph ``delta = (1 - beta) delta_from + beta delta_to``.

    ``linear``: ``beta = clip((t - start_s) / duration_s, 0, 1)`` (the paper's
    ``min{1, t/T_trans}``, where it prints ``1/T_trans``). ``logistic``: the clipped logistic of
    the paper's Remark 5, rescaled so ``beta(start_s) = 0`` and ``beta(start_s + duration_s) = 1``.
    """

    to_shape: str
    start_s: float = Field(default=0.0, ge=0)
    duration_s: float = Field(gt=0)
    kind: Literal["linear", "logistic"] = "linear"
    steepness: float = Field(default=10.0, gt=0,
                             description="logistic slope over the unit interval")


class ReferenceTrajectory(_Model):
    """Straight-line trajectory of the formation centre, trapezoidal speed profile."""

    start_m: list[float]
    goal_m: list[float]
    max_speed_mps: float = Field(default=1.0, gt=0)
    max_accel_mps2: float = Field(default=0.5, gt=0)
    start_time_s: float = Field(default=0.0, ge=0)


class Formation(_Model):
    """Formation graph, shapes and schedules. The formation centre is the robots' centroid; all
    shapes are shifted to zero mean so the centroid tracks the reference trajectory."""

    shapes: dict[str, FormationShape]
    initial_shape: str
    edges: Literal["complete", "ring"] | list[tuple[int, int]] = "ring"
    trajectory: ReferenceTrajectory
    scale_rotate: ScaleRotateSchedule = Field(default_factory=ScaleRotateSchedule)
    morph: MorphSchedule | None = None

    @model_validator(mode="after")
    def _shapes_exist(self) -> Formation:
        if self.initial_shape not in self.shapes:
            raise ValueError(f"initial_shape {self.initial_shape!r} is not in shapes")
        if self.morph is not None and self.morph.to_shape not in self.shapes:
            raise ValueError(f"morph.to_shape {self.morph.to_shape!r} is not in shapes")
        return self


class Goals(_Model):
    """Individual goals and no formation (goal-swap scenarios): each robot follows its own
    straight line to its goal with a trapezoidal speed profile. ``antipodal = true`` sends
    every robot through the centre of ``centre_m`` to the opposite point, the standard test of
    multi-robot collision avoidance; otherwise ``positions_m`` gives one goal per robot.

    Deadlock breaking: a robot slower than ``stuck_speed_mps`` for ``stuck_after_s`` while more
    than ``tolerance_m`` from its goal adds a sideways push (``push_mps2``, to the right of its
    goal direction) to its nominal control until it moves again. The push is a pure function of
    the robot's own state history, so runs stay deterministic.
    """

    positions_m: list[list[float]] | None = None
    antipodal: bool = False
    centre_m: list[float] | None = None
    max_speed_mps: float = Field(default=1.0, gt=0)
    max_accel_mps2: float = Field(default=0.5, gt=0)
    start_time_s: float = Field(default=0.0, ge=0)
    tolerance_m: float = Field(default=0.1, gt=0)
    stuck_speed_mps: float = Field(default=0.05, gt=0)
    stuck_after_s: float = Field(default=1.0, gt=0)
    push_mps2: float = Field(default=0.6, ge=0)

    @model_validator(mode="after")
    def _one_kind(self) -> Goals:
        if self.antipodal == (self.positions_m is not None):
            raise ValueError("give either 'positions_m' or 'antipodal = true'")
        return self


# --------------------------------------------------------------------------- robots


class InitialShape(_Model):
    """Robots placed on a named shape (as in ``Formation.shapes``) about ``centre_m``."""

    shape: ShapeKind
    centre_m: list[float]


class RandomPlacement(_Model):
    """Robots dropped uniformly in the box ``centre_m +- half_extent_m``, no two closer than
    ``min_separation_m`` (rejection sampling from the scenario seed, so reproducible)."""

    centre_m: list[float]
    half_extent_m: float = Field(gt=0)
    min_separation_m: float = Field(gt=0)


PositiveFloat = Annotated[float, Field(gt=0)]


class RobotClass(_Model):
    """``count`` robots of one kind: a body radius and an input bound (each defaults to the
    scenario's: ``safety.d_min_m / 2`` and ``safety.u_max_mps2``)."""

    name: str = Field(min_length=1)
    count: int = Field(ge=1)
    radius_m: float | None = Field(default=None, gt=0)
    u_max_mps2: float | None = Field(default=None, gt=0)
    sensing_range_m: float | None = Field(default=None, gt=0)


class Robots(_Model):
    """How many robots, where they start, and how they differ.

    A fleet of different robots gives either per-robot lists (``radius_m``, ``u_max_mps2``:
    one value per robot, in robot order) or named ``classes`` (robot ids in class order: the
    first class's ``count`` robots are 0.., the next class's follow); not both. A robot given
    nothing has radius ``safety.d_min_m / 2`` and bound ``safety.u_max_mps2``
    (``protocol.fleet``: a homogeneous scenario keeps its barrier distance ``d_min_m``).

    ``sensing_range_m`` (per robot, or per class): how far a robot's own sensor detects
    obstacles (``protocol.sensing``); a robot without one knows every obstacle of the
    scenario. A range too short for the speed the scenario asks for is refused at load with
    the shortest that would do; a robot with a range is capped at the speed its range allows
    (``agent.hocbf.speed_cap_row``).
    """

    count: int = Field(ge=1, le=200)
    initial: InitialShape | None = None
    positions_m: list[list[float]] | None = None
    random: RandomPlacement | None = None
    velocities_mps: list[list[float]] | None = None
    radius_m: list[PositiveFloat] | None = None
    u_max_mps2: list[PositiveFloat] | None = None
    sensing_range_m: list[PositiveFloat] | None = None
    classes: list[RobotClass] | None = None

    @model_validator(mode="after")
    def _one_placement(self) -> Robots:
        given = sum(x is not None for x in (self.initial, self.positions_m, self.random))
        if given != 1:
            raise ValueError("give exactly one of 'initial' (a named shape), 'positions_m' or "
                             "'random'")
        for name in ("radius_m", "u_max_mps2", "sensing_range_m"):
            values = getattr(self, name)
            if values is not None and len(values) != self.count:
                raise ValueError(f"robots.{name} has {len(values)} values, robots.count is "
                                 f"{self.count}")
        if self.classes is not None:
            if self.radius_m is not None or self.u_max_mps2 is not None \
                    or self.sensing_range_m is not None:
                raise ValueError("give robots.classes or per-robot robots.radius_m / "
                                 "robots.u_max_mps2 / robots.sensing_range_m, not both")
            total = sum(c.count for c in self.classes)
            if total != self.count:
                counts = " + ".join(f"{c.count} ({c.name})" for c in self.classes)
                raise ValueError(f"robots.classes count {counts} = {total} robots, "
                                 f"robots.count is {self.count}")
            names = [c.name for c in self.classes]
            if len(set(names)) != len(names):
                raise ValueError(f"robots.classes names repeat: {names}")
        if self.positions_m is not None and len(self.positions_m) != self.count:
            raise ValueError(f"positions_m has {len(self.positions_m)} rows, count is {self.count}")
        if self.velocities_mps is not None and len(self.velocities_mps) != self.count:
            raise ValueError(
                f"velocities_mps has {len(self.velocities_mps)} rows, count is {self.count}"
            )
        return self


# --------------------------------------------------------------------------- control


class Safety(_Model):
    """Safety filter parameters.

    The collision HOCBF is ``psi2 = h'' + (alpha1 + alpha2) h' + alpha1 alpha2 h >= 0`` with
    ``h = |p_i - p_j|^2 - d^2``: two first-order class-K stages with gains ``alpha1`` and
    ``alpha2`` (1/s). ``alpha1 = alpha2`` makes the barrier dynamics critically damped.
    ``d`` is the pair's barrier distance (``protocol.fleet``: the two robots' radii plus
    ``clearance_m``; ``d_min_m`` for two robots of the default radius ``d_min_m / 2``) plus
    ``sampling_margin_m`` plus what the pair can close over one held step
    (and the state's age in real time) at its relative speed: the condition is imposed at the
    samples, the dt-derived margin covers what a zero-order-held control can do between them
    (``protocol.reach.blind_interval_s``). ``sampling_margin_m`` is a constant allowance on top
    (robot size tolerance, round-off). A ``dt_s`` whose margin at rest (``u_max dt^2``, with
    the pair's mean bound) exceeds a quarter of some pair's barrier distance is refused.
    ``u_max_mps2`` is the input bound of every robot not given its own (``Robots``).
    """

    d_min_m: float = Field(gt=0)
    alpha1_per_s: float = Field(default=1.5, gt=0)
    alpha2_per_s: float = Field(default=1.5, gt=0)
    sampling_margin_m: float = Field(
        default=0.02, ge=0,
        description="constant allowance (m) added to d_min on top of the dt-derived margin")
    formation_tolerance_m: float = Field(default=0.5, gt=0, description="eps in h_f = eps^2-|e|^2")
    formation_slack_weight: float = Field(
        default=10.0, gt=0,
        description="W (m/s^2) of the linear slack cost W sigma of formation rows: a formation "
                    "row yields where holding it would cost more than W per m/s^2")
    u_max_mps2: float = Field(gt=0)
    input_facets: int = Field(default=16, ge=3, le=64)
    clearance_m: float = Field(
        default=0.0, ge=0,
        description="gap (m) every pair of robot bodies keeps on top of their two radii")


class Nominal(_Model):
    """Formation-tracking nominal controller gains (SI: 1/s^2 for stiffness, 1/s for damping)."""

    kp_per_s2: float = Field(default=2.0, ge=0)
    kd_per_s: float = Field(default=2.8, ge=0)
    k_formation_per_s2: float = Field(default=0.5, ge=0)
    kd_formation_per_s: float = Field(default=0.7, ge=0)


class Admm(_Model):
    """Consensus ADMM on the edge shares (rows are in acceleration units, m/s^2)."""

    rho: float = Field(default=1.0, gt=0)
    # Over-relaxation alpha of the share update (1: plain ADMM). Each end sends
    # alpha t + (1 - alpha) z + w, so both still compute the same z from the same two values
    # (``agent.admm``). 1.6 takes a quarter fewer rounds in lock-step for the same answer
    # (example 3: 2.39 a robot-step against 3.20, every step within 1e-3 of the central QP).
    # Without a commit slack its overshooting rounds cost formations under loss in real time
    # (example 3 at 20 ms and 30 % loss, seed 1, ended 1.58 m off); with it they do not
    # (BENCHMARKS.md, "Over-relaxation by default").
    relaxation: float = Field(default=1.6, gt=0, lt=2)
    max_rounds: int = Field(default=30, ge=0, le=1000)
    tolerance_mps2: float = Field(default=1e-5, gt=0)
    round_timeout_s: float = Field(default=0.05, gt=0)
    step_deadline_s: float = Field(default=1.0, gt=0)
    history_rounds: int = Field(default=3, ge=1, le=16)
    # A pair whose states of this step are not both in yet builds its rows from both robots'
    # states of this many steps ago, when each end has heard from the other that it holds
    # them: such rows are agreed before any message of the step (``agent.admm``). Enough when
    # an ack makes the round trip in time: lag >= 1 + 2 (one-way latency) / dt.
    agreement_lag_steps: int = Field(default=3, ge=1, le=8)
    # The most (m/s^2) a committed control may miss one of the robot's hard rows when its
    # shares and its input bound leave no control that meets them all (rounds cut short in
    # real time rarely converge exactly). Every hard row asks that much more of each robot it
    # binds, so the row itself still holds at such a commit: the slack is a disturbance the
    # robot allows itself. None: ``REALTIME_COMMIT_SLACK_MPS2`` in real time, 0 in lock-step
    # (``Scenario.commit_slack_mps2``).
    commit_slack_mps2: float | None = Field(default=None, ge=0)


# Real time's commit slack (m/s^2, 2.5 % of the shipped scenarios' 2 m/s^2 bound). Measured on
# goal_swap_8 at 20 ms one way and 10 % loss, in memory: the commits that found no control
# meeting every share missed by 0.03 m/s^2 (median) and 0.06 (p90); braked or fallback
# robot-steps were 7.3 % without a slack, 1.7 % at 0.02 and 0.8 % at 0.05.
REALTIME_COMMIT_SLACK_MPS2 = 0.05


# --------------------------------------------------------------------------- world


class DiscObstacle(_Model):
    """A disc (2D) or sphere (3D) obstacle, static or moving with a known constant velocity."""

    kind: Literal["disc"] = "disc"
    centre_m: list[float]
    radius_m: float = Field(gt=0)
    velocity_mps: list[float] | None = None


class PolygonObstacle(_Model):
    """A static convex polygon (2D only), vertices in order."""

    kind: Literal["polygon"] = "polygon"
    vertices_m: list[list[float]] = Field(min_length=3)


ObstacleKind = Annotated[DiscObstacle | PolygonObstacle, Field(discriminator="kind")]


class Coupling(_Model):
    """Which pairs share rows through ADMM.

    A pair couples when closer than ``radius_m`` and uncouples beyond ``radius_m +
    hysteresis_m``; both ends decide from the same ticks, so they agree. Any pair whose collision
    row could still bind without coupling is enforced by each end alone against the other's
    worst case (``|u| <= u_max``), which is safe even if the two ends disagree. At most
    ``max_neighbours`` robots (nearest first) are coupled per robot; the OSQP problems are padded
    to that count so their sparsity never changes.
    """

    radius_m: float | None = Field(default=None, gt=0)  # None: no limit, every pair couples
    hysteresis_m: float = Field(default=0.5, ge=0)
    max_neighbours: int | None = Field(default=None, ge=1)

    @field_validator("radius_m", mode="before")
    @classmethod
    def _legacy_unlimited(cls, value: object) -> object:
        # Records written while "no limit" was an infinite radius store it as the string
        # "inf" (JSON has no infinity); they still load. A scenario's float inf is refused.
        return None if value == "inf" else value

    @property
    def radius_limit_m(self) -> float:
        """The coupling radius as a number (inf: no limit), for the distance test."""
        return math.inf if self.radius_m is None else self.radius_m


class Disturbance(_Model):
    """Additive acceleration disturbance the sim applies: each robot, each step, uniform in the
    ball of radius ``max_mps2`` (seeded). The robots' rows carry a matching robust margin."""

    max_mps2: float = Field(default=0.0, ge=0)


# --------------------------------------------------------------------------- network faults


class FixedLatency(_Model):
    kind: Literal["fixed"] = "fixed"
    ms: float = Field(default=0.0, ge=0)


class UniformLatency(_Model):
    kind: Literal["uniform"] = "uniform"
    low_ms: float = Field(ge=0)
    high_ms: float = Field(ge=0)

    @model_validator(mode="after")
    def _ordered(self) -> UniformLatency:
        if self.high_ms < self.low_ms:
            raise ValueError("high_ms must be >= low_ms")
        return self


class LognormalLatency(_Model):
    """Heavy-tailed latency: lognormal with the given median and log-standard deviation."""

    kind: Literal["lognormal"] = "lognormal"
    median_ms: float = Field(gt=0)
    sigma: float = Field(default=0.5, gt=0)


LatencyKind = Annotated[
    FixedLatency | UniformLatency | LognormalLatency, Field(discriminator="kind")
]


class BurstDrops(_Model):
    """Gilbert-Elliott two-state loss: enter a burst with ``p_enter``, leave it with ``p_exit``;
    inside a burst every message is dropped with ``drop_probability``."""

    p_enter: float = Field(ge=0, le=1)
    p_exit: float = Field(gt=0, le=1)
    drop_probability: float = Field(default=1.0, ge=0, le=1)


class LinkFaults(_Model):
    latency: LatencyKind = Field(default_factory=FixedLatency)
    drop_probability: float = Field(default=0.0, ge=0, le=1)
    burst: BurstDrops | None = None


class LinkOverride(LinkFaults):
    """Faults for the links matching ``src`` -> ``dst``: ``sim``, ``robot/<i>`` or ``*``."""

    src: str = "*"
    dst: str = "*"


class Network(_Model):
    """Message faults on the receiving side of every link. ``all_links`` and ``links`` are the
    network between processes (the robots' states and ADMM messages). A robot's own links to its
    body are not: ``sensor`` is its sensor link (``sim -> robot/<i>``: its own state every
    step) and ``actuator`` its actuator link (``robot/<i> -> sim``: its control), each a local
    link that is reliable unless a fault is asked for here (the network faults never touch
    them): on a real robot neither crosses the network."""

    all_links: LinkFaults = Field(default_factory=LinkFaults)
    links: list[LinkOverride] = Field(default_factory=list)
    sensor: LinkFaults = Field(default_factory=LinkFaults)
    actuator: LinkFaults = Field(default_factory=LinkFaults)


class Scenario(_Model):
    name: str
    description: str = ""
    dim: Literal[2, 3] = 2
    dt_s: float = Field(gt=0, le=1.0)
    duration_s: float = Field(gt=0)
    seed: int = 0
    mode: Literal["lockstep", "realtime"] = "lockstep"
    robots: Robots
    formation: Formation | None = None
    goals: Goals | None = None
    safety: Safety
    nominal: Nominal = Field(default_factory=Nominal)
    admm: Admm = Field(default_factory=Admm)
    network: Network = Field(default_factory=Network)
    obstacles: list[ObstacleKind] = Field(default_factory=list)
    coupling: Coupling = Field(default_factory=Coupling)
    disturbance: Disturbance = Field(default_factory=Disturbance)

    @model_validator(mode="after")
    def _consistent(self) -> Scenario:
        if (self.formation is None) == (self.goals is None):
            raise ValueError("give exactly one of 'formation' or 'goals'")
        _check_vectors(self)
        _check_edges(self)
        _check_scale_positive(self)
        _check_sampling_margin(self)
        _check_sensing(self)
        return self

    def goal_positions(self) -> FloatArray:
        """Each robot's goal (N, dim): its slot of the final formation, or its own goal."""
        if self.goals is None:
            return formation_goal_positions_m(self)
        if self.goals.positions_m is not None:
            return np.asarray(self.goals.positions_m, dtype=np.float64)
        p0, _ = self.initial_state()
        centre = (np.asarray(self.goals.centre_m, dtype=np.float64)
                  if self.goals.centre_m is not None else p0.mean(axis=0))
        out: FloatArray = 2.0 * centre - p0
        return out

    def goal_centre(self) -> FloatArray:
        """Where the formation centre (the robots' centroid) should end."""
        if self.formation is not None:
            return np.asarray(self.formation.trajectory.goal_m, dtype=np.float64)
        out: FloatArray = self.goal_positions().mean(axis=0)
        return out

    @property
    def n_robots(self) -> int:
        return self.robots.count

    @property
    def steps(self) -> int:
        return round(self.duration_s / self.dt_s)

    def fleet(self) -> Fleet:
        """Every robot's body radius and input bound (``protocol.fleet``)."""
        n, safety = self.robots.count, self.safety
        radius = np.full(n, safety.d_min_m / 2.0)
        u_max = np.full(n, safety.u_max_mps2)
        if self.robots.radius_m is not None:
            radius = np.asarray(self.robots.radius_m, dtype=np.float64)
        if self.robots.u_max_mps2 is not None:
            u_max = np.asarray(self.robots.u_max_mps2, dtype=np.float64)
        sensing = np.full(n, math.inf)
        if self.robots.sensing_range_m is not None:
            sensing = np.asarray(self.robots.sensing_range_m, dtype=np.float64)
        start = 0
        for cls in self.robots.classes or []:
            if cls.radius_m is not None:
                radius[start:start + cls.count] = cls.radius_m
            if cls.u_max_mps2 is not None:
                u_max[start:start + cls.count] = cls.u_max_mps2
            if cls.sensing_range_m is not None:
                sensing[start:start + cls.count] = cls.sensing_range_m
            start += cls.count
        return Fleet(radius, u_max, safety.clearance_m, sensing)

    def reference_speed_mps(self) -> float:
        """The fastest the scenario's references move: the formation centre's or the goal
        lines' top speed."""
        if self.formation is not None:
            return self.formation.trajectory.max_speed_mps
        assert self.goals is not None
        return self.goals.max_speed_mps

    def fastest_obstacle_mps(self) -> float:
        """The largest obstacle speed (0 without moving ones)."""
        return max((math.hypot(*o.velocity_mps) for o in self.obstacles
                    if isinstance(o, DiscObstacle) and o.velocity_mps is not None),
                   default=0.0)

    def inner_accel_mps2(self, robot: int) -> float:
        """The acceleration robot ``robot``'s input polytope (``protocol.polytope``:
        ``input_facets`` facets inscribed in its ``u_max`` ball) allows in every direction."""
        return inner_accel_mps2(self.dim, self.safety.input_facets,
                                float(self.fleet().u_max_mps2[robot]))

    def speed_caps_mps(self) -> FloatArray:
        """Each robot's speed cap from its sensing range (``protocol.fleet.speed_cap_mps``;
        inf for a robot that knows every obstacle)."""
        fleet, safety = self.fleet(), self.safety
        return np.array([
            math.inf if math.isinf(float(fleet.sensing_range_m[i])) else speed_cap_mps(
                float(fleet.sensing_range_m[i]), float(fleet.radius_m[i]),
                float(fleet.u_max_mps2[i]), self.dt_s, safety.alpha1_per_s,
                safety.sampling_margin_m, self.fastest_obstacle_mps(), safety.alpha2_per_s,
                self.inner_accel_mps2(i), self.row_margin_mps2())
            for i in range(fleet.n)])

    def commit_slack_mps2(self) -> float:
        """The most (m/s^2) a robot's committed control may miss one of its hard rows
        (``admm.commit_slack_mps2``; by default ``REALTIME_COMMIT_SLACK_MPS2`` in real time and
        0 in lock-step, where the rounds run to convergence). Every hard row is built that much
        harder for each robot it binds (``agent.hocbf``), so it holds at such a commit."""
        slack = self.admm.commit_slack_mps2
        if slack is None:
            return REALTIME_COMMIT_SLACK_MPS2 if self.mode == "realtime" else 0.0
        return slack

    def row_margin_mps2(self) -> float:
        """What every hard row asks of each robot it binds on top of its barrier condition
        (m/s^2): the disturbance bound and the commit slack. The tests of which rows can bind
        (``protocol.reach``) and the speed caps use it too, so none leaves out a row that
        binds."""
        return self.disturbance.max_mps2 + self.commit_slack_mps2()

    def robot_class(self, robot: int) -> str | None:
        """The name of the class robot ``robot`` belongs to (None: no classes)."""
        start = 0
        for cls in self.robots.classes or []:
            if start <= robot < start + cls.count:
                return cls.name
            start += cls.count
        return None

    def max_neighbours(self) -> int:
        """Collision share slots per robot (the padding of the OSQP problems)."""
        others = self.robots.count - 1
        cap = self.coupling.max_neighbours
        return others if cap is None else min(others, cap)

    def formation_edges(self) -> list[tuple[int, int]]:
        """Formation graph edges ``(i, j)`` with ``i < j``, sorted (none with goals)."""
        n = self.robots.count
        if self.formation is None:
            return []
        if self.formation.edges == "complete":
            return [(i, j) for i in range(n) for j in range(i + 1, n)]
        if self.formation.edges == "ring":
            if n < 2:
                return []
            if n == 2:
                return [(0, 1)]
            return sorted({(min(i, (i + 1) % n), max(i, (i + 1) % n)) for i in range(n)})
        return sorted({(min(a, b), max(a, b)) for a, b in self.formation.edges})

    def shape_offsets(self, name: str) -> FloatArray:
        """Zero-mean offsets (N, dim) of formation shape ``name``, one row per robot."""
        if self.formation is None:
            raise ValueError("a goals scenario has no formation shapes")
        spec = self.formation.shapes[name]
        points: FloatArray = shape_points(spec.shape, self.robots.count, self.dim)
        points = points - points.mean(axis=0)
        if spec.assignment is not None:
            points = points[np.asarray(spec.assignment)]
        return np.asarray(points, dtype=np.float64)  # numpy's stubs type an indexed array Any

    def initial_state(self) -> tuple[FloatArray, FloatArray]:
        """Initial positions and velocities (N, dim)."""
        n, dim = self.robots.count, self.dim
        if self.robots.positions_m is not None:
            p = np.asarray(self.robots.positions_m, dtype=np.float64)
        elif self.robots.random is not None:
            p = _random_positions(self.robots.random, n, dim, self.seed)
        else:
            assert self.robots.initial is not None
            init = self.robots.initial
            p = shape_points(init.shape, n, dim) + np.asarray(init.centre_m, dtype=np.float64)
        if self.robots.velocities_mps is not None:
            v = np.asarray(self.robots.velocities_mps, dtype=np.float64)
        else:
            v = np.zeros((n, dim))
        return p, v


def _random_positions(spec: RandomPlacement, n: int, dim: int, seed: int) -> FloatArray:
    rng = np.random.default_rng([seed, 0x5AFE])
    centre = np.asarray(spec.centre_m, dtype=np.float64)
    points: list[FloatArray] = []
    for _ in range(200_000):
        if len(points) == n:
            break
        cand = centre + rng.uniform(-spec.half_extent_m, spec.half_extent_m, size=dim)
        if all(float(np.linalg.norm(cand - q)) >= spec.min_separation_m for q in points):
            points.append(cand)
    if len(points) < n:
        raise ValueError(f"robots.random: cannot place {n} robots {spec.min_separation_m} m "
                         f"apart in a box of half extent {spec.half_extent_m} m")
    return np.asarray(points)


def shape_points(shape: PolygonShape | TriangleShape | LineShape | PointsShape, count: int,
                 dim: int) -> FloatArray:
    """Points (count, dim) of a shape, not yet centred; planar shapes lie in z = 0 in 3D."""
    if isinstance(shape, PointsShape):
        pts = np.asarray(shape.points_m, dtype=np.float64)
        return pts
    if isinstance(shape, PolygonShape):
        ang = shape.rotation_rad + 2 * math.pi * np.arange(count) / count
        planar = shape.radius_m * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    elif isinstance(shape, TriangleShape):
        planar = _triangle_points(shape.radius_m, shape.rotation_rad, count)
    else:
        s = np.linspace(-0.5, 0.5, count) if count > 1 else np.zeros(1)
        direction = np.array([math.cos(shape.rotation_rad), math.sin(shape.rotation_rad)])
        planar = shape.length_m * s[:, None] * direction[None, :]
    if dim == 3:
        planar = np.hstack([planar, np.zeros((count, 1))])
    return np.asarray(planar, dtype=np.float64)


def _triangle_points(radius_m: float, rotation_rad: float, count: int) -> FloatArray:
    ang = rotation_rad + 2 * math.pi * np.arange(3) / 3
    corners = radius_m * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    if count <= 3:
        return np.asarray(corners[:count], dtype=np.float64)
    extra = count - 3
    per_edge = [extra // 3 + (1 if e < extra % 3 else 0) for e in range(3)]
    points = [corners[k] for k in range(3)]
    for e, k in enumerate(per_edge):
        a, b = corners[e], corners[(e + 1) % 3]
        for m in range(1, k + 1):
            points.append(a + (b - a) * m / (k + 1))
    return np.asarray(points)


# --------------------------------------------------------------------------- checks


def _check_vectors(sc: Scenario) -> None:
    dim, n = sc.dim, sc.robots.count

    def need(vec: list[float], where: str) -> None:
        if len(vec) != dim:
            raise ValueError(f"{where} has {len(vec)} coordinates, dim is {dim}")

    if sc.formation is not None:
        need(sc.formation.trajectory.start_m, "formation.trajectory.start_m")
        need(sc.formation.trajectory.goal_m, "formation.trajectory.goal_m")
    if sc.goals is not None:
        if sc.goals.positions_m is not None:
            if len(sc.goals.positions_m) != n:
                raise ValueError(f"goals.positions_m has {len(sc.goals.positions_m)} rows, "
                                 f"count is {n}")
            for k, row in enumerate(sc.goals.positions_m):
                need(row, f"goals.positions_m[{k}]")
        if sc.goals.centre_m is not None:
            need(sc.goals.centre_m, "goals.centre_m")
    if sc.robots.random is not None:
        need(sc.robots.random.centre_m, "robots.random.centre_m")
        sc.initial_state()  # fails early, naming robots.random, if the box is too small
    if sc.robots.initial is not None:
        need(sc.robots.initial.centre_m, "robots.initial.centre_m")
        _check_shape_count(sc.robots.initial.shape, n, dim, "robots.initial.shape")
    for rows, where in ((sc.robots.positions_m, "robots.positions_m"),
                        (sc.robots.velocities_mps, "robots.velocities_mps")):
        for k, row in enumerate(rows or []):
            need(row, f"{where}[{k}]")
    for k, obs in enumerate(sc.obstacles):
        if isinstance(obs, DiscObstacle):
            need(obs.centre_m, f"obstacles[{k}].centre_m")
            if obs.velocity_mps is not None:
                need(obs.velocity_mps, f"obstacles[{k}].velocity_mps")
        else:
            if dim != 2:
                raise ValueError(f"obstacles[{k}]: polygon obstacles are 2D; use discs in 3D")
            for m, vert in enumerate(obs.vertices_m):
                need(vert, f"obstacles[{k}].vertices_m[{m}]")
            if not _is_convex(obs.vertices_m):
                raise ValueError(f"obstacles[{k}].vertices_m is not a convex polygon")
    shapes = sc.formation.shapes if sc.formation is not None else {}
    for name, spec in shapes.items():
        _check_shape_count(spec.shape, n, dim, f"formation.shapes.{name}.shape")
        if spec.assignment is not None and sorted(spec.assignment) != list(range(n)):
            raise ValueError(
                f"formation.shapes.{name}.assignment must be a permutation of 0..{n - 1}"
            )


def _is_convex(vertices: list[list[float]]) -> bool:
    pts = np.asarray(vertices, dtype=np.float64)
    edges = np.roll(pts, -1, axis=0) - pts
    cross = edges[:, 0] * np.roll(edges, -1, axis=0)[:, 1] - edges[:, 1] * np.roll(edges, -1,
                                                                                  axis=0)[:, 0]
    return bool(np.all(cross > 0) or np.all(cross < 0))


def _check_shape_count(shape: ShapeKind, n: int, dim: int, where: str) -> None:
    if isinstance(shape, PointsShape):
        if len(shape.points_m) != n:
            raise ValueError(f"{where}.points_m has {len(shape.points_m)} points, count is {n}")
        for k, row in enumerate(shape.points_m):
            if len(row) != dim:
                raise ValueError(f"{where}.points_m[{k}] has {len(row)} coordinates, dim is {dim}")


# The sampling margin at zero relative speed (u_max dt^2, what two robots braking or pushing at
# u_max close over one held step) may take at most this share of d_min; beyond it the margin
# no longer describes a held control between samples but a step too long to control with.
MAX_SAMPLING_MARGIN_FRACTION = 0.25


def _check_sampling_margin(sc: Scenario) -> None:
    """A ``dt_s`` so long that the dt-derived sampling margin (``agent.hocbf``) swamps a pair's
    barrier distance even between robots at rest is refused, with the longest dt that would
    do (the pair closing fastest for its barrier distance decides)."""
    robots = sc.robots
    default_fleet = (robots.radius_m is None and robots.u_max_mps2 is None
                     and robots.classes is None and sc.safety.clearance_m == 0.0)
    fleet = sc.fleet()
    if not default_fleet and fleet.n >= 2:
        closing = fleet.u_max_mps2[:, None] + fleet.u_max_mps2[None, :]
        ratio = 0.5 * closing / fleet.barrier_matrix_m()
        np.fill_diagonal(ratio, 0.0)
        i, j = np.unravel_index(int(np.argmax(ratio)), ratio.shape)
        pair = fleet.pair(int(i), int(j))
        margin_m = 0.5 * pair.closing_accel_mps2 * sc.dt_s * sc.dt_s
        limit_m = MAX_SAMPLING_MARGIN_FRACTION * pair.barrier_m
        if margin_m > limit_m:
            longest_s = (limit_m / (0.5 * pair.closing_accel_mps2)) ** 0.5
            raise ValueError(
                f"dt_s = {sc.dt_s} s is too long for robots {min(i, j)} and {max(i, j)} "
                f"(barrier distance {pair.barrier_m:.3f} m, u_max {pair.u_max_i_mps2:g} and "
                f"{pair.u_max_j_mps2:g} m/s^2): one held step closes {margin_m:.3f} m between "
                f"them at rest (the sampling margin), more than "
                f"{MAX_SAMPLING_MARGIN_FRACTION:.0%} of it; use dt_s <= {longest_s:.3f} s")
        return
    margin_m = sc.safety.u_max_mps2 * sc.dt_s * sc.dt_s
    limit_m = MAX_SAMPLING_MARGIN_FRACTION * sc.safety.d_min_m
    if margin_m > limit_m:
        longest_s = (limit_m / sc.safety.u_max_mps2) ** 0.5
        raise ValueError(
            f"dt_s = {sc.dt_s} s is too long for d_min_m = {sc.safety.d_min_m} m at "
            f"u_max_mps2 = {sc.safety.u_max_mps2}: one held step closes {margin_m:.3f} m "
            f"between robots at rest (the sampling margin), more than "
            f"{MAX_SAMPLING_MARGIN_FRACTION:.0%} of d_min; use dt_s <= {longest_s:.3f} s")


def _check_sensing(sc: Scenario) -> None:
    """A sensing range too short for the scenario's reference speed (or to outrun its
    fastest obstacle) is refused, with the shortest range that would do
    (``protocol.sensing``: an obstacle first detected at the edge of the range must start
    inside its barrier's safe set at the speed cap)."""
    fleet = sc.fleet()
    if fleet.senses_all:
        return
    if sc.mode != "lockstep":
        raise ValueError("robots' sensing_range_m is for lock-step runs: the speed cap it "
                         "sets covers one held step, not the age of a real-time state")
    need_mps = sc.reference_speed_mps()
    caps = sc.speed_caps_mps()
    for i in range(fleet.n):
        range_m = float(fleet.sensing_range_m[i])
        if math.isinf(range_m):
            continue
        u_max = float(fleet.u_max_mps2[i])
        # The reference speed, and faster than any obstacle by what one held step adds: a
        # robot an obstacle comes at must be able to get away from it under its cap.
        speed = max(need_mps, sc.fastest_obstacle_mps() + u_max * sc.dt_s)
        if caps[i] < speed:
            cls = sc.robot_class(i)
            field = f"robots.classes ({cls!r}).sensing_range_m" if cls is not None \
                else "robots.sensing_range_m"
            authority = authority_closing_mps(
                sc.safety.alpha1_per_s, sc.safety.alpha2_per_s, sc.inner_accel_mps2(i),
                sc.row_margin_mps2()) - sc.fastest_obstacle_mps()
            if authority < speed:
                raise ValueError(
                    f"{field}: robot {i} (u_max {u_max:g} m/s^2) cannot hold an obstacle's "
                    f"row at {speed:g} m/s (the reference speed, or faster than obstacles of "
                    f"up to "
                    f"{sc.fastest_obstacle_mps():g} m/s) at any range: with a sensing range "
                    f"it goes at most {max(authority, 0.0):.3f} m/s; lower the reference "
                    f"speed or raise its u_max")
            shortest = range_for_speed_m(speed, float(fleet.radius_m[i]), u_max, sc.dt_s,
                                         sc.safety.alpha1_per_s, sc.safety.sampling_margin_m,
                                         sc.fastest_obstacle_mps())
            raise ValueError(
                f"{field}: robot {i} senses {range_m:g} m, too short to stop for an obstacle "
                f"it first sees at that range at {speed:g} m/s (the reference speed, or "
                f"faster than obstacles of up to {sc.fastest_obstacle_mps():g} m/s): its "
                f"range allows "
                f"{max(caps[i], 0.0):.3f} m/s; use sensing_range_m >= {shortest:.3f}")


def _check_edges(sc: Scenario) -> None:
    if sc.formation is not None and isinstance(sc.formation.edges, list):
        n = sc.robots.count
        for k, (a, b) in enumerate(sc.formation.edges):
            if not (0 <= a < n and 0 <= b < n) or a == b:
                raise ValueError(f"formation.edges[{k}] = ({a}, {b}) is not a pair of robots")


def _check_scale_positive(sc: Scenario) -> None:
    """Gamma(t) must stay invertible: reject a scale schedule that reaches 0 on [0, duration]."""
    if sc.formation is None:
        return
    sched = ScaleRotate(sc.formation.scale_rotate)
    ts = np.linspace(0.0, sc.duration_s, max(2, int(sc.duration_s * 1000) + 1))
    s_min = float(np.min(sched.scale_many(ts)))
    if not s_min > 1e-6:
        raise ValueError(
            f"formation.scale_rotate: the scale reaches {s_min:.3g} <= 0, so Gamma(t) is not "
            "invertible; keep every scale_to > 0"
        )


# --------------------------------------------------------------------------- loading


def format_validation_error(err: ValidationError) -> str:
    lines = []
    for e in err.errors():
        loc = ".".join(str(x) for x in e["loc"]) or "<root>"
        lines.append(f"{loc}: {e['msg']}")
    return "; ".join(lines)


def parse_scenario(data: dict[str, object], source: str = "<scenario>") -> Scenario:
    try:
        return Scenario.model_validate(data)
    except ValidationError as err:
        raise ScenarioError(f"{source}: {format_validation_error(err)}") from None


def load_scenario(path: str | Path) -> Scenario:
    """Load and validate a TOML scenario; raises ScenarioError naming the field on failure."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise ScenarioError(f"{path}: cannot read: {err.strerror}") from None
    except UnicodeDecodeError as err:
        raise ScenarioError(f"{path}: not a TOML text file (byte {err.start} is not "
                            "UTF-8)") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ScenarioError(f"{path}: not valid TOML: {err}") from None
    return parse_scenario(data, str(path))
