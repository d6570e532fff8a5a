"""Errors of the protocol package.

Two kinds, as in h11: :class:`UsageError` when the caller misuses the API (a message field out
of range, a key of the wrong length, an unknown URL) and :class:`ProtocolError` when the peer
sent bad bytes. The decoders never raise :class:`ProtocolError`: they count it in
:class:`protocol.link.LinkStats` and go on. :class:`LinkLost` is raised by a transport when the
peer is gone. Any other exception escaping this package is a bug.
"""

from __future__ import annotations


class Error(Exception):
    """Base class of every error this package raises on purpose."""


class UsageError(Error, ValueError):
    """The caller misused the API (bad argument, field out of range, unknown URL)."""


class ProtocolError(Error):
    """The peer sent bytes that are not a valid frame.

    ``kind`` is the statistics counter the rejection is counted in (``"crc_errors"``,
    ``"malformed"``, ``"unsigned"``, ``"bad_signature"``, ``"replayed"``, ``"stale"``) and
    ``reason`` a short human-readable explanation naming the byte or field.
    """

    def __init__(self, kind: str, reason: str) -> None:
        super().__init__(f"{kind}: {reason}")
        self.kind = kind
        self.reason = reason


class LinkLost(Error, ConnectionError):
    """The transport's peer is gone (pty master closed, socket reset, Zenoh peer's lease ended)."""
