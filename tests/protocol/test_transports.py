"""Transport details beyond the conformance suite: URL handling, the in-memory pair, the
socket listener, pty buffering, Zenoh configuration and lease."""

from __future__ import annotations

import json
import os
import signal
import socket
import uuid

import pytest

from protocol.codec import DatagramDecoder, Encoder, Frame, StreamDecoder
from protocol.errors import LinkLost, UsageError
from protocol.messages import Ping, Pong
from protocol.transports import open_transport
from tests.protocol.peers import Conversation, Peer, free_port, spawn_echo


@pytest.mark.parametrize("url, role", [
    ("", "ground"), ("memory://", "ground"), ("loop://", "pilot"), ("serial://", "ground"),
    ("loop://?baud=fast", "ground"), ("zenoh://", "car"), ("zenoh://a/*", "car"),
    ("zenoh://a?mode=router", "car"), ("zenoh://a?colour=red", "car"),
    ("socket://127.0.0.1:0?listen=maybe", "car"), ("nosuch://x", "ground"),
])
def test_bad_urls_are_usage_errors(url, role):
    with pytest.raises(UsageError):
        open_transport(url, role=role)


def test_unreachable_peers_are_link_lost():
    with pytest.raises(LinkLost):
        open_transport(f"socket://127.0.0.1:{free_port()}")  # nobody listens
    with pytest.raises(LinkLost):
        open_transport("/dev/does-not-exist-tty")


def test_memory_pair_semantics():
    name = f"memory://t-{uuid.uuid4().hex}"
    g = open_transport(name, role="ground")
    c = open_transport(name, role="car")
    with pytest.raises(UsageError):
        open_transport(name, role="car")
    g.write(b"ab")
    g.write(b"cd")
    assert c.read(1.0) == b"abcd"  # a stream: everything queued
    assert c.read(0.0) == b""
    c.write(b"x")
    c.close()
    assert g.read(1.0) == b"x"  # data written before close still arrives
    with pytest.raises(LinkLost):
        g.read(1.0)
    with pytest.raises(LinkLost):
        g.write(b"y")
    with pytest.raises(UsageError):
        c.read(0.0)
    g.close()
    g2 = open_transport(name, role="ground")  # both closed: a fresh pair
    c2 = open_transport(name, role="car")
    g2.write(b"z")
    assert c2.read(1.0) == b"z"
    g2.close()
    c2.close()


def test_memory_datagram_pair_keeps_boundaries():
    name = f"memory://d-{uuid.uuid4().hex}?datagram=1"
    g = open_transport(name, role="ground")
    c = open_transport(name, role="car")
    assert g.datagram and c.datagram
    enc = Encoder()
    for i in range(3):
        g.write(enc.encode_datagram(Ping(i, i), 0))
    dec = DatagramDecoder()
    got = [dec.feed(c.read(1.0), 0)[0].msg for _ in range(3)]
    assert got == [Ping(0, 0), Ping(1, 1), Ping(2, 2)]
    g.close()
    c.close()


def test_socket_listener_serves_one_client_after_another():
    lst = open_transport("socket://127.0.0.1:0?listen=1", role="car")
    try:
        port = lst.address[1]  # type: ignore[attr-defined]
        lst.write(b"nobody listens")  # dropped, no error
        assert lst.read(0.05) == b""
        for round_ in range(2):
            client = open_transport(f"socket://127.0.0.1:{port}")
            assert lst.wait_peer(10.0)
            lst.write(b"hello %d" % round_)
            got = b""
            while len(got) < 7:
                got += client.read(5.0)
            assert got == b"hello %d" % round_
            client.write(b"ping")
            assert lst.read(5.0) == b"ping"
            client.close()
            with pytest.raises(LinkLost):
                while True:
                    lst.read(5.0)
    finally:
        lst.close()


def test_pty_keeps_bytes_written_before_the_slave_is_opened():
    master = open_transport("pty://", role="car")
    try:
        frame = Encoder().encode(Ping(5, 6), 0)
        master.write(frame)
        slave = open_transport(master.slave_path + "?baud=115200")  # type: ignore[attr-defined]
        got = b""
        while len(got) < len(frame):
            chunk = slave.read(5.0)
            assert chunk, "timed out"
            got += chunk
        assert got == frame
        slave.write(b"back")
        assert master.read(5.0) == b"back"
        master.close()  # the master goes away: the slave side sees a clean LinkLost
        with pytest.raises(LinkLost):
            slave.read(5.0)
        with pytest.raises(LinkLost):
            slave.write(frame)
        slave.close()
    finally:
        master.close()


def test_zenoh_config_defaults():
    from protocol.transports.zenoh_link import zenoh_config

    conf = zenoh_config("peer", ["tcp/127.0.0.1:0"], [], 1000)
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    assert json.loads(conf.get_json("transport/link/tx/lease")) == 1000


def test_zenoh_peer_that_stops_answering_is_lost_after_the_lease():
    """SIGSTOP keeps the child's TCP connection open: only the 1 s lease can notice it."""
    port = free_port()
    prefix = f"lease/{uuid.uuid4().hex[:12]}"
    proc, _ = spawn_echo(f"zenoh://{prefix}?listen=tcp/127.0.0.1:{port}")
    ground = open_transport(f"zenoh://{prefix}?connect=tcp/127.0.0.1:{port}")
    try:
        assert ground.wait_peer(20.0)
        conv = Conversation(Peer("zenoh", ground, None))
        conv.sync()
        conv.send(Ping(77, 1))
        assert [f.msg for f in conv.receive(1)] == [Pong(77, 1)]
        os.kill(proc.pid, signal.SIGSTOP)
        with pytest.raises(LinkLost):
            for _ in range(200):  # bounded: 20 s
                ground.read(0.1)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        ground.close()


def test_free_port_helper_gives_a_bindable_port():
    p = free_port()
    with socket.socket() as s:
        s.bind(("127.0.0.1", p))


def test_pty_master_drops_instead_of_blocking_when_nobody_reads():
    master = open_transport("pty://", role="car")
    try:
        master.write_timeout_s = 0.05  # type: ignore[attr-defined]
        chunk = Encoder().encode(Ping(1, 2), 0) * 1000
        for _ in range(20):  # ~400 kB into a pty nobody reads: must return, not hang
            master.write(chunk)
        assert master.dropped_bytes > 0  # type: ignore[attr-defined]
        # a reader that comes later still finds intact frames after the buffered bytes
        slave = open_transport(master.slave_path)  # type: ignore[attr-defined]
        dec = StreamDecoder()
        got: list[Frame] = []
        while not got:
            data = slave.read(5.0)
            assert data
            got = dec.feed(data, 0)
        assert got[0].msg == Ping(1, 2)
        slave.close()
    finally:
        master.close()
