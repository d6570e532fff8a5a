"""Sans-I/O framing: encoder, stream decoder (COBS, 0x00 delimiters) and datagram decoder.

Frame body (little-endian)::

    version:u8 | type:u8 | seq:u16 | payload | [timestamp:u48 | signature:8] | crc32:u32

The signature of a signed frame is bound to the car's current ``boot_id`` (never sent; 0 for
Hello frames): the encoder and the decoders carry it as their ``boot_id`` attribute.

``type`` has bit 7 set when the frame is signed. ``crc32`` is ``zlib.crc32`` of everything
before it followed by the message type's schema byte (:data:`protocol.messages.SCHEMA_BYTES`).
On a stream a frame is ``0x00 | COBS(body) | 0x00``; as a datagram (Zenoh) it is the body.

The decoders never raise on bad bytes: they count them in :attr:`stats` and go on; time is
passed in (``now_ms``), nothing here reads a clock.
"""

from __future__ import annotations

import hmac
import zlib
from collections.abc import Callable
from typing import NamedTuple

from protocol.errors import ProtocolError, UsageError
from protocol.link import LinkStats
from protocol.messages import (
    BY_TYPE,
    PROTOCOL_VERSION,
    SCHEMA_BYTES,
    Hello,
    Message,
    payload_size_ok,
)
from protocol.signing import (
    DEFAULT_MAX_AGE_MS,
    SIG_SIZE,
    TRAILER_SIZE,
    TS_SIZE,
    ReplayGuard,
    TimestampSource,
    check_boot_id,
    check_key,
    signature,
)

HEADER_SIZE = 4
CRC_SIZE = 4
SIGNED_BIT = 0x80
MIN_BODY = HEADER_SIZE + CRC_SIZE
MAX_BODY = 254
"""Largest frame body accepted (today's largest, a signed 8-sample AdcBatch, is 47 bytes)."""
MAX_ENCODED = MAX_BODY + 2
"""Largest COBS-encoded body; a longer run without 0x00 is discarded as ``oversize``."""

_SEEDS: dict[int, bytes] = {t: bytes([s]) for t, s in SCHEMA_BYTES.items()}
_HELLO_TYPE = Hello.TYPE
_SIZES: dict[int, frozenset[int]] = {
    t: frozenset(k for k in range(MAX_BODY) if payload_size_ok(c, k)) for t, c in BY_TYPE.items()
}
_SPECS: dict[int, tuple[bytes, frozenset[int], Callable[[bytes], Message]]] = {
    t: (_SEEDS[t], _SIZES[t], c.from_payload) for t, c in BY_TYPE.items()
}
"""Per type byte: (schema seed, allowed payload lengths, payload parser), one lookup per frame."""
_crc32 = zlib.crc32
_tuple_new = tuple.__new__


# ----------------------------------------------------------------------------- COBS
def cobs_encode(data: bytes) -> bytes:
    """COBS-encode ``data``: the result has no 0x00 byte and is at most
    ``len(data) + len(data) // 254 + 1`` long."""
    out = bytearray()
    for piece in data.split(b"\x00"):
        while len(piece) >= 254:
            out.append(0xFF)
            out += piece[:254]
            piece = piece[254:]
        out.append(len(piece) + 1)
        out += piece
    return bytes(out)


def cobs_decode(enc: bytes) -> bytes | None:
    """Decode one COBS block sequence (no 0x00 inside); None if it is not valid COBS.

    Fast path for blocks shorter than 254 bytes: the code bytes are exactly where the decoded
    zeros go, so walk the chain of codes, zero them in a copy and drop the first byte.
    """
    n = len(enc)
    if n == 0 or b"\x00" in enc:
        return None
    i = enc[0]
    if i == n:  # one block: the body has no zero byte
        return enc[1:]
    if i == 0xFF:
        return _cobs_decode_slow(enc)
    buf = bytearray(enc)
    while i < n:
        c = buf[i]
        if c == 0xFF:
            return _cobs_decode_slow(enc)
        buf[i] = 0
        i += c
    if i != n:
        return None
    return bytes(buf[1:])


