"""Signing: forged, replayed, stale and unsigned frames are rejected with state unchanged;
the next valid frame is accepted."""

from __future__ import annotations

import zlib

import pytest

from protocol.codec import DatagramDecoder, Encoder, StreamDecoder, cobs_encode
from protocol.errors import UsageError
from protocol.messages import SCHEMA_BYTES, Command, Ping, examples
from protocol.signing import SIG_SIZE, TRAILER_SIZE, signature

KEY = bytes(range(32))
OTHER = bytes(range(1, 33))


def state(dec: StreamDecoder | DatagramDecoder) -> tuple[object, ...]:
    s = dec.stats
    return (s.frames, s.last_seq, s.lost, s.duplicated, s.reordered, s.last_rx_ms,
            dec.guard.last_ts, dec.guard.offset, dec.boot_id)


def recrc(body: bytes) -> bytes:
    head = body[:-4]
    return head + zlib.crc32(head + bytes([SCHEMA_BYTES[body[1] & 0x7F]])).to_bytes(4, "little")


@pytest.fixture
def link() -> tuple[Encoder, DatagramDecoder]:
    enc = Encoder(KEY, timestamp_base_ms=1_000_000)
    dec = DatagramDecoder(KEY, max_age_ms=500)
    assert len(dec.feed(enc.encode_datagram(Ping(1, 1), 0), 0)) == 1
    return enc, dec


def expect_reject(dec: DatagramDecoder, body: bytes, counter: str, now: int = 10) -> None:
    before = state(dec)
    n = getattr(dec.stats, counter)
    assert dec.feed(body, now) == []
    assert getattr(dec.stats, counter) == n + 1, dec.stats
    assert state(dec) == before


def test_signed_round_trip_every_type_stream_and_datagram():
    enc, enc2 = Encoder(KEY), Encoder(KEY)
    sdec, ddec = StreamDecoder(KEY), DatagramDecoder(KEY)
    for i, m in enumerate(examples()):
        (f,) = sdec.feed(enc.encode(m, i), i)
        assert f.msg == m and f.signed and f.timestamp == i
        (g,) = ddec.feed(enc2.encode_datagram(m, i), i)
        assert g.msg == m and g.signed
    assert sdec.stats.rejected == ddec.stats.rejected == 0


def test_signature_layout_is_hmac_sha256_truncated():
    body = Encoder(KEY).encode_datagram(Ping(5, 6), 77)
    end = len(body) - 4 - TRAILER_SIZE
    assert body[1] == 0x85
    assert int.from_bytes(body[end:end + 6], "little") == 77
    assert body[end + 6:end + 6 + SIG_SIZE] == signature(KEY, body[:end + 6])


def test_forged_frames_are_rejected_state_unchanged(link):
    enc, dec = link
    good = enc.encode_datagram(Command(9, 0.01, 5.0), 10)
    # another key, with a valid CRC
    expect_reject(dec, Encoder(OTHER, timestamp_base_ms=2_000_000).encode_datagram(Ping(2, 2), 5),
                  "bad_signature")
    # one payload bit changed and the CRC recomputed (what an attacker can do)
    forged = bytearray(good)
    forged[6] ^= 0x01
    expect_reject(dec, recrc(bytes(forged)), "bad_signature")
    # the timestamp pushed forward without re-signing
    t = bytearray(good)
    t[-4 - TRAILER_SIZE] ^= 0x10
    expect_reject(dec, recrc(bytes(t)), "bad_signature")
    # the signature zeroed
    z = bytearray(good)
    z[-4 - SIG_SIZE:-4] = bytes(SIG_SIZE)
    expect_reject(dec, recrc(bytes(z)), "bad_signature")
    assert dec.feed(good, 10)[0].msg == Command(9, 0.01, 5.0)


def test_replayed_frames_are_rejected(link):
    enc, dec = link
    a = enc.encode_datagram(Ping(2, 2), 20)
    b = enc.encode_datagram(Ping(3, 3), 21)
    assert len(dec.feed(a, 20)) == 1
    expect_reject(dec, a, "replayed", now=20)  # same frame again
    assert len(dec.feed(b, 21)) == 1
    expect_reject(dec, a, "replayed", now=21)  # older frame late
    assert dec.stats.frames == 3


def test_stale_frames_are_rejected(link):
    enc, dec = link
    held = enc.encode_datagram(Command(1, 0.0, 10.0), 30)
    # an attacker holds the frame back; it arrives 2 s later than its timestamp says
    expect_reject(dec, held, "stale", now=30 + 2000)
    fresh = enc.encode_datagram(Command(2, 0.0, 10.0), 2030)
    assert dec.feed(fresh, 2031)[0].msg.command_id == 2


def test_unsigned_frames_on_a_signed_link_are_rejected(link):
    enc, dec = link
    expect_reject(dec, Encoder().encode_datagram(Ping(4, 4), 0), "unsigned")
    sdec = StreamDecoder(KEY)
    assert sdec.feed(Encoder().encode(Ping(4, 4), 0), 0) == []
    assert sdec.stats.unsigned == 1 and sdec.stats.frames == 0
    assert len(dec.feed(enc.encode_datagram(Ping(5, 5), 40), 40)) == 1


def test_stream_decoder_rejects_forgery_in_the_middle_of_a_stream():
    enc = Encoder(KEY)
    dec = StreamDecoder(KEY)
    f1 = enc.encode(Ping(1, 1), 1)
    body = bytearray(Encoder(OTHER, timestamp_base_ms=9).encode_datagram(Ping(2, 2), 2))
    forged = b"\x00" + cobs_encode(bytes(body)) + b"\x00"
    f3 = enc.encode(Ping(3, 3), 3)
    got = dec.feed(f1 + forged + f1 + f3, 5)
    assert [f.msg.nonce for f in got] == [1, 3]  # type: ignore[attr-defined]
    assert dec.stats.bad_signature == 1 and dec.stats.replayed == 1


def test_encoder_timestamps_increase_strictly_even_within_one_ms():
    enc = Encoder(KEY, timestamp_base_ms=100)
    dec = DatagramDecoder(KEY)
    ts = [dec.feed(enc.encode_datagram(Ping(i, i), 5), 5)[0].timestamp for i in range(5)]
    assert ts == [105, 106, 107, 108, 109]


def test_unsigned_decoder_accepts_signed_frames_unverified():
    f = StreamDecoder().feed(Encoder(KEY).encode(Ping(1, 2), 3), 0)[0]
    assert f.signed and f.timestamp == 3 and f.msg == Ping(1, 2)


@pytest.mark.parametrize("key", [b"", bytes(31), bytes(33), "k" * 32])
def test_bad_keys_are_usage_errors(key):
    with pytest.raises(UsageError):
        Encoder(key)
    with pytest.raises(UsageError):
        StreamDecoder(key)
