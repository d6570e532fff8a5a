"""Signing: forged, replayed, stale and unsigned frames are rejected with state unchanged;
the next valid frame is accepted."""

from __future__ import annotations

import zlib

import pytest

from protocol.codec import DatagramDecoder, Encoder, StreamDecoder, cobs_encode
from protocol.errors import UsageError
from protocol.messages import SCHEMA_BYTES, Command, Hello, Ping, examples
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


def test_signatures_are_bound_to_the_cars_boot():
    """A frame signed in one boot of the car fails its signature in every other boot (even
    with its replay guard empty, as after a reboot); Hello is bound to 0 in both."""
    car_boot, new_boot = 0x1234ABCD, 0x0BADF00D
    ground = Encoder(KEY, timestamp_base_ms=1000, boot_id=car_boot)
    recorded = ground.encode_datagram(Command(5, 1, 0.0, 10.0), 0)
    old = DatagramDecoder(KEY, boot_id=car_boot)
    assert old.feed(recorded, 0)[0].msg.command_id == 1  # type: ignore[attr-defined]
    rebooted = DatagramDecoder(KEY, boot_id=new_boot)    # fresh replay window
    assert rebooted.feed(recorded, 0) == [] and rebooted.stats.bad_signature == 1
    hello = ground.encode_datagram(Hello(2, 0, 99), 1)   # binding 0 whatever boot_id says
    assert len(rebooted.feed(hello, 1)) == 1
    ground.boot_id = new_boot
    assert len(rebooted.feed(ground.encode_datagram(Ping(1, 1), 2), 2)) == 1
    # the signature itself: HMAC over boot_id (u32 LE) | signed bytes
    body = Encoder(KEY, boot_id=car_boot).encode_datagram(Ping(5, 6), 77)
    end = len(body) - 4 - SIG_SIZE
    assert body[end:end + SIG_SIZE] == signature(KEY, body[:end], car_boot) \
        != signature(KEY, body[:end], 0)


def test_ground_decoder_follows_the_cars_hello_within_one_chunk():
    """follow_hello: a Hello with a new boot_id rebinds the decoder at once (a Status in the
    same chunk verifies) and resets the replay guard (a new boot's clock offset)."""
    car = Encoder(KEY, timestamp_base_ms=5 << 32, boot_id=0xAAAA)
    dec = StreamDecoder(KEY, follow_hello=True)
    chunk = car.encode(Hello(2, 1, 0xAAAA), 0) + car.encode(Ping(1, 1), 1)
    assert [type(f.msg).__name__ for f in dec.feed(chunk, 0)] == ["Hello", "Ping"]
    assert dec.boot_id == 0xAAAA and dec.stats.rejected == 0
    # the car reboots (new boot_id, a later timestamp base, a new clock offset)
    car2 = Encoder(KEY, timestamp_base_ms=6 << 32, boot_id=0xBBBB)
    late = car.encode(Ping(2, 2), 3)                     # the old boot's frame, arriving late
    got = dec.feed(car2.encode(Hello(2, 1, 0xBBBB), 0) + late + car2.encode(Ping(3, 3), 1), 50)
    assert [type(f.msg).__name__ for f in got] == ["Hello", "Ping"]
    assert got[1].msg == Ping(3, 3) and dec.boot_id == 0xBBBB
    assert dec.stats.bad_signature == 1 and dec.stats.restarts == 1
    # a replayed Hello of the old boot does not rebind (its timestamp is older)
    assert dec.feed(car.encode(Hello(2, 1, 0xAAAA), 0), 60) == [] and dec.boot_id == 0xBBBB
    # the car's own decoder does not follow the ground's Hello
    cdec = StreamDecoder(KEY, boot_id=0xBBBB)
    ground = Encoder(KEY, boot_id=0xBBBB)
    assert len(cdec.feed(ground.encode(Hello(2, 0, 0x1111), 0), 0)) == 1
    assert cdec.boot_id == 0xBBBB
    cdec.rebind(0xCCCC)
    assert cdec.guard.last_ts is None and cdec.boot_id == 0xCCCC


def test_forged_frames_are_rejected_state_unchanged(link):
    enc, dec = link
    good = enc.encode_datagram(Command(77, 9, 0.01, 5.0), 10)
    # another key, with a valid CRC
    expect_reject(dec, Encoder(OTHER, timestamp_base_ms=2_000_000).encode_datagram(Ping(2, 2), 5),
                  "bad_signature")
    # one payload bit changed and the CRC recomputed (what an attacker can do)
    forged = bytearray(good)
    forged[10] ^= 0x01
    expect_reject(dec, recrc(bytes(forged)), "bad_signature")
    # the timestamp pushed forward without re-signing
    t = bytearray(good)
    t[-4 - TRAILER_SIZE] ^= 0x10
    expect_reject(dec, recrc(bytes(t)), "bad_signature")
    # the signature zeroed
    z = bytearray(good)
    z[-4 - SIG_SIZE:-4] = bytes(SIG_SIZE)
    expect_reject(dec, recrc(bytes(z)), "bad_signature")
    assert dec.feed(good, 10)[0].msg == Command(77, 9, 0.01, 5.0)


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
    held = enc.encode_datagram(Command(77, 1, 0.0, 10.0), 30)
    # an attacker holds the frame back; it arrives 2 s later than its timestamp says
    expect_reject(dec, held, "stale", now=30 + 2000)
    fresh = enc.encode_datagram(Command(77, 2, 0.0, 10.0), 2030)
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
