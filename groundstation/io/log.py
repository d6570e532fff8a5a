"""MCAP logging of everything the ground station sees and does, in JSON that Foxglove opens.

Every channel has a JSON schema (``jsonschema`` encoding, ``json`` messages). The standard
channels (documented with their fields in ``docs/groundstation.md``):

=====================  ======================  ================================================
topic                  schema                  one message per
=====================  ======================  ================================================
``/pose``              ``foxglove.PoseInFrame`` accepted tracker pose (metres, quaternion)
``/tracker/pose``      ``groundstation.Pose``   accepted tracker pose (cm, rad, tracker details)
``/tracker/frame``     ``groundstation.TrackFrame`` every camera frame: tracker status, region
``/link/rx``           ``groundstation.Frame``  received frame: raw bytes (base64) and decoded
``/link/tx``           ``groundstation.Frame``  sent frame (commands, pings): raw and decoded
``/link/stats``        ``groundstation.LinkStats`` link statistics snapshot
``/estimator``         ``groundstation.EstimatorSummary`` estimator summary
``/log``               ``foxglove.Log``         text event (mission phases, warnings)
=====================  ======================  ================================================

Other modules add channels with :meth:`LogWriter.register` and :meth:`LogWriter.write`.

Crash safety: the writer closes the chunk in progress and flushes it to the operating system
at least every ``flush_interval_s`` (default 0.5 s) of the injected clock, from the write path
and, with a real clock, from a small background thread as well, so that a log cut off by a
crash (SIGKILL, power loss of the process) holds everything written up to ~``flush_interval_s``
before the cut. Such a file has no summary section and ends in the middle of a record; the
stock time-ordered reader returns nothing from it. :func:`read_log` reads records in file order
without time ordering and stops cleanly at the first incomplete record.

Off the hot path: with ``background_write=True`` (the real-time mission) a call such as
:meth:`LogWriter.log_rx` only puts the record's fields on a queue (a few microseconds, no lock
shared with file I/O); a writer thread wakes every 50 ms, builds the JSON of what was queued,
adds it to the MCAP chunk, compresses and flushes, so that a control loop never waits for the
log and is not made to share the interpreter with the writer the moment it logs. Records keep the order of the calls;
:meth:`LogWriter.flush` and :meth:`LogWriter.close` first wait until the queue is written.
"""

from __future__ import annotations

import base64
import contextlib
import dataclasses
import enum
import io
import json
import math
import os
import queue
import struct
import threading
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Protocol

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import get_chunk_data_stream
from mcap.writer import CompressionType, Writer

from groundstation.clock import Clock, RealClock

__all__ = [
    "FOXGLOVE_LOG_SCHEMA",
    "POSE_IN_FRAME_SCHEMA",
    "LogContents",
    "LogRecord",
    "LogWriter",
    "PoseLike",
    "iter_log",
    "read_log",
    "read_metadata",
    "repair_log",
    "to_jsonable",
]

#: ``frame_id`` of the floor frame (origin at the floor's lower-left corner, z up).
FLOOR_FRAME = "floor"

_TIME = {
    "type": "object",
    "title": "time",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
    },
}
_VEC3 = {
    "type": "object",
    "properties": {k: {"type": "number"} for k in ("x", "y", "z")},
}
_QUAT = {
    "type": "object",
    "properties": {k: {"type": "number"} for k in ("x", "y", "z", "w")},
}

#: JSON schema of Foxglove's ``foxglove.PoseInFrame`` (what the 3D panel draws).
POSE_IN_FRAME_SCHEMA: dict[str, Any] = {
    "title": "foxglove.PoseInFrame",
    "description": "A timestamped pose for an object or reference frame in 3D space",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "frame_id": {"type": "string"},
        "pose": {"type": "object", "properties": {"position": _VEC3, "orientation": _QUAT}},
    },
}

