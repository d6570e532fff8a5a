"""Foxglove's message schemas as JSON schemas, and builders of those messages.

The live view (the page and the Foxglove WebSocket server) and the MCAP log use the same
schemas for the same channels, so that what a user sees live and what Foxglove shows from the
recorded file match. The schemas follow Foxglove's published JSON-schema definitions of
``foxglove.PoseInFrame``, ``foxglove.SceneUpdate``, ``foxglove.Grid``,
``foxglove.CompressedImage`` and ``foxglove.Log`` (the subset of fields this project writes;
``bytes`` fields are base64 strings, ``"contentEncoding": "base64"``, as in Foxglove's JSON
encoding). Units are Foxglove's: metres and radians in the ``floor`` frame (origin at the
floor's lower-left corner, z up); the project's cm are divided by 100.

Pure data and small pure functions: no I/O, no threads.
"""

from __future__ import annotations

import base64
import math
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

__all__ = [
    "COMPRESSED_IMAGE_SCHEMA",
    "FLOOR_FRAME",
    "GRID_SCHEMA",
    "LOG_SCHEMA",
    "MISSION_STATE_SCHEMA",
    "POSE_IN_FRAME_SCHEMA",
    "SCENE_UPDATE_SCHEMA",
    "SIGNAL_SCHEMA",
    "compressed_image",
    "grid_message",
    "line_entity",
    "pose_in_frame",
    "scene_update",
    "stamp",
]

#: ``frame_id`` of the floor frame (origin at the floor's lower-left corner, z up, metres).
FLOOR_FRAME = "floor"


def _obj(props: dict[str, Any], required: Sequence[str] = (), **kw: Any) -> dict[str, Any]:
    d: dict[str, Any] = {"type": "object", "properties": props}
    if required:
        d["required"] = list(required)
    d.update(kw)
    return d


