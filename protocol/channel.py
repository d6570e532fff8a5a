"""A noisy byte channel and random valid messages, for the corruption tests and the benchmark.

Pure and seeded (``random.Random``): a list of encoded stream frames goes in; the corrupted
byte stream comes out together with, for every frame, whether it is *intact*: its bytes and
both 0x00 delimiters arrived untouched and no byte was inserted between them. The decoder must
return every intact frame and no other frame than the ones sent.
"""

from __future__ import annotations

import random
from dataclasses import dataclass

from protocol.messages import (
    MAX_ADC,
    MAX_SAMPLES,
    STATUS_FLAGS_MASK,
    AdcBatch,
    Command,
    Estop,
    Hello,
    Message,
    Mode,
    Ping,
    Pong,
    Status,
)


def random_message(rng: random.Random) -> Message:
    """A valid message of a random type with random in-range fields (Hello is rare, as on a
    real link, so that it does not reset the sequence tracking too often)."""
    r = rng.random()
    u32 = 0xFFFF_FFFF
    if r < 0.01:
        return Hello(rng.randint(1, 255), rng.randint(0, 0xFFFF), rng.randint(0, u32))
    if r < 0.40:
        n = rng.randint(1, MAX_SAMPLES)
        return AdcBatch(rng.randint(0, u32), rng.randint(1, 100_000),
                        tuple(rng.randint(0, MAX_ADC) for _ in range(n)))
    if r < 0.60:
        return Command(rng.randint(1, u32), rng.randint(0, u32),
                       rng.randint(-30000, 30000) / 100_000, rng.randint(-10000, 10000) / 100)
    if r < 0.85:
        return Status(Mode(rng.randint(0, 3)), rng.randint(0, 255) & STATUS_FLAGS_MASK,
                      rng.randint(0, 0xFFFF), rng.randint(0, u32), rng.randint(0, u32),
                      rng.randint(0, u32), rng.randint(0, u32), rng.randint(0, 0xFFFF),
                      rng.randint(0, u32), rng.randint(0, 0xFFFF))
    if r < 0.87:
        return Estop(rng.randint(1, u32), rng.randint(0, 1))
    if r < 0.93:
        return Ping(rng.randint(0, u32), rng.randint(0, u32))
    return Pong(rng.randint(0, u32), rng.randint(0, u32))


@dataclass(frozen=True, slots=True)
class Impairment:
    """What the channel does; rates are per bit / per byte.

    ber: probability of flipping each bit; drop: probability of losing each byte;
    garbage: fraction of the output made of inserted random bytes, in bursts of
    1..``burst_max`` bytes (which may contain 0x00); truncate: probability that a frame is cut
    short (its tail, trailing delimiter included, is lost, as when the sender resets).
    """

    ber: float = 0.0
    drop: float = 0.0
    garbage: float = 0.0
    burst_max: int = 64
    truncate: float = 0.0


def _positions(rng: random.Random, p: float, n: int) -> list[int]:
    """Sorted positions in [0, n) each chosen independently with probability p
    (geometric gaps)."""
    if p <= 0.0:
        return []
    out = []
    lam = -_log1m(p)
    i = int(rng.expovariate(lam))
    while i < n:
        out.append(i)
        i += 1 + int(rng.expovariate(lam))
    return out


def _log1m(p: float) -> float:
    import math

    return math.log1p(-p)


