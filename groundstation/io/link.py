"""The link manager: one radio link to the car, with heartbeats, health and reconnection.

It wraps a protocol transport (``protocol.transports.open_transport(url, role="ground")``) and
the matching decoder, and runs on an injected clock (:mod:`groundstation.clock`): all timing
(heartbeats, the 0.5 s warning, the 1.5 s loss, reconnection attempts) compares
``clock.monotonic()`` against deadlines; the only waiting is the transport's own read timeout
that the caller passes to :meth:`LinkManager.poll` (0 in a lockstep simulation).

States (:class:`LinkState`):

- ``down``: no transport opened yet (the first opens failed); a new open is tried every
  ``reconnect_s``;
- ``waiting``: transport open, no valid frame received on it yet;
- ``up``: the last valid frame is younger than ``warn_after_s`` (0.5 s);
- ``degraded``: no valid frame for ``warn_after_s`` .. ``lost_after_s``;
- ``lost``: no valid frame for ``lost_after_s`` (1.5 s), or the transport reported the peer gone
  (a closed stream transport is reopened every ``reconnect_s`` meanwhile).

Reconnection: a stream transport (serial, pty, socket) that raises ``LinkLost`` (a pty closed,
a USB dongle unplugged) is closed and reopened from its URL every ``reconnect_s`` until it
opens; a datagram transport (Zenoh) is kept open, since it notices by itself when the peer's
session comes back. A ``Hello`` with a new ``boot_id`` (emulator or firmware restart) starts
sequence tracking anew and is reported as a ``peer_restarted`` event. On every (re)connection
and peer restart the ground station sends its own ``Hello``.

Protocol version 2 (docs/protocol.md sections 6-7): the manager draws a random nonzero
``session_id`` per start and numbers its commands per session (:meth:`LinkManager.command`,
:meth:`LinkManager.estop`); on a signed link it sends its Hello and signs nothing else before it
has accepted the car's Hello, and every Hello with a new ``boot_id`` rebinds its encoder and
decoder to that boot. A Status that shows another session owning the car after we sent
commands sets :attr:`LinkManager.refusal` to the one error line (and emits ``refused``): the
caller stops; the station that owns the car carries on.

Every received frame (raw bytes and decoded message) goes to ``on_frame`` and every sent frame
to ``on_tx``, so that the logger records all of them; ``on_bytes`` sees every chunk read from
the transport (including bytes that never formed a valid frame).

Thread safety: :meth:`send` may be called from any thread (one lock around encoder and
write); :meth:`poll` from one thread at a time.
"""

from __future__ import annotations

import contextlib
import enum
import random
import statistics
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from groundstation.clock import Clock
from groundstation.errors import GroundStationError
from protocol.codec import DatagramDecoder, Encoder, Frame, StreamDecoder
from protocol.errors import LinkLost, UsageError
from protocol.messages import (
    PROTOCOL_VERSION,
    Command,
    Estop,
    Hello,
    Message,
    Ping,
    Pong,
    Status,
)
from protocol.transports import Transport, open_transport

__all__ = [
    "LinkEvent",
    "LinkManager",
    "LinkSettings",
    "LinkSnapshot",
    "LinkState",
    "RxFrame",
    "SessionRefused",
    "TxFrame",
]

U32 = 0xFFFF_FFFF


class SessionRefused(GroundStationError):
    """Another ground station owns the car (its session holds the car's lease): the one-line
    reason of docs/protocol.md section 7.1; the CLI prints it and exits 2."""

    exit_status = 2


def refusal_line(car_id: int | None, session_id: int) -> str:
    """The error line for a car owned by another session."""
    car = "?" if car_id is None else str(car_id)
    return (f"car {car} is driven by another ground station (session {session_id:#010x}); "
            "refusing to start")


class LinkState(enum.Enum):
    DOWN = "down"
    WAITING = "waiting"
    UP = "up"
    DEGRADED = "degraded"
    LOST = "lost"


@dataclass(frozen=True)
class LinkSettings:
    """Timing and identity of the link (seconds)."""

    heartbeat_s: float = 0.25        # Ping period while the transport is open
    warn_after_s: float = 0.5        # no valid frame for this long: degraded
    lost_after_s: float = 1.5        # no valid frame for this long: lost
    reconnect_s: float = 0.5         # retry period for opening a closed transport
    ping_timeout_s: float = 2.0      # forget an unanswered Ping after this long
    latency_window: int = 64         # round trips kept for the latency median
    key: bytes | None = None         # 32-byte signing key, or None for an unsigned link
    car_id: int = 0                  # our Hello's car_id (the ground station's id)
    boot_id: int | None = None       # our Hello's boot_id (default: random)
    session_id: int | None = None    # our commands' session (default: random, 1..2**32-1)
    reopen_on_loss: bool | None = None  # default: stream transports yes, datagram no


