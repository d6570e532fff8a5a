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
- The command state machine of protocol version 2 (docs/protocol.md section 7, the text this
  code implements line by line; the C firmware is tested against it):

  * Session lease (``lease_ms``, 2000): a Command or Estop release whose session is not the
    owner's while the owner's last accepted command is younger than the lease is refused:
    ``commands_refused`` + 1, a Status at once, nothing else changes. Otherwise (no owner, or
    the lease expired) another session becomes the owner and its command is fresh whatever its
    id; the owner's own commands always follow the fresh-id rule, lease expired or not.
  * Fresh-id rule in the owner's session, wrapping compare ``newer(a, b) = (int32)(a - b) > 0``:
    IDLE / DRIVING: newer -> new setpoint (clamped to |curvature| <= 1 / min turning radius,
    |speed| <= max speed; speed 0 -> IDLE), same id -> keep-alive (feeds the watchdog),
    older -> ignored (no watchdog feed, no lease refresh). FAILSAFE: only a newer id drives;
    the same id keeps it stopped (and refreshes the lease), an older one is ignored.
  * Watchdog: in DRIVING, ``watchdog_ms`` without an accepted command -> FAILSAFE: speed 0,
    curvature 0 applied in the same tick, ``StatusFlag.WATCHDOG``, a Status at once.
  * E-stop latch: an Estop engage from any session latches (speed 0 at once, mode ESTOP, flag
    ESTOP, a Status at once); while latched the owner's Commands refresh its lease and change
    nothing else; a release (the owner's, or anyone's once the lease expired) -> IDLE and a
    Status at once; the car drives again on a newer id of the owner, or on the first command
    of a session that became the owner without driving (while latched or by its release).
    RAM state: a reboot starts IDLE with no owner.
- Signing: with a key, only valid signed frames are accepted (the codec enforces it and counts
  rejections, reported as ``frames_rejected``), and every frame sent is signed. Signatures are
  bound to this boot's ``boot_id`` both ways (Hello to 0): a frame signed in another boot of
  the car fails its signature, so nothing recorded before a reboot can move the car after it.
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
    Estop,
    Hello,
    Message,
    Mode,
    Ping,
    Pong,
    Status,
    StatusFlag,
)

LOW_BATTERY_MV = 3500
U32 = 0xFFFF_FFFF


def newer(a: int, b: int) -> bool:
    """Command id ``a`` is newer than ``b`` on the u32 circle: ``(int32_t)(a - b) > 0``."""
    d = (a - b) & U32
    return 0 < d < 0x8000_0000


@dataclass(frozen=True)
class FirmwareSettings:
    car_id: int = 1
    adc_rate_hz: float = 30.0
    batch_size: int = 3               # samples per AdcBatch, 1..3
    status_period_ms: int = 200       # 5 Hz heartbeat
    watchdog_ms: int = 500
    lease_ms: int = 2000              # session lease (one ground station at a time)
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
        if self.lease_ms <= 0:
            raise ValueError("lease_ms must be > 0")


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
    session_id: int = 0


