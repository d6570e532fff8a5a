"""Link state of one peer: statistics and 16-bit sequence tracking with wrap-around.

Sans-I/O: no clock; the decoder passes the receive time in. A rejected frame never touches the
sequence state, only the rejection counters.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

SEQ_MOD = 1 << 16
SEQ_HALF = 1 << 15


def seq_delta(new: int, last: int) -> int:
    """Signed distance from ``last`` to ``new`` on the 16-bit circle, in [-32768, 32767]."""
    d = (new - last) % SEQ_MOD
    return d - SEQ_MOD if d >= SEQ_HALF else d


@dataclass(slots=True)
class LinkStats:
    """Counters of one receiving link (mutable; read them, do not write them).

    frames: valid frames accepted; bytes: bytes fed to the decoder; crc_errors: frames whose
    CRC did not match (includes frames of an unknown schema); malformed: frames with bad COBS,
    wrong length, unknown version/type or an out-of-range field; lost: frames missing from the
    sequence (gaps); duplicated: frames with the same sequence number as the previous one;
    reordered: frames older than the newest seen (a late frame also takes one off ``lost``);
    unsigned / bad_signature / replayed / stale: signing rejections (see docs/protocol.md);
    restarts: Hello frames with a new boot id; reasons: count per rejection reason
    (first word(s) of the reason); last_reason: the last rejection reason in full.
    """

    frames: int = 0
    bytes: int = 0
    crc_errors: int = 0
    malformed: int = 0
    lost: int = 0
    duplicated: int = 0
    reordered: int = 0
    unsigned: int = 0
    bad_signature: int = 0
    replayed: int = 0
    stale: int = 0
    restarts: int = 0
    last_seq: int | None = None
    last_rx_ms: int | None = None
    last_reason: str = ""
    reasons: dict[str, int] = field(default_factory=dict)

    @property
    def rejected(self) -> int:
        """All rejected frames: CRC, malformed and signing rejections."""
        return (self.crc_errors + self.malformed + self.unsigned + self.bad_signature
                + self.replayed + self.stale)

    def reject(self, kind: str, reason: str) -> None:
        """Count one rejected frame in counter ``kind`` with ``reason``."""
        setattr(self, kind, getattr(self, kind) + 1)
        self.last_reason = reason
        key = f"{kind}: {reason.split(':', 1)[0]}"
        self.reasons[key] = self.reasons.get(key, 0) + 1

    def accept(self, seq: int, now_ms: int) -> None:
        """Count one valid frame with sequence number ``seq`` received at ``now_ms``."""
        self.frames += 1
        self.last_rx_ms = now_ms
        last = self.last_seq
        if last is None:
            self.last_seq = seq
            return
        d = (seq - last) & 0xFFFF
        if d == 1:
            self.last_seq = seq
        elif 0 < d < SEQ_HALF:
            self.lost += d - 1
            self.last_seq = seq
        elif d == 0:
            self.duplicated += 1
        else:
            self.reordered += 1
            if self.lost > 0:
                self.lost -= 1

    def accept_jump(self, seq: int, last: int) -> None:
        """The part of :meth:`accept` after ``frames``/``last_rx_ms`` for a frame that is not
        the successor of ``last`` (the decoder inlines the common case)."""
        d = (seq - last) & 0xFFFF
        if 0 < d < SEQ_HALF:
            self.lost += d - 1
            self.last_seq = seq
        elif d == 0:
            self.duplicated += 1
        else:
            self.reordered += 1
            if self.lost > 0:
                self.lost -= 1

    def restart(self) -> None:
        """The peer restarted (a Hello with a new boot id): sequence tracking starts anew."""
        self.restarts += 1
        self.last_seq = None

    def as_dict(self) -> dict[str, Any]:
        """All counters as a JSON-ready dict (``reasons`` included)."""
        d = asdict(self)
        d["rejected"] = self.rejected
        return d
