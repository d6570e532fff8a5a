"""The MCAP log writer (:class:`LogWriter`); channels and schemas in :mod:`.schemas`.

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
import json
import math
import os
import queue
import threading
from collections.abc import Mapping
from pathlib import Path
from typing import IO, Any

from mcap.writer import CompressionType, Writer

from groundstation.clock import Clock, RealClock
from groundstation.io.log.schemas import (
    _STANDARD_CHANNELS,
    FLOOR_FRAME,
    LOG_LEVELS,
    PoseLike,
    _message_dict,
    _stamp,
    to_jsonable,
)

__all__ = ["LogWriter"]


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


class CarLog(LogWriter):
    """One car's view of a team's log (issue 19): the same channels as a one-car log, each
    under ``/car<id>`` (``/car2/pose``, ``/car2/link/rx``, ``/car2/mission/stop``, ...), all
    written into ``base``. Use it wherever a :class:`LogWriter` is taken; closing it does
    nothing (the team closes ``base`` once)."""

    def __init__(self, base: LogWriter, car_id: int) -> None:   # no file of its own
        self._base = base
        self.car_id = int(car_id)
        self.prefix = f"/car{self.car_id}"
        self.clock = base.clock

    @property
    def messages_written(self) -> int:  # type: ignore[override]
        return self._base.messages_written

    def register(self, topic: str, schema: Mapping[str, Any], name: str | None = None) -> None:
        self._base.register(self.prefix + topic, schema, name)

    def _write(self, topic: str, data: Any, wall_ns: int | None) -> None:
        full = self.prefix + topic
        if full not in self._base._channels:
            schema = _STANDARD_CHANNELS.get(topic)
            if schema is None:
                raise KeyError(f"topic {topic!r} is not registered")
            self._base.register(full, schema)
        self._base._write(full, data, wall_ns)

    def maybe_flush(self) -> None:
        self._base.maybe_flush()

    def flush(self) -> None:
        self._base.flush()

    def close(self) -> None:
        """The team's log is closed by its owner."""