#: JSON schema of Foxglove's ``foxglove.Log`` (what the Log panel lists).
FOXGLOVE_LOG_SCHEMA: dict[str, Any] = {
    "title": "foxglove.Log",
    "description": "A log message",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "level": {"type": "integer", "description": "0 unknown, 1 debug, 2 info, 3 warning, "
                  "4 error, 5 fatal"},
        "message": {"type": "string"},
        "name": {"type": "string"},
        "file": {"type": "string"},
        "line": {"type": "integer", "minimum": 0},
    },
}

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


class LogWriter:
    """An MCAP log on the injected clock; safe to call from several threads.

    ``output`` is a path or a binary stream. Log times are the clock's wall time
    (``clock.wall_ns()``); a record about an earlier event (a pose captured at clock time
    ``t``) is stamped at that event's time. ``background_flush`` (default: on for a
    :class:`~groundstation.clock.RealClock`) starts a daemon thread that applies the flush
    deadline even when nothing is written. ``background_write`` makes that thread the writer:
    every ``log_*``/``write`` call only enqueues (see the module docstring); ``writer_nice``
    (>= 0) lowers that thread's scheduling priority by this niceness (Linux: per thread,
    permitted without privileges), so that it yields the CPU to the control loop.
    """

    def __init__(self, output: str | Path | IO[bytes], clock: Clock | None = None, *,
                 flush_interval_s: float = 0.5, compression: str = "zstd",
                 background_flush: bool | None = None,
                 metadata: Mapping[str, str] | None = None, background_write: bool = False,
                 writer_nice: int = 0) -> None:
        if flush_interval_s <= 0:
            raise ValueError("flush_interval_s must be > 0")
        self.clock: Clock = clock if clock is not None else RealClock()
        self.flush_interval_s = float(flush_interval_s)
        self._own_stream = isinstance(output, str | Path)
        self._stream: IO[bytes] = (open(output, "wb") if isinstance(output, str | Path)  # noqa: SIM115
                                   else output)
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                "none": CompressionType.NONE}[compression]
        # chunk_size is a cap; the time-based flush normally closes chunks first.
        self._writer = Writer(self._stream, chunk_size=4 * 1024 * 1024, compression=comp)
        self._writer.start(profile="", library="groundstation")
        self._lock = threading.RLock()
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = {}
        self._pending = 0
        self._last_flush = self.clock.monotonic()
        self._closed = False
        self.messages_written = 0
        if metadata:
            self._writer.add_metadata("groundstation", {str(k): str(v)
                                                        for k, v in metadata.items()})
        for topic, schema in _STANDARD_CHANNELS.items():
            self.register(topic, schema)
        self._writer.flush()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._queue: queue.Queue[Any] | None = None
        self.writer_nice = int(writer_nice)
        #: the writer thread writes what was enqueued every this many seconds (wall clock)
        self.batch_s = min(0.05, self.flush_interval_s / 4)
        self.write_errors = 0
        if background_flush is None:
            background_flush = isinstance(self.clock, RealClock)
        if background_write:
            self._queue = queue.Queue()
            self._thread = threading.Thread(target=self._writer_loop, name="mcap-writer",
                                            daemon=True)
            self._thread.start()
        elif background_flush:
            self._thread = threading.Thread(target=self._flush_loop, name="mcap-flush",
                                            daemon=True)
            self._thread.start()

    # -- channels and raw writes ------------------------------------------------------------

    def register(self, topic: str, schema: Mapping[str, Any], name: str | None = None) -> None:
        """Add a JSON channel (idempotent); ``name`` defaults to the schema's ``title``."""
        with self._lock:
            if topic in self._channels:
                return
            schema_name = name or str(schema.get("title", topic))
            sid = self._writer.register_schema(name=schema_name, encoding="jsonschema",
                                               data=json.dumps(schema).encode())
            self._channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding="json", schema_id=sid)
            self._sequence[topic] = 0

    def write(self, topic: str, data: Mapping[str, Any], *, wall_ns: int | None = None) -> None:
        """Write one JSON message on a registered topic, stamped ``wall_ns`` (default: now).
        ``data`` may hold dataclasses, enums, bytes, numpy values (see :func:`to_jsonable`)."""
        self._write(topic, to_jsonable(data), wall_ns)

    def _write(self, topic: str, data: Any, wall_ns: int | None) -> None:
        """Write ``data`` (JSON values, or a zero-argument callable that returns them: built
        in the writer thread with ``background_write``) on ``topic``."""
        q = self._queue
        if q is None:
            self._write_now(topic, data() if callable(data) else data, wall_ns)
            return
        if self._closed:
            raise ValueError("write to a closed LogWriter")
        if topic not in self._channels:
            raise KeyError(f"topic {topic!r} is not registered")
        q.put((topic, data, self.clock.wall_ns() if wall_ns is None else int(wall_ns)))

    def _write_now(self, topic: str, data: Any, wall_ns: int | None) -> None:
        try:
            payload = json.dumps(data, separators=(",", ":"), allow_nan=False).encode()
        except (ValueError, TypeError):   # a NaN or an odd value slipped through: convert
            payload = json.dumps(to_jsonable(data), separators=(",", ":")).encode()
        with self._lock:
            if self._closed:
                raise ValueError("write to a closed LogWriter")
            if topic not in self._channels:
                raise KeyError(f"topic {topic!r} is not registered")
            now_ns = self.clock.wall_ns()
            stamp = now_ns if wall_ns is None else int(wall_ns)
            seq = self._sequence[topic]
            self._sequence[topic] = seq + 1
            self._writer.add_message(channel_id=self._channels[topic], log_time=stamp,
                                     publish_time=stamp, data=payload, sequence=seq)
            self._pending += 1
            self.messages_written += 1
            self._maybe_flush_locked()

    def wall_ns_of(self, t: float) -> int:
        """The wall time (ns) of the clock's monotonic time ``t``."""
        return self.clock.wall_ns() + round((t - self.clock.monotonic()) * 1e9)

    # -- the standard channels -------------------------------------------------------------

    def log_pose(self, pose: PoseLike, **extra: Any) -> None:
        """A tracker pose on ``/pose`` (foxglove.PoseInFrame) and ``/tracker/pose`` (cm)."""
        t, x, y, theta = float(pose.t), float(pose.x), float(pose.y), float(pose.theta)
        wall = self.wall_ns_of(t)

        def in_frame() -> dict[str, Any]:
            half = 0.5 * theta
            return {
                "timestamp": _stamp(wall),
                "frame_id": FLOOR_FRAME,
                "pose": {
                    "position": {"x": x / 100.0, "y": y / 100.0, "z": 0.0},
                    "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(half),
                                    "w": math.cos(half)},
                },
            }

        self._write("/pose", in_frame, wall)
        self._write("/tracker/pose", lambda: {"t": t, "x": x, "y": y, "theta": theta,
                                              **(to_jsonable(extra) if extra else {})}, wall)

    def log_track(self, result: Any, **extra: Any) -> None:
        """One tracker result (:class:`groundstation.vision.tracker.TrackResult`): every frame
        on ``/tracker/frame`` (status, region, rejected candidate), and its pose, if any, on
        ``/pose`` and ``/tracker/pose`` (with the status)."""
        cand = result.candidate
        self._write("/tracker/frame", {
            "t": float(result.t), "status": str(result.status),
            "markers_seen": int(result.markers_seen),
            "homography_updated": bool(result.homography_updated),
            "roi": None if result.roi is None else [int(v) for v in result.roi],
            "candidate": None if cand is None else {"x": float(cand.x), "y": float(cand.y),
                                                    "theta": float(cand.theta)},
            **(to_jsonable(extra) if extra else {}),
        }, self.wall_ns_of(float(result.t)))
        if result.pose is not None:
            self.log_pose(result.pose, status=str(result.status), **extra)

    def _frame(self, topic: str, raw: bytes, msg: Any, t: float | None, seq: int | None,
               extra: Mapping[str, Any]) -> None:
        t_now = self.clock.monotonic() if t is None else float(t)
        raw = bytes(raw)

        def build() -> dict[str, Any]:
            return {
                "t": t_now,
                "seq": seq,
                "type": None if msg is None else type(msg).__name__,
                "raw_b64": base64.b64encode(raw).decode("ascii"),
                "len": len(raw),
                "msg": None if msg is None else _message_dict(msg),
                **(to_jsonable(extra) if extra else {}),
            }

        self._write(topic, build, self.wall_ns_of(t_now))

    def log_rx(self, raw: bytes, msg: Any, *, t: float | None = None, seq: int | None = None,
               **extra: Any) -> None:
        """A received frame: its bytes as received and the decoded message (or ``None``)."""
        self._frame("/link/rx", raw, msg, t, seq, extra)

    def log_tx(self, raw: bytes, msg: Any, *, t: float | None = None, seq: int | None = None,
               **extra: Any) -> None:
        """A sent frame (a command, a ping): its bytes and the message."""
        self._frame("/link/tx", raw, msg, t, seq, extra)

    def record_rx(self, rx: Any) -> None:
        """``LinkManager(on_frame=log.record_rx)``: an :class:`groundstation.io.link.RxFrame`."""
        self.log_rx(rx.frame.raw, rx.frame.msg, t=rx.t, seq=rx.frame.seq)

    def record_tx(self, tx: Any) -> None:
        """``LinkManager(on_tx=log.record_tx)``: a :class:`groundstation.io.link.TxFrame`."""
        self.log_tx(tx.raw, tx.msg, t=tx.t, seq=tx.seq)

    def record_event(self, event: Any) -> None:
        """``LinkManager(on_event=log.record_event)``: a link event as a ``/log`` line
        (warning for ``degraded``/``lost``/``transport_lost``, info otherwise)."""
        level = "warning" if event.kind in ("degraded", "lost", "transport_lost",
                                            "open_failed") else "info"
        text = f"link {event.kind}" + (f": {event.detail}" if event.detail else "")
        self.log_text(text, level=level, name="link")

    def log_link_stats(self, stats: Any, **extra: Any) -> None:
        """A link statistics snapshot (a dataclass or mapping)."""
        d = to_jsonable(stats)
        if not isinstance(d, dict):
            d = {"value": d}
        d.setdefault("t", self.clock.monotonic())
        d.update(to_jsonable(extra))
        self.write("/link/stats", d)

    def log_estimator(self, summary: Any) -> None:
        """An estimator summary (a dataclass or mapping of JSON-able values)."""
        d = to_jsonable(summary)
        if not isinstance(d, dict):
            d = {"value": d}
        d.setdefault("t", self.clock.monotonic())
        self.write("/estimator", d)

    def log_text(self, message: str, level: str = "info", name: str = "groundstation") -> None:
        """A text event on ``/log`` (foxglove.Log)."""
        now = self.clock.wall_ns()
        self.write("/log", {"timestamp": _stamp(now), "level": LOG_LEVELS[level],
                            "message": message, "name": name, "file": "", "line": 0},
                   wall_ns=now)

    # -- flushing and closing --------------------------------------------------------------

    def _maybe_flush_locked(self) -> None:
        now = self.clock.monotonic()
        if self._pending and now - self._last_flush >= self.flush_interval_s:
            self._flush_locked(now)

    def _flush_locked(self, now: float) -> None:
        self._writer.flush()  # closes the chunk in progress and flushes the stream
        self._pending = 0
        self._last_flush = now

    def maybe_flush(self) -> None:
        """Flush if the flush interval has passed since the last flush (call from a loop)."""
        with self._lock:
            if not self._closed:
                self._maybe_flush_locked()

    def flush(self) -> None:
        """Close the chunk in progress and hand everything to the operating system now
        (with ``background_write``: everything enqueued so far)."""
        if self._queue is not None and not self._closed:
            self._queue.join()
        with self._lock:
            if not self._closed:
                self._flush_locked(self.clock.monotonic())

    def _flush_loop(self) -> None:
        period = min(0.1, self.flush_interval_s / 4)
        while not self._stop.wait(period):
            self.maybe_flush()

    def _writer_loop(self) -> None:
        q = self._queue
        assert q is not None
        if self.writer_nice > 0:
            with contextlib.suppress(OSError, AttributeError):   # Linux: this thread only
                os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), self.writer_nice)
        # Batches on a timer instead of waking on every record: a record enqueued by the
        # control loop must not wake this thread to contend for the GIL right then.
        while True:
            stopping = self._stop.wait(self.batch_s)
            while True:
                try:
                    topic, data, stamp = q.get_nowait()
                except queue.Empty:
                    break
                try:
                    self._write_now(topic, data() if callable(data) else data, stamp)
                except (ValueError, TypeError, KeyError):
                    self.write_errors += 1      # a bad record must not end the log
                finally:
                    q.task_done()
            if stopping:
                return
            self.maybe_flush()

    def close(self) -> None:
        """Write the summary section and close the file (a complete, indexed MCAP)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._writer.finish()
            if self._own_stream:
                self._stream.close()
            else:
                self._stream.flush()

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# -- reading ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class LogRecord:
    """One logged message, decoded from JSON."""

    topic: str
    schema: str
    log_time_ns: int
    sequence: int
    data: Any


@dataclass(frozen=True)
class LogContents:
    """What :func:`read_log` recovered: the records in file order, and whether the file ended
    properly (``complete``; ``False`` for a log cut off by a crash, with ``error`` saying where
    and why reading stopped). ``bytes_read`` of the file's ``size`` bytes are whole
    records; the records recovered from the first part of a chunk the cut went through lie
    beyond them, and everything after is lost."""

    records: tuple[LogRecord, ...]
    complete: bool
    error: str | None
    bytes_read: int = 0
    size: int = 0

    def topic(self, name: str) -> list[LogRecord]:
        return [r for r in self.records if r.topic == name]

    def describe(self) -> str:
        """One line: how much was recovered, e.g. ``412 records from 65536 of 71727 bytes
        (cut: byte 65536: a Chunk record cut after 1210 of 6191 bytes)``."""
        head = f"{len(self.records)} records from {self.bytes_read} of {self.size} bytes"
        if self.complete:
            return head + " (complete)"
        return head + f" ({self.error or 'no footer'})"


_MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEAD = 9            # opcode u8 + length u64
_HEAD = struct.Struct("<BQ")
_OPNAMES = {int(op): op.name.title().replace("_", "") for op in Opcode}
_PARSERS: dict[int, Any] = {
    Opcode.HEADER: Header.read, Opcode.SCHEMA: Schema.read, Opcode.CHANNEL: Channel.read,
    Opcode.METADATA: Metadata.read, Opcode.FOOTER: Footer.read,
}


@dataclass
class _ReadStatus:
    """Where :func:`_records` stopped: ``end`` is the offset just past the last whole
    top-level record (the records recovered from the start of a cut chunk lie beyond it)."""

    complete: bool = False
    error: str | None = None
    end: int = 0
    size: int = 0


def _parse(opcode: int, body: bytes, length: int) -> Any:
    stream = ReadDataStream(io.BytesIO(body))
    if opcode == Opcode.MESSAGE:
        return Message.read(stream, length)
    if opcode == Opcode.CHUNK:
        return Chunk.read(stream)
    parser = _PARSERS.get(opcode)
    return None if parser is None else parser(stream)


def _inner(data: bytes) -> Iterator[tuple[int, Any]]:
    """The records inside a chunk's uncompressed bytes that are whole: (offset, record)."""
    pos = 0
    while pos + _RECORD_HEAD <= len(data):
        opcode, length = _HEAD.unpack_from(data, pos)
        if pos + _RECORD_HEAD + length > len(data):
            return
        body = data[pos + _RECORD_HEAD:pos + _RECORD_HEAD + length]
        if opcode in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE):
            yield pos, _parse(opcode, body, length)
        pos += _RECORD_HEAD + length


