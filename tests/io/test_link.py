"""The link manager against a scripted car built from the real protocol pieces (encoder,
decoder, transports): memory pair on a virtual clock, a real pty, real Zenoh on 127.0.0.1."""

from __future__ import annotations

import os
import socket
import time
import uuid
from collections.abc import Callable
from pathlib import Path

import pytest

from groundstation.clock import RealClock, VirtualClock
from groundstation.io.link import LinkEvent, LinkManager, LinkSettings, LinkState, RxFrame, TxFrame
from protocol.codec import DatagramDecoder, Encoder, StreamDecoder
from protocol.errors import LinkLost
from protocol.messages import AdcBatch, Hello, Mode, Ping, Pong, Status
from protocol.transports import Transport, open_transport


def _status(n: int) -> Status:
    return Status(mode=Mode.IDLE, flags=0, battery_mv=7400, frames_rx=n, frames_rejected=0,
                  last_command_id=0, uptime_ms=n, collisions=0)


class Car:
    """The car's end: answers Pings, sends what it is told; everything it received is kept."""

    def __init__(self, transport: Transport, boot_id: int) -> None:
        self.tr = transport
        self.enc = Encoder()
        self.dec: StreamDecoder | DatagramDecoder = (DatagramDecoder() if transport.datagram
                                                     else StreamDecoder())
        self.boot_id = boot_id
        self.received: list[object] = []
        self.sent_raw: list[bytes] = []
        self.answer_pings = True

    def _write(self, raw: bytes) -> None:
        self.tr.write(raw)
        self.sent_raw.append(raw)

    def send(self, msg: object, now_ms: int = 0, *, drop: bool = False) -> None:
        raw = (self.enc.encode_datagram(msg, now_ms) if self.tr.datagram  # type: ignore[arg-type]
               else self.enc.encode(msg, now_ms))  # type: ignore[arg-type]
        if not drop:
            self._write(raw)

    def hello(self, now_ms: int = 0) -> None:
        self.send(Hello(protocol_version=2, car_id=3, boot_id=self.boot_id), now_ms)

    def restart(self, boot_id: int) -> None:
        self.enc = Encoder()
        self.boot_id = boot_id
        self.hello()

    def service(self, timeout_s: float = 0.0) -> None:
        while True:
            data = self.tr.read(timeout_s)
            if not data:
                return
            timeout_s = 0.0
            for fr in self.dec.feed(data, 0):
                self.received.append(fr.msg)
                if isinstance(fr.msg, Ping) and self.answer_pings:
                    self.send(Pong(nonce=fr.msg.nonce, t_ms=fr.msg.t_ms))


def _run_virtual(clock: VirtualClock, link: LinkManager, car: Car | None, seconds: float,
                 dt: float = 0.01, every: Callable[[float], None] | None = None) -> None:
    steps = round(seconds / dt)
    t0 = clock.monotonic()
    for i in range(steps):
        link.poll(0.0)
        if car is not None:
            car.service()
        if every is not None:
            every(clock.monotonic())
        clock.jump_to(t0 + (i + 1) * dt)   # no float drift


def test_heartbeats_latency_loss_and_frame_callbacks_on_a_virtual_clock() -> None:
    clock = VirtualClock()
    url = f"memory://{uuid.uuid4().hex}"
    got: list[RxFrame] = []
    sent: list[TxFrame] = []
    link = LinkManager(url, clock, LinkSettings(boot_id=0xABCD), on_frame=got.append,
                       on_tx=sent.append)
    car = Car(open_transport(url, role="car"), boot_id=77)
    car.hello()
    dropped = 0
    n = 0

    def car_traffic(now: float) -> None:
        nonlocal dropped, n
        if round(now * 100) % 10 == 0:          # a Status every 100 ms
            n += 1
            drop = n % 7 == 0                   # the radio loses every 7th one
            dropped += drop
            car.send(_status(n), drop=drop)

    _run_virtual(clock, link, car, 10.0, every=car_traffic)
    snap = link.snapshot()
    assert link.state is LinkState.UP and link.healthy
    # our Hello first, then a Ping every 0.25 s
    assert isinstance(car.received[0], Hello) and car.received[0].boot_id == 0xABCD
    pings = [m for m in car.received if isinstance(m, Ping)]
    assert len(pings) == snap.pings == 40
    assert snap.pongs == 40
    assert snap.rtt_ms_median == pytest.approx(10.0, abs=1e-6)   # one 10 ms step each way
    # loss from sequence numbers: exactly the frames the car did not send
    assert snap.lost == dropped == 14
    assert snap.loss == pytest.approx(dropped / (snap.frames + dropped))
    # every frame that arrived reached the callback, with its bytes as sent
    assert [f.raw for f in got] == car.sent_raw
    assert snap.frames == len(car.sent_raw)
    assert snap.counts_by_type["Status"] == n - dropped
    assert link.peer_boot_id == 77
    assert [s.msg for s in sent][:1] == [Hello(protocol_version=2, car_id=0, boot_id=0xABCD)]
    assert all(isinstance(s.raw, bytes) and s.raw[0] == 0 for s in sent)
    link.close()
    car.tr.close()