_NUM = {"type": "number"}
TIME: dict[str, Any] = _obj({"sec": {"type": "integer", "minimum": 0},
                             "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}},
                            title="time")
DURATION: dict[str, Any] = _obj({"sec": {"type": "integer"},
                                 "nsec": {"type": "integer", "minimum": 0,
                                          "maximum": 999_999_999}}, title="duration")
VECTOR3 = _obj({"x": _NUM, "y": _NUM, "z": _NUM}, ("x", "y", "z"), title="foxglove.Vector3")
POINT3 = _obj({"x": _NUM, "y": _NUM, "z": _NUM}, ("x", "y", "z"), title="foxglove.Point3")
VECTOR2 = _obj({"x": _NUM, "y": _NUM}, ("x", "y"), title="foxglove.Vector2")
QUATERNION = _obj({"x": _NUM, "y": _NUM, "z": _NUM, "w": _NUM}, ("x", "y", "z", "w"),
                  title="foxglove.Quaternion")
POSE = _obj({"position": VECTOR3, "orientation": QUATERNION}, ("position", "orientation"),
            title="foxglove.Pose")
COLOR = _obj({"r": _NUM, "g": _NUM, "b": _NUM, "a": _NUM}, ("r", "g", "b", "a"),
             title="foxglove.Color")
KEY_VALUE = _obj({"key": {"type": "string"}, "value": {"type": "string"}}, ("key", "value"),
                 title="foxglove.KeyValuePair")

_LINE_TYPE = {"title": "foxglove.LineType",
              "oneOf": [{"title": "LINE_STRIP", "const": 0}, {"title": "LINE_LOOP", "const": 1},
                        {"title": "LINE_LIST", "const": 2}]}
LINE_PRIMITIVE = _obj({
    "type": _LINE_TYPE, "pose": POSE, "thickness": _NUM,
    "scale_invariant": {"type": "boolean"},
    "points": {"type": "array", "items": POINT3},
    "color": COLOR, "colors": {"type": "array", "items": COLOR},
    "indices": {"type": "array", "items": {"type": "integer", "minimum": 0}},
}, ("type", "pose", "thickness", "scale_invariant", "points", "color", "colors", "indices"),
    title="foxglove.LinePrimitive")
CUBE_PRIMITIVE = _obj({"pose": POSE, "size": VECTOR3, "color": COLOR}, ("pose", "size", "color"),
                      title="foxglove.CubePrimitive")
SPHERE_PRIMITIVE = _obj({"pose": POSE, "size": VECTOR3, "color": COLOR},
                        ("pose", "size", "color"), title="foxglove.SpherePrimitive")
TEXT_PRIMITIVE = _obj({"pose": POSE, "billboard": {"type": "boolean"}, "font_size": _NUM,
                       "scale_invariant": {"type": "boolean"}, "color": COLOR,
                       "text": {"type": "string"}},
                      ("pose", "billboard", "font_size", "scale_invariant", "color", "text"),
                      title="foxglove.TextPrimitive")
SCENE_ENTITY = _obj({
    "timestamp": TIME, "frame_id": {"type": "string"}, "id": {"type": "string"},
    "lifetime": DURATION, "frame_locked": {"type": "boolean"},
    "metadata": {"type": "array", "items": KEY_VALUE},
    "arrows": {"type": "array"},
    "cubes": {"type": "array", "items": CUBE_PRIMITIVE},
    "spheres": {"type": "array", "items": SPHERE_PRIMITIVE},
    "cylinders": {"type": "array"},
    "lines": {"type": "array", "items": LINE_PRIMITIVE},
    "triangles": {"type": "array"},
    "texts": {"type": "array", "items": TEXT_PRIMITIVE},
    "models": {"type": "array"},
}, ("timestamp", "frame_id", "id", "lifetime", "frame_locked", "metadata", "arrows", "cubes",
    "spheres", "cylinders", "lines", "triangles", "texts", "models"),
    title="foxglove.SceneEntity")
SCENE_ENTITY_DELETION = _obj({
    "timestamp": TIME,
    "type": {"title": "foxglove.SceneEntityDeletionType",
             "oneOf": [{"title": "MATCHING_ID", "const": 0}, {"title": "ALL", "const": 1}]},
    "id": {"type": "string"}}, ("timestamp", "type", "id"), title="foxglove.SceneEntityDeletion")

#: ``foxglove.PoseInFrame``: the car's pose (what Foxglove's 3D panel draws).
POSE_IN_FRAME_SCHEMA: dict[str, Any] = _obj(
    {"timestamp": TIME, "frame_id": {"type": "string"}, "pose": POSE},
    title="foxglove.PoseInFrame",
    description="A timestamped pose for an object or reference frame in 3D space")

#: ``foxglove.SceneUpdate``: obstacles, walls, driven and planned paths, targets, stops,
#: the estimate and the car's footprint.
SCENE_UPDATE_SCHEMA: dict[str, Any] = _obj(
    {"deletions": {"type": "array", "items": SCENE_ENTITY_DELETION},
     "entities": {"type": "array", "items": SCENE_ENTITY}},
    title="foxglove.SceneUpdate", description="An update to the entities displayed in a 3D scene")

_NUMERIC_TYPE = {"title": "foxglove.NumericType",
                 "oneOf": [{"title": n, "const": i} for i, n in enumerate(
                     ("UNKNOWN", "UINT8", "INT8", "UINT16", "INT16", "UINT32", "INT32",
                      "FLOAT32", "FLOAT64"))]}
PACKED_ELEMENT_FIELD = _obj({"name": {"type": "string"},
                             "offset": {"type": "integer", "minimum": 0},
                             "type": _NUMERIC_TYPE}, title="foxglove.PackedElementField")

#: ``foxglove.Grid``: the posterior (or Algorithm 1's P_M) and its level sets.
GRID_SCHEMA: dict[str, Any] = _obj({
    "timestamp": TIME, "frame_id": {"type": "string"}, "pose": POSE,
    "column_count": {"type": "integer", "minimum": 0}, "cell_size": VECTOR2,
    "row_stride": {"type": "integer", "minimum": 0},
    "cell_stride": {"type": "integer", "minimum": 0},
    "fields": {"type": "array", "items": PACKED_ELEMENT_FIELD},
    "data": {"type": "string", "contentEncoding": "base64"},
}, title="foxglove.Grid", description="A 2D grid of data")

#: ``foxglove.CompressedImage``: the overhead camera with the tracker's overlay.
COMPRESSED_IMAGE_SCHEMA: dict[str, Any] = _obj({
    "timestamp": TIME, "frame_id": {"type": "string"},
    "data": {"type": "string", "contentEncoding": "base64"},
    "format": {"type": "string"}}, title="foxglove.CompressedImage",
    description="A compressed image")

#: ``foxglove.Log``: phases, progress lines and warnings.
LOG_SCHEMA: dict[str, Any] = _obj({
    "timestamp": TIME,
    "level": {"type": "integer",
              "description": "0 unknown, 1 debug, 2 info, 3 warning, 4 error, 5 fatal"},
    "message": {"type": "string"}, "name": {"type": "string"}, "file": {"type": "string"},
    "line": {"type": "integer", "minimum": 0}}, title="foxglove.Log", description="A log message")

#: ``groundstation.MissionState``: phase, hold, pause, link health, estimate summary.
MISSION_STATE_SCHEMA: dict[str, Any] = _obj({
    "t": {"type": "number", "description": "s, ground-station clock"},
    "t0": {"type": ["number", "null"], "description": "mission start, s, same clock"},
    "phase": {"type": "string"}, "hold": {"type": "string"}, "paused": {"type": "boolean"},
    "error": {"type": ["string", "null"]}, "stops": {"type": "integer"},
    "algorithm": {"type": "string"},
    "estimate": {"type": ["object", "null"]},
    "link": {"type": ["object", "null"], "description": "state, rtt_ms_last, rtt_ms_median, "
             "loss, since_rx_s (age of the last valid frame), frames, lost"},
}, ("t", "phase", "paused"), title="groundstation.MissionState", additionalProperties=True)

#: ``groundstation.Signal``: calibrated samples placed since the last message.
SIGNAL_SCHEMA: dict[str, Any] = _obj({
    "t": {"type": "array", "items": _NUM, "description": "s, ground-station clock"},
    "x": {"type": "array", "items": _NUM, "description": "cm"},
    "y": {"type": "array", "items": _NUM, "description": "cm"},
    "u": {"type": "array", "items": _NUM, "description": "calibrated signal"},
    "sigma": {"type": "array", "items": _NUM},
    "saturated": {"type": "array", "items": {"type": "boolean"}},
}, ("t", "u"), title="groundstation.Signal", additionalProperties=True)


# -- builders --------------------------------------------------------------------------------

def stamp(wall_ns: int) -> dict[str, int]:
    """A Foxglove ``time`` from nanoseconds since the epoch."""
    sec, nsec = divmod(int(wall_ns), 1_000_000_000)
    return {"sec": max(sec, 0), "nsec": nsec}


def _pose(x_cm: float = 0.0, y_cm: float = 0.0, theta: float = 0.0) -> dict[str, Any]:
    half = 0.5 * theta
    return {"position": {"x": x_cm / 100.0, "y": y_cm / 100.0, "z": 0.0},
            "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(half), "w": math.cos(half)}}


def _color(rgba: Sequence[float]) -> dict[str, float]:
    r, g, b, a = (float(v) for v in rgba)
    return {"r": r, "g": g, "b": b, "a": a}


def pose_in_frame(wall_ns: int, x_cm: float, y_cm: float, theta: float) -> dict[str, Any]:
    """``foxglove.PoseInFrame`` of a floor pose (x, y cm, theta rad ccw from +x)."""
    return {"timestamp": stamp(wall_ns), "frame_id": FLOOR_FRAME,
            "pose": _pose(x_cm, y_cm, theta)}


def _entity(wall_ns: int, ident: str, role: str, **prims: list[dict[str, Any]]
            ) -> dict[str, Any]:
    e: dict[str, Any] = {
        "timestamp": stamp(wall_ns), "frame_id": FLOOR_FRAME, "id": ident,
        "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False,
        "metadata": [{"key": "role", "value": role}],
        "arrows": [], "cubes": [], "spheres": [], "cylinders": [], "lines": [],
        "triangles": [], "texts": [], "models": []}
    e.update(prims)
    return e


def line_entity(wall_ns: int, ident: str, role: str, points_cm: Iterable[Sequence[float]],
                rgba: Sequence[float], *, loop: bool = False, thickness_cm: float = 0.5
                ) -> dict[str, Any]:
    """A scene entity of one line strip (or closed loop) through ``points_cm`` ((n, 2) cm)."""
    pts = [{"x": float(p[0]) / 100.0, "y": float(p[1]) / 100.0, "z": 0.0} for p in points_cm]
    return _entity(wall_ns, ident, role, lines=[{
        "type": 1 if loop else 0, "pose": _pose(), "thickness": thickness_cm / 100.0,
        "scale_invariant": False, "points": pts, "color": _color(rgba), "colors": [],
        "indices": []}])


def spheres_entity(wall_ns: int, ident: str, role: str, points_cm: Iterable[Sequence[float]],
                   diameter_cm: float, rgba: Sequence[float]) -> dict[str, Any]:
    """A scene entity of one sphere per point (targets, stops, the estimate)."""
    d = diameter_cm / 100.0
    return _entity(wall_ns, ident, role, spheres=[
        {"pose": _pose(float(p[0]), float(p[1])), "size": {"x": d, "y": d, "z": d},
         "color": _color(rgba)} for p in points_cm])


def footprint_entity(wall_ns: int, x_cm: float, y_cm: float, theta: float, length_cm: float,
                     width_cm: float, rgba: Sequence[float]) -> dict[str, Any]:
    """The car's footprint: a flat box ``length`` x ``width`` cm centred on the reference
    point, along the heading."""
    return _entity(wall_ns, "car", "car", cubes=[{
        "pose": _pose(x_cm, y_cm, theta),
        "size": {"x": length_cm / 100.0, "y": width_cm / 100.0, "z": 0.02},
        "color": _color(rgba)}])


def scene_update(entities: list[dict[str, Any]], *, delete_all_at: int | None = None
                 ) -> dict[str, Any]:
    """``foxglove.SceneUpdate`` holding ``entities`` (each replaces the one with its id)."""
    dels = [] if delete_all_at is None else [
        {"timestamp": stamp(delete_all_at), "type": 1, "id": ""}]
    return {"deletions": dels, "entities": entities}


def obstacle_outline(obstacle: Any, segments: int = 48) -> list[tuple[float, float]]:
    """The outline of an arena obstacle (a ``Polygon``'s points, a ``Circle`` as a regular
    ``segments``-gon), cm."""
    if getattr(obstacle, "kind", "") == "circle":
        cx, cy = obstacle.center
        r = obstacle.radius
        return [(cx + r * math.cos(2 * math.pi * k / segments),
                 cy + r * math.sin(2 * math.pi * k / segments)) for k in range(segments)]
    return [(float(p[0]), float(p[1])) for p in obstacle.points]


def level_sets(field: np.ndarray, kind: str, region: np.ndarray | None,
               masses: Sequence[float] = (0.5, 0.95)) -> np.ndarray:
    """Nested level sets of a field as a (ny, nx) uint8 count of the sets each node is in.

    For a posterior (``kind == "posterior"``): the highest-density regions holding ``masses``
    of the probability (0.95 is the credible region). For Algorithm 1's ``P_M``: the sets
    ``P_M >= 0.5 max`` and ``P_M >= 0.9 max``. ``region`` (the strategy's own region, bool)
    counts as one more set when given."""
    f = np.nan_to_num(np.asarray(field, dtype=np.float64), nan=0.0)
    out = np.zeros(f.shape, dtype=np.uint8)
    if kind == "posterior":
        flat = f.ravel()
        total = float(flat.sum())
        if total > 0:
            order = np.argsort(flat)[::-1]
            cum = np.cumsum(flat[order]) / total
            for m in masses:
                k = int(np.searchsorted(cum, m)) + 1
                sel = np.zeros(flat.size, dtype=bool)
                sel[order[:k]] = True
                out += sel.reshape(f.shape)
    else:
        top = float(f.max()) if f.size else 0.0
        if top > 0:
            for q in (0.5, 0.9):
                out += (f >= q * top)
    if region is not None and region.shape == f.shape and kind != "posterior":
        out += np.asarray(region, dtype=bool)
    return out


def grid_message(wall_ns: int, field: np.ndarray, h_cm: float, levels: np.ndarray
                 ) -> dict[str, Any]:
    """``foxglove.Grid`` of a (ny, nx) field on the nodes x = j h, y = i h (cm): each cell is
    ``value`` (float32, the field over its maximum, in [0, 1]) then ``level`` (uint8, see
    :func:`level_sets`); cells are centred on the nodes (the grid's corner at (-h/2, -h/2))."""
    f = np.nan_to_num(np.asarray(field, dtype=np.float64), nan=0.0)
    ny, nx = f.shape
    top = float(f.max()) if f.size else 0.0
    val = (f / top if top > 0 else np.zeros_like(f)).astype("<f4")
    cells = np.zeros((ny, nx), dtype=[("value", "<f4"), ("level", "u1")])
    cells["value"] = val
    cells["level"] = levels
    return {
        "timestamp": stamp(wall_ns), "frame_id": FLOOR_FRAME,
        "pose": _pose(-h_cm / 2, -h_cm / 2),
        "column_count": int(nx), "cell_size": {"x": h_cm / 100.0, "y": h_cm / 100.0},
        "row_stride": int(5 * nx), "cell_stride": 5,
        "fields": [{"name": "value", "offset": 0, "type": 7},
                   {"name": "level", "offset": 4, "type": 1}],
        "data": base64.b64encode(cells.tobytes()).decode("ascii"),
    }


def compressed_image(wall_ns: int, jpeg: bytes, frame_id: str = "camera") -> dict[str, Any]:
    """``foxglove.CompressedImage`` of JPEG bytes."""
    return {"timestamp": stamp(wall_ns), "frame_id": frame_id,
            "data": base64.b64encode(jpeg).decode("ascii"), "format": "jpeg"}


def log_message(wall_ns: int, text: str, level: int = 2, name: str = "groundstation"
                ) -> dict[str, Any]:
    """``foxglove.Log`` of one line."""
    return {"timestamp": stamp(wall_ns), "level": int(level), "message": text, "name": name,
            "file": "", "line": 0}
