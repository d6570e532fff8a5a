"""Structure-aware fuzzing (hypothesis): frames with valid CRCs and arbitrary field values are
accepted exactly when every field is in its documented range and otherwise counted as
malformed with a reason naming the field; no input makes a decoder raise."""

from __future__ import annotations

import struct
import zlib
from typing import Any

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocol.codec import DatagramDecoder, Encoder, StreamDecoder, cobs_encode
from protocol.errors import UsageError
from protocol.messages import (
    SCHEMA_BYTES,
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

FAST = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])

u8 = st.integers(0, 0xFF)
u16 = st.integers(0, 0xFFFF)
u32 = st.integers(0, 0xFFFF_FFFF)
i16 = st.integers(-0x8000, 0x7FFF)


def frame_body(t: int, payload: bytes, seq: int) -> bytes:
    """A frame body built from the documented layout, independently of the encoder."""
    head = struct.pack("<BBH", 2, t, seq) + payload
    return head + zlib.crc32(head + bytes([SCHEMA_BYTES[t]])).to_bytes(4, "little")


@st.composite
def wire_fields(draw: Any) -> tuple[int, bytes, dict[str, Any] | None, str]:
    """(type, payload, expected fields or None if out of range, field named in the reason)."""
    kind = draw(st.sampled_from(["Hello", "AdcBatch", "Command", "Status", "Ping", "Pong",
                                 "Estop"]))
    if kind == "Hello":
        pv, car, boot = draw(u8), draw(u16), draw(u32)
        ok = pv >= 1
        return 1, struct.pack("<BHI", pv, car, boot), (
            dict(protocol_version=pv, car_id=car, boot_id=boot) if ok else None), "protocol_version"
    if kind == "AdcBatch":
        n = draw(st.integers(0, 12))
        t0 = draw(u32)
        period = draw(st.one_of(st.integers(0, 20), st.integers(9_999_990, 10_000_010), u32))
        samples = draw(st.lists(st.one_of(st.integers(0, 1023), u16), min_size=n, max_size=n))
        payload = struct.pack(f"<IIB{n}H", t0, period, n, *samples)
        bad = ("period_us" if not 1 <= period <= 10_000_000 else
               "samples" if not 1 <= n <= 8 or max(samples) > 1023 else "")
        if not 1 <= n <= 8:
            bad = "payload" if n == 0 or n > 8 else bad
        exp = None if bad else dict(t0_ms=t0, period_us=period, samples=tuple(samples))
        return 2, payload, exp, bad
    if kind == "Command":
        sid = draw(st.one_of(st.integers(0, 2), u32))
        cid = draw(u32)
        k = draw(st.one_of(st.integers(-30005, -29995), st.integers(29995, 30005), i16))
        v = draw(st.one_of(st.integers(-10005, -9995), st.integers(9995, 10005), i16))
        bad = ("session_id" if sid == 0 else "curvature" if abs(k) > 30000
               else "speed" if abs(v) > 10000 else "")
        exp = None if bad else dict(session_id=sid, command_id=cid, curvature=k / 1e5,
                                    speed=v / 100)
        return 3, struct.pack("<IIhh", sid, cid, k, v), exp, bad
    if kind == "Status":
        mode = draw(st.one_of(st.integers(0, 4), u8))
        flags = draw(st.one_of(st.integers(0, 31), u8))
        rest = [draw(u16), draw(u32), draw(u32), draw(u32), draw(u32), draw(u16), draw(u32),
                draw(u16)]
        bad = "mode" if mode > 3 else "flags" if flags & ~31 else ""
        names = ["battery_mv", "frames_rx", "frames_rejected", "last_command_id", "uptime_ms",
                 "collisions", "session_id", "commands_refused"]
        exp = None if bad else dict(mode=Mode(mode), flags=flags, **dict(zip(names, rest,
                                                                                  strict=True)))
        return 4, struct.pack("<BBHIIIIHIH", mode, flags, *rest), exp, bad
    if kind == "Estop":
        sid = draw(st.one_of(st.integers(0, 2), u32))
        engage = draw(st.one_of(st.integers(0, 2), u8))
        bad = "session_id" if sid == 0 else "engage" if engage > 1 else ""
        exp = None if bad else dict(session_id=sid, engage=engage)
        return 7, struct.pack("<IB", sid, engage), exp, bad
    nonce, t = draw(u32), draw(u32)
    return (5 if kind == "Ping" else 6), struct.pack("<II", nonce, t), dict(nonce=nonce, t_ms=t), ""