@dataclass(frozen=True)
class RxFrame:
    """A valid received frame: ``t`` the clock time (s) it was read, ``frame`` the decoder's
    :class:`protocol.codec.Frame` (``msg``, ``seq``, ``raw`` bytes as received, ``t_ms``)."""

    t: float
    frame: Frame

    @property
    def msg(self) -> Message:
        return self.frame.msg

    @property
    def raw(self) -> bytes:
        return self.frame.raw


@dataclass(frozen=True)
class TxFrame:
    """A frame written to the transport: clock time, message, the bytes written and the
    sequence number it consumed."""

    t: float
    msg: Message
    raw: bytes
    seq: int


@dataclass(frozen=True)
class LinkEvent:
    """A change worth telling the operator: ``kind`` is one of ``opened``, ``open_failed``,
    ``up``, ``degraded``, ``lost``, ``transport_lost``, ``peer_back`` (a kept transport
    receives again), ``peer_restarted`` (new Hello boot_id), ``refused`` (another ground
    station owns the car; ``detail`` is the error line), ``closed``."""

    t: float
    kind: str
    detail: str = ""


@dataclass(frozen=True)
class LinkSnapshot:
    """Link statistics at clock time ``t`` (counts since the manager started, across
    reconnections). ``loss`` = lost / (frames + lost) from sequence gaps; latencies are
    Ping/Pong round trips in ms (``None`` before the first Pong)."""

    t: float
    state: str
    url: str
    frames: int
    bytes: int
    lost: int
    loss: float
    crc_errors: int
    malformed: int
    duplicated: int
    reordered: int
    rejected: int
    restarts: int
    reconnects: int
    tx_frames: int
    tx_failures: int
    pings: int
    pongs: int
    rtt_ms_last: float | None
    rtt_ms_median: float | None
    since_rx_s: float | None
    peer_boot_id: int | None
    counts_by_type: dict[str, int] = field(default_factory=dict)


_COUNTERS = ("frames", "bytes", "lost", "crc_errors", "malformed", "duplicated", "reordered",
             "rejected")


