"""Framing: round trips (whole, byte by byte, every split, trailing data), COBS, CRC seeds,
sequence tracking with wrap-around, and length limits."""

from __future__ import annotations

import random
import zlib

import pytest

from protocol.codec import (
    MAX_BODY,
    MAX_ENCODED,
    DatagramDecoder,
    Encoder,
    StreamDecoder,
    _cobs_decode_slow,
    cobs_decode,
    cobs_encode,
)
from protocol.errors import UsageError
from protocol.messages import SCHEMA_BYTES, AdcBatch, Hello, Message, Ping, examples

EXAMPLES = examples()
IDS = [type(m).__name__ for m in EXAMPLES]


def decode_all(dec: StreamDecoder, chunks: list[bytes]) -> list[Message]:
    out = []
    for c in chunks:
        out += [f.msg for f in dec.feed(c, 0)]
    return out


@pytest.mark.parametrize("msg", EXAMPLES, ids=IDS)
def test_round_trip_whole_byte_by_byte_and_split_everywhere(msg):
    frame = Encoder(seq=65535).encode(msg, 0)
    assert frame[0] == 0 and frame[-1] == 0 and 0 not in frame[1:-1]
    trailing = b"\x00\x05\x01\x02"  # the start of a next frame, incomplete
    assert decode_all(StreamDecoder(), [frame]) == [msg]
    assert decode_all(StreamDecoder(), [frame + trailing]) == [msg]
    dec = StreamDecoder()
    assert decode_all(dec, [bytes([b]) for b in frame + trailing]) == [msg]
    assert dec.pending == len(trailing) - 1
    for cut in range(len(frame) + 1):
        dec = StreamDecoder()
        got = decode_all(dec, [frame[:cut], frame[cut:] + trailing])
        assert got == [msg], cut
        assert dec.stats.rejected == 0 and dec.stats.frames == 1
    f = StreamDecoder().feed(frame, 123)[0]
    assert (f.seq, f.raw, f.t_ms, f.signed, f.timestamp) == (65535, frame, 123, False, None)


@pytest.mark.parametrize("msg", EXAMPLES, ids=IDS)
def test_datagram_round_trip(msg):
    body = Encoder(seq=9).encode_datagram(msg, 0)
    (f,) = DatagramDecoder().feed(body, 5)
    assert f.msg == msg and f.seq == 9 and f.raw == body
    assert DatagramDecoder().feed(body + b"\x00", 5) == []  # trailing data breaks the CRC


def test_all_messages_in_one_stream_with_garbage_between():
    enc = Encoder()
    data = b"garbage\xff\x01" + b"".join(enc.encode(m, 0) + b"\x07\x07" for m in EXAMPLES)
    dec = StreamDecoder()
    assert decode_all(dec, [data]) == EXAMPLES
    assert dec.stats.frames == len(EXAMPLES) and dec.stats.lost == 0


def test_sequence_numbers_wrap_and_loss_is_counted_across_the_wrap():
    enc = Encoder(seq=65530)
    frames = [enc.encode(Ping(i, i), 0) for i in range(12)]  # seq 65530..65535, 0..5
    dec = StreamDecoder()
    got = dec.feed(b"".join(frames[:4] + frames[7:]), 0)  # drop 3 across the wrap
    assert [f.seq for f in got] == [65530, 65531, 65532, 65533, 1, 2, 3, 4, 5]
    assert dec.stats.lost == 3 and dec.stats.reordered == 0
    dec.feed(frames[5], 0)  # late frame seq 65535
    assert dec.stats.reordered == 1 and dec.stats.lost == 2
    dec.feed(frames[-1], 0)  # duplicate of the last one
    assert dec.stats.duplicated == 1


def test_hello_with_new_boot_id_restarts_sequence_tracking():
    dec = StreamDecoder()
    a = Encoder(seq=1000)
    dec.feed(a.encode(Hello(1, 7, 111), 0) + a.encode(Ping(1, 1), 0), 0)
    b = Encoder()  # the car rebooted: seq starts again at 0
    dec.feed(b.encode(Hello(1, 7, 222), 0) + b.encode(Ping(2, 2), 0), 0)
    assert dec.stats.restarts == 1 and dec.stats.lost == 0 and dec.stats.reordered == 0
    dec.feed(b.encode(Hello(1, 7, 222), 0), 0)  # periodic Hello, same boot
    assert dec.stats.restarts == 1


def test_crc_is_seeded_with_the_schema_byte():
    msg = Ping(1, 2)
    body = Encoder().encode_datagram(msg, 0)
    crc = int.from_bytes(body[-4:], "little")
    assert crc == zlib.crc32(body[:-4] + bytes([SCHEMA_BYTES[Ping.TYPE]]))
    # same bytes with a plain CRC (a peer with another schema) are rejected as a CRC error
    plain = body[:-4] + zlib.crc32(body[:-4]).to_bytes(4, "little")
    dec = DatagramDecoder()
    assert dec.feed(plain, 0) == [] and dec.stats.crc_errors == 1
    # Ping and Pong share a layout but not a schema byte: retyping is detected
    retyped = bytes([body[0], 6]) + body[2:]
    assert dec.feed(retyped, 0) == [] and dec.stats.crc_errors == 2


def _with_crc(head: bytes, t: int) -> bytes:
    return head + zlib.crc32(head + bytes([SCHEMA_BYTES.get(t, 0)])).to_bytes(4, "little")