def _partial_chunk(body: bytes) -> bytes:
    """The uncompressed bytes that the first part of a cut Chunk record gives (possibly
    empty): zstd and lz4 frames decompress as a stream, so the records before the cut are
    whole."""
    # start u64, end u64, uncompressed size u64, uncompressed crc u32, compression (u32 length
    # and UTF-8), records (u64 length and bytes)
    if len(body) < 32:
        return b""
    (clen,) = struct.unpack_from("<I", body, 28)
    if len(body) < 32 + clen + 8:
        return b""
    compression = body[32:32 + clen].decode("utf-8", "replace")
    payload = body[32 + clen + 8:]
    if compression == "":
        return bytes(payload)
    if compression == "zstd":
        import zstandard
        return bytes(zstandard.ZstdDecompressor().decompressobj().decompress(payload))
    if compression == "lz4":
        import lz4.frame
        return bytes(lz4.frame.LZ4FrameDecompressor().decompress(payload))
    return b""


def _records(data: bytes, status: _ReadStatus) -> Iterator[Any]:
    """The MCAP records of ``data`` (a whole file or any prefix of one) in file order, the
    records inside chunks in place of the chunks: every record that is whole before the first
    incomplete or corrupt one. Never raises on bad bytes: ``status`` says where it stopped."""
    status.size = len(data)
    if data[:len(_MAGIC)] != _MAGIC[:len(data)]:
        status.error = "byte 0: not an MCAP file (bad magic)"
        return
    if len(data) < len(_MAGIC):
        status.error = f"cut at byte {len(data)}: inside the file's magic"
        return
    pos = status.end = len(_MAGIC)
    while True:
        if pos == len(data):
            status.error = f"cut at byte {pos}: no footer (the writer did not close the log)"
            return
        if pos + _RECORD_HEAD > len(data):
            status.error = f"cut at byte {len(data)}: inside a record's header at byte {pos}"
            return
        opcode, length = _HEAD.unpack_from(data, pos)
        name = _OPNAMES.get(opcode, f"opcode 0x{opcode:02x}")
        avail = len(data) - pos - _RECORD_HEAD
        if length > avail:
            status.error = (f"cut at byte {len(data)}: a {name} record at byte {pos} cut after "
                            f"{avail} of {length} bytes")
            if opcode == Opcode.CHUNK:
                # the records of a chunk cut by the crash that are whole in its first part
                try:
                    inner = _partial_chunk(data[pos + _RECORD_HEAD:])
                    for _, rec in _inner(inner):
                        yield rec
                except Exception:  # noqa: BLE001 - bad bytes end the recovery, never the reader
                    return
            return
        body = data[pos + _RECORD_HEAD:pos + _RECORD_HEAD + length]
        try:
            rec = _parse(opcode, body, length)
            inner_recs: list[Any] = []
            if isinstance(rec, Chunk):
                stream, n = get_chunk_data_stream(rec, validate_crc=True)
                inner_recs = [r for _, r in _inner(stream.read(n) if n else b"")]
        except Exception as exc:  # noqa: BLE001 - any bad byte ends the recovery cleanly
            status.error = (f"byte {pos}: a corrupt {name} record "
                            f"({type(exc).__name__}{': ' + str(exc) if str(exc) else ''})")
            return
        pos += _RECORD_HEAD + length
        status.end = pos
        if isinstance(rec, Chunk):
            yield from inner_recs
        elif rec is not None:
            yield rec
        if isinstance(rec, Footer):
            if data[pos:pos + len(_MAGIC)] == _MAGIC:
                status.end = pos + len(_MAGIC)
                status.complete = True
                status.error = None
            else:
                status.error = f"cut at byte {len(data)}: inside the closing magic"
            return