def _cobs_decode_slow(enc: bytes) -> bytes | None:
    """Reference COBS decoder (any block length, including 0xFF blocks)."""
    n = len(enc)
    out = bytearray()
    i = 0
    while i < n:
        code = enc[i]
        if code == 0:
            return None
        j = i + code
        if j > n:
            return None
        out += enc[i + 1:j]
        if j < n and code != 0xFF:
            out.append(0)
        i = j
    return bytes(out)


# ----------------------------------------------------------------------------- frames
class Frame(NamedTuple):
    """One accepted frame (immutable).

    msg: the message; seq: its 16-bit sequence number; raw: the frame's bytes as received
    (stream: the COBS bytes with both delimiters; datagram: the body); t_ms: receive time
    passed to ``feed``; signed: whether it carried a signature (verified when the decoder has
    a key); timestamp: the signing timestamp (ms, 48 bit) or None.
    """

    msg: Message
    seq: int
    raw: bytes
    t_ms: int
    signed: bool = False
    timestamp: int | None = None


def _check_now(now_ms: int) -> int:
    if isinstance(now_ms, bool) or not isinstance(now_ms, int | float):
        raise UsageError(f"now_ms must be a number of ms, got {now_ms!r}")
    return int(now_ms)


class Encoder:
    """Turns messages into frames, assigning sequence numbers in order (mod 2**16).

    key: 32-byte signing key or None; seq: first sequence number; timestamp_base_ms: added to
    ``now_ms`` to form the signing timestamp (choose it so that timestamps keep increasing
    across restarts, e.g. the wall clock in ms at start-up, or boot_counter << 32 on the car);
    boot_id: the binding of every signed frame but Hello (which always uses 0): on the car its
    own boot_id, on the ground station the boot_id of the car's newest accepted Hello. The
    attribute is writable (set it when the car's Hello shows a new boot).
    """

    def __init__(self, key: bytes | None = None, *, seq: int = 0,
                 timestamp_base_ms: int = 0, boot_id: int = 0) -> None:
        self.key = check_key(key)
        if isinstance(seq, bool) or not isinstance(seq, int) or not 0 <= seq <= 0xFFFF:
            raise UsageError(f"seq must be an int in [0, 65535], got {seq!r}")
        self.seq = seq
        self._ts = TimestampSource(timestamp_base_ms)
        self.boot_id = check_boot_id(boot_id)

    def body(self, msg: Message, now_ms: int) -> bytes:
        """The frame body of ``msg`` (no COBS), consuming one sequence number."""
        if not isinstance(msg, Message):
            raise UsageError(f"cannot encode {type(msg).__name__}: not a protocol message")
        now = _check_now(now_ms)
        t = msg.TYPE
        seq = self.seq
        self.seq = (seq + 1) & 0xFFFF
        key = self.key
        if key is None:
            head = bytes((PROTOCOL_VERSION, t, seq & 0xFF, seq >> 8)) + msg.payload()
        else:
            head = bytes((PROTOCOL_VERSION, t | SIGNED_BIT, seq & 0xFF, seq >> 8)) + msg.payload()
            signed = head + self._ts.next(now).to_bytes(TS_SIZE, "little")
            head = signed + signature(key, signed, 0 if t == _HELLO_TYPE else self.boot_id)
        crc = zlib.crc32(_SEEDS[t], zlib.crc32(head))
        return head + crc.to_bytes(4, "little")

    def encode(self, msg: Message, now_ms: int) -> bytes:
        """One stream frame: ``0x00 | COBS(body) | 0x00``."""
        return b"\x00" + cobs_encode(self.body(msg, now_ms)) + b"\x00"

    def encode_datagram(self, msg: Message, now_ms: int) -> bytes:
        """One datagram (Zenoh sample): the body, no COBS, no delimiters."""
        return self.body(msg, now_ms)


