"""``memory://NAME``: an in-process pair of transports for unit tests (thread-safe)."""

from __future__ import annotations

import queue
import threading
from urllib.parse import urlsplit

from protocol.errors import LinkLost, UsageError
from protocol.transports.base import Transport

_CLOSED = object()
_lock = threading.Lock()
_pairs: dict[str, dict[str, MemoryTransport]] = {}


class MemoryTransport(Transport):
    """One end of an in-memory pair. Stream mode: ``read`` returns everything queued;
    datagram mode: one written chunk per ``read``."""

    def __init__(self, url: str, name: str, role: str, datagram: bool) -> None:
        self.url = url
        self.name = name
        self.role = role
        self.datagram = datagram
        self.inbox: queue.Queue[object] = queue.Queue()
        self.peer: MemoryTransport | None = None
        self.claimed = False
        self.closed = False
        self._peer_gone = False

    def write(self, data: bytes) -> None:
        if self.closed:
            raise UsageError(f"{self.url}: write after close")
        peer = self.peer
        if peer is None or peer.closed or self._peer_gone:
            raise LinkLost(f"{self.url}: peer closed")
        if data:
            peer.inbox.put(bytes(data))

    def read(self, timeout_s: float) -> bytes:
        if self.closed:
            raise UsageError(f"{self.url}: read after close")
        if self._peer_gone:
            raise LinkLost(f"{self.url}: peer closed")
        try:
            item = self.inbox.get(timeout=max(0.0, timeout_s)) if timeout_s > 0 else \
                self.inbox.get_nowait()
        except queue.Empty:
            return b""
        if item is _CLOSED:
            self._peer_gone = True
            raise LinkLost(f"{self.url}: peer closed")
        assert isinstance(item, bytes)
        if self.datagram:
            return item
        chunks = [item]
        while True:
            try:
                nxt = self.inbox.get_nowait()
            except queue.Empty:
                break
            if nxt is _CLOSED:
                self.inbox.put(_CLOSED)  # report it on the next read, after this data
                break
            assert isinstance(nxt, bytes)
            chunks.append(nxt)
        return b"".join(chunks)

    def close(self) -> None:
        with _lock:
            if self.closed:
                return
            self.closed = True
            if self.peer is not None:
                self.peer.inbox.put(_CLOSED)
            pair = _pairs.get(self.name)
            if pair is not None and all(t.closed or not t.claimed for t in pair.values()):
                del _pairs[self.name]


def open_memory(url: str, role: str, datagram: bool = False) -> MemoryTransport:
    """The ``role`` end of the pair named by ``memory://NAME`` (created on first use)."""
    parts = urlsplit(url)
    name = (parts.netloc + parts.path).strip("/")
    if not name:
        raise UsageError(f"{url}: memory URL needs a name, e.g. memory://link1")
    with _lock:
        pair = _pairs.get(name)
        if pair is None:
            g = MemoryTransport(url, name, "ground", datagram)
            c = MemoryTransport(url, name, "car", datagram)
            g.peer, c.peer = c, g
            pair = _pairs[name] = {"ground": g, "car": c}
        end = pair[role]
        if end.claimed:
            raise UsageError(f"{url}: the {role} end is already open")
        if end.datagram != datagram:
            raise UsageError(f"{url}: both ends must agree on datagram={end.datagram}")
        end.claimed = True
        end.url = url
        return end
