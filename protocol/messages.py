"""Messages between the car and the ground station: frozen dataclasses, one type each.

Every constructor validates its fields and raises :class:`protocol.errors.UsageError` naming
the field when one is out of range, so a message object is always encodable. The decoder builds
messages through the same constructors and counts a frame with an out-of-range field as
``malformed`` with that reason. Fixed-point fields (``Command.curvature``, ``Command.speed``)
are stored already quantized to the wire resolution, so ``decode(encode(m)) == m`` exactly.

Units: time in ms (car time is ms since boot, u32), curvature in 1/cm (+ = left turn), speed in
cm/s (negative = reverse), battery in mV, ADC in raw 10-bit counts (0..1023). The byte layout of
each payload (little-endian) is in ``docs/protocol.md``.
"""

from __future__ import annotations

import enum
import math
import struct
import zlib
from dataclasses import dataclass, fields
from typing import Any, ClassVar

from protocol.errors import UsageError

PROTOCOL_VERSION = 2
"""Value of the version byte of every frame and of ``Hello.protocol_version`` from this code
(a receiver rejects any other version byte as ``malformed``)."""

U8 = 0xFF
U16 = 0xFFFF
U32 = 0xFFFF_FFFF

MAX_ADC = 1023
MAX_SAMPLES = 8
MAX_PERIOD_US = 10_000_000
MAX_CURVATURE = 0.3
"""|curvature| limit in 1/cm (a turning radius of 3.33 cm; the car's own limit is lower)."""
CURVATURE_SCALE = 100_000
"""Wire units of curvature per 1/cm: int16 in units of 1e-5 /cm."""
MAX_SPEED = 100.0
"""|speed| limit in cm/s."""
SPEED_SCALE = 100
"""Wire units of speed per cm/s: int16 in units of 0.01 cm/s."""


class Mode(enum.IntEnum):
    """Operating mode of the car reported in :class:`Status`."""

    IDLE = 0
    DRIVING = 1
    FAILSAFE = 2
    ESTOP = 3


class StatusFlag(enum.IntFlag):
    """Bits of ``Status.flags``; the other bits are reserved and must be 0."""

    COLLISION = 1 << 0
    """The bumper/contact sensor is pressed now."""
    SIGNING = 1 << 1
    """The car has a key and accepts only signed frames."""
    WATCHDOG = 1 << 2
    """The command watchdog tripped (0.5 s without a valid command); cleared by a fresh id."""
    LOW_BATTERY = 1 << 3
    """Battery below the firmware's low threshold."""
    ESTOP = 1 << 4
    """The emergency stop is latched (cleared only by an :class:`Estop` with engage 0)."""


STATUS_FLAGS_MASK = int(StatusFlag.COLLISION | StatusFlag.SIGNING | StatusFlag.WATCHDOG
                        | StatusFlag.LOW_BATTERY | StatusFlag.ESTOP)