def test_warning_at_half_a_second_and_loss_at_one_and_a_half() -> None:
    clock = VirtualClock()
    url = f"memory://{uuid.uuid4().hex}"
    events: list[LinkEvent] = []
    link = LinkManager(url, clock, on_event=events.append)
    car = Car(open_transport(url, role="car"), boot_id=1)
    car.hello()

    def chatter(now: float) -> None:
        car.send(_status(1))

    _run_virtual(clock, link, car, 1.0, every=chatter)
    assert link.state is LinkState.UP
    car.answer_pings = False
    last_rx = clock.monotonic() - 0.01
    _run_virtual(clock, link, car, 2.0)          # silence
    kinds = [(e.kind, e.t) for e in events if e.kind in ("degraded", "lost")]
    assert [k for k, _ in kinds] == ["degraded", "lost"]
    assert 0.5 <= kinds[0][1] - last_rx < 0.5 + 0.011
    assert 1.5 <= kinds[1][1] - last_rx < 1.5 + 0.011
    assert link.state is LinkState.LOST and not link.healthy
    # the car speaks again: up at once
    car.send(_status(2))
    link.poll(0.0)
    assert link.state is LinkState.UP and events[-1].kind == "up"
    link.close()
    car.tr.close()


def test_emulator_restart_is_seen_from_the_new_boot_id() -> None:
    clock = VirtualClock()
    url = f"memory://{uuid.uuid4().hex}"
    events: list[LinkEvent] = []
    link = LinkManager(url, clock, on_event=events.append)
    car = Car(open_transport(url, role="car"), boot_id=1)
    car.hello()
    _run_virtual(clock, link, car, 0.5, every=lambda now: car.send(_status(1)))
    lost_before = link.snapshot().lost
    hellos_before = sum(isinstance(m, Hello) for m in car.received)
    car.restart(boot_id=2)   # sequence numbers start again at 0
    _run_virtual(clock, link, car, 0.5, every=lambda now: car.send(_status(2)))
    snap = link.snapshot()
    assert snap.restarts == 1 and link.peer_boot_id == 2
    assert [e.kind for e in events].count("peer_restarted") == 1
    assert snap.lost == lost_before == 0        # the restart is not counted as loss
    assert sum(isinstance(m, Hello) for m in car.received) == hellos_before + 1
    link.close()
    car.tr.close()


def test_send_fails_softly_without_a_peer() -> None:
    clock = VirtualClock()
    url = f"memory://{uuid.uuid4().hex}"
    link = LinkManager(url, clock)
    car_tr = open_transport(url, role="car")
    car_tr.close()
    assert link.send(AdcBatch(t0_ms=0, period_us=1000, samples=(1,))) is False
    link.poll(0.0)
    assert link.state is LinkState.LOST
    assert link.snapshot().tx_failures >= 1
    link.close()