class _Core:
    """Validation shared by both decoders; owns the link state of one peer."""

    def __init__(self, key: bytes | None, max_age_ms: int | None, boot_id: int,
                 follow_hello: bool) -> None:
        self.key = check_key(key)
        self.stats = LinkStats()
        self.guard = ReplayGuard(max_age_ms)
        self.boot_id = check_boot_id(boot_id)
        """The binding signed frames but Hello are verified with (writable)."""
        self.follow_hello = bool(follow_hello)
        """Rebind to the boot_id of every accepted Hello that shows a new one (the ground
        station's decoder; the car's stays bound to its own boot)."""
        self.peer_boot_id: int | None = None
        """The boot_id of the newest accepted Hello (sequence tracking restarts on a new one)."""

    def rebind(self, boot_id: int) -> None:
        """Verify signed frames with the binding ``boot_id`` from now on and forget the peer's
        replay state (its last timestamp and clock offset): the peer rebooted."""
        self.boot_id = check_boot_id(boot_id)
        self.guard.reset()

    def _process(self, body: bytes, raw: bytes, now: int, out: list[Frame]) -> None:
        """Check one body; count it as rejected (with a reason) or append it to ``out``.

        Order: length, type, CRC (cheap, catches noise), version, signature, payload length,
        fields, replay/stale. Nothing but the rejection counters changes before the end.
        """
        stats = self.stats
        n = len(body)
        if not MIN_BODY <= n <= MAX_BODY:
            if n < MIN_BODY:
                stats.reject("malformed", f"short frame: {n} bytes, minimum {MIN_BODY}")
            else:
                stats.reject("malformed", f"oversize frame: {n} bytes, maximum {MAX_BODY}")
            return
        tbyte = body[1]
        t = tbyte & 0x7F
        spec = _SPECS.get(t)
        if spec is None:
            stats.reject("malformed", f"unknown type: byte 1 = 0x{tbyte:02x}")
            return
        seed, sizes, parse = spec
        end = n - CRC_SIZE
        if _crc32(seed, _crc32(body[:end])) != int.from_bytes(body[end:], "little"):
            stats.reject("crc_errors", f"crc mismatch: type 0x{t:02x}, {n} bytes")
            return
        if body[0] != PROTOCOL_VERSION:
            stats.reject("malformed", f"version: byte 0 = {body[0]}, expected {PROTOCOL_VERSION}")
            return
        key = self.key
        ts: int | None = None
        signed = tbyte >= SIGNED_BIT
        if signed:
            end -= TRAILER_SIZE
            if end < HEADER_SIZE:
                stats.reject("malformed", f"short signed frame: {n} bytes")
                return
            ts = int.from_bytes(body[end:end + TS_SIZE], "little")
            if key is not None:
                expect = signature(key, body[:end + TS_SIZE],
                                   0 if t == _HELLO_TYPE else self.boot_id)
                if not hmac.compare_digest(expect, body[end + TS_SIZE:end + TRAILER_SIZE]):
                    stats.reject("bad_signature",
                                 f"signature mismatch: type 0x{t:02x}, timestamp {ts}")
                    return
        elif key is not None:
            stats.reject("unsigned", f"unsigned frame on a signed link: type 0x{t:02x}")
            return
        if end - HEADER_SIZE not in sizes:
            stats.reject("malformed", f"length: {BY_TYPE[t].__name__} payload of "
                                      f"{end - HEADER_SIZE} bytes")
            return
        try:
            msg = parse(body[HEADER_SIZE:end])
        except UsageError as e:
            stats.reject("malformed", f"field: {e}")
            return
        rebind = (t == _HELLO_TYPE and self.follow_hello
                  and msg.boot_id != self.boot_id)  # type: ignore[attr-defined]
        if ts is not None and key is not None:
            guard = self.guard
            try:
                guard.check(ts, now, stale=not rebind)
            except ProtocolError as e:
                stats.reject(e.kind, e.reason)
                return
            if rebind:
                guard.reset()
            guard.commit(ts, now)
        seq = body[2] | (body[3] << 8)
        if t == _HELLO_TYPE:
            boot = msg.boot_id  # type: ignore[attr-defined]
            if self.peer_boot_id is not None and boot != self.peer_boot_id:
                stats.restart()
            self.peer_boot_id = boot
            if rebind:
                self.boot_id = boot
        # stats.accept(seq, now), inlined (the hot path of every valid frame)
        stats.frames += 1
        stats.last_rx_ms = now
        last = stats.last_seq
        if last is None or (seq - last) & 0xFFFF == 1:
            stats.last_seq = seq
        else:
            stats.accept_jump(seq, last)
        out.append(_tuple_new(Frame, (msg, seq, raw, now, signed, ts)))


