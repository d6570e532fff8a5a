"""Frame signing: HMAC-SHA256 truncated to 8 bytes over the frame and a 48-bit timestamp.

A signed frame carries, after its payload, ``timestamp:u48 LE | signature:8`` (then the CRC).
The signature is ``HMAC-SHA256(key, binding | version | type | seq | payload | timestamp)[:8]``
where ``binding`` (4 bytes, never transmitted) is the car's current ``boot_id`` as u32 LE, or
0 for Hello frames (protocol version 2, docs/protocol.md section 6): a frame signed during one
boot of the car fails its signature in every other boot. The
timestamp is the sender's monotonic clock in ms and must increase strictly from frame to frame
and across restarts of the sender (see docs/protocol.md). The receiver rejects a frame whose
timestamp is not newer than the last accepted one (``replayed``) and a frame that arrives much
later than its timestamp says (``stale``, when ``max_age_ms`` is set). State changes only when
a frame is accepted (:meth:`ReplayGuard.commit`).
"""

from __future__ import annotations

import hashlib
import hmac

from protocol.errors import ProtocolError, UsageError

KEY_SIZE = 32
SIG_SIZE = 8
TS_SIZE = 6
TRAILER_SIZE = TS_SIZE + SIG_SIZE
TS_MAX = (1 << 48) - 1
DEFAULT_MAX_AGE_MS = 2000


def check_key(key: bytes | None) -> bytes | None:
    """Validate a signing key: None (signing off) or exactly 32 bytes."""
    if key is None:
        return None
    if not isinstance(key, bytes | bytearray) or len(key) != KEY_SIZE:
        n = len(key) if isinstance(key, bytes | bytearray) else type(key).__name__
        raise UsageError(f"signing key must be {KEY_SIZE} bytes, got {n}")
    return bytes(key)


def binding_bytes(boot_id: int) -> bytes:
    """The 4 bytes prepended to the signed part: ``boot_id`` as u32 little-endian."""
    return boot_id.to_bytes(4, "little")


def check_boot_id(boot_id: int) -> int:
    """Validate a binding: an int in [0, 2**32)."""
    if isinstance(boot_id, bool) or not isinstance(boot_id, int) or not 0 <= boot_id <= 0xFFFF_FFFF:
        raise UsageError(f"boot_id must be an int in [0, 2**32), got {boot_id!r}")
    return boot_id


def signature(key: bytes, signed_part: bytes, boot_id: int = 0) -> bytes:
    """The 8-byte truncated HMAC-SHA256 of ``binding(boot_id) | signed_part`` where
    ``signed_part`` is header | payload | timestamp (the binding is never transmitted)."""
    h = hmac.new(key, binding_bytes(boot_id), hashlib.sha256)
    h.update(signed_part)
    return h.digest()[:SIG_SIZE]


class TimestampSource:
    """Sender side: strictly increasing 48-bit timestamps from ``base_ms + now_ms``."""

    __slots__ = ("base_ms", "last")

    def __init__(self, base_ms: int = 0) -> None:
        if not isinstance(base_ms, int) or not 0 <= base_ms <= TS_MAX:
            raise UsageError(f"timestamp base must be an int in [0, 2**48), got {base_ms!r}")
        self.base_ms = base_ms
        self.last = -1

    def next(self, now_ms: int) -> int:
        ts = max(self.base_ms + int(now_ms), self.last + 1)
        if ts > TS_MAX:
            raise UsageError("signing timestamp exceeds 48 bits")
        self.last = ts
        return ts


class ReplayGuard:
    """Receiver side: rejects replayed and stale timestamps of one peer.

    ``offset`` is the smallest ``now_ms - ts`` seen on accepted frames (clock offset plus the
    fastest delivery); a frame is stale when ``now_ms - ts`` exceeds it by more than
    ``max_age_ms``. ``max_age_ms=None`` turns the stale check off.
    """

    __slots__ = ("last_ts", "max_age_ms", "offset")

    def __init__(self, max_age_ms: int | None = DEFAULT_MAX_AGE_MS) -> None:
        self.last_ts: int | None = None
        self.offset: int | None = None
        self.max_age_ms = max_age_ms

    def reset(self) -> None:
        """Forget the peer (its last timestamp and clock offset): a new boot of the peer."""
        self.last_ts = None
        self.offset = None

    def check(self, ts: int, now_ms: int, stale: bool = True) -> None:
        """Raise ProtocolError("replayed"/"stale") if ``ts`` must be refused; changes nothing.
        ``stale=False`` skips the stale test (a Hello of a new boot: the peer's clock offset
        is about to be learnt again)."""
        if self.last_ts is not None and ts <= self.last_ts:
            raise ProtocolError("replayed", f"timestamp {ts} not newer than {self.last_ts}")
        if stale and self.max_age_ms is not None and self.offset is not None:
            age = (now_ms - ts) - self.offset
            if age > self.max_age_ms:
                raise ProtocolError("stale", f"timestamp {ts} is {age} ms late "
                                             f"(max {self.max_age_ms})")

    def commit(self, ts: int, now_ms: int) -> None:
        """Record an accepted frame's timestamp."""
        self.last_ts = ts
        d = now_ms - ts
        if self.offset is None or d < self.offset:
            self.offset = d
