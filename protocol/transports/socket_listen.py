"""``socket://HOST:PORT?listen=1``: a TCP listener serving one client at a time.

The emulator side of ``socket://``: the ground station connects with the plain pyserial URL.
Port 0 binds a free port; ``address`` gives the bound ``(host, port)``. Before a client
connects ``read`` waits for one (b"" on timeout) and ``write`` drops the data (a radio nobody
listens to). When the client goes away, ``read``/``write`` raise LinkLost once; the next call
waits for a new client.
"""

from __future__ import annotations

import select
import socket
from urllib.parse import urlsplit

from protocol.errors import LinkLost, UsageError
from protocol.transports.base import Transport


class SocketListenTransport(Transport):
    """A listening TCP socket bound to HOST:PORT (default host 127.0.0.1)."""

    datagram = False

    def __init__(self, url: str) -> None:
        self.url = url
        parts = urlsplit(url)
        host = parts.hostname or "127.0.0.1"
        try:
            port = parts.port or 0
        except ValueError:
            raise UsageError(f"{url}: bad port") from None
        self._listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._listener.bind((host, port))
        except OSError as e:
            self._listener.close()
            raise UsageError(f"{url}: cannot listen: {e}") from None
        self._listener.listen(1)
        self.address: tuple[str, int] = self._listener.getsockname()[:2]
        self._conn: socket.socket | None = None
        self._closed = False

    @property
    def connected(self) -> bool:
        return self._conn is not None

    def _accept(self, timeout_s: float) -> bool:
        r, _, _ = select.select([self._listener], [], [], max(0.0, timeout_s))
        if not r:
            return False
        conn, _ = self._listener.accept()
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._conn = conn
        return True

    def wait_peer(self, timeout_s: float) -> bool:
        return self._conn is not None or self._accept(timeout_s)

    def _lost(self, why: str) -> LinkLost:
        if self._conn is not None:
            self._conn.close()
            self._conn = None
        return LinkLost(f"{self.url}: client {why}")

    def read(self, timeout_s: float) -> bytes:
        if self._closed:
            raise UsageError(f"{self.url}: read after close")
        if self._conn is None and not self._accept(timeout_s):
            return b""
        conn = self._conn
        assert conn is not None
        try:
            r, _, _ = select.select([conn], [], [], max(0.0, timeout_s))
            if not r:
                return b""
            data = conn.recv(4096)
        except OSError as e:
            raise self._lost(f"error: {e}") from None
        if not data:
            raise self._lost("disconnected")
        return data

    def write(self, data: bytes) -> None:
        if self._closed:
            raise UsageError(f"{self.url}: write after close")
        if self._conn is None and not self._accept(0.0):
            return
        assert self._conn is not None
        try:
            self._conn.sendall(data)
        except OSError as e:
            raise self._lost(f"error: {e}") from None

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._conn is not None:
            self._conn.close()
            self._conn = None
        self._listener.close()
