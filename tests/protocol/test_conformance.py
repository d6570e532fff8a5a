"""One conformance suite over every transport: the in-memory pair, loop://, a real pty, a
socket:// to a local listener and Zenoh between two processes on 127.0.0.1.

The peer is ``python -m protocol echo`` in a child process (pty, socket, zenoh), a thread
(memory), or the loop itself (loop://, which returns what is written). Everything synchronizes
on messages: a ready line from the child, then Ping until Pong; timeouts only bound the test.
"""

from __future__ import annotations

import json
import random
import select
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from protocol.channel import random_message
from protocol.cli import serve_echo
from protocol.codec import DatagramDecoder, Encoder, Frame, StreamDecoder
from protocol.errors import LinkLost
from protocol.messages import Message, Ping, Pong, examples
from protocol.transports import Transport, open_transport

ROOT = Path(__file__).resolve().parents[2]
KINDS = ["memory", "loop", "pty", "socket", "zenoh"]
LOSABLE = ["memory", "pty", "socket", "zenoh"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def read_line(proc: subprocess.Popen[str], timeout_s: float) -> str:
    assert proc.stdout is not None
    r, _, _ = select.select([proc.stdout], [], [], timeout_s)
    if not r:
        raise AssertionError(f"child printed nothing within {timeout_s} s")
    line = proc.stdout.readline()
    if not line:
        err = proc.stderr.read() if proc.stderr else ""
        raise AssertionError(f"child exited: {err}")
    return line


@dataclass
class Peer:
    kind: str
    ground: Transport
    kill: Any
    cleanup: list[Any] = field(default_factory=list)

    @property
    def echo_is_identity(self) -> bool:
        return self.kind == "loop"


def spawn_echo(url: str) -> tuple[subprocess.Popen[str], dict[str, Any]]:
    proc = subprocess.Popen([sys.executable, "-m", "protocol", "echo", "--link", url],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        ready = json.loads(read_line(proc, 30.0))
    except BaseException:
        proc.kill()
        proc.wait()
        raise
    assert ready["ready"] is True
    return proc, ready


def make_peer(kind: str) -> Peer:
    if kind == "memory":
        name = f"memory://conf-{uuid.uuid4().hex}"
        car = open_transport(name, role="car")
        ground = open_transport(name, role="ground")
        stop = threading.Event()
        th = threading.Thread(target=serve_echo, args=(car,), kwargs={"stop": stop.is_set},
                              daemon=True)
        th.start()

        def kill() -> None:
            stop.set()
            th.join(10)
            car.close()

        return Peer(kind, ground, kill, [kill])
    if kind == "loop":
        return Peer(kind, open_transport("loop://"), None)
    if kind == "pty":
        proc, ready = spawn_echo("pty://")
        ground = open_transport(ready["slave_path"])
    elif kind == "socket":
        proc, ready = spawn_echo("socket://127.0.0.1:0?listen=1")
        ground = open_transport(f"socket://127.0.0.1:{ready['address'][1]}")
    else:
        port = free_port()
        prefix = f"conf/{uuid.uuid4().hex[:12]}"
        proc, _ = spawn_echo(f"zenoh://{prefix}?listen=tcp/127.0.0.1:{port}")
        ground = open_transport(f"zenoh://{prefix}?connect=tcp/127.0.0.1:{port}")
        assert ground.wait_peer(20.0), "zenoh peer's liveliness token never seen"

    def kill_proc() -> None:
        proc.kill()
        proc.wait(10)

    return Peer(kind, ground, kill_proc, [kill_proc])


class Conversation:
    """The ground side of a link: encode, write, read and decode."""

    def __init__(self, peer: Peer) -> None:
        self.peer = peer
        self.link = peer.ground
        self.enc = Encoder()
        self.dec: StreamDecoder | DatagramDecoder = (
            DatagramDecoder() if self.link.datagram else StreamDecoder())

    def send(self, msg: Message) -> None:
        data = (self.enc.encode_datagram(msg, 0) if self.link.datagram
                else self.enc.encode(msg, 0))
        self.link.write(data)

    def receive(self, n: int, timeout_s: float = 10.0) -> list[Frame]:
        got: list[Frame] = []
        deadline = time.monotonic() + timeout_s
        while len(got) < n and time.monotonic() < deadline:
            data = self.link.read(0.1)
            if data:
                got += self.dec.feed(data, int(time.monotonic() * 1000))
        return got

    def expected(self, msg: Message) -> Message:
        if isinstance(msg, Ping) and not self.peer.echo_is_identity:
            return Pong(msg.nonce, msg.t_ms)
        return msg

    def sync(self, timeout_s: float = 20.0) -> None:
        """Ping until the first answer: the peer's subscription/route is up."""
        deadline = time.monotonic() + timeout_s
        nonce = 0
        while time.monotonic() < deadline:
            nonce += 1
            self.send(Ping(nonce, 0))
            for f in self.receive(1, 0.2):
                if f.msg == self.expected(Ping(nonce, 0)):
                    self.receive(10, 0.2)  # drain late answers to earlier pings
                    return
        raise AssertionError("no answer to Ping")


@pytest.fixture(params=KINDS)
def conv(request: pytest.FixtureRequest) -> Iterator[Conversation]:
    peer = make_peer(request.param)
    c = Conversation(peer)
    try:
        c.sync()
        yield c
    finally:
        for f in peer.cleanup:
            f()
        peer.ground.close()


def test_every_message_type_round_trips(conv: Conversation) -> None:
    rng = random.Random(7)
    msgs = examples() + [random_message(rng) for _ in range(40)]
    for msg in msgs:
        conv.send(msg)
        got = conv.receive(1)
        assert [f.msg for f in got] == [conv.expected(msg)]
    assert conv.dec.stats.crc_errors == 0 and conv.dec.stats.malformed == 0


def test_split_writes_and_garbage_do_not_break_the_link(conv: Conversation) -> None:
    msg = Ping(0xABCD, 1234)
    frame = conv.enc.encode(msg, 0)
    if conv.link.datagram:
        conv.link.write(b"\x01\x02garbage datagram")
        conv.link.write(conv.enc.encode_datagram(msg, 0))
    else:
        conv.link.write(b"\x13\x00garbage\xff")
        for a, b in ((0, 3), (3, 9), (9, len(frame))):
            conv.link.write(frame[a:b])
    got = conv.receive(1)
    assert [f.msg for f in got] == [conv.expected(msg)]


def test_ping_pong_round_trips_in_order(conv: Conversation) -> None:
    n = 30
    for i in range(n):
        conv.send(Ping(i, i * 7))
    got = conv.receive(n)
    assert [f.msg for f in got] == [conv.expected(Ping(i, i * 7)) for i in range(n)]
    assert conv.dec.stats.lost == 0


@pytest.mark.parametrize("kind", LOSABLE)
def test_peer_gone_is_a_clean_link_lost(kind: str) -> None:
    peer = make_peer(kind)
    c = Conversation(peer)
    try:
        c.sync()
        peer.kill()
        deadline = time.monotonic() + 15.0
        with pytest.raises(LinkLost):
            while time.monotonic() < deadline:
                c.link.read(0.1)
        # writing to a lost link is LinkLost too, never another exception
        with pytest.raises(LinkLost):
            for _ in range(50):
                c.link.write(c.enc.encode(Ping(1, 1), 0))
                c.link.read(0.05)
    finally:
        for f in peer.cleanup:
            f()
        peer.ground.close()
