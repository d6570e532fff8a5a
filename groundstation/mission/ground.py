"""The ground station's side of the radio link as the mission uses it, sans I/O: bytes in
(:meth:`LinkSide.feed`), commands out (:meth:`LinkSide.command`), both logged.

Shared by every driver (lockstep, real time), so ``sim`` and ``run`` decode, time-stamp, log
and answer exactly the same way.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from groundstation.mission.timeline import CarClock
from protocol.codec import DatagramDecoder, Encoder, StreamDecoder
from protocol.messages import AdcBatch, Command, Hello, Ping, Pong, Status

__all__ = ["LinkHealth", "LinkSide"]


@dataclass(frozen=True)
class LinkHealth:
    """``ok`` is False when nothing valid arrived for ``warn_s`` (the controller holds);
    ``lost`` after ``lost_s``."""

    ok: bool
    lost: bool
    silence_s: float


class LinkSide:
    """Decodes what the car sends, feeds the executive, encodes the commands.

    ``executive`` gets ``on_adc(t_ground, samples, dt)``; ``log`` is an optional
    :class:`groundstation.log.LogWriter` (every valid received frame raw and decoded on
    ``/link/rx``, every sent frame on ``/link/tx``).
    """

    def __init__(self, executive: Any, *, datagram: bool, key: bytes | None = None,
                 log: Any = None, warn_s: float = 0.5, lost_s: float = 1.5) -> None:
        self.executive = executive
        self.datagram = datagram
        self.decoder: StreamDecoder | DatagramDecoder = (DatagramDecoder(key) if datagram
                                                          else StreamDecoder(key))
        self.encoder = Encoder(key)
        self.log = log
        self.warn_s = warn_s
        self.lost_s = lost_s
        self.car_clock = CarClock()
        self.last_rx: float | None = None
        self.boot_id: int | None = None
        self.status: Status | None = None
        self.restarts = 0
        self.rx_frames = 0
        self.rx_by_type: dict[str, int] = {}
        self.command_id = 0
        self.last_command: Command | None = None
        self.pongs: list[tuple[float, float]] = []   # (t_rx, rtt_s)
        self._ping_nonce = 0
        self._ping_sent: dict[int, float] = {}
        self.adc_rx_times: list[tuple[float, int]] = []  # (t_rx, last sample car ms) for latency

    def _ms(self, now: float) -> int:
        return max(0, round(now * 1000.0))

    def reset_decoder(self) -> None:
        """A new connection (reconnect): start a fresh stream decoder."""
        key = getattr(self.decoder, "key", None)
        self.decoder = DatagramDecoder(key) if self.datagram else StreamDecoder(key)

    def feed(self, data: bytes, now: float) -> int:
        """Bytes (or one datagram) received at ``now``; returns the number of valid frames."""
        if not data:
            return 0
        frames = self.decoder.feed(data, self._ms(now))
        for f in frames:
            self.handle(now, f.msg, f.raw, f.seq)
        return len(frames)

    def handle(self, now: float, m: Any, raw: bytes, seq: int | None) -> None:
        """One valid frame received at ``now`` (from :meth:`feed` or a link manager)."""
        name = type(m).__name__
        self.rx_frames += 1
        self.rx_by_type[name] = self.rx_by_type.get(name, 0) + 1
        self.last_rx = now
        if self.log is not None:
            self.log.log_rx(raw, m, t=now, seq=seq)
        if isinstance(m, AdcBatch):
            dt = m.period_us / 1e6
            last_ms = m.t0_ms + (len(m.samples) - 1) * m.period_us / 1000.0
            self.car_clock.observe(int(last_ms), now)
            t0 = self.car_clock.to_ground(m.t0_ms)
            if t0 is not None:
                self.executive.on_adc(t0, m.samples, dt)
        elif isinstance(m, Hello):
            if self.boot_id is not None and m.boot_id != self.boot_id:
                self.restarts += 1
                self.car_clock.reset()
            self.boot_id = m.boot_id
        elif isinstance(m, Status):
            self.status = m
            self.car_clock.observe(m.uptime_ms, now)
        elif isinstance(m, Pong):
            t_sent = self._ping_sent.pop(m.nonce, None)
            if t_sent is not None:
                self.pongs.append((now, now - t_sent))

    def health(self, now: float) -> LinkHealth:
        if self.last_rx is None:
            return LinkHealth(False, False, float("inf"))
        s = now - self.last_rx
        return LinkHealth(s < self.warn_s, s >= self.lost_s, s)

    def _encode(self, msg: Any, now: float) -> bytes:
        ms = self._ms(now)
        return (self.encoder.encode_datagram(msg, ms) if self.datagram
                else self.encoder.encode(msg, ms))

    def command(self, curvature: float, speed: float, now: float) -> bytes:
        """The bytes of a fresh Command (a new id every period: each is a new decision, so the
        firmware drives again at once after a watchdog stop)."""
        self.command_id = (self.command_id + 1) & 0xFFFF_FFFF
        cmd = Command(self.command_id, curvature, speed)
        self.last_command = cmd
        raw = self._encode(cmd, now)
        if self.log is not None:
            self.log.log_tx(raw, cmd, t=now, seq=None)
        return raw

    def ping(self, now: float) -> bytes:
        self._ping_nonce = (self._ping_nonce + 1) & 0xFFFF_FFFF
        self._ping_sent[self._ping_nonce] = now
        if len(self._ping_sent) > 64:
            self._ping_sent.pop(next(iter(self._ping_sent)))
        msg = Ping(self._ping_nonce, self._ms(now) & 0xFFFF_FFFF)
        raw = self._encode(msg, now)
        if self.log is not None:
            self.log.log_tx(raw, msg, t=now)
        return raw

    def hello(self, now: float, boot_id: int) -> bytes:
        msg = Hello(1, 0, boot_id & 0xFFFF_FFFF)
        raw = self._encode(msg, now)
        if self.log is not None:
            self.log.log_tx(raw, msg, t=now)
        return raw