CLASSES: dict[int, type[Message]] = {1: Hello, 2: AdcBatch, 3: Command, 4: Status, 5: Ping,
                                     6: Pong, 7: Estop}


@FAST
@given(wire_fields(), u16)
def test_valid_crc_frames_accepted_iff_fields_in_range(case, seq):
    t, payload, expected, bad = case
    body = frame_body(t, payload, seq)
    for dec, data in ((StreamDecoder(), b"\x00" + cobs_encode(body) + b"\x00"),
                      (DatagramDecoder(), body)):
        got = dec.feed(data, 0)
        if expected is None:
            assert got == [] and dec.stats.malformed == 1, dec.stats
            assert bad in dec.stats.last_reason, (bad, dec.stats.last_reason)
        else:
            assert len(got) == 1 and dec.stats.rejected == 0
            msg = got[0].msg
            assert type(msg) is CLASSES[t] and got[0].seq == seq
            assert msg == CLASSES[t](**expected)
            # a decoded message re-encodes to the same bytes
            assert Encoder(seq=seq).encode_datagram(msg, 0) == body


@FAST
@given(st.binary(max_size=600), st.integers(1, 64))
def test_arbitrary_bytes_never_raise(data, step):
    sdec = StreamDecoder(bytes(32))
    for i in range(0, len(data), step):
        sdec.feed(data[i:i + step], i)
    assert sdec.stats.bytes == len(data)
    ddec = DatagramDecoder()
    ddec.feed(data, 0)
    assert ddec.stats.frames + ddec.stats.rejected == 1


@FAST
@given(st.lists(st.tuples(wire_fields(), st.binary(max_size=40)), min_size=1, max_size=8),
       st.integers(1, 50))
def test_valid_frames_survive_arbitrary_garbage_between_them(items, step):
    stream = bytearray()
    want = []
    for (t, payload, expected, _), garbage in items:
        stream += garbage + b"\x00" + cobs_encode(frame_body(t, payload, 1)) + b"\x00"
        if expected is not None:
            want.append(CLASSES[t](**expected))
    dec = StreamDecoder()
    got = []
    for i in range(0, len(stream), step):
        got += [f.msg for f in dec.feed(bytes(stream[i:i + step]), 0)]
    # garbage may by chance contain a valid frame (no: it would need a CRC match), so exact
    assert got == want


anything = st.one_of(st.integers(-2**40, 2**40), st.floats(allow_nan=True), st.text(max_size=3),
                     st.none(), st.booleans(), st.tuples(st.integers(-5, 1100)),
                     st.lists(st.integers(-5, 1100), max_size=10))


@FAST
@given(st.sampled_from([Hello, AdcBatch, Command, Status, Ping, Pong, Estop]), st.data())
def test_constructors_raise_only_usage_error(cls, data):
    n = {Hello: 3, AdcBatch: 3, Command: 4, Status: 10, Ping: 2, Pong: 2, Estop: 2}[cls]
    args = [data.draw(anything) for _ in range(n)]
    try:
        msg = cls(*args)
    except UsageError as e:
        assert str(e)
        return
    # what the constructor accepts always encodes and decodes back to itself
    (f,) = DatagramDecoder().feed(Encoder().encode_datagram(msg, 0), 0)
    assert f.msg == msg


