"""Reading the log back: :func:`read_log` walks the records in file order, without time
ordering or index, and keeps every whole record before the first incomplete or corrupt one (a
log cut off by a crash at any byte), saying how much it recovered; :func:`repair_log` copies
what is readable into a complete, indexed MCAP.

The walk is this module's own (the MCAP record framing: an opcode byte and a u64 length before
each record), so that no cut can reach the stock stream reader's unchecked reads; the records
themselves are parsed by the ``mcap`` package's record classes.
"""

from __future__ import annotations

import io
import json
import struct
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import get_chunk_data_stream
from mcap.writer import CompressionType, Writer

__all__ = ["LogContents", "LogRecord", "iter_log", "read_log", "read_metadata", "repair_log"]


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
        import lz4.frame  # type: ignore[import-untyped]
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
                except Exception:  # bad bytes end the recovery, never the reader
                    return
            return
        body = data[pos + _RECORD_HEAD:pos + _RECORD_HEAD + length]
        try:
            rec = _parse(opcode, body, length)
            inner_recs: list[Any] = []
            if isinstance(rec, Chunk):
                stream, n = get_chunk_data_stream(rec, validate_crc=True)
                inner_recs = [r for _, r in _inner(stream.read(n) if n else b"")]
        except Exception as exc:  # any bad byte ends the recovery cleanly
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
