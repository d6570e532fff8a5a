""":class:`LiveView`: the publisher, the view's thread and its sinks, started and stopped
together (what ``run_mission`` uses)."""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from groundstation.view.hub import LogSink, Sink, ViewHub
from groundstation.view.publisher import ViewConfig, ViewPublisher

__all__ = ["LiveView", "ViewOptions"]


@dataclass(frozen=True)
class ViewOptions:
    """``page``: serve the page (``port`` on 127.0.0.1, 0 = a free port); ``foxglove_port``:
    the Foxglove WebSocket server's port (``None``: none; when the port is taken a free one
    is used and printed); ``source``: the true source to draw (demo only);
    ``camera_period_s``: the page's camera rate (s between frames)."""

    page: bool = True
    port: int = 0
    foxglove_port: int | None = 8765
    source: tuple[float, float] | None = None
    camera_period_s: float = 0.1


class LiveView:
    """Starts the sinks that ``options`` asks for (and :class:`LogSink` when ``log`` is
    given), the hub thread, and publishes ``config``. ``publisher.publish`` is the mission's
    hook; :meth:`close` ends it all (the pages are told the stream ended)."""

    def __init__(self, options: ViewOptions | None, clock: Any, config: ViewConfig, *,
                 log: Any = None, tracker: Any = None,
                 say: Callable[[str], None] = print) -> None:
        self.publisher = ViewPublisher()
        self.web: Any = None
        self.foxglove: Any = None
        sinks: list[Sink] = []
        opts = options
        if opts is not None and opts.foxglove_port is not None:
            from groundstation.view.foxglove_ws import FoxgloveSink

            try:
                self.foxglove = FoxgloveSink(opts.foxglove_port)
            except OSError:
                self.foxglove = FoxgloveSink(0)
            sinks.append(self.foxglove)
        if opts is not None and opts.page:
            from groundstation.view.web import WebSink

            self.web = WebSink(opts.port, on_stop=self.publisher.stop,
                               on_resume=self.publisher.resume, mode=config.mode,
                               foxglove_url=None if self.foxglove is None else self.foxglove.url)
            sinks.append(self.web)
        if log is not None:
            sinks.append(LogSink(log))
        self.hub = ViewHub(self.publisher, clock, sinks, tracker=tracker,
                           camera_period_s=opts.camera_period_s if opts else 1.0)
        self.publisher.publish("config", config)
        self.hub.start()
        if self.web is not None:
            say(f"view: {self.web.url}" + (f" (Foxglove: {self.foxglove.url})"
                                           if self.foxglove is not None else ""))
        elif self.foxglove is not None:
            say(f"view: Foxglove {self.foxglove.url}")

    @property
    def url(self) -> str | None:
        return None if self.web is None else str(self.web.url)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.hub.close()