json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-2**70, 2**70) | st.floats() | st.text(max_size=5),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=5), inner,
                                                                 max_size=4),
    max_leaves=4)


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(["Hello", "AdcBatch", "Command", "Status", "Ping", "Pong", "Estop",
                        "Nope", 3]),
       st.dictionaries(st.sampled_from(["protocol_version", "car_id", "boot_id", "t0_ms",
                                        "period_us", "samples", "command_id", "curvature",
                                        "speed", "mode", "flags", "battery_mv", "frames_rx",
                                        "frames_rejected", "last_command_id", "uptime_ms",
                                        "collisions", "nonce", "t_ms", "seq", "extra",
                                        "session_id", "commands_refused", "engage"]),
                       json_values, max_size=10))
def test_from_dict_raises_only_usage_error(kind, fields):
    from protocol.messages import from_dict

    try:
        msg = from_dict({"type": kind, **fields})
    except UsageError:
        return
    assert DatagramDecoder().feed(Encoder().encode_datagram(msg, 0), 0)[0].msg == msg


@FAST
@given(st.integers(0, 0xFFFF), st.lists(st.integers(0, 3000), min_size=1, max_size=200,
                                        unique=True), st.randoms(use_true_random=False))
def test_lost_and_reordered_counts_match_a_reference(start, offsets, rnd):
    """Frames start+o (mod 2**16, so the wrap is crossed) delivered in a locally shuffled order
    without duplicates, the oldest first: ``lost`` is exactly the number of frames missing
    between the first and the newest, ``reordered`` the frames arriving after a newer one."""
    offsets = sorted(offsets)
    order = offsets[:1]
    rest = offsets[1:]
    for i in range(0, len(rest), 3):
        chunk = rest[i:i + 3]
        rnd.shuffle(chunk)
        order += chunk
    dec = StreamDecoder()
    for o in order:
        dec.feed(Encoder(seq=(start + o) & 0xFFFF).encode(Ping(o, 0), 0), 0)
    missing = (max(order) - order[0] + 1) - len(order)
    reordered = sum(1 for i, o in enumerate(order) if i and o < max(order[:i]))
    assert dec.stats.frames == len(order)
    assert dec.stats.duplicated == 0
    assert dec.stats.reordered == reordered
    assert dec.stats.lost == missing
    assert dec.stats.last_seq == (start + max(order)) & 0xFFFF


KEY = bytes(range(32))


@FAST
@given(wire_fields(), u16, st.integers(1, 2**47), u32)
def test_signed_frames_with_bad_fields_are_malformed_and_change_no_state(case, seq, ts, boot):
    """The same structure-aware frames, correctly signed and bound to the car's boot (Hello to
    0): out-of-range fields are still malformed, and a rejected frame does not advance the
    replay guard; bound to another boot, a frame other than Hello fails its signature."""
    import hashlib
    import hmac

    t, payload, expected, bad = case
    binding = 0 if t == 1 else boot
    head = struct.pack("<BBH", 2, t | 0x80, seq) + payload + ts.to_bytes(6, "little")
    head += hmac.new(KEY, binding.to_bytes(4, "little") + head, hashlib.sha256).digest()[:8]
    body = head + zlib.crc32(head + bytes([SCHEMA_BYTES[t]])).to_bytes(4, "little")
    if t != 1:
        other = DatagramDecoder(KEY, max_age_ms=None, boot_id=boot ^ 0x8000_0001)
        assert other.feed(body, 0) == [] and other.stats.bad_signature == 1
    dec = DatagramDecoder(KEY, max_age_ms=None, boot_id=boot)
    got = dec.feed(body, 0)
    if expected is None:
        assert got == [] and dec.stats.malformed == 1 and bad in dec.stats.last_reason
        assert dec.guard.last_ts is None
    else:
        assert len(got) == 1 and got[0].timestamp == ts and got[0].signed
        assert got[0].msg == CLASSES[t](**expected)
        assert dec.guard.last_ts == ts
        assert dec.feed(body, 0) == [] and dec.stats.replayed == 1
