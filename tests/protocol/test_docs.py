"""docs/protocol.md's golden vectors and schema table match the code, both ways."""

from __future__ import annotations

import hashlib
import hmac
import json
import re
import zlib
from pathlib import Path

import pytest

from protocol.codec import DatagramDecoder, Encoder, StreamDecoder
from protocol.messages import BY_TYPE, MESSAGE_TYPES, SCHEMA_BYTES, from_dict

DOC = Path(__file__).resolve().parents[2] / "docs" / "protocol.md"


def golden_blocks() -> list[tuple[bytes | None, int, dict[str, object], bytes, bytes]]:
    """(key, boot binding, message dict, body, stream) of every vector in the doc."""
    text = DOC.read_text()
    out = []
    for m in re.finditer(r"```golden(?: key=([0-9a-f]{64}) boot=([0-9a-f]{8}))?\n(.*?)```",
                         text, re.S):
        key = bytes.fromhex(m.group(1)) if m.group(1) else None
        boot = int(m.group(2), 16) if m.group(2) else 0
        lines = [ln for ln in m.group(3).splitlines() if ln.strip()]
        assert len(lines) % 3 == 0, "each vector is 3 lines: json, body, stream"
        for i in range(0, len(lines), 3):
            d = json.loads(lines[i])
            assert lines[i + 1].startswith("body: ") and lines[i + 2].startswith("stream: ")
            out.append((key, boot, d, bytes.fromhex(lines[i + 1][6:]),
                        bytes.fromhex(lines[i + 2][8:])))
    return out


def golden_vectors() -> list[tuple[bytes | None, dict[str, object], bytes, bytes]]:
    """(key, message dict, body, stream) of every vector (the C reference test uses them)."""
    return [(k, d, body, stream) for k, _, d, body, stream in golden_blocks()]


BLOCKS = golden_blocks()
VECTORS = golden_vectors()


def test_every_message_type_has_unsigned_and_some_signed_vectors():
    assert {d["type"] for k, d, *_ in VECTORS if k is None} == {c.__name__ for c in MESSAGE_TYPES}
    signed = {d["type"] for k, d, *_ in VECTORS if k is not None}
    assert {"Hello", "Command", "Status", "Estop"} <= signed
    assert all(b != 0 for k, b, *_ in BLOCKS if k is not None)
    assert all(body[0] == 2 for *_, body, _ in BLOCKS)


@pytest.mark.parametrize("key, boot, d, body, stream", BLOCKS,
                         ids=[f"{v[2]['type']}-{'signed' if v[0] else 'plain'}" for v in BLOCKS])
def test_golden_vector(key, boot, d, body, stream):
    msg = from_dict(d)
    ts = int(d.get("timestamp", 0))
    seq = int(d["seq"])
    assert Encoder(key, seq=seq, boot_id=boot).encode_datagram(msg, ts) == body
    assert Encoder(key, seq=seq, boot_id=boot).encode(msg, ts) == stream
    (f,) = StreamDecoder(key, boot_id=boot).feed(stream, ts)
    assert f.msg == msg and f.seq == seq and f.raw == stream
    (g,) = DatagramDecoder(key, boot_id=boot).feed(body, ts)
    assert g.msg == msg and g.timestamp == (ts if key else None)


@pytest.mark.parametrize("key, boot, d, body, stream", [v for v in BLOCKS if v[0] is not None],
                         ids=[str(v[2]["type"]) for v in BLOCKS if v[0] is not None])
def test_signed_vector_is_bound_to_the_boot(key, boot, d, body, stream):
    """Recomputed with hmac from the body bytes (independently of protocol.signing): the
    binding is the boot_id u32 LE, 0 for Hello; with another binding the frame is rejected."""
    binding = 0 if d["type"] == "Hello" else boot
    signed_part, sig = body[:-12], body[-12:-4]
    mac = hmac.new(key, binding.to_bytes(4, "little") + signed_part, hashlib.sha256).digest()
    assert mac[:8] == sig
    ts = int(str(d["timestamp"]))
    other = DatagramDecoder(key, boot_id=boot ^ 1)
    if d["type"] == "Hello":
        assert len(other.feed(body, ts)) == 1        # Hello: binding 0 whatever the boot
    else:
        assert other.feed(body, ts) == [] and other.stats.bad_signature == 1


def test_schema_table_matches_the_code():
    text = DOC.read_text()
    rows = re.findall(r"^\| `0x([0-9a-f]{2})` \| (\w+) \| `([^`]+)` \| `0x([0-9a-f]{2})` \|$",
                      text, re.M)
    assert len(rows) == len(MESSAGE_TYPES)
    for t, name, schema, byte in rows:
        cls = BY_TYPE[int(t, 16)]
        assert cls.__name__ == name and schema == cls.SCHEMA
        assert SCHEMA_BYTES[cls.TYPE] == int(byte, 16) == zlib.crc32(schema.encode()) & 0xFF


def test_crc_check_value_quoted_in_the_doc():
    assert "0xCBF43926" in DOC.read_text()
    assert zlib.crc32(b"123456789") == 0xCBF43926
