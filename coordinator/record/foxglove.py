"""Foxglove well-known message schemas (JSON encoding) and the payloads safeform records.

``coordinator.record.writer`` writes these next to its own channels so that ``run.mcap`` opens in
Foxglove with a ready 3D scene and plottable metrics:

- ``/viz/scene`` (``foxglove.SceneUpdate``), one per tick: entity ``robot/<i>`` per robot (a
  sphere, its safety disc of radius ``d_min/2`` as a translucent flat cylinder in 2D or a
  translucent sphere in 3D, a velocity arrow of length ``|v| * 1 s`` and a label),
  ``formation_edges`` (a ``LINE_LIST`` over the scenario's formation graph), ``reference``
  (the formation reference ``c(t) + r_i(t)``: grey spheres, its edges and a cube at the
  reference centre ``c(t)``; in a goals scenario each robot's point on its own reference
  line) and ``obstacles`` (discs and polygons of the scenario, when it
  has any). Entities carry the same ``id`` every tick, so each update replaces the last.
- ``/viz/robot/<i>/pose`` (``foxglove.PoseInFrame``), one per robot and tick: position, and
  the heading along the velocity (the last heading while the robot stands still; identity
  before it first moves). Foxglove's 3D panel can draw a trail from this topic's history.

All poses are in frame ``world`` (``FRAME_ID``); 2D runs lie in the plane ``z = 0``. Message
timestamps are the coordinator's receive time of the tick (the MCAP ``log_time``), so they
line up with Foxglove's playback clock; sim time is ``t_s`` in ``/metrics/step``.

The schema dicts follow the published Foxglove JSON schemas field for field (names, types,
required lists) for the primitives used here; the primitive lists safeform never fills
(triangles, models) are declared as arrays of objects. Foxglove recognises a schema by its
name (``foxglove.SceneUpdate``), the JSON Schema text only documents the fields.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from protocol.arrays import FloatArray
from protocol.profiles import disc_centre_m
from protocol.scenario import DiscObstacle, PolygonObstacle

Json = dict[str, Any]

FRAME_ID = "world"
TOPIC_SCENE = "/viz/scene"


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


def robot_colour(robot: int) -> tuple[float, float, float]:
    return ROBOT_COLOURS_RGB[robot % len(ROBOT_COLOURS_RGB)]


# --------------------------------------------------------------------------- schemas


def _num(description: str) -> Json:
    return {"type": "number", "description": description}


def _obj(title: str, description: str, properties: Json) -> Json:
    return {"title": title, "description": description, "type": "object",
            "properties": properties, "required": list(properties)}


def _time(description: str) -> Json:
    return {"type": "object", "title": "time", "description": description,
            "properties": {"sec": {"type": "integer", "minimum": 0},
                           "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}}}


def _duration(description: str) -> Json:
    return {"type": "object", "title": "duration", "description": description,
            "properties": {"sec": {"type": "integer"},
                           "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}}}


def _vector3(description: str) -> Json:
    return _obj("foxglove.Vector3", description,
                {"x": _num("x component"), "y": _num("y component"), "z": _num("z component")})


def _point3(description: str) -> Json:
    return _obj("foxglove.Point3", description,
                {"x": _num("x coordinate position"), "y": _num("y coordinate position"),
                 "z": _num("z coordinate position")})


def _quaternion(description: str) -> Json:
    return _obj("foxglove.Quaternion", description,
                {"x": _num("x value"), "y": _num("y value"), "z": _num("z value"),
                 "w": _num("w value")})


def _pose(description: str) -> Json:
    return _obj("foxglove.Pose", description, {
        "position": _vector3("Point denoting position in 3D space"),
        "orientation": _quaternion("Quaternion denoting orientation in 3D space")})


def _colour(description: str) -> Json:
    unit = {"minimum": 0, "maximum": 1}
    return _obj("foxglove.Color", description, {
        "r": {**_num("Red value between 0 and 1"), **unit},
        "g": {**_num("Green value between 0 and 1"), **unit},
        "b": {**_num("Blue value between 0 and 1"), **unit},
        "a": {**_num("Alpha value between 0 and 1"), **unit}})


def _array(items: Json, description: str) -> Json:
    return {"type": "array", "items": items, "description": description}


_SPHERE = _obj("foxglove.SpherePrimitive", "A primitive representing a sphere or ellipsoid", {
    "pose": _pose("Position of the center of the sphere and orientation of the sphere"),
    "size": _vector3("Size (diameter) of the sphere along each axis"),
    "color": _colour("Color of the sphere")})

_CUBE = _obj("foxglove.CubePrimitive", "A primitive representing a cube or rectangular prism", {
    "pose": _pose("Position of the center of the cube and orientation of the cube"),
    "size": _vector3("Size of the cube along each axis"),
    "color": _colour("Color of the cube")})

_CYLINDER = _obj(
    "foxglove.CylinderPrimitive",
    "A primitive representing a cylinder, elliptic cylinder, or truncated cone", {
        "pose": _pose("Position of the center of the cylinder and orientation of the cylinder. "
                      "The flat face(s) are perpendicular to the z-axis."),
        "size": _vector3("Size of the cylinder's bounding box"),
        "bottom_scale": _num("0-1, ratio of the diameter of the cylinder's bottom face (min z) "
                             "to the bottom of the bounding box"),
        "top_scale": _num("0-1, ratio of the diameter of the cylinder's top face (max z) to "
                          "the top of the bounding box"),
        "color": _colour("Color of the cylinder")})

_ARROW = _obj("foxglove.ArrowPrimitive", "A primitive representing an arrow", {
    "pose": _pose("Position of the arrow's tail and orientation of the arrow. Identity "
                  "orientation means the arrow points in the +x direction."),
    "shaft_length": _num("Length of the arrow shaft"),
    "shaft_diameter": _num("Diameter of the arrow shaft"),
    "head_length": _num("Length of the arrow head"),
    "head_diameter": _num("Diameter of the arrow head"),
    "color": _colour("Color of the arrow")})

LINE_STRIP, LINE_LOOP, LINE_LIST = 0, 1, 2

_LINE = _obj("foxglove.LinePrimitive",
             "A primitive representing a series of points connected by lines", {
                 "type": {"title": "foxglove.LineType",
                          "description": "Drawing primitive to use for lines",
                          "oneOf": [{"title": "LINE_STRIP", "const": LINE_STRIP},
                                    {"title": "LINE_LOOP", "const": LINE_LOOP},
                                    {"title": "LINE_LIST", "const": LINE_LIST}]},
                 "pose": _pose("Origin of lines relative to reference frame"),
                 "thickness": _num("Line thickness"),
                 "scale_invariant": {"type": "boolean", "description": (
                     "Indicates whether `thickness` is a fixed size in screen pixels (true), "
                     "or specified in world coordinates and scales with distance from the "
                     "camera (false)")},
                 "points": _array(_point3("A point representing a position in 3D space"),
                                  "Points along the line"),
                 "color": _colour("Solid color to use for the whole line. Ignored if "
                                  "`colors` is non-empty."),
                 "colors": _array(_colour("A color in RGBA format"), "Per-point colors"),
                 "indices": _array({"type": "integer", "minimum": 0},
                                   "Indices into the `points` and `colors` attribute arrays")})

_TEXT = _obj("foxglove.TextPrimitive", "A primitive representing a text label", {
    "pose": _pose("Position of the center of the text box and orientation of the text."),
    "billboard": {"type": "boolean", "description": "Whether the text should respect "
                  "`pose.orientation` (false) or always face the camera (true)"},
    "font_size": _num("Font size (height of one line of text)"),
    "scale_invariant": {"type": "boolean", "description": "Indicates whether `font_size` is "
                        "a fixed size in screen pixels (true), or specified in world "
                        "coordinates and scales with distance from the camera (false)"},
    "color": _colour("Color of the text"),
    "text": {"type": "string", "description": "Text"}})

_KEY_VALUE = _obj("foxglove.KeyValuePair", "A key with its associated value",
                  {"key": {"type": "string", "description": "Key"},
                   "value": {"type": "string", "description": "Value"}})

_ENTITY = _obj(
    "foxglove.SceneEntity",
    "A visual element in a 3D scene. An entity may be composed of multiple primitives which "
    "all share the same frame of reference.", {
        "timestamp": _time("Timestamp of the entity"),
        "frame_id": {"type": "string", "description": "Frame of reference"},
        "id": {"type": "string", "description": "Identifier for the entity. A entity will "
               "replace any prior entity on the same topic with the same `id`."},
        "lifetime": _duration("Length of time (relative to `timestamp`) after which the entity "
                              "should be automatically removed. Zero value indicates the "
                              "entity should remain visible until it is replaced or deleted."),
        "frame_locked": {"type": "boolean", "description": "Whether the entity should keep its "
                         "location in the fixed frame (false) or follow the frame specified "
                         "in `frame_id` as it moves relative to the fixed frame (true)"},
        "metadata": _array(_KEY_VALUE, "Additional user-provided metadata associated with "
                           "the entity. Keys must be unique."),
        "arrows": _array(_ARROW, "Arrow primitives"),
        "cubes": _array(_CUBE, "Cube primitives"),
        "spheres": _array(_SPHERE, "Sphere primitives"),
        "cylinders": _array(_CYLINDER, "Cylinder primitives"),
        "lines": _array(_LINE, "Line primitives"),
        "triangles": _array({"title": "foxglove.TriangleListPrimitive", "type": "object"},
                            "Triangle list primitives (unused by safeform)"),
        "texts": _array(_TEXT, "Text primitives"),
        "models": _array({"title": "foxglove.ModelPrimitive", "type": "object"},
                         "Model primitives (unused by safeform)")})

_DELETION = _obj("foxglove.SceneEntityDeletion", "Command to remove previously published "
                 "entities", {
                     "timestamp": _time("Timestamp of the deletion. Only matching entities "
                                        "earlier than this timestamp will be deleted."),
                     "type": {"title": "foxglove.SceneEntityDeletionType",
                              "description": "Type of deletion action to perform",
                              "oneOf": [{"title": "MATCHING_ID", "const": 0},
                                        {"title": "ALL", "const": 1}]},
                     "id": {"type": "string", "description": "Identifier which must match "
                            "if `type` is `MATCHING_ID`."}})

SCHEMAS: dict[str, Json] = {
    "foxglove.SceneUpdate": {
        "title": "foxglove.SceneUpdate",
        "description": "An update to the entities displayed in a 3D scene",
        "type": "object",
        "properties": {"deletions": _array(_DELETION, "Scene entities to delete"),
                       "entities": _array(_ENTITY, "Scene entities to add or replace")},
        "required": ["deletions", "entities"]},
    "foxglove.PoseInFrame": _obj(
        "foxglove.PoseInFrame", "A timestamped pose for an object or reference frame in 3D "
        "space", {"timestamp": _time("Timestamp of pose"),
                  "frame_id": {"type": "string",
                               "description": "Frame of reference for pose position and "
                                              "orientation"},
                  "pose": _pose("Pose in 3D space")}),
}


# --------------------------------------------------------------------------- payloads

IDENTITY: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)


def timestamp(t_ns: int) -> Json:
    t_ns = max(0, int(t_ns))
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


def _xyz(point: Sequence[float] | FloatArray) -> Json:
    """A 2D or 3D point as a Foxglove Vector3/Point3 (z = 0 in 2D)."""
    z = float(point[2]) if len(point) > 2 else 0.0
    return {"x": float(point[0]), "y": float(point[1]), "z": z}


def _pose_of(position: Sequence[float] | FloatArray,
             orientation: tuple[float, float, float, float] = IDENTITY) -> Json:
    x, y, z, w = orientation
    return {"position": _xyz(position), "orientation": {"x": x, "y": y, "z": z, "w": w}}


def _rgba(rgb: tuple[float, float, float], alpha: float = 1.0) -> Json:
    return {"r": rgb[0], "g": rgb[1], "b": rgb[2], "a": alpha}


def heading_quaternion(direction: FloatArray) -> tuple[float, float, float, float] | None:
    """The rotation taking +x onto ``direction`` (2D or 3D); None for a (near) zero vector."""
    d = np.zeros(3)
    d[: len(direction)] = direction
    norm = float(np.linalg.norm(d))
    if not math.isfinite(norm) or norm < MIN_ARROW_SPEED_MPS:
        return None
    d /= norm
    # Half-way quaternion between +x and d: axis = x cross d, w = 1 + x.d, then normalise.
    q = np.array([0.0, -d[2], d[1], 1.0 + d[0]])
    q_norm = float(np.linalg.norm(q))
    if q_norm < 1e-9:  # d = -x: any axis orthogonal to x; turn about z
        return (0.0, 0.0, 1.0, 0.0)
    q /= q_norm
    return (float(q[0]), float(q[1]), float(q[2]), float(q[3]))


def pose_in_frame(position: FloatArray, orientation: tuple[float, float, float, float],
                  t_ns: int) -> Json:
    return {"timestamp": timestamp(t_ns), "frame_id": FRAME_ID,
            "pose": _pose_of(position, orientation)}


def _entity(entity_id: str, t_ns: int, **primitives: list[Json]) -> Json:
    # Every field present: Foxglove reads JSON messages as given, with no defaults filled in.
    out: Json = {"timestamp": timestamp(t_ns), "frame_id": FRAME_ID, "id": entity_id,
                 "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False, "metadata": []}
    for name in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts",
                 "models"):
        out[name] = primitives.get(name, [])
    return out


def _line(kind: int, points: list[Json], rgb: tuple[float, float, float], alpha: float,
          thickness_m: float) -> Json:
    return {"type": kind, "pose": _pose_of((0.0, 0.0, 0.0)), "thickness": thickness_m,
            "scale_invariant": False, "points": points, "color": _rgba(rgb, alpha),
            "colors": [], "indices": []}


def _obstacle_entity(obstacles: Sequence[DiscObstacle | PolygonObstacle], t_s: float,
                     t_ns: int, dim: int) -> Json:
    red = (0.8, 0.1, 0.1)
    spheres: list[Json] = []
    cylinders: list[Json] = []
    lines: list[Json] = []
    for obs in obstacles:
        if isinstance(obs, DiscObstacle):
            c, d = disc_centre_m(obs, t_s), 2.0 * obs.radius_m
            if dim == 3:
                spheres.append({"pose": _pose_of(c), "size": {"x": d, "y": d, "z": d},
                                "color": _rgba(red, 0.5)})
            else:
                cylinders.append({"pose": _pose_of(c), "size": {"x": d, "y": d,
                                                                "z": OBSTACLE_HEIGHT_M},
                                  "bottom_scale": 1.0, "top_scale": 1.0,
                                  "color": _rgba(red, 0.5)})
        else:
            lines.append(_line(LINE_LOOP, [_xyz(v) for v in obs.vertices_m], red, 1.0,
                               2 * EDGE_THICKNESS_M))
    return _entity("obstacles", t_ns, spheres=spheres, cylinders=cylinders, lines=lines)


def scene_update(*, t_ns: int, t_s: float, p_m: FloatArray, v_mps: FloatArray,
                 d_min_m: float, edges: Sequence[tuple[int, int]],
                 reference_m: FloatArray, reference_centre_m: FloatArray | None,
                 obstacles: Sequence[DiscObstacle | PolygonObstacle] = ()) -> Json:
    """The 3D scene at one tick (see the module docstring). ``reference_m`` (N, dim): each
    robot's reference position; ``reference_centre_m``: the formation's reference centre, None
    in a goals scenario (each robot has its own reference line). Robots whose state is not
    finite are left out (JSON has no NaN, and Foxglove would place them at the origin)."""
    n, dim = p_m.shape
    marker = ROBOT_MARKER_FRACTION * d_min_m
    finite = [bool(np.all(np.isfinite(p_m[i]))) for i in range(n)]
    entities: list[Json] = []
    for i in range(n):
        if not finite[i]:
            continue
        rgb, p = robot_colour(i), p_m[i]
        spheres = [{"pose": _pose_of(p), "size": {"x": marker, "y": marker, "z": marker},
                    "color": _rgba(rgb)}]
        cylinders: list[Json] = []
        if dim == 3:
            spheres.append({"pose": _pose_of(p),
                            "size": {"x": d_min_m, "y": d_min_m, "z": d_min_m},
                            "color": _rgba(rgb, SAFETY_DISC_ALPHA)})
        else:
            cylinders.append({"pose": _pose_of(p), "size": {"x": d_min_m, "y": d_min_m,
                                                            "z": SAFETY_DISC_THICKNESS_M},
                              "bottom_scale": 1.0, "top_scale": 1.0,
                              "color": _rgba(rgb, SAFETY_DISC_ALPHA)})
        arrows: list[Json] = []
        heading = heading_quaternion(v_mps[i]) if np.all(np.isfinite(v_mps[i])) else None
        if heading is not None:
            speed = float(np.linalg.norm(v_mps[i]))  # arrow length: metres per m/s over 1 s
            head = min(0.3 * speed, 0.5 * marker)
            arrows.append({"pose": _pose_of(p, heading), "shaft_length": max(speed - head, 0.0),
                           "shaft_diameter": 0.2 * marker, "head_length": head,
                           "head_diameter": 0.5 * marker, "color": _rgba(rgb)})
        label_at = np.zeros(3)
        label_at[:dim] = p
        label_at[1] += 0.6 * d_min_m
        texts = [{"pose": _pose_of(label_at), "billboard": True, "font_size": 14.0,
                  "scale_invariant": True, "color": _rgba((0.1, 0.1, 0.1)), "text": str(i)}]
        entity = _entity(f"robot/{i}", t_ns, spheres=spheres, cylinders=cylinders,
                         arrows=arrows, texts=texts)
        entity["metadata"] = [{"key": "robot", "value": str(i)}]
        entities.append(entity)

    grey = (0.35, 0.35, 0.35)
    edge_points = [_xyz(p_m[k]) for i, j in edges if finite[i] and finite[j] for k in (i, j)]
    entities.append(_entity("formation_edges", t_ns, lines=[
        _line(LINE_LIST, edge_points, grey, 1.0, EDGE_THICKNESS_M)] if edge_points else []))

    ref_spheres = [{"pose": _pose_of(r), "size": {"x": marker, "y": marker, "z": marker},
                    "color": _rgba((0.6, 0.6, 0.6), 0.6)} for r in reference_m]
    ref_points = [_xyz(reference_m[k]) for i, j in edges for k in (i, j)]
    c = 0.5 * marker
    entities.append(_entity(
        "reference", t_ns, spheres=ref_spheres,
        lines=[_line(LINE_LIST, ref_points, (0.6, 0.6, 0.6), 0.6, 0.5 * EDGE_THICKNESS_M)]
        if ref_points else [],
        cubes=[{"pose": _pose_of(reference_centre_m), "size": {"x": c, "y": c, "z": c},
                "color": _rgba((0.0, 0.0, 0.0), 0.8)}] if reference_centre_m is not None
        else []))
    if obstacles:
        entities.append(_obstacle_entity(obstacles, t_s, t_ns, dim))
    return {"deletions": [], "entities": entities}