def impair(frames: list[bytes], imp: Impairment, rng: random.Random) -> tuple[bytes, list[bool]]:
    """Concatenate ``frames`` through the channel; return (received bytes, intact per frame)."""
    starts = []
    pos = 0
    for f in frames:
        starts.append(pos)
        pos += len(f)
    total = pos
    data = bytearray(b"".join(frames))
    damaged = bytearray(len(frames))  # 1 = not intact
    # per-byte events: ("flip" mask) | ("drop") ; kept as dicts keyed by position
    flips: dict[int, int] = {}
    for bit in _positions(rng, imp.ber, total * 8):
        flips[bit >> 3] = flips.get(bit >> 3, 0) ^ (1 << (bit & 7))
    drops = set(_positions(rng, imp.drop, total))
    cuts: dict[int, int] = {}  # start of a cut tail -> its end (exclusive)
    if imp.truncate > 0:
        for k, f in enumerate(frames):
            if rng.random() < imp.truncate:
                keep = rng.randint(1, len(f) - 1)
                cuts[starts[k] + keep] = starts[k] + len(f)
    inserts: dict[int, bytes] = {}
    if imp.garbage > 0:
        mean_burst = (1 + imp.burst_max) / 2
        # bursts per byte so that inserted bytes are `garbage` of the output
        rate = imp.garbage / (1 - imp.garbage) / mean_burst
        for p in _positions(rng, min(rate, 1.0), total + 1):
            inserts[p] = rng.randbytes(rng.randint(1, imp.burst_max))
    # which frames are touched
    events = sorted(set(flips) | drops | set(cuts))
    fi = 0
    for p in events:
        while fi + 1 < len(frames) and starts[fi + 1] <= p:
            fi += 1
        damaged[fi] = 1
    fi = 0
    for p in sorted(inserts):
        while fi + 1 < len(frames) and starts[fi + 1] <= p:
            fi += 1
        if starts[fi] < p < starts[fi] + len(frames[fi]):
            damaged[fi] = 1
    # build the output
    for p, mask in flips.items():
        data[p] ^= mask
    out = bytearray()
    marks = sorted(set(drops) | set(cuts) | set(inserts))
    i = 0
    for p in marks:
        if p < i:  # inside a cut tail already skipped
            if p in inserts:
                out += inserts[p]
            continue
        out += data[i:p]
        if p in inserts:
            out += inserts[p]
        if p in cuts:
            i = cuts[p]
        elif p in drops:
            i = p + 1
        else:
            i = p
    out += data[i:]
    return bytes(out), [not d for d in damaged]


@dataclass(frozen=True, slots=True)
class Outcome:
    """Result of :func:`run_channel`.

    sent: frames sent; intact: frames that arrived intact; decoded: frames the decoder
    returned; intact_lost: intact frames it did not return (must be 0); corrupted_accepted:
    returned frames that are not one of the frames sent, in order (must be 0); stats: the
    decoder's LinkStats as a dict.
    """

    sent: int
    intact: int
    decoded: int
    intact_lost: int
    corrupted_accepted: int
    stats: dict[str, object]


def run_channel(n_frames: int, imp: Impairment, seed: int, max_chunk: int = 512) -> Outcome:
    """Encode ``n_frames`` random messages, pass them through ``imp``, feed the result to a
    StreamDecoder in random chunks of 1..``max_chunk`` bytes, and compare."""
    from protocol.codec import Encoder, StreamDecoder

    rng = random.Random(seed)
    enc = Encoder(seq=rng.randint(0, 0xFFFF))
    frames = [enc.encode(random_message(rng), 0) for _ in range(n_frames)]
    data, intact = impair(frames, imp, rng)
    dec = StreamDecoder()
    got = []
    i = 0
    while i < len(data):
        j = i + rng.randint(1, max_chunk)
        got += dec.feed(data[i:j], 0)
        i = j
    # match decoded frames to sent frames in order (raw bytes identify a frame)
    k = 0
    matched = bytearray(n_frames)
    corrupted = 0
    for f in got:
        j = k
        while j < n_frames and frames[j] != f.raw:
            j += 1
        if j == n_frames:
            corrupted += 1
            continue
        matched[j] = 1
        k = j + 1
    lost = sum(1 for i in range(n_frames) if intact[i] and not matched[i])
    return Outcome(n_frames, sum(intact), len(got), lost, corrupted, dec.stats.as_dict())