def _int(cls: str, name: str, value: Any, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise UsageError(f"{cls}.{name} must be an int, got {type(value).__name__} {value!r}")
    if not lo <= value <= hi:
        raise UsageError(f"{cls}.{name}={value} out of range [{lo}, {hi}]")
    return int(value)


def _fixed(cls: str, name: str, value: Any, limit: float, scale: int) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise UsageError(f"{cls}.{name} must be a number, got {type(value).__name__} {value!r}")
    v = float(value)
    if not math.isfinite(v) or abs(v) > limit * (1 + 1e-12):
        raise UsageError(f"{cls}.{name}={value!r} out of range [-{limit}, {limit}]")
    return round(v * scale) / scale


class Message:
    """Base of every message. Subclasses are frozen dataclasses with class constants:

    ``TYPE`` (the type byte, 1..127), ``SCHEMA`` (the layout description whose CRC gives the
    schema byte), ``FORMAT`` (``struct`` format of the fixed part of the payload).
    """

    __slots__ = ()

    TYPE: ClassVar[int]
    SCHEMA: ClassVar[str]
    FORMAT: ClassVar[struct.Struct]

    def payload(self) -> bytes:
        """The payload bytes of this message (little-endian, see docs/protocol.md)."""
        raise NotImplementedError

    @classmethod
    def from_payload(cls, payload: bytes) -> Message:
        """Parse a payload of the right length (the codec checks it first); raises UsageError
        with the reason if a field is out of range. Same rules as the constructor, checked
        faster: the struct format already bounds the unsigned fields."""
        return cls(*cls.FORMAT.unpack(payload))


_new = object.__new__


def _setters(cls: type) -> tuple[Any, ...]:
    """The slot descriptors' setters of a frozen slotted dataclass, in field order: the fast
    way for the decoder to fill a message it has already validated."""
    return tuple(cls.__dict__[f.name].__set__ for f in fields(cls))


@dataclass(frozen=True, slots=True)
class Hello(Message):
    """First message of each side after (re)boot or connect.

    protocol_version: 1..255; car_id: 0..65535; boot_id: 0..2**32-1, random per boot, so that a
    restart of the car is visible to the ground station even when the sequence number happens
    to continue.
    """

    protocol_version: int
    car_id: int
    boot_id: int

    TYPE: ClassVar[int] = 0x01
    SCHEMA: ClassVar[str] = "Hello u8:protocol_version u16:car_id u32:boot_id"
    FORMAT: ClassVar[struct.Struct] = struct.Struct("<BHI")

    def __post_init__(self) -> None:
        _int("Hello", "protocol_version", self.protocol_version, 1, U8)
        _int("Hello", "car_id", self.car_id, 0, U16)
        _int("Hello", "boot_id", self.boot_id, 0, U32)

    def payload(self) -> bytes:
        return self.FORMAT.pack(self.protocol_version, self.car_id, self.boot_id)

    @classmethod
    def from_payload(cls, payload: bytes) -> Message:
        pv, car, boot = _HELLO.unpack(payload)
        if pv == 0:
            raise UsageError("Hello.protocol_version=0 out of range [1, 255]")
        m = _new(cls)
        a, b, c = _SET_HELLO
        a(m, pv)
        b(m, car)
        c(m, boot)
        return m


@dataclass(frozen=True, slots=True)
class AdcBatch(Message):
    """Floor-sensor readings, car -> ground.

    t0_ms: car time of the first sample (ms since boot, u32); period_us: time between samples
    (1..10_000_000 us); samples: 1..8 raw 10-bit ADC counts (0..1023), sample i taken at
    ``t0_ms + i * period_us / 1000``. The firmware packs 1-3 samples per packet at 30 Hz.
    """

    t0_ms: int
    period_us: int
    samples: tuple[int, ...]

    TYPE: ClassVar[int] = 0x02
    SCHEMA: ClassVar[str] = "AdcBatch u32:t0_ms u32:period_us u8:count u16[count]:samples"
    FORMAT: ClassVar[struct.Struct] = struct.Struct("<IIB")

    def __post_init__(self) -> None:
        _int("AdcBatch", "t0_ms", self.t0_ms, 0, U32)
        _int("AdcBatch", "period_us", self.period_us, 1, MAX_PERIOD_US)
        s = self.samples
        if not isinstance(s, tuple):
            if isinstance(s, list):
                s = tuple(s)
                object.__setattr__(self, "samples", s)
            else:
                raise UsageError(f"AdcBatch.samples must be a tuple of ints, got {type(s).__name__}")
        if not 1 <= len(s) <= MAX_SAMPLES:
            raise UsageError(f"AdcBatch.samples has {len(s)} samples, allowed 1..{MAX_SAMPLES}")
        for i, v in enumerate(s):
            _int("AdcBatch", f"samples[{i}]", v, 0, MAX_ADC)

    def payload(self) -> bytes:
        n = len(self.samples)
        return self.FORMAT.pack(self.t0_ms, self.period_us, n) + struct.pack(f"<{n}H", *self.samples)

    @classmethod
    def from_payload(cls, payload: bytes) -> Message:
        t0, period, n = cls.FORMAT.unpack_from(payload)
        if len(payload) != 9 + 2 * n:
            raise UsageError(f"AdcBatch count={n} needs {9 + 2 * n} payload bytes, "
                             f"got {len(payload)}")
        if not 1 <= period <= MAX_PERIOD_US:
            raise UsageError(f"AdcBatch.period_us={period} out of range [1, {MAX_PERIOD_US}]")
        if not 1 <= n <= MAX_SAMPLES:
            raise UsageError(f"AdcBatch.samples has {n} samples, allowed 1..{MAX_SAMPLES}")
        samples = _SAMPLES[n].unpack_from(payload, 9)
        if max(samples) > MAX_ADC:
            i = next(i for i, v in enumerate(samples) if v > MAX_ADC)
            raise UsageError(f"AdcBatch.samples[{i}]={samples[i]} out of range [0, {MAX_ADC}]")
        m = _new(cls)
        a, b, c = _SET_ADC
        a(m, t0)
        b(m, period)
        c(m, samples)
        return m


@dataclass(frozen=True, slots=True)
class Command(Message):
    """Setpoint, ground -> car.

    session_id: 1..2**32-1, drawn at random once per ground-station start (0 is malformed);
    the car obeys one session at a time (a lease, docs/protocol.md section 7).
    command_id: 0..2**32-1, counted per session, a new (newer, wrapping compare) id for each
    new decision; a repeat of the current id is a keep-alive. curvature: signed, 1/cm,
    + = left turn, |k| <= 0.3, int16 in 1e-5 /cm on the wire; speed: cm/s, negative = reverse,
    |v| <= 100, int16 in 0.01 cm/s on the wire. Both are stored quantized to that resolution.
    """

    session_id: int
    command_id: int
    curvature: float
    speed: float

    TYPE: ClassVar[int] = 0x03
    SCHEMA: ClassVar[str] = ("Command u32:session_id u32:command_id i16:curvature_1e-5_per_cm "
                             "i16:speed_0.01_cm_s")
    FORMAT: ClassVar[struct.Struct] = struct.Struct("<IIhh")

    def __post_init__(self) -> None:
        _int("Command", "session_id", self.session_id, 1, U32)
        _int("Command", "command_id", self.command_id, 0, U32)
        object.__setattr__(self, "curvature",
                           _fixed("Command", "curvature", self.curvature, MAX_CURVATURE,
                                  CURVATURE_SCALE))
        object.__setattr__(self, "speed",
                           _fixed("Command", "speed", self.speed, MAX_SPEED, SPEED_SCALE))

    def payload(self) -> bytes:
        return self.FORMAT.pack(self.session_id, self.command_id,
                                round(self.curvature * CURVATURE_SCALE),
                                round(self.speed * SPEED_SCALE))

    @classmethod
    def from_payload(cls, payload: bytes) -> Message:
        sid, cid, k, v = cls.FORMAT.unpack(payload)
        if sid == 0:
            raise UsageError("Command.session_id=0 out of range [1, 4294967295]")
        if abs(k) > MAX_CURVATURE * CURVATURE_SCALE:
            raise UsageError(f"Command.curvature={k / CURVATURE_SCALE} out of range "
                             f"[-{MAX_CURVATURE}, {MAX_CURVATURE}]")
        if abs(v) > MAX_SPEED * SPEED_SCALE:
            raise UsageError(f"Command.speed={v / SPEED_SCALE} out of range "
                             f"[-{MAX_SPEED}, {MAX_SPEED}]")
        m = _new(cls)
        a, b, c, d = _SET_COMMAND
        a(m, sid)
        b(m, cid)
        c(m, k / CURVATURE_SCALE)
        d(m, v / SPEED_SCALE)
        return m


@dataclass(frozen=True, slots=True)
class Status(Message):
    """Heartbeat, car -> ground, at least 2 Hz.

    mode: :class:`Mode`; flags: :class:`StatusFlag` bits (reserved bits 0); battery_mv:
    0..65535 mV; frames_rx / frames_rejected: valid / rejected frames received since boot
    (u32); last_command_id: id of the last command executed (u32); uptime_ms: ms since boot
    (u32); collisions: number of collisions since boot (u16); session_id: the session that
    owns the car now (u32, 0 = none); commands_refused: commands (and Estop releases) refused
    since boot because another session owned the car (u16, saturates at 65535).
    """

    mode: Mode
    flags: int
    battery_mv: int
    frames_rx: int
    frames_rejected: int
    last_command_id: int
    uptime_ms: int
    collisions: int
    session_id: int = 0
    commands_refused: int = 0

    TYPE: ClassVar[int] = 0x04
    SCHEMA: ClassVar[str] = ("Status u8:mode u8:flags u16:battery_mv u32:frames_rx "
                             "u32:frames_rejected u32:last_command_id u32:uptime_ms u16:collisions "
                             "u32:session_id u16:commands_refused")
    FORMAT: ClassVar[struct.Struct] = struct.Struct("<BBHIIIIHIH")

    def __post_init__(self) -> None:
        m = self.mode
        if isinstance(m, bool) or not isinstance(m, int):
            raise UsageError(f"Status.mode must be a Mode, got {m!r}")
        try:
            object.__setattr__(self, "mode", Mode(m))
        except ValueError:
            raise UsageError(f"Status.mode={int(m)} is not a Mode "
                             f"({', '.join(f'{x.value}={x.name}' for x in Mode)})") from None
        f = _int("Status", "flags", self.flags, 0, U8)
        if f & ~STATUS_FLAGS_MASK:
            raise UsageError(f"Status.flags=0x{f:02x} sets reserved bits "
                             f"0x{f & ~STATUS_FLAGS_MASK:02x}")
        object.__setattr__(self, "flags", f)
        _int("Status", "battery_mv", self.battery_mv, 0, U16)
        _int("Status", "frames_rx", self.frames_rx, 0, U32)
        _int("Status", "frames_rejected", self.frames_rejected, 0, U32)
        _int("Status", "last_command_id", self.last_command_id, 0, U32)
        _int("Status", "uptime_ms", self.uptime_ms, 0, U32)
        _int("Status", "collisions", self.collisions, 0, U16)
        _int("Status", "session_id", self.session_id, 0, U32)
        _int("Status", "commands_refused", self.commands_refused, 0, U16)

    def payload(self) -> bytes:
        return self.FORMAT.pack(int(self.mode), self.flags, self.battery_mv, self.frames_rx,
                                self.frames_rejected, self.last_command_id, self.uptime_ms,
                                self.collisions, self.session_id, self.commands_refused)

    @classmethod
    def from_payload(cls, payload: bytes) -> Message:
        mode, flags, batt, rx, rej, last, up, coll, sid, refused = _STATUS.unpack(payload)
        if mode > _MAX_MODE:
            raise UsageError(f"Status.mode={mode} is not a Mode "
                             f"({', '.join(f'{x.value}={x.name}' for x in Mode)})")
        if flags & ~STATUS_FLAGS_MASK:
            raise UsageError(f"Status.flags=0x{flags:02x} sets reserved bits "
                             f"0x{flags & ~STATUS_FLAGS_MASK:02x}")
        m = _new(cls)
        s0, s1, s2, s3, s4, s5, s6, s7, s8, s9 = _SET_STATUS
        s0(m, _MODES[mode])
        s1(m, flags)
        s2(m, batt)
        s3(m, rx)
        s4(m, rej)
        s5(m, last)
        s6(m, up)
        s7(m, coll)
        s8(m, sid)
        s9(m, refused)
        return m


@dataclass(frozen=True, slots=True)
class _Echo(Message):
    """The layout Ping and Pong share: nonce u32, t_ms u32."""

    nonce: int
    t_ms: int

    FORMAT: ClassVar[struct.Struct] = struct.Struct("<II")

    def __post_init__(self) -> None:
        name = type(self).__name__
        _int(name, "nonce", self.nonce, 0, U32)
        _int(name, "t_ms", self.t_ms, 0, U32)

    def payload(self) -> bytes:
        return self.FORMAT.pack(self.nonce, self.t_ms)

    @classmethod
    def from_payload(cls, payload: bytes) -> Message:
        nonce, t = _ECHO.unpack(payload)
        m = _new(cls)
        a, b = _SET_ECHO
        a(m, nonce)
        b(m, t)
        return m


@dataclass(frozen=True, slots=True)
class Ping(_Echo):
    """Latency probe, ground -> car. nonce: u32 chosen by the sender; t_ms: sender's clock (u32 ms)."""

    TYPE: ClassVar[int] = 0x05
    SCHEMA: ClassVar[str] = "Ping u32:nonce u32:t_ms"


@dataclass(frozen=True, slots=True)
class Pong(_Echo):
    """Answer to :class:`Ping`, car -> ground: the same nonce and t_ms, echoed unchanged."""

    TYPE: ClassVar[int] = 0x06
    SCHEMA: ClassVar[str] = "Pong u32:nonce u32:t_ms"


@dataclass(frozen=True, slots=True)
class Estop(Message):
    """Emergency stop, ground -> car, accepted from any session (a second terminal can stop the
    car). session_id: 1..2**32-1, the sender's session as in :class:`Command` (0 is
    malformed); engage: 1 = latch the stop (speed 0, wheels straight, mode ESTOP, flag ESTOP),
    0 = release it (only the owner may while its lease is held). The latch lives in the car's
    RAM: it survives ground-station restarts, a reboot starts IDLE.
    """

    session_id: int
    engage: int

    TYPE: ClassVar[int] = 0x07
    SCHEMA: ClassVar[str] = "Estop u32:session_id u8:engage"
    FORMAT: ClassVar[struct.Struct] = struct.Struct("<IB")

    def __post_init__(self) -> None:
        _int("Estop", "session_id", self.session_id, 1, U32)
        _int("Estop", "engage", self.engage, 0, 1)

    def payload(self) -> bytes:
        return self.FORMAT.pack(self.session_id, self.engage)

    @classmethod
    def from_payload(cls, payload: bytes) -> Message:
        sid, engage = _ESTOP.unpack(payload)
        if sid == 0:
            raise UsageError("Estop.session_id=0 out of range [1, 4294967295]")
        if engage > 1:
            raise UsageError(f"Estop.engage={engage} out of range [0, 1]")
        m = _new(cls)
        a, b = _SET_ESTOP
        a(m, sid)
        b(m, engage)
        return m


_HELLO = Hello.FORMAT
_ESTOP = Estop.FORMAT
_MAX_MODE = max(Mode)
_STATUS = Status.FORMAT
_ECHO = _Echo.FORMAT
_MODES = tuple(Mode)
_SET_HELLO = _setters(Hello)
_SET_ADC = _setters(AdcBatch)
_SET_COMMAND = _setters(Command)
_SET_STATUS = _setters(Status)
_SET_ECHO = _setters(_Echo)
_SET_ESTOP = _setters(Estop)
_SAMPLES = [struct.Struct(f"<{n}H") for n in range(MAX_SAMPLES + 1)]

MESSAGE_TYPES: tuple[type[Message], ...] = (Hello, AdcBatch, Command, Status, Ping, Pong, Estop)
BY_TYPE: dict[int, type[Message]] = {cls.TYPE: cls for cls in MESSAGE_TYPES}
BY_NAME: dict[str, type[Message]] = {cls.__name__: cls for cls in MESSAGE_TYPES}


def schema_byte(cls: type[Message]) -> int:
    """The CRC seed ("CRC extra") of a message type: low byte of CRC-32 of its SCHEMA text.

    It changes whenever the layout description changes, so a peer built with another layout
    fails the CRC instead of being misread.
    """
    return zlib.crc32(cls.SCHEMA.encode("ascii")) & 0xFF


SCHEMA_BYTES: dict[int, int] = {cls.TYPE: schema_byte(cls) for cls in MESSAGE_TYPES}


def payload_size_ok(cls: type[Message], n: int) -> bool:
    """Whether ``n`` payload bytes can be a payload of ``cls`` (checked before any parse)."""
    if cls is AdcBatch:
        return 11 <= n <= 9 + 2 * MAX_SAMPLES and (n - 9) % 2 == 0
    return n == cls.FORMAT.size


def to_dict(msg: Message) -> dict[str, Any]:
    """``{"type": "Status", field: value, ...}``: JSON-ready (Mode by name, tuples as lists)."""
    out: dict[str, Any] = {"type": type(msg).__name__}
    for f in fields(msg):  # type: ignore[arg-type]
        v = getattr(msg, f.name)
        if isinstance(v, Mode):
            v = v.name
        elif isinstance(v, tuple):
            v = list(v)
        out[f.name] = v
    return out


def from_dict(d: dict[str, Any]) -> Message:
    """Inverse of :func:`to_dict`; keys other than the fields and the frame metadata ``seq``
    and ``timestamp`` are refused (UsageError)."""
    if not isinstance(d, dict):
        raise UsageError(f"a message must be a JSON object, got {type(d).__name__}")
    name = d.get("type")
    cls = BY_NAME.get(name) if isinstance(name, str) else None
    if cls is None:
        raise UsageError(f"unknown message type {name!r} (known: {', '.join(BY_NAME)})")
    names = [f.name for f in fields(cls)]  # type: ignore[arg-type]
    extra = sorted(set(d) - set(names) - {"type", "seq", "timestamp"})
    if extra:
        raise UsageError(f"{name}: unknown field(s) {', '.join(extra)}")
    missing = [n for n in names if n not in d]
    if missing:
        raise UsageError(f"{name}: missing field(s) {', '.join(missing)}")
    kwargs = {n: d[n] for n in names}
    if cls is Status and isinstance(kwargs["mode"], str):
        try:
            kwargs["mode"] = Mode[kwargs["mode"]]
        except KeyError:
            raise UsageError(f"Status.mode={kwargs['mode']!r} is not a Mode") from None
    if cls is AdcBatch and isinstance(kwargs["samples"], list):
        kwargs["samples"] = tuple(kwargs["samples"])
    return cls(**kwargs)


def examples() -> list[Message]:
    """One representative message of each type (used by the CLI, the docs and the tests)."""
    return [
        Hello(protocol_version=PROTOCOL_VERSION, car_id=7, boot_id=0x1234ABCD),
        AdcBatch(t0_ms=123_456, period_us=33_333, samples=(512, 0, 1023)),
        Command(session_id=0x5E55_1D01, command_id=42, curvature=-0.0667, speed=12.5),
        Status(mode=Mode.DRIVING, flags=int(StatusFlag.COLLISION | StatusFlag.SIGNING),
               battery_mv=3712, frames_rx=1000, frames_rejected=3, last_command_id=42,
               uptime_ms=600_000, collisions=1, session_id=0x5E55_1D01, commands_refused=2),
        Ping(nonce=0xDEADBEEF, t_ms=5000),
        Pong(nonce=0xDEADBEEF, t_ms=5000),
        Estop(session_id=0x5E55_1D01, engage=1),
    ]
