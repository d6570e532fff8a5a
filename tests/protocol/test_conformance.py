"""One conformance suite over every transport: the in-memory pair, loop://, a real pty, a
socket:// to a local listener and Zenoh between two processes on 127.0.0.1.

The peer is ``python -m protocol echo`` in a child process (pty, socket, zenoh), a thread
(memory), or the loop itself (loop://, which returns what is written). Everything synchronizes
on messages: a ready line from the child, then Ping until Pong; timeouts only bound the test.
"""

from __future__ import annotations

import random
import time
from collections.abc import Iterator

import pytest

from protocol.channel import random_message
from protocol.errors import LinkLost
from protocol.messages import Ping, examples
from tests.protocol.peers import Conversation, make_peer

KINDS = ["memory", "loop", "pty", "socket", "zenoh"]
LOSABLE = ["memory", "pty", "socket", "zenoh"]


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
