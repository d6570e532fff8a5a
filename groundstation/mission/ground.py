"""The ground station's side of the radio link as the mission uses it: a thin adapter over
:class:`groundstation.io.link.LinkManager`.

All link logic (decoding, signing, sequence and loss statistics, Hello / Ping heartbeats, the
0.5 s warning and 1.5 s loss thresholds, reconnection after a pty close, an emulator restart or
a Zenoh peer's return) lives in the link manager, once. What this module adds is what only the
mission knows:

- the car's clock (ms since its boot) mapped to the ground clock (s) by a
  :class:`~groundstation.mission.timeline.CarClock`, so that ADC samples are dated in the ground
  station's time line and handed to the executive's ``on_adc(t, samples, dt)``;
- the last ``Status`` the car sent;
- fresh ``Command`` ids (a new id every period: each is a new decision, so the firmware drives
  again at once after a watchdog stop);
- the MCAP log of every valid received frame (``/link/rx``) and every sent frame
  (``/link/tx``), written *after* the frame's effect (the command goes out first).

Every driver uses it the same way: the real-time loop (:mod:`~groundstation.mission.realtime`,
any transport URL) and the lockstep simulation (:mod:`~groundstation.mission.lockstep`, over an
in-memory ``memory://`` pair whose car end the simulation feeds with the emulator's radio bytes).
Replay (:mod:`~groundstation.mission.replay`) has no link at all and calls :meth:`LinkSide.handle`
with logged messages.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from groundstation.clock import Clock
from groundstation.io.link import LinkEvent, LinkManager, LinkSettings, RxFrame, TxFrame
from groundstation.mission.timeline import CarClock
from protocol.messages import AdcBatch, Command, Hello, Message, Status
from protocol.transports import Transport

__all__ = ["LinkSide"]


class LinkSide:
    """The executive's link: frames in (ADC batches dated on the ground clock), commands out.

    ``executive`` gets ``on_adc(t_ground_s, samples, dt_s)``. With ``url`` (and ``clock``) the
    side opens a :class:`~groundstation.io.link.LinkManager` on it (``self.link``; ``settings``,
    ``on_event`` and ``opener`` are passed through) and is its frame and transmit callback;
    without ``url`` there is no link and frames come only through :meth:`handle` (replay).
    ``log`` is an optional :class:`groundstation.io.log.LogWriter`; ``on_adc_frame`` (optional)
    sees every received ``AdcBatch`` frame after the executive did (the real-time loop uses it
    to send the next command at once and to measure the latency).

    Threads: :meth:`command` may be called from any thread (the link manager serializes
    writes); :meth:`poll` and :meth:`handle` from one thread at a time.
    """

    def __init__(self, executive: Any, url: str | None = None, clock: Clock | None = None,
                 settings: LinkSettings | None = None, *, log: Any = None,
                 on_event: Callable[[LinkEvent], None] | None = None,
                 on_adc_frame: Callable[[RxFrame], None] | None = None,
                 opener: Callable[[str], Transport] | None = None) -> None:
        self.executive = executive
        self.log = log
        self.on_adc_frame = on_adc_frame
        self.car_clock = CarClock()
        self.status: Status | None = None
        self.command_id = 0
        self.last_command: Command | None = None
        self._clock_boot_id: int | None = None   # the boot the car clock's offset belongs to
        #: clock time (s) right after the last Command was written, before it was logged
        self.command_sent_at: float | None = None
        self.link: LinkManager | None = None
        if url is not None:
            if clock is None:
                raise ValueError("LinkSide with a url needs a clock")
            self.link = LinkManager(url, clock, settings or LinkSettings(), on_frame=self._on_frame,
                                    on_tx=self._on_tx, on_event=on_event, opener=opener)

    # -- the link manager's callbacks ------------------------------------------------------

    def _on_frame(self, rx: RxFrame) -> None:
        msg = rx.frame.msg
        self.handle(rx.t, msg)
        if self.log is not None:
            self.log.log_rx(rx.frame.raw, msg, t=rx.t, seq=rx.frame.seq)
        if self.on_adc_frame is not None and isinstance(msg, AdcBatch):
            self.on_adc_frame(rx)

    def _on_tx(self, tx: TxFrame) -> None:
        if isinstance(tx.msg, Command) and self.link is not None:
            self.command_sent_at = self.link.clock.monotonic()
        if self.log is not None:
            self.log.log_tx(tx.raw, tx.msg, t=tx.t, seq=tx.seq)

    # -- what the mission does with a frame ------------------------------------------------

    def handle(self, now: float, m: Message) -> None:
        """One valid frame received at ground-clock time ``now`` (s): date ADC samples on the
        ground clock and give them to the executive; keep the last Status. A Hello with a new
        ``boot_id`` starts the car clock's offset anew (the link manager counts the restart)."""
        if isinstance(m, AdcBatch):
            dt = m.period_us / 1e6
            last_ms = m.t0_ms + (len(m.samples) - 1) * m.period_us / 1000.0
            self.car_clock.observe(int(last_ms), now)
            t0 = self.car_clock.to_ground(m.t0_ms)
            if t0 is not None:
                self.executive.on_adc(t0, m.samples, dt)
        elif isinstance(m, Hello):
            if self._clock_boot_id is not None and m.boot_id != self._clock_boot_id:
                self.car_clock.reset()
            self._clock_boot_id = m.boot_id
        elif isinstance(m, Status):
            self.status = m
            self.car_clock.observe(m.uptime_ms, now)

    # -- the link --------------------------------------------------------------------------

    def _need_link(self) -> LinkManager:
        if self.link is None:
            raise ValueError("this LinkSide has no link (it was made without a url)")
        return self.link

    def poll(self, timeout_s: float = 0.0) -> int:
        """Read and handle what the link has (waiting up to ``timeout_s`` s), then run the
        link's timers; returns the number of valid frames received."""
        return len(self._need_link().poll(timeout_s))

    @property
    def healthy(self) -> bool:
        """The link manager's state is ``up`` (a valid frame within 0.5 s): safe to drive."""
        return self._need_link().healthy

    def command(self, curvature: float, speed: float) -> bool:
        """Send a fresh Command (curvature 1/cm, speed cm/s) now; False if the link could not
        write it (counted by the link manager)."""
        link = self._need_link()
        cmd = link.command(curvature, speed)      # numbered per session by the link manager
        self.command_id = cmd.command_id
        self.last_command = cmd
        return link.send(cmd)

    def close(self) -> None:
        if self.link is not None:
            self.link.close()
