"""The page: an HTTP server on 127.0.0.1 that serves the static page (package data, loaded
with :mod:`importlib.resources`; no CDN, works offline) and streams the hub's messages to it
as Server-Sent Events.

Routes:

- ``GET /`` (``index.html``), ``/view.js``, ``/view.css``: the page;
- ``GET /api/config``: ``{"mode": "live" | "replay", "foxglove": "ws://..." | null,
  "controls": bool}``;
- ``GET /events``: ``text/event-stream``; each event's data is a JSON list of
  ``[topic, log_time_ns, message]``; a new client first gets the newest message of every state
  channel (a team's ``/car<id>/pose`` too), the last 300 log lines and the last 200 signal
  batches (one event), then every batch;
- ``GET /api/log``: replay mode: every message of the log, ``[[topic, log_time_ns, message],
  ...]`` in time order;
- ``POST /api/stop``, ``POST /api/resume``: the buttons (``409`` when there is no mission,
  as in a replay).

A client that does not keep up (its queue of 64 batches is full) loses batches; the next one
it gets is preceded by a fresh copy of every state channel, so its page is whole again.
"""

from __future__ import annotations

import collections
import contextlib
import json
import queue
import threading
from collections.abc import Callable
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from typing import Any

__all__ = ["WebSink", "static_file"]

#: topics whose newest message is the page's whole state for that topic
STATE_TOPICS = ("/pose", "/scene", "/posterior", "/camera", "/mission/state")
_END = b"event: end\ndata: {}\n\n"
_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
          ".css": "text/css; charset=utf-8", ".png": "image/png"}


def static_file(name: str) -> bytes:
    """One file of the page (package data ``groundstation/view/static/NAME``)."""
    return resources.files("groundstation.view").joinpath("static", name).read_bytes()


class _Client:
    def __init__(self, maxsize: int) -> None:
        self.q: queue.Queue[bytes] = queue.Queue(maxsize=maxsize)
        self.dropped = 0
        self.stale = False


