"""Transports chosen by URL: serial and any pyserial URL, Zenoh, and an in-memory pair.

The only I/O of the protocol package. Every transport moves bytes, never messages: pair it with
:class:`protocol.codec.StreamDecoder` (``datagram`` False) or
:class:`protocol.codec.DatagramDecoder` (``datagram`` True).

URLs (see docs/architecture.md and docs/protocol.md):

- ``serial:///dev/ttyUSB0?baud=115200`` and any pyserial URL: ``loop://``,
  ``socket://127.0.0.1:PORT`` (connect), a plain device path such as a pty slave ``/dev/pts/5``;
- ``socket://127.0.0.1:PORT?listen=1``: listen on that address and serve one client at a time
  (port 0 picks a free port, read it back from ``transport.address``);
- ``pty://``: create a pseudo-terminal and serve its master; the slave's path is
  ``transport.slave_path`` (what the other side opens as a serial port);
- ``zenoh://PREFIX?mode=peer&listen=tcp/127.0.0.1:7447`` or ``&connect=...``: the car publishes on
  ``PREFIX/up`` and subscribes to ``PREFIX/down``, the ground station the other way round;
- ``memory://NAME``: in-process pair; the first open with ``role="ground"`` and the first with
  ``role="car"`` are its two ends (``?datagram=1`` makes it a datagram pair).
"""

from __future__ import annotations

from urllib.parse import urlsplit

from protocol.errors import LinkLost, UsageError
from protocol.transports.base import Role, Transport, _query


def _flag(q: dict[str, str], name: str) -> bool:
    v = q.get(name, "0").lower()
    if v in ("1", "true", "yes", "on", ""):
        return True
    if v in ("0", "false", "no", "off"):
        return False
    raise UsageError(f"URL parameter {name}={v!r}: expected 1 or 0")


def open_transport(url: str, role: Role = "ground") -> Transport:
    """Open the transport named by ``url`` for ``role`` ("ground" or "car").

    Raises UsageError for a malformed URL or role, LinkLost when the peer cannot be reached
    (connection refused, device missing).
    """
    if role not in ("ground", "car"):
        raise UsageError(f"role must be 'ground' or 'car', got {role!r}")
    if not isinstance(url, str) or not url:
        raise UsageError(f"transport URL must be a non-empty string, got {url!r}")
    scheme = urlsplit(url).scheme.lower() if "://" in url else ""
    q = _query(url) if "?" in url else {}
    if scheme == "memory":
        from protocol.transports.memory import open_memory

        return open_memory(url, role, datagram=_flag(q, "datagram"))
    if scheme == "zenoh":
        from protocol.transports.zenoh_link import ZenohTransport

        return ZenohTransport(url, role)
    if scheme == "pty":
        from protocol.transports.pty_master import PtyMasterTransport

        return PtyMasterTransport(url)
    if scheme == "socket" and _flag(q, "listen"):
        from protocol.transports.socket_listen import SocketListenTransport

        return SocketListenTransport(url)
    from protocol.transports.serial_url import SerialTransport

    return SerialTransport(url)


__all__ = ["LinkLost", "Role", "Transport", "UsageError", "open_transport"]
