"""docs/protocol.md's golden vectors in C (under ASan+UBSan): the C encoder builds every
vector's body and stream frame byte for byte from the message's fields, and the C stream
decoder gives back the fields, the sequence number and the signing timestamp; a signed vector
verified with another boot binding is rejected (bad_signature, except Hello: always bound to 0)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from protocol.messages import BY_NAME, Mode
from tests.firmware.conftest import run_driver
from tests.protocol.test_docs import golden_blocks

REJECT_BAD_SIGNATURE = 4   # enum fw_reject in firmware/frame.h


def wire_fields(d: dict[str, Any]) -> list[int]:
    """The payload's fields in wire units and payload order, from the vector's JSON."""
    t = d["type"]
    if t == "Hello":
        return [d["protocol_version"], d["car_id"], d["boot_id"]]
    if t == "AdcBatch":
        return [d["t0_ms"], d["period_us"], len(d["samples"]), *d["samples"]]
    if t == "Command":
        return [d["session_id"], d["command_id"], round(d["curvature"] * 100_000),
                round(d["speed"] * 100)]
    if t == "Status":
        return [int(Mode[d["mode"]]), d["flags"], d["battery_mv"], d["frames_rx"],
                d["frames_rejected"], d["last_command_id"], d["uptime_ms"], d["collisions"],
                d["session_id"], d["commands_refused"]]
    if t in ("Ping", "Pong"):
        return [d["nonce"], d["t_ms"]]
    assert t == "Estop"
    return [d["session_id"], d["engage"]]


def test_golden_vectors_in_c(fwtest: Path) -> None:
    blocks = golden_blocks()
    assert len(blocks) >= 9
    lines = []
    for key, boot, d, _body, stream in blocks:
        k = key.hex() if key else "-"
        f = " ".join(map(str, wire_fields(d)))
        lines.append(f"E {k} {boot} {d['seq']} {d.get('timestamp', 0)} "
                     f"{BY_NAME[str(d['type'])].TYPE} {f}")
        lines.append(f"D {k} {boot} {stream.hex()}")
        if key is not None:
            lines.append(f"D {k} {boot ^ 1} {stream.hex()}")
    r = run_driver(fwtest, ["vec"], "\n".join(lines) + "\n")
    assert r.returncode == 0, r.stderr
    out = iter(r.stdout.splitlines())
    for key, _boot, d, body, stream in blocks:
        assert next(out) == f"{body.hex()} {stream.hex()}", d
        ok = next(out).split()
        assert ok[0] == "OK", (d, ok)
        assert list(map(int, ok[1:])) == [BY_NAME[str(d["type"])].TYPE, d["seq"],
                                          d.get("timestamp", 0) if key else 0,
                                          *wire_fields(d)]
        if key is not None:
            other = next(out).split()
            if d["type"] == "Hello":
                assert other[0] == "OK", d
            else:
                assert other == ["REJECT", str(REJECT_BAD_SIGNATURE)], (d, other)
