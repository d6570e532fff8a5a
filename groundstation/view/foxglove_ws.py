"""The same channels on a Foxglove WebSocket server (protocol ``foxglove.websocket.v1``),
served by the ``foxglove-sdk`` package: a Foxglove user opens *Open connection* ->
``ws://127.0.0.1:PORT`` and sees the mission live, with the schemas the MCAP log uses.

Each channel is JSON-encoded with its JSON schema (:data:`groundstation.view.hub.CHANNEL_SCHEMAS`);
a team's ``/car<id>/pose`` channels (``foxglove.PoseInFrame``) are added as their cars appear.
The SDK's server runs on its own (native) threads; a slow client loses messages, never blocks
the hub.
"""

from __future__ import annotations

import json
from typing import Any

from groundstation.view.hub import CHANNEL_SCHEMAS

__all__ = ["FoxgloveSink"]


class FoxgloveSink:
    """A hub sink serving Foxglove's WebSocket protocol on ``host:port`` (0 = a free port;
    read ``self.port`` / ``self.url``). Raises ``OSError`` when the port cannot be bound."""

    def __init__(self, port: int = 8765, host: str = "127.0.0.1",
                 name: str = "groundstation") -> None:
        import foxglove

        self._ctx = foxglove.Context()
        try:
            self._server = foxglove.start_server(name=name, host=host, port=port,
                                                 context=self._ctx)
        except Exception as exc:   # the SDK raises its own error type for a busy port
            raise OSError(f"Foxglove server on {host}:{port}: {exc}") from None
        self.port = int(self._server.port)
        self.url = f"ws://{host}:{self.port}"
        self._channels: dict[str, Any] = {
            topic: foxglove.Channel(topic, schema=schema, context=self._ctx)
            for topic, schema in CHANNEL_SCHEMAS.items()}
        self.sent = 0

    def send(self, batch: list[tuple[str, int, Any, bool]]) -> None:
        for topic, t_ns, msg, _ in batch:
            ch = self._channels.get(topic)
            if ch is None and topic.endswith("/pose"):     # a team's /car<id>/pose
                import foxglove

                ch = self._channels[topic] = foxglove.Channel(
                    topic, schema=CHANNEL_SCHEMAS["/pose"], context=self._ctx)
            if ch is None or not ch.has_sinks():
                continue
            ch.base.log(json.dumps(msg, separators=(",", ":")).encode(), int(t_ns))
            self.sent += 1

    def close(self) -> None:
        self._server.stop()
        for ch in self._channels.values():
            ch.close()
