"""docs/protocol.md's golden vectors and schema table match the code, both ways."""

from __future__ import annotations

import json
import re
import zlib
from pathlib import Path

import pytest

from protocol.codec import DatagramDecoder, Encoder, StreamDecoder
from protocol.messages import BY_TYPE, MESSAGE_TYPES, SCHEMA_BYTES, from_dict

DOC = Path(__file__).resolve().parents[2] / "docs" / "protocol.md"


def golden_vectors() -> list[tuple[bytes | None, dict[str, object], bytes, bytes]]:
    text = DOC.read_text()
    out = []
    for m in re.finditer(r"```golden(?: key=([0-9a-f]{64}))?\n(.*?)```", text, re.S):
        key = bytes.fromhex(m.group(1)) if m.group(1) else None
        lines = [ln for ln in m.group(2).splitlines() if ln.strip()]
        assert len(lines) % 3 == 0, "each vector is 3 lines: json, body, stream"
        for i in range(0, len(lines), 3):
            d = json.loads(lines[i])
            assert lines[i + 1].startswith("body: ") and lines[i + 2].startswith("stream: ")
            out.append((key, d, bytes.fromhex(lines[i + 1][6:]), bytes.fromhex(lines[i + 2][8:])))
    return out


VECTORS = golden_vectors()


def test_every_message_type_has_unsigned_and_some_signed_vectors():
    assert {d["type"] for k, d, *_ in VECTORS if k is None} == {c.__name__ for c in MESSAGE_TYPES}
    assert any(k is not None for k, *_ in VECTORS)


@pytest.mark.parametrize("key, d, body, stream", VECTORS,
                         ids=[f"{v[1]['type']}-{'signed' if v[0] else 'plain'}" for v in VECTORS])
def test_golden_vector(key, d, body, stream):
    msg = from_dict(d)
    ts = int(d.get("timestamp", 0))
    seq = int(d["seq"])
    assert Encoder(key, seq=seq).encode_datagram(msg, ts) == body
    assert Encoder(key, seq=seq).encode(msg, ts) == stream
    (f,) = StreamDecoder(key).feed(stream, ts)
    assert f.msg == msg and f.seq == seq and f.raw == stream
    (g,) = DatagramDecoder(key).feed(body, ts)
    assert g.msg == msg and g.timestamp == (ts if key else None)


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
