"""What every transport shares: the :class:`Transport` base class and URL query helpers.

The transports' modules import this, never the package itself, so that the package (which
picks one of them by URL) and the transports import in one direction only.
"""

from __future__ import annotations

from typing import Literal
from urllib.parse import parse_qs, urlsplit

Role = Literal["ground", "car"]


class Transport:
    """Bytes to and from one peer.

    ``write(data)`` sends (a whole frame; on a datagram transport one call is one datagram);
    ``read(timeout_s)`` returns what arrived, ``b""`` on timeout, one datagram per call on a
    datagram transport; ``close()`` is idempotent. Both raise :class:`LinkLost` when the peer
    is gone and :class:`UsageError` after ``close()``.
    """

    url: str = ""
    datagram: bool = False

    def write(self, data: bytes) -> None:
        raise NotImplementedError

    def read(self, timeout_s: float) -> bytes:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def wait_peer(self, timeout_s: float) -> bool:
        """Wait until the peer is known to be there (Zenoh: its liveliness token); stream
        transports return True at once. Use it before the first write when loss matters."""
        return True

    def __enter__(self) -> Transport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.url}>"


def _query(url: str) -> dict[str, str]:
    q = parse_qs(urlsplit(url).query, keep_blank_values=True)
    return {k: v[-1] for k, v in q.items()}


def _strip_query(url: str, drop: set[str]) -> str:
    """``url`` without the query parameters in ``drop`` (they are ours, not pyserial's)."""
    if "?" not in url:
        return url
    base, query = url.split("?", 1)
    keep = [p for p in query.split("&") if p and p.split("=", 1)[0] not in drop]
    return base + ("?" + "&".join(keep) if keep else "")