@dataclass(frozen=True)
class Refused:
    """A Command (``command_id``) or an Estop release (``command_id`` None) refused because
    another session held the lease, for the truth log."""

    t_ms: int
    session_id: int
    owner: int
    command_id: int | None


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
    owner: int = field(init=False, default=0)            # owning session, 0 = none
    estop: bool = field(init=False, default=False)       # the emergency stop is latched
    commands_refused: int = field(init=False, default=0)
    out: list[OutFrame] = field(init=False, default_factory=list)
    executed: list[Executed] = field(init=False, default_factory=list)
    refused: list[Refused] = field(init=False, default_factory=list)
    mode_changes: list[tuple[int, Mode, str]] = field(init=False, default_factory=list)

    def __post_init__(self) -> None:
        # signatures bound to this boot both ways (the codec binds Hello to 0)
        self._enc = Encoder(self.key, timestamp_base_ms=self.timestamp_base_ms,
                            boot_id=self.boot_id)
        self._dec: StreamDecoder | DatagramDecoder = (
            DatagramDecoder(self.key, boot_id=self.boot_id) if self.datagram
            else StreamDecoder(self.key, boot_id=self.boot_id))
        self._owner_ms = 0                # time of the owner's last accepted command
        self._fresh_next = False          # the owner's next command is fresh whatever its id
        self._tripped = False             # the watchdog tripped (WATCHDOG flag)
        self._last_cmd_ms = 0             # the watchdog's last feed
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
        if self._tripped:
            flags |= StatusFlag.WATCHDOG
        if self.estop:
            flags |= StatusFlag.ESTOP
        mv = max(0, min(0xFFFF, self.hal.battery_mv()))
        if mv < LOW_BATTERY_MV:
            flags |= StatusFlag.LOW_BATTERY
        st = self._dec.stats
        return Status(mode=self.mode, flags=int(flags), battery_mv=mv,
                      frames_rx=st.frames & 0xFFFF_FFFF,
                      frames_rejected=st.rejected & 0xFFFF_FFFF,
                      last_command_id=self.last_command_id, uptime_ms=self._uptime(now_ms),
                      collisions=min(0xFFFF, self.hal.collision_count()),
                      session_id=self.owner if self._lease_held(now_ms) else 0,
                      commands_refused=self.commands_refused)

    def _send_status(self, now_ms: int) -> None:
        self._send(self._status(now_ms), now_ms)
        self._next_status = now_ms + self.settings.status_period_ms

    def _set_mode(self, mode: Mode, now_ms: int, why: str) -> None:
        if mode != self.mode:
            self.mode = mode
            self.mode_changes.append((now_ms, mode, why))
            self._send_status(now_ms)

    def _lease_held(self, now_ms: int) -> bool:
        return self.owner != 0 and now_ms - self._owner_ms < self.settings.lease_ms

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
            elif isinstance(msg, Estop):
                self._on_estop(msg, now_ms)
            elif isinstance(msg, Ping):
                self._send(Pong(msg.nonce, msg.t_ms), now_ms)
            elif isinstance(msg, Hello):      # the ground (re)connected: introduce ourselves
                self._send(Hello(PROTOCOL_VERSION, self.settings.car_id, self.boot_id), now_ms)

    def _claim(self, session_id: int, command_id: int | None, now_ms: int) -> int:
        """The lease check of a Command (``command_id``) or an Estop release (None):
        0 refused (a Status went out), 1 the owner's, 2 the sender just became the owner.
        The owner's own session stays the owner after its lease expired (it does not become
        the owner anew, so its ids still follow the fresh-id rule)."""
        if session_id == self.owner:
            return 1
        if self._lease_held(now_ms):
            if self.commands_refused < 0xFFFF:
                self.commands_refused += 1
            self.refused.append(Refused(now_ms, session_id, self.owner, command_id))
            self._send_status(now_ms)
            return 0
        self.owner = session_id
        return 2

    def _on_command(self, c: Command, now_ms: int) -> None:
        claim = self._claim(c.session_id, c.command_id, now_ms)
        if claim == 0:
            return
        fresh = claim == 2 or self._fresh_next
        if self.estop:                    # latched: refresh the lease, nothing else
            self._owner_ms = now_ms
            if claim == 2:
                self._fresh_next = True
            return
        cid = c.command_id
        if fresh or newer(cid, self.last_command_id):
            self._owner_ms = now_ms
            self._fresh_next = False
            self._execute(c, now_ms)
        elif cid == self.last_command_id:
            self._owner_ms = now_ms       # a keep-alive; in FAILSAFE it keeps the car stopped
            if self.mode == Mode.DRIVING:
                self._last_cmd_ms = now_ms
        # else: an older id (delayed, reordered): ignored, feeds nothing

    def _execute(self, c: Command, now_ms: int) -> None:
        s = self.settings
        kmax = 1.0 / s.min_turning_radius
        speed = max(-s.max_speed, min(s.max_speed, c.speed))
        curv = max(-kmax, min(kmax, c.curvature))
        self.last_command_id = c.command_id
        self._last_cmd_ms = now_ms
        self._tripped = False
        self._drive(speed, curv)
        self.executed.append(Executed(now_ms, c.command_id, c.curvature, c.speed, curv, speed,
                                      c.session_id))
        self._set_mode(Mode.IDLE if speed == 0.0 else Mode.DRIVING, now_ms,
                       f"command {c.command_id}")

    def _on_estop(self, e: Estop, now_ms: int) -> None:
        if e.engage:                      # from any session, owner or not
            self._drive(0.0, 0.0)
            self.estop = True
            if self.mode != Mode.ESTOP:
                self._set_mode(Mode.ESTOP, now_ms, f"estop engage (session {e.session_id:#010x})")
            else:
                self._send_status(now_ms)
            return
        claim = self._claim(e.session_id, None, now_ms)
        if claim == 0:
            return
        self._owner_ms = now_ms
        if claim == 2:
            self._fresh_next = True
        if self.estop:
            self.estop = False
            self._set_mode(Mode.IDLE, now_ms, f"estop release (session {e.session_id:#010x})")
        else:
            self._send_status(now_ms)     # not latched: nothing to release, say so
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
            self._drive(0.0, 0.0)         # the motor driver is cut in this very tick
            self._tripped = True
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