def _iter(path: str | Path, topics: set[str] | None, status: _ReadStatus) -> Iterator[LogRecord]:
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    for rec in _records(Path(path).read_bytes(), status):
        if isinstance(rec, Schema):
            schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            channels[rec.id] = rec
        elif isinstance(rec, Message):
            ch = channels.get(rec.channel_id)
            if ch is None:
                continue
            if topics is not None and ch.topic not in topics:
                continue
            try:
                value = json.loads(rec.data)
            except ValueError as exc:
                status.complete = False
                status.error = f"a message on {ch.topic} is not JSON ({exc})"
                return
            sc = schemas.get(ch.schema_id)
            yield LogRecord(topic=ch.topic, schema=sc.name if sc else "",
                            log_time_ns=rec.log_time, sequence=rec.sequence, data=value)


def iter_log(path: str | Path, topics: Sequence[str] | None = None) -> Iterator[LogRecord]:
    """Yield the messages of an MCAP log in file order (not time order), stopping silently
    at the end of what a crash left readable."""
    yield from _iter(path, set(topics) if topics is not None else None, _ReadStatus())


def read_log(path: str | Path, topics: Sequence[str] | None = None) -> LogContents:
    """Read every message of a complete or truncated MCAP log, in file order.

    A log cut off by a crash (at any byte) has no summary and ends mid-record; this walks the
    records from the start without time ordering or index, keeps every whole record before the
    first incomplete or corrupt one (also the whole records at the start of a cut chunk) and
    says in ``error`` where and why it stopped. Raises ``OSError`` only when the file cannot
    be read at all.
    """
    status = _ReadStatus()
    records = tuple(_iter(path, set(topics) if topics is not None else None, status))
    return LogContents(records=records, complete=status.complete, error=status.error,
                       bytes_read=status.end, size=status.size)


