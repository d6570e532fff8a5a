"""The car's firmware, written as it would be on the micro-controller.

Events in (radio bytes, ``tick(now_ms)`` from the timer), frames out; no threads, no clock, no
allocation-heavy structures: a port to C is a transliteration. The hardware is reached through
a small HAL (:class:`Hal`): read the ADC, set the drive (speed and curvature), read the
collision switch and the battery.

Behaviour (see docs/emulator.md):

- At boot: mode IDLE, a ``Hello`` at once and again every ``hello_period_ms`` until the first
  valid frame from the ground station arrives.
- ADC sampled at ``adc_rate_hz`` (30 Hz) on the timer; ``batch_size`` (1-3) samples per
  ``AdcBatch``; sample k of this boot is taken at ms ``ceil(k * 1000 / rate)`` and reported at
  ``t0_ms + i * period_us / 1000``.
- ``Status`` every ``status_period_ms`` (>= 2 Hz) and at once on a mode change or a new
  collision.
- ``Ping`` -> ``Pong`` with the same nonce and t_ms; a ``Hello`` from the ground station (it
  connected or restarted) -> our ``Hello`` at once.
- ``Command``: executed within the car's limits (|curvature| <= 1 / min turning radius,
  |speed| <= max speed). In IDLE and FAILSAFE only a command whose id differs from the last
  executed one starts driving; in DRIVING any valid command (a repeat included) is executed and
  feeds the watchdog.
- Watchdog: in DRIVING, ``watchdog_ms`` without a valid command -> FAILSAFE: speed 0, wheels
  straight, ``StatusFlag.WATCHDOG`` set, Status sent at once.
- Signing: with a key, only valid signed frames are accepted (the codec enforces it and counts
  rejections, reported as ``frames_rejected``), and every frame sent is signed.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

from protocol.codec import DatagramDecoder, Encoder, StreamDecoder
from protocol.link import LinkStats
from protocol.messages import (
    PROTOCOL_VERSION,
    AdcBatch,
    Command,
    Hello,
    Message,
    Mode,
    Ping,
    Pong,
    Status,
    StatusFlag,
)

LOW_BATTERY_MV = 3500


@dataclass(frozen=True)
class FirmwareSettings:
    car_id: int = 1
    adc_rate_hz: float = 30.0
    batch_size: int = 3               # samples per AdcBatch, 1..3
    status_period_ms: int = 200       # 5 Hz heartbeat
    watchdog_ms: int = 500
    hello_period_ms: int = 1000
    min_turning_radius: float = 15.0  # cm
    max_speed: float = 15.0           # cm/s

    def __post_init__(self) -> None:
        if not 1 <= self.batch_size <= 3:
            raise ValueError(f"batch_size must be 1..3, got {self.batch_size}")
        if not 0 < self.adc_rate_hz <= 1000:
            raise ValueError(f"adc_rate_hz must be in (0, 1000], got {self.adc_rate_hz}")
        if not 0 < self.status_period_ms <= 500:
            raise ValueError("status_period_ms must be in (0, 500] (heartbeat >= 2 Hz)")
        if self.watchdog_ms <= 0:
            raise ValueError("watchdog_ms must be > 0")


class Hal(Protocol):
    """What the firmware can reach of the hardware."""

    def read_adc(self, now_ms: int) -> int: ...

    def set_drive(self, speed: float, curvature: float) -> None: ...

    def collision_count(self) -> int: ...

    def in_contact(self) -> bool: ...

    def battery_mv(self) -> int: ...


@dataclass(frozen=True)
class OutFrame:
    """One frame the firmware hands to the radio: its bytes, message and sequence number."""

    data: bytes
    msg: Message
    seq: int


@dataclass(frozen=True)
class Executed:
    """A command as executed (after saturation), for the truth log."""

    t_ms: int
    command_id: int
    curvature_req: float
    speed_req: float
    curvature: float
    speed: float


@dataclass
class Firmware:
    settings: FirmwareSettings
    hal: Hal
    boot_id: int
    key: bytes | None = None
    datagram: bool = False
    timestamp_base_ms: int = 0
    boot_ms: int = 0                  # HAL time at boot; car time is now - boot_ms
    mode: Mode = field(init=False, default=Mode.IDLE)
    last_command_id: int = field(init=False, default=0)
    out: list[OutFrame] = field(init=False, default_factory=list)
    executed: list[Executed] = field(init=False, default_factory=list)
    mode_changes: list[tuple[int, Mode, str]] = field(init=False, default_factory=list)

    def __post_init__(self) -> None:
        self._enc = Encoder(self.key, timestamp_base_ms=self.timestamp_base_ms)
        self._dec: StreamDecoder | DatagramDecoder = (
            DatagramDecoder(self.key) if self.datagram else StreamDecoder(self.key))
        self._have_command = False
        self._last_cmd_ms = 0
        self._contact = False             # a valid frame from the ground arrived
        self._next_hello = 0
        self._next_status = 0
        self._k = 0                       # index of the next ADC sample
        self._batch: list[int] = []
        self._batch_t0 = 0
        self._collisions_seen = 0
        self._booted = False
        self._speed = 0.0
        self._curv = 0.0

    # --------------------------------------------------------------------- helpers
    def _uptime(self, now_ms: int) -> int:
        return max(0, now_ms - self.boot_ms) & 0xFFFF_FFFF

    def _send(self, msg: Message, now_ms: int) -> None:
        seq = self._enc.seq
        t = self._uptime(now_ms)
        data = self._enc.encode_datagram(msg, t) if self.datagram else self._enc.encode(msg, t)
        self.out.append(OutFrame(data, msg, seq))

    def _status(self, now_ms: int) -> Status:
        flags = 0
        if self.hal.in_contact():
            flags |= StatusFlag.COLLISION
        if self.key is not None:
            flags |= StatusFlag.SIGNING
        if self.mode == Mode.FAILSAFE:
            flags |= StatusFlag.WATCHDOG
        mv = max(0, min(0xFFFF, self.hal.battery_mv()))
        if mv < LOW_BATTERY_MV:
            flags |= StatusFlag.LOW_BATTERY
        st = self._dec.stats
        return Status(mode=self.mode, flags=int(flags), battery_mv=mv,
                      frames_rx=st.frames & 0xFFFF_FFFF,
                      frames_rejected=st.rejected & 0xFFFF_FFFF,
                      last_command_id=self.last_command_id, uptime_ms=self._uptime(now_ms),
                      collisions=min(0xFFFF, self.hal.collision_count()))

    def _send_status(self, now_ms: int) -> None:
        self._send(self._status(now_ms), now_ms)
        self._next_status = now_ms + self.settings.status_period_ms

    def _set_mode(self, mode: Mode, now_ms: int, why: str) -> None:
        if mode != self.mode:
            self.mode = mode
            self.mode_changes.append((now_ms, mode, why))
            self._send_status(now_ms)

    def _drive(self, speed: float, curvature: float) -> None:
        self._speed, self._curv = speed, curvature
        self.hal.set_drive(speed, curvature)

    def _sample_ms(self, k: int) -> int:
        # ceil(k * 1000 / rate) in integers where possible
        return self.boot_ms + -(-k * 1000 * 1000 // round(self.settings.adc_rate_hz * 1000))

    @property
    def stats(self) -> LinkStats:
        """The receiving link's statistics (``protocol.link.LinkStats``)."""
        return self._dec.stats

    @property
    def collisions_seen(self) -> int:
        """The collision count last reported (a new one sends a Status at the next tick)."""
        return self._collisions_seen

    @property
    def drive(self) -> tuple[float, float]:
        """The drive setpoint now: (speed cm/s, curvature 1/cm)."""
        return (self._speed, self._curv)

    # ------------------------------------------------------------------------ events
    def receive(self, data: bytes, now_ms: int) -> None:
        """Radio bytes (a chunk of the stream, or one datagram) arrived at ``now_ms``."""
        self._boot(now_ms)
        for fr in self._dec.feed(data, self._uptime(now_ms)):
            self._contact = True
            msg = fr.msg
            if isinstance(msg, Command):
                self._on_command(msg, now_ms)
            elif isinstance(msg, Ping):
                self._send(Pong(msg.nonce, msg.t_ms), now_ms)
            elif isinstance(msg, Hello):      # the ground (re)connected: introduce ourselves
                self._send(Hello(PROTOCOL_VERSION, self.settings.car_id, self.boot_id), now_ms)

    def _on_command(self, c: Command, now_ms: int) -> None:
        if self.mode != Mode.DRIVING and self._have_command and \
                c.command_id == self.last_command_id:
            return        # stale: after a failsafe only a fresh id drives again
        s = self.settings
        kmax = 1.0 / s.min_turning_radius
        speed = max(-s.max_speed, min(s.max_speed, c.speed))
        curv = max(-kmax, min(kmax, c.curvature))
        self._have_command = True
        self.last_command_id = c.command_id
        self._last_cmd_ms = now_ms
        self._drive(speed, curv)
        self.executed.append(Executed(now_ms, c.command_id, c.curvature, c.speed, curv, speed))
        self._set_mode(Mode.DRIVING, now_ms, f"command {c.command_id}")

    def _boot(self, now_ms: int) -> None:
        if self._booted:
            return
        self._booted = True
        self._drive(0.0, 0.0)
        self._send(Hello(PROTOCOL_VERSION, self.settings.car_id, self.boot_id), now_ms)
        self._next_hello = now_ms + self.settings.hello_period_ms
        self._send_status(now_ms)

    def tick(self, now_ms: int) -> None:
        """The timer: run everything due at ``now_ms`` (call it at least every ms that
        :meth:`next_deadline_ms` names; calling it more often is harmless)."""
        s = self.settings
        self._boot(now_ms)
        if not self._contact and now_ms >= self._next_hello:
            self._send(Hello(PROTOCOL_VERSION, s.car_id, self.boot_id), now_ms)
            self._next_hello = now_ms + s.hello_period_ms
        if self.mode == Mode.DRIVING and now_ms - self._last_cmd_ms >= s.watchdog_ms:
            self._drive(0.0, 0.0)
            self._set_mode(Mode.FAILSAFE, now_ms, "watchdog")
        period_us = round(1_000_000 / s.adc_rate_hz)
        while self._sample_ms(self._k) <= now_ms:
            t = self._sample_ms(self._k)
            if not self._batch:
                self._batch_t0 = self._uptime(t)
            self._batch.append(max(0, min(1023, self.hal.read_adc(t))))
            self._k += 1
            if len(self._batch) >= s.batch_size:
                self._send(AdcBatch(self._batch_t0, period_us, tuple(self._batch)), now_ms)
                self._batch = []
        n = self.hal.collision_count()
        if n != self._collisions_seen:
            self._collisions_seen = n
            self._send_status(now_ms)
        if now_ms >= self._next_status:
            self._send_status(now_ms)

    def next_deadline_ms(self) -> int:
        """The next ms at which :meth:`tick` has something to do (absent new radio bytes)."""
        s = self.settings
        if not self._booted:
            return self.boot_ms
        d = min(self._next_status, self._sample_ms(self._k))
        if not self._contact:
            d = min(d, self._next_hello)
        if self.mode == Mode.DRIVING:
            d = min(d, self._last_cmd_ms + s.watchdog_ms)
        return d

    def take_output(self) -> list[OutFrame]:
        """The frames produced since the last call, in order."""
        out, self.out = self.out, []
        return out
