"""Message constructors validate every field; dict/JSON form round-trips."""

from __future__ import annotations

import math

import pytest

from protocol.errors import UsageError
from protocol.messages import (
    BY_TYPE,
    MESSAGE_TYPES,
    SCHEMA_BYTES,
    AdcBatch,
    Command,
    Estop,
    Hello,
    Mode,
    Ping,
    Pong,
    Status,
    StatusFlag,
    examples,
    from_dict,
    to_dict,
)


def status(**kw: object) -> Status:
    base: dict[str, object] = dict(mode=Mode.IDLE, flags=0, battery_mv=3700, frames_rx=0,
                                   frames_rejected=0, last_command_id=0, uptime_ms=0,
                                   collisions=0)
    base.update(kw)
    return Status(**base)  # type: ignore[arg-type]


@pytest.mark.parametrize("make, field", [
    (lambda: Hello(0, 1, 2), "protocol_version"),
    (lambda: Hello(256, 1, 2), "protocol_version"),
    (lambda: Hello(1, -1, 2), "car_id"),
    (lambda: Hello(1, 1, 2**32), "boot_id"),
    (lambda: Hello(1, 1.0, 2), "car_id"),  # type: ignore[arg-type]
    (lambda: AdcBatch(0, 33333, ()), "samples"),
    (lambda: AdcBatch(0, 33333, tuple(range(9))), "samples"),
    (lambda: AdcBatch(0, 33333, (1024,)), "samples[0]"),
    (lambda: AdcBatch(0, 33333, (5, -1)), "samples[1]"),
    (lambda: AdcBatch(0, 0, (5,)), "period_us"),
    (lambda: AdcBatch(-1, 1, (5,)), "t0_ms"),
    (lambda: AdcBatch(0, 1, "ab"), "samples"),  # type: ignore[arg-type]
    (lambda: Command(5, 1, 0.31, 0.0), "curvature"),
    (lambda: Command(5, 1, -0.31, 0.0), "curvature"),
    (lambda: Command(5, 1, math.nan, 0.0), "curvature"),
    (lambda: Command(5, 1, 0.0, 100.5), "speed"),
    (lambda: Command(5, 1, 0.0, -math.inf), "speed"),
    (lambda: Command(5, -1, 0.0, 0.0), "command_id"),
    (lambda: Command(5, 1, "0", 0.0), "curvature"),  # type: ignore[arg-type]
    (lambda: Command(0, 1, 0.0, 0.0), "session_id"),
    (lambda: Command(2**32, 1, 0.0, 0.0), "session_id"),
    (lambda: status(mode=4), "mode"),
    (lambda: status(flags=0x20), "flags"),
    (lambda: status(session_id=-1), "session_id"),
    (lambda: status(commands_refused=65536), "commands_refused"),
    (lambda: Estop(0, 1), "session_id"),
    (lambda: Estop(1, 2), "engage"),
    (lambda: Estop(1, True), "engage"),
    (lambda: status(flags=256), "flags"),
    (lambda: status(battery_mv=70000), "battery_mv"),
    (lambda: status(collisions=-1), "collisions"),
    (lambda: status(uptime_ms=True), "uptime_ms"),
    (lambda: Ping(2**32, 0), "nonce"),
    (lambda: Pong(0, -5), "t_ms"),
])
def test_out_of_range_fields_raise_usage_error_naming_the_field(make, field):
    with pytest.raises(UsageError) as e:
        make()
    assert field in str(e.value)


def test_fixed_point_fields_are_quantized_to_wire_resolution():
    c = Command(3, 7, 0.0123456, -12.3456)
    assert c.curvature == 0.01235 and c.speed == -12.35
    assert Command(3, 7, c.curvature, c.speed) == c
    assert Command(3, 1, 0.3, -100).curvature == 0.3  # limits are inclusive


def test_status_mode_is_stored_as_mode_and_flags_documented():
    s = status(mode=1, flags=int(StatusFlag.COLLISION | StatusFlag.WATCHDOG))
    assert s.mode is Mode.DRIVING
    assert StatusFlag.WATCHDOG in StatusFlag(s.flags)
    assert [int(f) for f in StatusFlag] == [1, 2, 4, 8, 16]
    assert status(mode=3).mode is Mode.ESTOP


def test_messages_are_frozen():
    h = Hello(1, 2, 3)
    with pytest.raises(AttributeError):
        h.car_id = 5  # type: ignore[misc]


def test_type_bytes_and_schema_bytes_are_unique():
    assert len(BY_TYPE) == len(MESSAGE_TYPES) == 7 and Estop.TYPE == 0x07
    assert all(1 <= t < 0x80 for t in BY_TYPE)
    assert len(set(SCHEMA_BYTES.values())) == len(SCHEMA_BYTES)


@pytest.mark.parametrize("msg", examples(), ids=lambda m: type(m).__name__)
def test_dict_round_trip(msg):
    d = to_dict(msg)
    assert d["type"] == type(msg).__name__
    assert from_dict(d) == msg
    assert from_dict({**d, "seq": 5}) == msg


@pytest.mark.parametrize("d, words", [
    ({"type": "Nope"}, "unknown message type"),
    ({"type": "Ping", "nonce": 1}, "missing field(s) t_ms"),
    ({"type": "Ping", "nonce": 1, "t_ms": 2, "x": 3}, "unknown field(s) x"),
    ({"type": "Status", **{k: 0 for k in ("flags", "battery_mv", "frames_rx", "frames_rejected",
                                          "last_command_id", "uptime_ms", "collisions",
                                          "session_id", "commands_refused")},
      "mode": "FLYING"}, "not a Mode"),
    ([1, 2], "JSON object"),
])
def test_from_dict_rejects_bad_input_with_reason(d, words):
    with pytest.raises(UsageError) as e:
        from_dict(d)
    assert words in str(e.value)
