"""The Foxglove channels of a run: the 3D scene, the robots' poses and the run's log, built as
the Foxglove SDK's typed messages (``foxglove.messages``, protobuf-encoded).

``coordinator.record.writer`` writes them next to its own channels, so that ``run.mcap`` opens
in Foxglove with a ready 3D scene, and hands the same bytes to the live view
(``coordinator.record.live``):

- ``/viz/scene`` (``foxglove.SceneUpdate``), one per drawn tick: entity ``robot/<i>`` per
  robot (a sphere, its body disc of its own radius, ``d_min/2`` by default, as a flat cylinder in 2D
  or a translucent sphere in 3D, a velocity arrow of length ``|v| * 1 s`` and a label),
  ``formation_edges`` (a line list over the scenario's formation graph), ``reference`` (the
  formation reference ``c(t) + r_i(t)``: grey spheres, its edges and a cube at the reference
  centre ``c(t)``; in a goals scenario each robot's point on its own reference line) and
  ``obstacles`` (discs and polygons of the scenario, when it has any). Entities carry the same
  ``id`` every tick, so each update replaces the last.
- ``/viz/robot/<i>/pose`` (``foxglove.PoseInFrame``), one per robot and drawn tick: position,
  and the heading along the velocity (the last heading while the robot stands still;
  identity before it first moves). Foxglove's 3D panel can draw a trail from its history.
- ``/run/events`` (``foxglove.Log``): the run's events (``log_message``).

All poses are in frame ``world`` (``FRAME_ID``); 2D runs lie in the plane ``z = 0``. Message
timestamps are the coordinator's receive time of the tick (the MCAP ``log_time``), so they
line up with Foxglove's playback clock; sim time is ``t_s`` in ``/metrics/step``.

The SDK's message classes are write-only (no field getters): a reader decodes the bytes with
the schema the channel carries (``SCHEMAS``: the SDK's own protobuf descriptors).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import numpy as np
from foxglove import Schema
from foxglove.messages import (
    ArrowPrimitive,
    Color,
    CubePrimitive,
    CylinderPrimitive,
    Duration,
    KeyValuePair,
    LinePrimitive,
    LinePrimitiveLineType,
    Log,
    LogLevel,
    Point3,
    Pose,
    PoseInFrame,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    TextPrimitive,
    Timestamp,
    Vector3,
)

from protocol.arrays import FloatArray
from protocol.profiles import disc_centre_m
from protocol.scenario import DiscObstacle, PolygonObstacle

FRAME_ID = "world"
TOPIC_SCENE = "/viz/scene"

# The Foxglove schemas of the record, by name: what the channels' schema records carry.
SCENE_SCHEMA = "foxglove.SceneUpdate"
POSE_SCHEMA = "foxglove.PoseInFrame"
LOG_SCHEMA = "foxglove.Log"
SCHEMAS: dict[str, Schema] = {SCENE_SCHEMA: SceneUpdate.get_schema(),
                              POSE_SCHEMA: PoseInFrame.get_schema(),
                              LOG_SCHEMA: Log.get_schema()}
MESSAGE_ENCODING = "protobuf"  # what the SDK's encode() writes

FoxgloveMessage = SceneUpdate | PoseInFrame | Log

# foxglove.Log levels, by safeform's event level (coordinator.record.channels.EventLevel).
_LOG_LEVELS: dict[str, LogLevel] = {"debug": LogLevel.Debug, "info": LogLevel.Info,
                                    "warning": LogLevel.Warning, "error": LogLevel.Error}
# And back, from a decoded foxglove.Log's level number (older records' JSON ones too).
LEVEL_NAME: dict[int, str] = {int(level.value): name for name, level in _LOG_LEVELS.items()}


def robot_pose_topic(robot: int) -> str:
    return f"/viz/robot/{robot}/pose"


# tab10: the same colour per robot in Foxglove and in the report's figures.
ROBOT_COLOURS_RGB: tuple[tuple[float, float, float], ...] = tuple(
    (int(h[0:2], 16) / 255, int(h[2:4], 16) / 255, int(h[4:6], 16) / 255)
    for h in ("1f77b4", "ff7f0e", "2ca02c", "d62728", "9467bd", "8c564b", "e377c2", "7f7f7f",
              "bcbd22", "17becf"))

ROBOT_MARKER_FRACTION = 0.3  # robot sphere diameter as a fraction of d_min (robots are points)
SAFETY_DISC_ALPHA = 0.25
SAFETY_DISC_THICKNESS_M = 0.01
EDGE_THICKNESS_M = 0.02
OBSTACLE_HEIGHT_M = 0.3  # 2D obstacles are drawn as prisms this tall
MIN_ARROW_SPEED_MPS = 1e-3
LABEL_FONT_PX = 14.0  # robot labels keep this size on screen (scale invariant)


def robot_colour(robot: int) -> tuple[float, float, float]:
    return ROBOT_COLOURS_RGB[robot % len(ROBOT_COLOURS_RGB)]


# --------------------------------------------------------------------------- payloads

IDENTITY: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)


def timestamp(t_ns: int) -> Timestamp:
    """A Foxglove timestamp of ``t_ns`` ns since the epoch (negative times clamp to 0)."""
    t_ns = max(0, int(t_ns))
    return Timestamp(sec=t_ns // 1_000_000_000, nsec=t_ns % 1_000_000_000)


def _xyz(point: Sequence[float] | FloatArray) -> tuple[float, float, float]:
    """A 2D or 3D point as three coordinates (z = 0 in 2D)."""
    z = float(point[2]) if len(point) > 2 else 0.0
    return float(point[0]), float(point[1]), z


def _point(point: Sequence[float] | FloatArray) -> Point3:
    x, y, z = _xyz(point)
    return Point3(x=x, y=y, z=z)


def _pose_of(position: Sequence[float] | FloatArray,
             orientation: tuple[float, float, float, float] = IDENTITY) -> Pose:
    x, y, z = _xyz(position)
    qx, qy, qz, qw = orientation
    return Pose(position=Vector3(x=x, y=y, z=z),
                orientation=Quaternion(x=qx, y=qy, z=qz, w=qw))


# Sizes and colours repeat from scene to scene: each is built once and shared by every
# primitive that uses it (the SDK's messages are immutable).
@functools.lru_cache(maxsize=1024)
def _size(x_m: float, y_m: float, z_m: float) -> Vector3:
    return Vector3(x=x_m, y=y_m, z=z_m)


@functools.lru_cache(maxsize=1024)
def _rgba(rgb: tuple[float, float, float], alpha: float = 1.0) -> Color:
    return Color(r=rgb[0], g=rgb[1], b=rgb[2], a=alpha)


def heading_quaternion(direction: FloatArray) -> tuple[float, float, float, float] | None:
    """The rotation taking +x onto ``direction`` (2D or 3D); None for a (near) zero vector or
    one that is not finite. Plain floats, not numpy: it runs for every robot of every scene."""
    x, y, z = _xyz(direction)
    norm = math.sqrt(x * x + y * y + z * z)
    if not math.isfinite(norm) or norm < MIN_ARROW_SPEED_MPS:
        return None
    x, y, z = x / norm, y / norm, z / norm
    # Half-way quaternion between +x and d: axis = x cross d, w = 1 + x.d, then normalise.
    qy, qz, qw = -z, y, 1.0 + x
    q_norm = math.sqrt(qy * qy + qz * qz + qw * qw)
    if q_norm < 1e-9:  # d = -x: any axis orthogonal to x; turn about z
        return (0.0, 0.0, 1.0, 0.0)
    return (0.0, qy / q_norm, qz / q_norm, qw / q_norm)


def pose_in_frame(position: FloatArray, orientation: tuple[float, float, float, float],
                  t_ns: int) -> PoseInFrame:
    return PoseInFrame(timestamp=timestamp(t_ns), frame_id=FRAME_ID,
                       pose=_pose_of(position, orientation))


def log_message(text: str, t_ns: int, level: str, name: str = "coordinator") -> Log:
    """One event as a ``foxglove.Log`` (``level``: debug, info, warning or error)."""
    return Log(timestamp=timestamp(t_ns), level=_LOG_LEVELS[level], message=text, name=name)


def _entity(entity_id: str, t_ns: int, *, metadata: Sequence[tuple[str, str]] = (),
            arrows: list[ArrowPrimitive] | None = None, cubes: list[CubePrimitive] | None = None,
            spheres: list[SpherePrimitive] | None = None,
            cylinders: list[CylinderPrimitive] | None = None,
            lines: list[LinePrimitive] | None = None,
            texts: list[TextPrimitive] | None = None) -> SceneEntity:
    # lifetime 0: an entity stays until the next update with its id replaces it.
    return SceneEntity(timestamp=timestamp(t_ns), frame_id=FRAME_ID, id=entity_id,
                       lifetime=Duration(sec=0, nsec=0), frame_locked=False,
                       metadata=[KeyValuePair(key=k, value=v) for k, v in metadata],
                       arrows=arrows or [], cubes=cubes or [], spheres=spheres or [],
                       cylinders=cylinders or [], lines=lines or [], texts=texts or [])


def _line(kind: LinePrimitiveLineType, points: list[Point3], rgb: tuple[float, float, float],
          alpha: float, thickness_m: float) -> LinePrimitive:
    return LinePrimitive(type=kind, pose=_pose_of((0.0, 0.0, 0.0)), thickness=thickness_m,
                         scale_invariant=False, points=points, color=_rgba(rgb, alpha))


def _obstacle_entity(obstacles: Sequence[DiscObstacle | PolygonObstacle], t_s: float,
                     t_ns: int, dim: int) -> SceneEntity:
    red = (0.8, 0.1, 0.1)
    spheres: list[SpherePrimitive] = []
    cylinders: list[CylinderPrimitive] = []
    lines: list[LinePrimitive] = []
    for obs in obstacles:
        if isinstance(obs, DiscObstacle):
            c, d = disc_centre_m(obs, t_s), 2.0 * obs.radius_m
            if dim == 3:
                spheres.append(SpherePrimitive(pose=_pose_of(c), size=_size(d, d, d),
                                               color=_rgba(red, 0.5)))
            else:
                cylinders.append(CylinderPrimitive(
                    pose=_pose_of(c), size=_size(d, d, OBSTACLE_HEIGHT_M), bottom_scale=1.0,
                    top_scale=1.0, color=_rgba(red, 0.5)))
        else:
            lines.append(_line(LinePrimitiveLineType.LineLoop,
                               [_point(v) for v in obs.vertices_m], red, 1.0,
                               2 * EDGE_THICKNESS_M))
    return _entity("obstacles", t_ns, spheres=spheres, cylinders=cylinders, lines=lines)


def scene_update(*, t_ns: int, t_s: float, p_m: FloatArray, v_mps: FloatArray,
                 d_min_m: float, edges: Sequence[tuple[int, int]],
                 reference_m: FloatArray, reference_centre_m: FloatArray | None,
                 obstacles: Sequence[DiscObstacle | PolygonObstacle] = (),
                 radius_m: FloatArray | None = None) -> SceneUpdate:
    """The 3D scene at one tick (see the module docstring). ``reference_m`` (N, dim): each
    robot's reference position; ``reference_centre_m``: the formation's reference centre, None
    in a goals scenario (each robot has its own reference line). ``radius_m`` (N,): each
    robot's body radius, its disc's (None: ``d_min_m / 2`` for every robot). Robots whose
    state is not finite are left out (Foxglove would draw them at the origin or not at all)."""
    n, dim = p_m.shape
    marker = ROBOT_MARKER_FRACTION * d_min_m
    diameter_m = [d_min_m if radius_m is None else 2.0 * float(radius_m[i]) for i in range(n)]
    finite = np.all(np.isfinite(p_m), axis=1).tolist()
    entities: list[SceneEntity] = []
    for i in range(n):
        if not finite[i]:
            continue
        rgb, p = robot_colour(i), p_m[i].tolist()
        spheres = [SpherePrimitive(pose=_pose_of(p), size=_size(marker, marker, marker),
                                   color=_rgba(rgb))]
        cylinders: list[CylinderPrimitive] = []
        if dim == 3:
            spheres.append(SpherePrimitive(pose=_pose_of(p),
                                           size=_size(diameter_m[i], diameter_m[i],
                                                      diameter_m[i]),
                                           color=_rgba(rgb, SAFETY_DISC_ALPHA)))
        else:
            cylinders.append(CylinderPrimitive(
                pose=_pose_of(p),
                size=_size(diameter_m[i], diameter_m[i], SAFETY_DISC_THICKNESS_M),
                bottom_scale=1.0, top_scale=1.0, color=_rgba(rgb, SAFETY_DISC_ALPHA)))
        arrows: list[ArrowPrimitive] = []
        heading = heading_quaternion(v_mps[i])
        if heading is not None:
            # Arrow length: metres per m/s over 1 s (a sum of squares, as numpy's norm).
            speed = math.sqrt(sum(c * c for c in v_mps[i].tolist()))
            head = min(0.3 * speed, 0.5 * marker)
            arrows.append(ArrowPrimitive(
                pose=_pose_of(p, heading), shaft_length=max(speed - head, 0.0),
                shaft_diameter=0.2 * marker, head_length=head, head_diameter=0.5 * marker,
                color=_rgba(rgb)))
        label_at = (p[0], p[1] + 0.6 * d_min_m, p[2] if dim == 3 else 0.0)
        texts = [TextPrimitive(pose=_pose_of(label_at), billboard=True, font_size=LABEL_FONT_PX,
                               scale_invariant=True, color=_rgba((0.1, 0.1, 0.1)),
                               text=str(i))]
        entities.append(_entity(f"robot/{i}", t_ns, metadata=[("robot", str(i))],
                                spheres=spheres, cylinders=cylinders, arrows=arrows,
                                texts=texts))

    grey = (0.35, 0.35, 0.35)
    edge_points = [_point(p_m[k]) for i, j in edges if finite[i] and finite[j] for k in (i, j)]
    entities.append(_entity("formation_edges", t_ns, lines=[
        _line(LinePrimitiveLineType.LineList, edge_points, grey, 1.0, EDGE_THICKNESS_M)]
        if edge_points else []))

    ref_spheres = [SpherePrimitive(pose=_pose_of(r), size=_size(marker, marker, marker),
                                   color=_rgba((0.6, 0.6, 0.6), 0.6)) for r in reference_m]
    ref_points = [_point(reference_m[k]) for i, j in edges for k in (i, j)]
    c = 0.5 * marker
    entities.append(_entity(
        "reference", t_ns, spheres=ref_spheres,
        lines=[_line(LinePrimitiveLineType.LineList, ref_points, (0.6, 0.6, 0.6), 0.6,
                     0.5 * EDGE_THICKNESS_M)] if ref_points else [],
        cubes=[CubePrimitive(pose=_pose_of(reference_centre_m), size=_size(c, c, c),
                             color=_rgba((0.0, 0.0, 0.0), 0.8))]
        if reference_centre_m is not None else []))
    if obstacles:
        entities.append(_obstacle_entity(obstacles, t_s, t_ns, dim))
    return SceneUpdate(deletions=[], entities=entities)
