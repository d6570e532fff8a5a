"""``zenoh://PREFIX?mode=peer&listen=tcp/127.0.0.1:7447`` (or ``&connect=...``).

One Zenoh sample is one frame body (a datagram, no COBS). The car publishes on ``PREFIX/up``
and subscribes to ``PREFIX/down``; the ground station the other way round. Defaults chosen for
a control link on one machine or a LAN: listen on 127.0.0.1 only (``tcp/127.0.0.1:0`` when
neither ``listen`` nor ``connect`` is given), multicast scouting off, publications best-effort
with drop congestion control, express (no batching), real-time priority, and a short lease
(``lease_ms``, default 1000) so that a vanished peer is noticed within about a second.

Presence: each side declares the liveliness token ``PREFIX/alive/<role>`` and watches the
peer's. When a peer seen once drops its token (closed session or expired lease), ``read`` and
``write`` raise LinkLost until it is back.
"""

from __future__ import annotations

import contextlib
import json
import queue
import threading
from typing import Any

import zenoh

from protocol.errors import LinkLost, UsageError
from protocol.transports.base import Transport, _query

_LOST = object()
_ALLOWED = {"mode", "listen", "connect", "lease_ms"}


def zenoh_config(mode: str, listen: list[str], connect: list[str], lease_ms: int) -> Any:
    """The zenoh.Config used by :class:`ZenohTransport` (exposed for tests and tools)."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    conf.insert_json5("transport/link/tx/lease", str(lease_ms))
    conf.insert_json5("transport/link/tx/keep_alive", "4")
    # Drop congestion control stays (a stale command is worth nothing), but with room to
    # breathe: Zenoh's defaults (2 batches per priority, drop after 1 ms) lost ~0.5 % of the
    # 30 Hz frames on a loaded 2-core machine when the TX thread was scheduled late. 16 batches
    # and a 20 ms wait (under one ADC period) lose none there; a peer that really cannot keep up
    # still sees drops instead of a blocked sender.
    conf.insert_json5("transport/link/tx/queue/size/real_time", "16")
    conf.insert_json5("transport/link/tx/queue/congestion_control/drop/wait_before_drop",
                      "20000")   # microseconds
    return conf


class ZenohTransport(Transport):
    """A Zenoh session publishing our frames and subscribing to the peer's."""

    datagram = True

    def __init__(self, url: str, role: str) -> None:
        self.url = url
        rest = url.split("://", 1)[1]
        prefix = rest.split("?", 1)[0].strip("/")
        if not prefix or any(c in prefix for c in "*$#"):
            raise UsageError(f"{url}: zenoh URL needs a plain key prefix, e.g. zenoh://testbed")
        q = _query(url) if "?" in url else {}
        unknown = sorted(set(q) - _ALLOWED)
        if unknown:
            raise UsageError(f"{url}: unknown parameter(s) {', '.join(unknown)} "
                             f"(known: {', '.join(sorted(_ALLOWED))})")
        mode = q.get("mode", "peer")
        if mode not in ("peer", "client"):
            raise UsageError(f"{url}: mode must be peer or client, got {mode!r}")
        listen = [e for e in q.get("listen", "").split(",") if e]
        connect = [e for e in q.get("connect", "").split(",") if e]
        if not listen and not connect and mode == "peer":
            listen = ["tcp/127.0.0.1:0"]
        try:
            lease_ms = int(q.get("lease_ms", "1000"))
        except ValueError:
            raise UsageError(f"{url}: lease_ms must be an integer") from None
        self.prefix = prefix
        self.role = role
        peer = "ground" if role == "car" else "car"
        tx, rx = ("up", "down") if role == "car" else ("down", "up")
        self._q: queue.Queue[object] = queue.Queue()
        self._cv = threading.Condition()
        self._peer_alive = False
        self._lost = False
        self._closed = False
        try:
            self._session = zenoh.open(zenoh_config(mode, listen, connect, lease_ms))
        except zenoh.ZError as e:
            raise UsageError(f"{url}: cannot open zenoh session: {e}") from None
        self._pub = self._session.declare_publisher(
            f"{prefix}/{tx}",
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
            reliability=zenoh.Reliability.BEST_EFFORT,
        )
        self._sub = self._session.declare_subscriber(f"{prefix}/{rx}", self._on_sample)
        live = self._session.liveliness()
        self._token = live.declare_token(f"{prefix}/alive/{role}")
        self._live_sub = live.declare_subscriber(f"{prefix}/alive/{peer}", self._on_live,
                                                 history=True)

    # callbacks run on Zenoh's threads
    def _on_sample(self, sample: Any) -> None:
        self._q.put(sample.payload.to_bytes())

    def _on_live(self, sample: Any) -> None:
        with self._cv:
            if sample.kind == zenoh.SampleKind.PUT:
                self._peer_alive = True
                self._lost = False
            elif self._peer_alive:
                self._peer_alive = False
                self._lost = True
                self._q.put(_LOST)
            self._cv.notify_all()

    @property
    def peer_alive(self) -> bool:
        return self._peer_alive

    def wait_peer(self, timeout_s: float) -> bool:
        with self._cv:
            return self._cv.wait_for(lambda: self._peer_alive, timeout=max(0.0, timeout_s))

    def read(self, timeout_s: float) -> bytes:
        if self._closed:
            raise UsageError(f"{self.url}: read after close")
        try:
            item = self._q.get(timeout=timeout_s) if timeout_s > 0 else self._q.get_nowait()
        except queue.Empty:
            if self._lost:
                raise LinkLost(f"{self.url}: peer lost (liveliness token gone)") from None
            return b""
        if item is _LOST:
            if self._lost:
                raise LinkLost(f"{self.url}: peer lost (liveliness token gone)")
            return b""
        assert isinstance(item, bytes)
        return item

    def write(self, data: bytes) -> None:
        if self._closed:
            raise UsageError(f"{self.url}: write after close")
        if self._lost:
            raise LinkLost(f"{self.url}: peer lost (liveliness token gone)")
        self._pub.put(bytes(data))

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for obj in (self._live_sub, self._token, self._sub, self._pub):
            with contextlib.suppress(zenoh.ZError):
                obj.undeclare()
        self._session.close()