class WebSink:
    """The page server; a hub sink. ``port`` 0 picks a free port (read ``self.port`` /
    ``self.url``). ``on_stop`` / ``on_resume`` (return False when there is no mission) are
    the buttons; ``log_messages`` (replay) is what ``/api/log`` returns."""

    def __init__(self, port: int = 0, *, host: str = "127.0.0.1",
                 on_stop: Callable[[], bool] | None = None,
                 on_resume: Callable[[], bool] | None = None,
                 mode: str = "live", foxglove_url: str | None = None,
                 log_messages: list[Any] | None = None, client_queue: int = 64) -> None:
        self.on_stop = on_stop
        self.on_resume = on_resume
        self.mode = mode
        self.foxglove_url = foxglove_url
        self._log_json: bytes | None = (json.dumps(log_messages, separators=(",", ":"))
                                        .encode() if log_messages is not None else None)
        self.client_queue = client_queue
        self._clients: list[_Client] = []
        self._lock = threading.Lock()
        self._latest: dict[str, tuple[str, int, Any]] = {}
        self._logs: collections.deque[tuple[str, int, Any]] = collections.deque(maxlen=300)
        self._signal: collections.deque[tuple[str, int, Any]] = collections.deque(maxlen=200)
        self._closing = threading.Event()
        self.batches = 0
        sink = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, format: str, *args: Any) -> None:   # quiet
                pass

            def do_GET(self) -> None:
                path = self.path.split("?", 1)[0]
                if path == "/events":
                    sink._serve_events(self)
                    return
                if path == "/api/config":
                    self._send(200, json.dumps({
                        "mode": sink.mode, "foxglove": sink.foxglove_url,
                        "controls": sink.on_stop is not None}).encode(), ".json")
                    return
                if path == "/api/log":
                    if sink._log_json is None:
                        self._send(404, b'{"error": "not a replay"}', ".json")
                    else:
                        self._send(200, sink._log_json, ".json")
                    return
                name = "index.html" if path in ("/", "/index.html") else path.lstrip("/")
                if name not in ("index.html", "view.js", "view.css"):
                    self._send(404, b"not found", ".txt")
                    return
                self._send(200, static_file(name), "." + name.rsplit(".", 1)[-1])

            def do_POST(self) -> None:
                path = self.path.split("?", 1)[0]
                n = int(self.headers.get("Content-Length") or 0)
                if n:
                    self.rfile.read(n)
                fn = {"/api/stop": sink.on_stop, "/api/resume": sink.on_resume}.get(path)
                if path not in ("/api/stop", "/api/resume"):
                    self._send(404, b'{"error": "no such action"}', ".json")
                elif fn is None or not fn():
                    self._send(409, b'{"error": "no mission to control"}', ".json")
                else:
                    self._send(200, json.dumps({"ok": True, "action": path[5:]}).encode(),
                               ".json")

            def _send(self, code: int, body: bytes, ext: str) -> None:
                self.send_response(code)
                self.send_header("Content-Type", _TYPES.get(ext, "application/json"))
                self.send_header("Content-Length", str(len(body)))
                self.send_header("Cache-Control", "no-store")
                self.end_headers()
                with contextlib.suppress(OSError):
                    self.wfile.write(body)

        self._server = ThreadingHTTPServer((host, port), Handler)
        self._server.daemon_threads = True
        self.port = int(self._server.server_address[1])
        self.url = f"http://{host}:{self.port}/"
        self._thread = threading.Thread(target=self._server.serve_forever, name="view-http",
                                        kwargs={"poll_interval": 0.2}, daemon=True)
        self._thread.start()

    # -- the hub's side ---------------------------------------------------------------------

    def _snapshot_locked(self) -> list[tuple[str, int, Any]]:
        return ([self._latest[t] for t in STATE_TOPICS if t in self._latest]
                + [v for t, v in self._latest.items() if t not in STATE_TOPICS]
                + list(self._logs) + list(self._signal))

    def send(self, batch: list[tuple[str, int, Any, bool]]) -> None:
        items = [(t, ns, m) for t, ns, m, _ in batch]
        data = self._event(items)
        with self._lock:
            for it in items:
                if it[0] in STATE_TOPICS or it[0].endswith("/pose"):   # a team's /car<id>/pose
                    self._latest[it[0]] = it
                elif it[0] == "/log":
                    self._logs.append(it)
                elif it[0] == "/signal":
                    self._signal.append(it)
            clients = list(self._clients)
            snap = None
            for c in clients:
                try:
                    if c.stale:
                        if snap is None:
                            snap = self._event(self._snapshot_locked())
                        c.q.put_nowait(snap)
                        c.stale = False
                    else:
                        c.q.put_nowait(data)
                except queue.Full:
                    c.dropped += 1
                    c.stale = True
        self.batches += 1

    @staticmethod
    def _event(items: list[Any]) -> bytes:
        return b"data: " + json.dumps(items, separators=(",", ":")).encode() + b"\n\n"

    # -- a page's event stream --------------------------------------------------------------

    def _serve_events(self, h: BaseHTTPRequestHandler) -> None:
        c = _Client(self.client_queue)
        with self._lock:
            first = self._event(self._snapshot_locked())
            self._clients.append(c)
        try:
            h.send_response(HTTPStatus.OK)
            h.send_header("Content-Type", "text/event-stream")
            h.send_header("Cache-Control", "no-store")
            h.send_header("Connection", "close")
            h.end_headers()
            h.wfile.write(b"retry: 1000\n\n" + first)
            h.wfile.flush()
            while not self._closing.is_set():
                try:
                    data = c.q.get(timeout=1.0)
                except queue.Empty:
                    data = b": keep-alive\n\n"
                h.wfile.write(data)
                h.wfile.flush()
                if data is _END:
                    break
        except OSError:
            pass
        finally:
            with self._lock:
                if c in self._clients:
                    self._clients.remove(c)
            h.close_connection = True

    @property
    def clients(self) -> int:
        with self._lock:
            return len(self._clients)

    def close(self, linger_s: float = 1.0) -> None:
        """Tell every page the stream ends (``event: end``: it stops reconnecting), wait up to
        ``linger_s`` for them to take it, then stop the server."""
        import time

        with self._lock:
            for c in self._clients:
                with contextlib.suppress(queue.Full):
                    c.q.put_nowait(_END)
        t_end = time.monotonic() + linger_s
        while self.clients and time.monotonic() < t_end:
            time.sleep(0.02)
        self._closing.set()
        self._server.shutdown()
        self._server.server_close()
