"""``groundstation replay LOG.mcap --view``: a logged mission in the live view's page, with a
time slider.

The page gets the log's view channels (the same Foxglove messages it gets live: ``/scene``,
``/posterior``, ``/camera``, ``/mission/state``, ``/signal``, ``/log``, and every ``/pose``)
in time order from ``/api/log`` and folds them up to the slider's time, so a replayed page
looks like the live one did then. Logs written before the view existed have only ``/pose``
and ``/log``: the page then shows the car and the messages. A team's log (``sim --cars N
--log``, ``demo --cars N``) has each car's poses on ``/car<id>/pose`` and the team's
``/scene`` and ``/mission/state``: the page draws every car. Truncated logs are read as far as
they go (:func:`groundstation.io.log.read_log`).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = ["TEAM_TOPICS", "VIEW_TOPICS", "log_messages", "serve_replay"]

VIEW_TOPICS = ("/pose", "/scene", "/posterior", "/camera", "/mission/state", "/signal", "/log")
#: a team's log (issue 19): each car's poses, ``/car<id>/pose`` (ids 1..MAX_CARS)
MAX_CARS = 8
TEAM_TOPICS = tuple(f"/car{i}/pose" for i in range(1, MAX_CARS + 1))


def log_messages(path: str | Path) -> list[list[Any]]:
    """The view channels of a log: ``[[topic, log_time_ns, message], ...]`` in time order
    (a team's log: every car's ``/car<id>/pose`` too)."""
    from groundstation.io.log import read_log

    contents = read_log(path, topics=[*VIEW_TOPICS, *TEAM_TOPICS])
    out = [[r.topic, int(r.log_time_ns), r.data] for r in contents.records]
    out.sort(key=lambda m: m[1])
    return out


def serve_replay(path: str | Path, port: int = 0, *, say: Callable[[str], None] = print,
                 stop: threading.Event | None = None) -> int:
    """Serve the page for the log at ``path`` on 127.0.0.1:``port`` until ``stop`` is set
    (Ctrl-C / SIGTERM in the CLI); returns the number of messages served."""
    from groundstation.view.web import WebSink

    msgs = log_messages(path)
    web = WebSink(port, mode="replay", log_messages=msgs)
    say(f"view: {web.url} ({len(msgs)} messages of {path}; Ctrl-C ends)")
    ev = stop or threading.Event()
    try:
        while not ev.wait(0.5):
            pass
    finally:
        web.close(linger_s=0.0)
    return len(msgs)