@pytest.mark.parametrize("head, counter, reason", [
    (b"\x02\x05\x00", "malformed", "short frame"),
    (bytes([2, 0x33, 0, 0]) + bytes(8), "malformed", "unknown type"),
    (bytes([1, 5, 0, 0]) + bytes(8), "malformed", "version"),      # a version 1 peer
    (bytes([3, 5, 0, 0]) + bytes(8), "malformed", "version"),
    (bytes([2, 5, 0, 0]) + bytes(7), "malformed", "length"),
    (bytes([2, 2, 0, 0]) + bytes([0, 0, 0, 0, 1, 0, 0, 0, 2, 1, 0]), "malformed", "count=2"),
    (bytes([2, 2, 0, 0]) + bytes([0, 0, 0, 0, 1, 0, 0, 0, 1]) + (1024).to_bytes(2, "little"),
     "malformed", "samples[0]=1024"),
    (bytes([2, 2, 0, 0]) + bytes([0, 0, 0, 0, 0, 0, 0, 0, 1, 5, 0]), "malformed", "period_us=0"),
    (bytes([2, 3, 0, 0]) + bytes([1, 0, 0, 0]) + bytes(4)
     + (30001).to_bytes(2, "little", signed=True) + bytes(2), "malformed", "curvature"),
    (bytes([2, 3, 0, 0]) + bytes([1, 0, 0, 0]) + bytes(6)
     + (-10001).to_bytes(2, "little", signed=True), "malformed", "speed"),
    (bytes([2, 3, 0, 0]) + bytes(12), "malformed", "session_id=0"),
    (bytes([2, 3, 0, 0]) + bytes(8), "malformed", "length"),      # a version 1 Command
    (bytes([2, 4, 0, 0, 4]) + bytes(27), "malformed", "mode=4"),
    (bytes([2, 4, 0, 0, 0, 0x20]) + bytes(26), "malformed", "reserved bits"),
    (bytes([2, 4, 0, 0, 3]) + bytes(21), "malformed", "length"),   # a version 1 Status
    (bytes([2, 7, 0, 0, 1, 0, 0, 0, 2]), "malformed", "engage=2"),
    (bytes([2, 7, 0, 0, 0, 0, 0, 0, 1]), "malformed", "session_id=0"),
    (bytes([2, 1, 0, 0, 0]) + bytes(6), "malformed", "protocol_version=0"),
    (bytes([2, 0x85, 0, 0]), "malformed", "short signed frame"),
])
def test_bad_frames_with_valid_crc_are_counted_with_a_reason(head, counter, reason):
    t = head[1] & 0x7F if len(head) > 1 else 0
    body = _with_crc(head, t) if len(head) > 4 or t == 5 else head
    for dec, data in ((StreamDecoder(), b"\x00" + cobs_encode(body) + b"\x00"),
                      (DatagramDecoder(), body)):
        assert dec.feed(data, 0) == []
        assert getattr(dec.stats, counter) == 1, dec.stats
        assert reason in dec.stats.last_reason
        assert dec.stats.frames == 0 and dec.stats.last_seq is None


def test_overlong_run_without_zero_is_discarded_and_the_next_frame_decodes():
    dec = StreamDecoder()
    frame = Encoder().encode(Ping(3, 4), 0)
    for _ in range(10):
        assert dec.feed(b"\x01" * 100, 0) == []
    assert dec.pending <= MAX_ENCODED
    assert dec.stats.malformed == 1 and "oversize" in dec.stats.last_reason
    assert [f.msg for f in dec.feed(frame, 0)] == [Ping(3, 4)]
    assert dec.feed(b"\x00" + b"\x02" * 300 + frame, 0)[0].msg == Ping(3, 4)


def test_cobs_against_reference_on_random_and_edge_inputs():
    rng = random.Random(1)
    cases = [b"", b"\x00", b"\x00\x00", b"\x01" * 253, b"\x01" * 254, b"\x01" * 255,
             b"\x01" * 254 + b"\x00", b"\x00" + b"\x01" * 254, b"\x01" * 600]
    cases += [rng.randbytes(rng.randint(0, 700)) for _ in range(300)]
    cases += [bytes(rng.choice((0, 1, 255)) for _ in range(rng.randint(0, 520)))
              for _ in range(300)]
    for data in cases:
        enc = cobs_encode(data)
        assert 0 not in enc
        assert len(enc) <= len(data) + len(data) // 254 + 1
        assert cobs_decode(enc) == data == _cobs_decode_slow(enc)
    # invalid encodings: a code pointing past the end, a zero inside
    assert cobs_decode(b"\x05\x01\x01") is None
    assert cobs_decode(b"\x02\x01\x05\x01") is None
    assert cobs_decode(b"\x02\x00\x01") is None
    assert cobs_decode(b"") is None


def test_largest_frame_fits_the_limits():
    batch = AdcBatch(2**32 - 1, 10_000_000, (1023,) * 8)
    body = Encoder(key=bytes(32)).encode_datagram(batch, 2**40)
    assert len(body) == 47 <= MAX_BODY


def test_misuse_raises_usage_error():
    with pytest.raises(UsageError):
        Encoder().encode("Ping", 0)  # type: ignore[arg-type]
    with pytest.raises(UsageError):
        Encoder(seq=70000)
    with pytest.raises(UsageError):
        Encoder(key=b"short")
    with pytest.raises(UsageError):
        StreamDecoder().feed("text", 0)  # type: ignore[arg-type]
    with pytest.raises(UsageError):
        DatagramDecoder().feed(b"", "now")  # type: ignore[arg-type]
