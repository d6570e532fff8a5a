"""Reading the log back: :func:`read_log` reads records in file order, without time ordering,
and stops cleanly at the first incomplete record (a log cut off by a crash);
:func:`repair_log` copies what is readable into a complete, indexed MCAP."""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

__all__ = ["LogContents", "LogRecord", "iter_log", "read_log", "repair_log"]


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
    reading stopped)."""

    records: tuple[LogRecord, ...]
    complete: bool
    error: str | None

    def topic(self, name: str) -> list[LogRecord]:
        return [r for r in self.records if r.topic == name]


def _iter(path: str | Path, topics: set[str] | None, status: dict[str, Any]) -> Iterator[LogRecord]:
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    with open(path, "rb") as f:
        reader = StreamReader(f, validate_crcs=True)
        try:
            for rec in reader.records:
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
                    sc = schemas.get(ch.schema_id)
                    yield LogRecord(topic=ch.topic, schema=sc.name if sc else "",
                                    log_time_ns=rec.log_time, sequence=rec.sequence,
                                    data=json.loads(rec.data))
            status["complete"] = True
        except (McapError, EOFError, ValueError, OSError) as exc:
            # A truncated file ends inside a record (EndOfFile) or inside a compressed chunk.
            status["error"] = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__


def iter_log(path: str | Path, topics: Sequence[str] | None = None) -> Iterator[LogRecord]:
    """Yield the messages of an MCAP log in file order (not time order), stopping silently
    at the end of what a crash left readable."""
    yield from _iter(path, set(topics) if topics is not None else None, {})


def read_log(path: str | Path, topics: Sequence[str] | None = None) -> LogContents:
    """Read every message of a complete or truncated MCAP log, in file order.

    A log cut off by a crash has no summary and ends mid-record; this reads the data section
    sequentially (no time ordering, no index) and keeps every complete chunk.
    """
    status: dict[str, Any] = {"complete": False, "error": None}
    records = tuple(_iter(path, set(topics) if topics is not None else None, status))
    return LogContents(records=records, complete=bool(status["complete"]),
                       error=status["error"])


def repair_log(src: str | Path, dst: str | Path) -> int:
    """Copy what is readable of a (possibly truncated) log into a new, complete and indexed
    MCAP at ``dst`` (same schemas, channels, times and sequence numbers), for tools that need
    the summary section. Returns the number of messages copied."""
    n = 0
    with open(src, "rb") as f, open(dst, "wb") as out:
        writer = Writer(out, compression=CompressionType.ZSTD)
        writer.start(profile="", library="groundstation repair_log")
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        reader = StreamReader(f, validate_crcs=True)
        try:
            for rec in reader.records:
                if isinstance(rec, Schema) and rec.id not in schema_ids:
                    schema_ids[rec.id] = writer.register_schema(rec.name, rec.encoding,
                                                                rec.data)
                elif isinstance(rec, Channel) and rec.id not in channel_ids:
                    channel_ids[rec.id] = writer.register_channel(
                        rec.topic, rec.message_encoding, schema_ids.get(rec.schema_id, 0),
                        rec.metadata)
                elif isinstance(rec, Message) and rec.channel_id in channel_ids:
                    writer.add_message(channel_ids[rec.channel_id], rec.log_time, rec.data,
                                       rec.publish_time, rec.sequence)
                    n += 1
        except (McapError, EOFError, ValueError, OSError):
            pass
        writer.finish()
    return n
