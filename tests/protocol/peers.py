"""Peers for the transport tests: echo children, the in-memory echo thread, a conversation."""

from __future__ import annotations

import json
import select
import socket
import subprocess
import sys
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from protocol.cli import serve_echo
from protocol.codec import DatagramDecoder, Encoder, Frame, StreamDecoder
from protocol.messages import Message, Ping, Pong
from protocol.transports import Transport, open_transport

ROOT = Path(__file__).resolve().parents[2]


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