class LinkManager:
    """One link to the car; see the module docstring.

    ``opener(url)`` opens the transport (default ``open_transport(url, role="ground")``); it
    is called at construction unless ``connect=False`` and then whenever a reconnection is
    due. Callbacks run on the thread that calls :meth:`poll` (``on_tx`` on the sender's).
    """

    def __init__(self, url: str, clock: Clock, settings: LinkSettings = LinkSettings(), *,
                 on_frame: Callable[[RxFrame], None] | None = None,
                 on_tx: Callable[[TxFrame], None] | None = None,
                 on_event: Callable[[LinkEvent], None] | None = None,
                 on_bytes: Callable[[float, bytes], None] | None = None,
                 opener: Callable[[str], Transport] | None = None,
                 connect: bool = True) -> None:
        self.url = url
        self.clock = clock
        self.settings = settings
        self.on_frame = on_frame
        self.on_tx = on_tx
        self.on_event = on_event
        self.on_bytes = on_bytes
        self._opener = opener or (lambda u: open_transport(u, role="ground"))
        self.boot_id = (settings.boot_id if settings.boot_id is not None
                        else random.SystemRandom().getrandbits(32))
        sid = settings.session_id
        if sid is None:
            sid = random.SystemRandom().randrange(1, U32 + 1)
        if isinstance(sid, bool) or not isinstance(sid, int) or not 1 <= sid <= U32:
            raise UsageError(f"session_id must be an int in [1, 2**32), got {sid!r}")
        self.session_id: int = sid
        self._command_id = 0                # ids counted per session, the first is 1
        self._commands_sent = False
        #: the error line when a Status showed another session owning the car (see module doc)
        self.refusal: str | None = None
        self._tx_lock = threading.Lock()
        # signing timestamps = wall-clock ms (start-up wall time + monotonic), so that they
        # keep increasing across restarts of the ground station (docs/protocol.md, signing)
        base = clock.wall_ns() // 1_000_000 - int(clock.monotonic() * 1000.0)
        self._encoder = Encoder(settings.key, timestamp_base_ms=max(base, 0))
        self._transport: Transport | None = None
        self._decoder: StreamDecoder | DatagramDecoder | None = None
        self._base = dict.fromkeys(_COUNTERS, 0)   # counts of decoders already retired
        self._restarts = 0
        self._reconnects = 0
        self._opened_once = False
        self._state = LinkState.DOWN
        self._transport_lost = False
        self._next_open = clock.monotonic()
        self._last_rx: float | None = None
        self._next_ping = clock.monotonic()
        self._nonce = 0
        self._pings: dict[int, float] = {}
        self._rtts: deque[float] = deque(maxlen=settings.latency_window)
        self._n_pings = 0
        self._n_pongs = 0
        self._tx_frames = 0
        self._tx_failures = 0
        self._by_type: dict[str, int] = {}
        self.peer_boot_id: int | None = None
        self.last_hello: Hello | None = None
        self.events: deque[LinkEvent] = deque(maxlen=256)
        self._closed = False
        self._wake = threading.Event()
        if connect:
            self._try_open(clock.monotonic())

    # -- public API ------------------------------------------------------------------------

    @property
    def state(self) -> LinkState:
        return self._state

    @property
    def healthy(self) -> bool:
        """True while frames keep arriving (state ``up``): safe to drive on."""
        return self._state is LinkState.UP

    @property
    def transport(self) -> Transport | None:
        return self._transport

    def now_ms(self) -> int:
        """The clock in ms (what the codec's ``now_ms`` receives)."""
        return int(self.clock.monotonic() * 1000.0)

    def command(self, curvature: float, speed: float) -> Command:
        """The next Command of this session (a new, newer id; curvature 1/cm, speed cm/s),
        not sent: pass it to :meth:`send` (re-send it as the keep-alive)."""
        with self._tx_lock:
            self._command_id = (self._command_id + 1) & U32
            cid = self._command_id
        return Command(self.session_id, cid, curvature, speed)

    def estop(self, engage: bool = True) -> bool:
        """Send an Estop (latch with ``engage``, else release) of this session now."""
        return self.send(Estop(self.session_id, 1 if engage else 0))

    def send(self, msg: Message) -> bool:
        """Encode and write ``msg``; False (and counted) if the link has no transport or the
        peer is gone, or on a signed link before the car's Hello was accepted (only a Hello
        goes out then). Never raises for link trouble."""
        t = self.clock.monotonic()
        with self._tx_lock:
            tr = self._transport
            if tr is None or self._closed or (
                    self.settings.key is not None and self.peer_boot_id is None
                    and not isinstance(msg, Hello)):
                self._tx_failures += 1
                return False
            seq = self._encoder.seq
            now_ms = int(t * 1000.0)
            raw = (self._encoder.encode_datagram(msg, now_ms) if tr.datagram
                   else self._encoder.encode(msg, now_ms))
            try:
                tr.write(raw)
            except LinkLost as exc:
                self._tx_failures += 1
                lost_exc: LinkLost | None = exc
            else:
                lost_exc = None
                self._tx_frames += 1
                if isinstance(msg, Command):
                    self._commands_sent = True
        if lost_exc is not None:
            self._on_transport_lost(t, str(lost_exc))
            return False
        if self.on_tx is not None:
            self.on_tx(TxFrame(t=t, msg=msg, raw=raw, seq=seq))
        return True

    def poll(self, timeout_s: float = 0.0) -> list[RxFrame]:
        """Read what the transport has (waiting up to ``timeout_s`` for it), decode it, then
        run the timers (:meth:`tick`). Returns the valid frames received."""
        out: list[RxFrame] = []
        tr = self._transport
        if tr is not None and not self._closed:
            try:
                data = tr.read(timeout_s)
            except LinkLost as exc:
                self._on_transport_lost(self.clock.monotonic(), str(exc))
            else:
                if data:
                    out = self._receive(data)
        elif timeout_s > 0 and not self._closed:
            # no transport: wait (as a read would) until the next reopen attempt is due, so
            # that a caller polling in a loop does not spin; close() ends the wait
            due = self._next_open - self.clock.monotonic()
            self._wake.wait(min(timeout_s, max(due, 0.0)))
        self.tick()
        return out

    def tick(self) -> None:
        """Run the timers: reconnection attempts, heartbeats, state changes."""
        if self._closed:
            return
        now = self.clock.monotonic()
        if self._transport is None:
            if now >= self._next_open:
                self._try_open(now)
        elif now >= self._next_ping and not self._transport_lost:
            hb = self.settings.heartbeat_s
            nxt = self._next_ping + hb          # a fixed grid: no drift with poll jitter
            self._next_ping = nxt if nxt > now else now + hb
            self._send_ping(now)
        self._pings = {n: t0 for n, t0 in self._pings.items()
                       if now - t0 <= self.settings.ping_timeout_s}
        self._update_state(now)

    def snapshot(self) -> LinkSnapshot:
        """Statistics now (cheap; log it at ~1 Hz)."""
        now = self.clock.monotonic()
        c = self._counts()
        total = c["frames"] + c["lost"]
        return LinkSnapshot(
            t=now, state=self._state.value, url=self.url, frames=c["frames"],
            bytes=c["bytes"], lost=c["lost"], loss=(c["lost"] / total) if total else 0.0,
            crc_errors=c["crc_errors"], malformed=c["malformed"], duplicated=c["duplicated"],
            reordered=c["reordered"], rejected=c["rejected"], restarts=self._restarts,
            reconnects=self._reconnects, tx_frames=self._tx_frames,
            tx_failures=self._tx_failures, pings=self._n_pings, pongs=self._n_pongs,
            rtt_ms_last=self._rtts[-1] if self._rtts else None,
            rtt_ms_median=statistics.median(self._rtts) if self._rtts else None,
            since_rx_s=None if self._last_rx is None else now - self._last_rx,
            peer_boot_id=self.peer_boot_id, counts_by_type=dict(self._by_type))

    def signing_rejections(self) -> tuple[int, int]:
        """Frames the current decoder rejected as (unsigned, bad_signature): a key mismatch
        shows here while no valid frame arrives."""
        d = self._decoder
        if d is None:
            return (0, 0)
        return (d.stats.unsigned, d.stats.bad_signature)

    def retarget(self, url: str) -> None:
        """Use ``url`` from now on (a restarted emulator's new pty path, another radio): the
        current transport is closed and the new one opened at once (then retried every
        ``reconnect_s``). Statistics carry on."""
        if self._closed:
            raise ValueError("retarget on a closed LinkManager")
        now = self.clock.monotonic()
        self.url = url
        if self._transport is not None:
            self._drop_transport()
            self._emit(now, "transport_lost", f"retarget to {url}")
        self._transport_lost = False
        self._next_open = now
        self._try_open(now)
        self._update_state(now)

    def close(self) -> None:
        """Close the transport; the manager stays closed."""
        if self._closed:
            return
        self._closed = True
        self._wake.set()
        self._drop_transport()
        self._emit(self.clock.monotonic(), "closed")

    def __enter__(self) -> LinkManager:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- internals -------------------------------------------------------------------------

    def _emit(self, t: float, kind: str, detail: str = "") -> None:
        ev = LinkEvent(t=t, kind=kind, detail=detail)
        self.events.append(ev)
        if self.on_event is not None:
            self.on_event(ev)

    def _counts(self) -> dict[str, int]:
        c = dict(self._base)
        d = self._decoder
        if d is not None:
            s = d.stats
            c["frames"] += s.frames
            c["bytes"] += s.bytes
            c["lost"] += s.lost
            c["crc_errors"] += s.crc_errors
            c["malformed"] += s.malformed
            c["duplicated"] += s.duplicated
            c["reordered"] += s.reordered
            c["rejected"] += s.rejected
        return c

    def _retire_decoder(self) -> None:
        d = self._decoder
        if d is not None:
            self._base = self._counts()
            self._decoder = None

    def _try_open(self, now: float) -> None:
        try:
            tr = self._opener(self.url)
        except (LinkLost, OSError) as exc:
            self._next_open = now + self.settings.reconnect_s
            self._emit(now, "open_failed", str(exc))
            return
        except UsageError:
            raise
        with self._tx_lock:
            self._transport = tr
            self._transport_lost = False
        self._retire_decoder()
        self._decoder = self._new_decoder(tr)
        if self._opened_once:
            self._reconnects += 1
        self._opened_once = True
        self._emit(now, "opened", self.url)
        self._state = LinkState.WAITING
        self._last_rx = None
        self._send_hello()
        self._next_ping = now

    def _drop_transport(self) -> None:
        with self._tx_lock:
            tr = self._transport
            self._transport = None
        if tr is not None:
            with contextlib.suppress(LinkLost, OSError):
                tr.close()

    def _reopen_on_loss(self) -> bool:
        if self.settings.reopen_on_loss is not None:
            return self.settings.reopen_on_loss
        tr = self._transport
        return tr is not None and not tr.datagram

    def _on_transport_lost(self, now: float, detail: str) -> None:
        if self._transport is None:
            return
        first = not self._transport_lost
        if first:
            self._emit(now, "transport_lost", detail)
        self._transport_lost = True
        if self._reopen_on_loss():
            self._drop_transport()
            self._next_open = now + self.settings.reconnect_s
        elif first:
            # a kept (Zenoh) transport: the peer's session ended, the next one is a new peer
            # (fresh sequence tracking and signing replay state, as after a reopen)
            tr = self._transport
            self._retire_decoder()
            if tr is not None:
                self._decoder = self._new_decoder(tr)
        self._update_state(now)

    def _new_decoder(self, tr: Transport) -> StreamDecoder | DatagramDecoder:
        """A decoder for the car's frames: bound to the car's boot we know (if any), and
        rebinding itself at every Hello with a new boot_id (in the same ``feed`` call)."""
        boot = self.peer_boot_id or 0
        return (DatagramDecoder(self.settings.key, boot_id=boot, follow_hello=True)
                if tr.datagram else
                StreamDecoder(self.settings.key, boot_id=boot, follow_hello=True))

    def _send_hello(self) -> None:
        self.send(Hello(protocol_version=PROTOCOL_VERSION, car_id=self.settings.car_id,
                        boot_id=self.boot_id))

    def _send_ping(self, now: float) -> None:
        self._nonce = (self._nonce + 1) & U32
        t_ms = int(now * 1000.0) & U32
        if self.send(Ping(nonce=self._nonce, t_ms=t_ms)):
            self._n_pings += 1
            self._pings[self._nonce] = now

    def _receive(self, data: bytes) -> list[RxFrame]:
        now = self.clock.monotonic()
        if self.on_bytes is not None:
            self.on_bytes(now, data)
        dec = self._decoder
        if dec is None:
            return []
        frames = dec.feed(data, int(now * 1000.0))
        out = []
        for fr in frames:
            self._last_rx = now
            if self._transport_lost:  # a kept (datagram) transport: the peer is back
                self._transport_lost = False
                self._emit(now, "peer_back")
                self._send_hello()
            msg = fr.msg
            name = type(msg).__name__
            self._by_type[name] = self._by_type.get(name, 0) + 1
            if isinstance(msg, Hello):
                self.last_hello = msg
                with self._tx_lock:          # sign for this boot of the car from now on
                    self._encoder.boot_id = msg.boot_id
                if self.peer_boot_id is not None and msg.boot_id != self.peer_boot_id:
                    self._restarts += 1
                    self._emit(now, "peer_restarted",
                               f"boot_id {self.peer_boot_id:#010x} -> {msg.boot_id:#010x}")
                    self._send_hello()
                self.peer_boot_id = msg.boot_id
            elif isinstance(msg, Status):
                owner = msg.session_id
                if (self._commands_sent and owner not in (0, self.session_id)
                        and self.refusal is None):
                    car = self.last_hello.car_id if self.last_hello is not None else None
                    self.refusal = refusal_line(car, owner)
                    self._emit(now, "refused", self.refusal)
            elif isinstance(msg, Pong):
                t0 = self._pings.pop(msg.nonce, None)
                if t0 is not None:
                    self._n_pongs += 1
                    self._rtts.append((now - t0) * 1000.0)
            rx = RxFrame(t=now, frame=fr)
            out.append(rx)
            if self.on_frame is not None:
                self.on_frame(rx)
        self._update_state(now)
        return out

    def _update_state(self, now: float) -> None:
        s = self.settings
        if self._transport is None:
            new = LinkState.LOST if self._opened_once else LinkState.DOWN
        elif self._transport_lost:
            new = LinkState.LOST
        elif self._last_rx is None:
            new = LinkState.WAITING
        else:
            age = now - self._last_rx
            if age >= s.lost_after_s:
                new = LinkState.LOST
            elif age >= s.warn_after_s:
                new = LinkState.DEGRADED
            else:
                new = LinkState.UP
        if new is not self._state:
            old = self._state
            self._state = new
            if new in (LinkState.UP, LinkState.DEGRADED, LinkState.LOST):
                self._emit(now, new.value, f"from {old.value}")

    def describe(self) -> dict[str, Any]:
        """The snapshot as a JSON-ready dict (for the log's ``/link/stats``)."""
        from dataclasses import asdict

        return asdict(self.snapshot())