def _until(cond: Callable[[], bool], step: Callable[[], object], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        step()
        if cond():
            return True
    return False


@pytest.mark.timeout(60)
def test_serial_unplug_and_replug_reconnects(tmp_path: Path) -> None:
    """The car serves a pty; the ground station opens it through a stable symlink (as udev
    names a USB radio). Closing the pty is the unplug; a new pty behind the symlink the
    replug."""
    link_path = tmp_path / "ttyCAR"
    master = open_transport("pty://", role="car")
    os.symlink(master.slave_path, link_path)  # type: ignore[attr-defined]
    car = Car(master, boot_id=5)
    events: list[LinkEvent] = []
    link = LinkManager(str(link_path), RealClock(),
                       LinkSettings(reconnect_s=0.1), on_event=events.append)
    car.hello()

    def step() -> None:
        link.poll(0.01)
        try:
            car.service()
            car.send(_status(1))
        except LinkLost:
            pass

    assert _until(lambda: link.state is LinkState.UP, step, 20)
    master.close()                                    # unplug
    link_path.unlink()
    assert _until(lambda: link.state is LinkState.LOST, lambda: link.poll(0.01), 20)
    assert "transport_lost" in [e.kind for e in events]
    assert _until(lambda: "open_failed" in [e.kind for e in events], lambda: link.poll(0.01),
                  20)
    master2 = open_transport("pty://", role="car")    # replug
    os.symlink(master2.slave_path, link_path)  # type: ignore[attr-defined]
    car2 = Car(master2, boot_id=5)

    last = [0.0]

    def step2() -> None:
        link.poll(0.01)
        car2.service()
        if time.monotonic() - last[0] > 0.05:   # 20 Hz, so the unread pty never fills
            last[0] = time.monotonic()
            car2.send(_status(2))

    assert _until(lambda: link.state is LinkState.UP, step2, 20)
    assert link.snapshot().reconnects == 1
    assert any(isinstance(m, Hello) for m in car2.received)   # we said hello again
    # a restarted emulator process comes up on another pty: retarget the link there
    master3 = open_transport("pty://", role="car")
    car3 = Car(master3, boot_id=6)
    master2.close()
    link.retarget(master3.slave_path)  # type: ignore[attr-defined]
    car3.hello()

    def step3() -> None:
        link.poll(0.01)
        car3.service()
        if time.monotonic() - last[0] > 0.05:
            last[0] = time.monotonic()
            car3.send(_status(3))

    assert _until(lambda: link.state is LinkState.UP and link.peer_boot_id == 6, step3, 20)
    assert link.snapshot().reconnects == 2 and link.snapshot().restarts == 1
    assert link.url == master3.slave_path  # type: ignore[attr-defined]
    link.close()
    master3.close()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.timeout(90)
def test_zenoh_peer_coming_back() -> None:
    port = _free_port()
    prefix = f"gs-link-test-{uuid.uuid4().hex[:8]}"
    events: list[LinkEvent] = []
    link = LinkManager(f"zenoh://{prefix}?mode=peer&listen=tcp/127.0.0.1:{port}", RealClock(),
                       on_event=events.append)
    car_url = f"zenoh://{prefix}?mode=peer&connect=tcp/127.0.0.1:{port}"
    cars: list[Car] = []

    def session(boot: int) -> Car:
        car = Car(open_transport(car_url, role="car"), boot_id=boot)
        cars.append(car)
        assert car.tr.wait_peer(20)
        car.hello()
        return car

    def step(c: Car) -> Callable[[], None]:
        def f() -> None:
            link.poll(0.02)
            c.service()
            c.send(_status(1))
        return f

    try:
        car = session(1)
        assert _until(lambda: link.state is LinkState.UP and link.snapshot().pongs >= 1,
                      step(car), 30)
        car.tr.close()                                   # the car's session goes away
        assert _until(lambda: link.state is LinkState.LOST, lambda: link.poll(0.02), 30)
        pongs = link.snapshot().pongs
        car = session(1)                                 # ... and comes back
        assert _until(lambda: link.state is LinkState.UP and link.snapshot().pongs > pongs,
                      step(car), 30)
        kinds = [e.kind for e in events]
        assert kinds.count("lost") == 1 and kinds.index("lost") < kinds.index("peer_back")
        assert kinds[-1] == "up"
        assert link.snapshot().reconnects == 0           # the Zenoh session itself was kept
        assert sum(isinstance(m, Hello) for m in car.received) >= 1   # hello on return
    finally:
        link.close()
        for c in cars:
            c.tr.close()


def test_signed_link_and_rejected_unsigned_frames() -> None:
    key = bytes(range(32))
    clock = VirtualClock()
    url = f"memory://{uuid.uuid4().hex}"
    link = LinkManager(url, clock, LinkSettings(key=key))
    car = Car(open_transport(url, role="car"), boot_id=9)
    car.enc = Encoder(key, timestamp_base_ms=1 << 32, boot_id=9)   # signed for its boot
    car.dec = StreamDecoder(key, boot_id=9)
    # before the car's Hello the station signs nothing but its own Hello
    _run_virtual(clock, link, car, 0.6)
    assert [type(m).__name__ for m in car.received] == ["Hello"]
    assert not link.send(link.command(0.0, 5.0)) and car.dec.stats.rejected == 0
    car.hello()
    _run_virtual(clock, link, car, 1.0, every=lambda now: car.send(_status(1)))
    link.poll(0.0)
    assert link.state is LinkState.UP and link.snapshot().pongs >= 3
    assert car.dec.stats.rejected == 0 and car.dec.stats.frames > 0   # ours verify
    assert link.peer_boot_id == 9
    before = link.snapshot()
    unsigned = Encoder()
    for _ in range(3):
        car.tr.write(unsigned.encode(_status(2), 0))
    link.poll(0.0)
    snap = link.snapshot()
    assert snap.frames == before.frames and snap.rejected == before.rejected + 3
    # our signing timestamps are wall-clock ms, so they keep increasing across restarts
    link.send(Ping(nonce=1, t_ms=0))
    frames = car.dec.feed(car.tr.read(0.0), 0)
    assert frames and frames[-1].timestamp is not None
    assert frames[-1].timestamp == pytest.approx(clock.wall_ns() / 1e6, abs=2)
    link.close()
    car.tr.close()


def test_sessions_commands_and_a_foreign_owner() -> None:
    """A random nonzero session per start, commands numbered from 1 per session; a Status
    showing another session is an error only after we sent commands (docs/protocol.md 7.1)."""
    from groundstation.io.link import refusal_line
    from protocol.messages import Command

    clock = VirtualClock()
    url = f"memory://{uuid.uuid4().hex}"
    events: list[LinkEvent] = []
    link = LinkManager(url, clock, LinkSettings(), on_event=events.append)
    other = LinkManager(f"memory://{uuid.uuid4().hex}", clock, LinkSettings())
    assert 1 <= link.session_id <= 0xFFFF_FFFF and link.session_id != other.session_id
    other.close()
    car = Car(open_transport(url, role="car"), boot_id=4)
    car.hello()
    foreign = 0x0BAD_CAFE
    _run_virtual(clock, link, car, 0.3, every=lambda now: car.send(_status(1)))
    car.send(_replace_status(foreign))           # before any command of ours: not an error
    _run_virtual(clock, link, car, 0.1)
    assert link.refusal is None
    cmds = [link.command(0.01, 5.0) for _ in range(3)]
    assert [(c.session_id, c.command_id) for c in cmds] == [(link.session_id, i) for i in (1, 2, 3)]
    assert link.send(cmds[0])
    car.send(_replace_status(link.session_id))   # we own it
    _run_virtual(clock, link, car, 0.1)
    assert link.refusal is None
    car.send(_replace_status(foreign))
    _run_virtual(clock, link, car, 0.05)
    assert link.refusal == refusal_line(3, foreign) == (
        "car 3 is driven by another ground station (session 0x0badcafe); refusing to start")
    assert [e.detail for e in events if e.kind == "refused"] == [link.refusal]
    got = [m for m in car.received if isinstance(m, Command)]
    assert got == [cmds[0]]
    assert link.estop(True)
    car.service()
    assert car.received[-1].__class__.__name__ == "Estop"
    link.close()
    car.tr.close()


def _replace_status(session_id: int) -> Status:
    s = _status(1)
    return Status(s.mode, s.flags, s.battery_mv, s.frames_rx, s.frames_rejected,
                  s.last_command_id, s.uptime_ms, s.collisions, session_id, 0)


def test_rebinds_to_the_cars_new_boot() -> None:
    """Signed link: our frames are bound to the boot of the car's newest Hello; after the car's
    restart (new boot_id) the next frames verify only for the new boot."""
    key = bytes(range(32))
    clock = VirtualClock()
    url = f"memory://{uuid.uuid4().hex}"
    link = LinkManager(url, clock, LinkSettings(key=key))
    car = Car(open_transport(url, role="car"), boot_id=0x1111)
    car.enc = Encoder(key, timestamp_base_ms=1 << 32, boot_id=0x1111)
    car.dec = StreamDecoder(key, boot_id=0x1111)
    car.hello()
    _run_virtual(clock, link, car, 0.5, every=lambda now: car.send(_status(1)))
    assert link.state is LinkState.UP and car.dec.stats.rejected == 0
    assert link.send(link.command(0.0, 5.0))
    car.service()
    # the car reboots: a new boot, a new decoder bound to it, timestamps from a higher base
    car.enc = Encoder(key, timestamp_base_ms=2 << 32, boot_id=0x2222)
    car.dec = StreamDecoder(key, boot_id=0x2222)
    old = Encoder(key, timestamp_base_ms=(1 << 32) + 10**6, boot_id=0x1111)
    car.boot_id = 0x2222
    car.hello()
    car.tr.write(old.encode(_status(5), 0))  # a late frame of the old boot: rejected now
    _run_virtual(clock, link, car, 0.5, every=lambda now: car.send(_status(2)))
    snap = link.snapshot()
    assert snap.restarts == 1 and link.peer_boot_id == 0x2222 and snap.rejected == 1
    n = car.dec.stats.frames
    assert link.send(link.command(0.0, 5.0))
    car.service()
    assert car.dec.stats.frames > n and car.dec.stats.rejected == 0
    link.close()
    car.tr.close()
