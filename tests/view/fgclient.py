"""A small Foxglove WebSocket client (protocol ``foxglove.sdk.v1`` / ``foxglove.websocket.v1``) for the tests, on the
``websockets`` package: it reads the server's ``advertise``, subscribes to the topics asked
for and collects ``(topic, log_time_ns, message)`` of JSON channels with their schemas."""

from __future__ import annotations

import json
import struct
import time
from typing import Any

from websockets.sync.client import connect

#: the Foxglove SDK's server speaks ``foxglove.sdk.v1`` (the successor of ``foxglove.websocket.v1``,
#: the same messages); the Foxglove app offers both
SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")


def collect(url: str, topics: set[str], *, per_topic: int = 1, timeout_s: float = 60.0
            ) -> tuple[dict[str, dict[str, Any]], list[tuple[str, int, Any]]]:
    """Connect to ``url``, subscribe to ``topics``, return (the advertised channels by topic,
    the messages received) once every topic has ``per_topic`` messages (or at the timeout)."""
    channels: dict[str, dict[str, Any]] = {}
    by_sub: dict[int, str] = {}
    got: list[tuple[str, int, Any]] = []
    counts: dict[str, int] = {}
    t_end = time.monotonic() + timeout_s
    with connect(url, subprotocols=list(SUBPROTOCOLS), open_timeout=10) as ws:  # type: ignore[arg-type]
        assert ws.subprotocol in SUBPROTOCOLS
        while time.monotonic() < t_end:
            try:
                raw = ws.recv(timeout=max(0.05, t_end - time.monotonic()))
            except TimeoutError:
                break
            if isinstance(raw, str):
                msg = json.loads(raw)
                if msg.get("op") == "advertise":
                    subs = []
                    for ch in msg["channels"]:
                        channels[ch["topic"]] = ch
                        if ch["topic"] in topics and ch["topic"] not in by_sub.values():
                            sid = len(by_sub) + 1
                            by_sub[sid] = ch["topic"]
                            subs.append({"id": sid, "channelId": ch["id"]})
                    if subs:
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                continue
            if raw[0] != 0x01:     # 0x01 = message data
                continue
            sid, t_ns = struct.unpack_from("<IQ", raw, 1)
            topic = by_sub.get(sid)
            if topic is None:
                continue
            got.append((topic, t_ns, json.loads(bytes(raw[13:]))))
            counts[topic] = counts.get(topic, 0) + 1
            if all(counts.get(t, 0) >= per_topic for t in topics):
                break
    return channels, got
