"""The log's channels: the JSON schemas of the standard channels (see :mod:`groundstation.io.log`)
and the JSON encoding of what is logged (dataclasses, enums, bytes, numpy values)."""

from __future__ import annotations

import base64
import dataclasses
import enum
import math
from collections.abc import Mapping, Sequence
from typing import Any, Protocol

from groundstation.io import schemas as _fx

__all__ = [
    "FLOOR_FRAME",
    "FOXGLOVE_LOG_SCHEMA",
    "LOG_LEVELS",
    "POSE_IN_FRAME_SCHEMA",
    "PoseLike",
    "to_jsonable",
]

#: ``frame_id`` of the floor frame (origin at the floor's lower-left corner, z up).
FLOOR_FRAME = "floor"

#: Foxglove's ``foxglove.PoseInFrame`` and ``foxglove.Log``: the same JSON schemas as the live
#: view's channels (:mod:`groundstation.io.schemas`), so live and recorded views match.
POSE_IN_FRAME_SCHEMA: dict[str, Any] = _fx.POSE_IN_FRAME_SCHEMA
FOXGLOVE_LOG_SCHEMA: dict[str, Any] = _fx.LOG_SCHEMA

POSE_SCHEMA: dict[str, Any] = {
    "title": "groundstation.Pose",
    "description": "Roof-tag pose in the floor frame: cm and radians",
    "type": "object",
    "properties": {
        "t": {"type": "number", "description": "capture time, s, ground-station clock"},
        "x": {"type": "number", "description": "cm"},
        "y": {"type": "number", "description": "cm"},
        "theta": {"type": "number", "description": "rad, counter-clockwise from +x"},
    },
    "additionalProperties": True,
}

FRAME_SCHEMA: dict[str, Any] = {
    "title": "groundstation.Frame",
    "description": "One protocol frame: the bytes as on the wire and the decoded message",
    "type": "object",
    "properties": {
        "t": {"type": "number", "description": "s, ground-station clock"},
        "seq": {"type": ["integer", "null"]},
        "type": {"type": ["string", "null"], "description": "message class name"},
        "raw_b64": {"type": "string", "description": "frame bytes, base64"},
        "len": {"type": "integer"},
        "msg": {"type": ["object", "null"], "description": "decoded message fields"},
    },
    "additionalProperties": True,
}

LINK_STATS_SCHEMA: dict[str, Any] = {
    "title": "groundstation.LinkStats",
    "type": "object",
    "properties": {"t": {"type": "number"}, "state": {"type": "string"}},
    "additionalProperties": True,
}

TRACK_SCHEMA: dict[str, Any] = {
    "title": "groundstation.TrackFrame",
    "description": "What the tracker made of one camera frame",
    "type": "object",
    "properties": {
        "t": {"type": "number", "description": "capture time, s, ground-station clock"},
        "status": {"type": "string", "description": "roi, full, lost, rejected, no_homography"},
        "markers_seen": {"type": "integer"},
        "homography_updated": {"type": "boolean"},
        "roi": {"type": ["array", "null"], "description": "[x0, y0, x1, y1] px"},
        "candidate": {"type": ["object", "null"], "description": "a rejected pose"},
    },
    "additionalProperties": True,
}

ESTIMATOR_SCHEMA: dict[str, Any] = {
    "title": "groundstation.EstimatorSummary",
    "type": "object",
    "properties": {"t": {"type": "number"}},
    "additionalProperties": True,
}

_STANDARD_CHANNELS: dict[str, dict[str, Any]] = {
    "/pose": POSE_IN_FRAME_SCHEMA,
    "/tracker/pose": POSE_SCHEMA,
    "/tracker/frame": TRACK_SCHEMA,
    "/link/rx": FRAME_SCHEMA,
    "/link/tx": FRAME_SCHEMA,
    "/link/stats": LINK_STATS_SCHEMA,
    "/estimator": ESTIMATOR_SCHEMA,
    "/log": FOXGLOVE_LOG_SCHEMA,
}

#: foxglove.Log levels by name.
LOG_LEVELS = {"unknown": 0, "debug": 1, "info": 2, "warning": 3, "error": 4, "fatal": 5}


class PoseLike(Protocol):
    """Anything with a capture time ``t`` (s, clock time), ``x``, ``y`` (cm), ``theta`` (rad)."""

    @property
    def t(self) -> float: ...
    @property
    def x(self) -> float: ...
    @property
    def y(self) -> float: ...
    @property
    def theta(self) -> float: ...


def to_jsonable(obj: Any) -> Any:
    """Turn a message (dataclasses, enums, bytes, tuples, numpy scalars) into JSON values.

    Bytes become base64 strings; enums their name; non-finite floats ``None``.
    """
    if isinstance(obj, enum.Enum):
        return obj.name
    if obj is None or isinstance(obj, bool | int | str):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, bytes | bytearray | memoryview):
        return base64.b64encode(bytes(obj)).decode("ascii")
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, Sequence | set | frozenset):
        return [to_jsonable(v) for v in obj]
    if hasattr(obj, "tolist"):  # numpy arrays and scalars
        return to_jsonable(obj.tolist())
    if hasattr(obj, "__float__"):
        return to_jsonable(float(obj))
    return repr(obj)


_FIELDS: dict[type, tuple[str, ...]] = {}


def _message_dict(msg: Any) -> Any:
    """A protocol message (a flat frozen dataclass) as a JSON dict, fast: enums by name,
    tuples as lists, bytes as base64; anything else through :func:`to_jsonable`."""
    cls = type(msg)
    names = _FIELDS.get(cls)
    if names is None:
        if not (dataclasses.is_dataclass(msg) and not isinstance(msg, type)):
            return to_jsonable(msg)
        names = _FIELDS[cls] = tuple(f.name for f in dataclasses.fields(msg))
    out: dict[str, Any] = {}
    for name in names:
        v = getattr(msg, name)
        if isinstance(v, enum.Enum):
            v = v.name
        elif isinstance(v, float):
            if not math.isfinite(v):
                v = None
        elif not isinstance(v, int | str | tuple) or (
                isinstance(v, tuple) and not all(type(x) is int for x in v)):
            v = to_jsonable(v)
        out[name] = v
    return out


def _stamp(wall_ns: int) -> dict[str, int]:
    sec, nsec = divmod(int(wall_ns), 1_000_000_000)
    return {"sec": max(sec, 0), "nsec": nsec}