def read_metadata(path: str | Path, name: str) -> dict[str, str]:
    """The metadata record ``name`` of an MCAP log (also of a cut one; empty when the file
    holds none whole)."""
    for rec in _records(Path(path).read_bytes(), _ReadStatus()):
        if isinstance(rec, Metadata) and rec.name == name:
            return dict(rec.metadata)
    return {}


def repair_log(src: str | Path, dst: str | Path) -> int:
    """Copy what is readable of a (possibly truncated) log into a new, complete and indexed
    MCAP at ``dst`` (same schemas, channels, metadata, times and sequence numbers), for tools
    that need the summary section. Returns the number of messages copied."""
    n = 0
    with open(dst, "wb") as out:
        writer = Writer(out, compression=CompressionType.ZSTD)
        writer.start(profile="", library="groundstation repair_log")
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        for rec in _records(Path(src).read_bytes(), _ReadStatus()):
            if isinstance(rec, Schema) and rec.id not in schema_ids:
                schema_ids[rec.id] = writer.register_schema(rec.name, rec.encoding, rec.data)
            elif isinstance(rec, Channel) and rec.id not in channel_ids:
                channel_ids[rec.id] = writer.register_channel(
                    rec.topic, rec.message_encoding, schema_ids.get(rec.schema_id, 0),
                    rec.metadata)
            elif isinstance(rec, Metadata):
                writer.add_metadata(rec.name, rec.metadata)
            elif isinstance(rec, Message) and rec.channel_id in channel_ids:
                writer.add_message(channel_ids[rec.channel_id], rec.log_time, rec.data,
                                   rec.publish_time, rec.sequence)
                n += 1
        writer.finish()
    return n
