"""Corruption suite: >= 100k frames through a noisy channel; nothing raises, no corrupted frame
is accepted, no intact frame (bytes and both delimiters untouched) is lost."""

from __future__ import annotations

import random
import zlib

import pytest

from protocol.channel import Impairment, impair, run_channel
from protocol.codec import Encoder, StreamDecoder
from protocol.messages import Ping

SCENARIOS = {
    "ber_1e-4": Impairment(ber=1e-4),
    "ber_1e-3": Impairment(ber=1e-3),
    "drop_1pct": Impairment(drop=0.01),
    "garbage_20pct": Impairment(garbage=0.20),
    "truncation_5pct": Impairment(truncate=0.05),
    "all_at_once": Impairment(ber=1e-3, drop=0.01, garbage=0.20, truncate=0.05),
}
N = 17_000  # x 6 scenarios = 102k frames


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_corruption_scenario(name):
    imp = SCENARIOS[name]
    out = run_channel(N, imp, seed=zlib.crc32(name.encode()))
    assert out.sent == N
    assert out.corrupted_accepted == 0
    assert out.intact_lost == 0
    assert out.decoded >= out.intact
    damaged = N - out.intact
    # the channel really damaged frames, and the decoder counted them
    assert damaged > {"ber_1e-4": 100, "ber_1e-3": 1500}.get(name, 500), damaged
    stats = out.stats
    rejected = stats["crc_errors"] + stats["malformed"]  # type: ignore[operator]
    assert rejected > 0.5 * (out.sent - out.decoded)
    assert stats["frames"] == out.decoded


def test_intact_flags_are_exact_on_a_hand_made_case():
    enc = Encoder()
    frames = [enc.encode(Ping(i, i), 0) for i in range(3)]
    data, intact = impair(frames, Impairment(), random.Random(0))
    assert data == b"".join(frames) and intact == [True, True, True]
    stream = b"".join(frames)
    # a byte dropped inside frame 1: frames 0 and 2 still decode
    cut = len(frames[0]) + 3
    got = StreamDecoder().feed(stream[:cut] + stream[cut + 1:], 0)
    assert [f.msg.nonce for f in got] == [0, 2]  # type: ignore[attr-defined]
    # frame 1's trailing delimiter dropped: frame 2's leading one still closes frame 1
    cut = len(frames[0]) + len(frames[1]) - 1
    got = StreamDecoder().feed(stream[:cut] + stream[cut + 1:], 0)
    assert [f.msg.nonce for f in got] == [0, 1, 2]  # type: ignore[attr-defined]
    # truncating every frame damages every frame
    _, intact = impair(frames, Impairment(truncate=1.0), random.Random(1))
    assert intact == [False, False, False]