class StreamDecoder(_Core):
    """Decoder for a byte stream (serial, pty, socket): feed it arbitrary chunks.

    key: 32-byte signing key (then only valid signed frames are accepted) or None;
    max_age_ms: stale limit for signed frames (None: off); boot_id: the binding signed frames
    other than Hello are verified with (the car: its own boot_id; the ground station: 0 until
    the car's Hello); follow_hello: rebind to the boot_id of each accepted Hello that shows a
    new one, in the same call (the ground station's side). Bad bytes are counted in
    :attr:`stats`; an intact frame (its bytes and both 0x00 delimiters untouched) always decodes.
    """

    def __init__(self, key: bytes | None = None, *,
                 max_age_ms: int | None = DEFAULT_MAX_AGE_MS, boot_id: int = 0,
                 follow_hello: bool = False) -> None:
        super().__init__(key, max_age_ms, boot_id, follow_hello)
        self._buf = b""
        self._discarding = False

    def feed(self, data: bytes, now_ms: int) -> list[Frame]:
        """Feed received bytes; return the frames completed by them, in order."""
        if not isinstance(data, bytes | bytearray | memoryview):
            raise UsageError(f"feed() needs bytes, got {type(data).__name__}")
        now = _check_now(now_ms)
        out: list[Frame] = []
        if not data:
            return out
        self.stats.bytes += len(data)
        buf = self._buf + bytes(data) if self._buf else bytes(data)
        parts = buf.split(b"\x00")
        rest = parts.pop()
        if parts:
            if self._discarding:  # the tail of an overlong run: not a frame
                self._discarding = False
                parts[0] = b""
            process = self._process
            reject = self.stats.reject
            for chunk in parts:
                n = len(chunk)
                if not n:
                    continue
                if n > MAX_ENCODED:
                    reject("malformed", f"oversize: {n} bytes without 0x00")
                    continue
                # cobs_decode(chunk), inlined: walk the chain of codes, zero them in a copy
                i = chunk[0]
                if i == n:
                    body: bytes | None = chunk[1:]
                elif i == 0xFF:
                    body = _cobs_decode_slow(chunk)
                else:
                    buf2 = bytearray(chunk)
                    while i < n:
                        c = buf2[i]
                        if c == 0xFF:
                            break
                        buf2[i] = 0
                        i += c
                    if i == n:
                        body = bytes(buf2[1:])
                    elif i < n:
                        body = _cobs_decode_slow(chunk)
                    else:
                        body = None
                if body is None:
                    reject("malformed", f"cobs: invalid block code in {n} bytes")
                    continue
                process(body, b"\x00" + chunk + b"\x00", now, out)
        if len(rest) > MAX_ENCODED:
            if not self._discarding:
                self.stats.reject("malformed", f"oversize: more than {MAX_ENCODED} bytes "
                                               "without 0x00")
                self._discarding = True
            rest = b""
        self._buf = rest
        return out

    @property
    def pending(self) -> int:
        """Bytes buffered waiting for a closing 0x00."""
        return len(self._buf)


class DatagramDecoder(_Core):
    """Decoder for datagrams (one Zenoh sample = one frame body, no COBS); the arguments are
    those of :class:`StreamDecoder`."""

    def __init__(self, key: bytes | None = None, *,
                 max_age_ms: int | None = DEFAULT_MAX_AGE_MS, boot_id: int = 0,
                 follow_hello: bool = False) -> None:
        super().__init__(key, max_age_ms, boot_id, follow_hello)

    def feed(self, data: bytes, now_ms: int) -> list[Frame]:
        """Feed one datagram; return [] or [frame]."""
        if not isinstance(data, bytes | bytearray | memoryview):
            raise UsageError(f"feed() needs bytes, got {type(data).__name__}")
        now = _check_now(now_ms)
        out: list[Frame] = []
        body = bytes(data)
        self.stats.bytes += len(body)
        self._process(body, body, now, out)
        return out


__all__ = [
    "MAX_BODY",
    "SIG_SIZE",
    "DatagramDecoder",
    "Encoder",
    "Frame",
    "StreamDecoder",
    "cobs_decode",
    "cobs_encode",
]
