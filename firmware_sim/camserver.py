"""Serving the simulated camera: MJPEG over HTTP on 127.0.0.1, JPEG samples on Zenoh.

HTTP endpoints (``http://127.0.0.1:PORT``):

- ``GET /stream.mjpg``: ``multipart/x-mixed-replace`` MJPEG stream (``cv2.VideoCapture`` opens
  it); each part carries the headers ``X-Timestamp-Ms`` (emulator time) and ``X-Frame``.
- ``GET /frame.jpg``: one fresh JPEG frame.
- ``GET /truth``: the current true state as JSON (pose in cm and degrees, mode, counters).
- ``POST /place?x=..&y=..&theta_deg=..``: teleport the car (the user's hand); answers the new
  truth as JSON. 400 with a one-line reason on bad parameters.

Zenoh: with a ``zenoh://PREFIX`` link, every frame is also published as a JPEG sample on
``PREFIX/camera`` with the attachment ``t_ms=<emulator time>`` (while someone subscribes).
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any
from urllib.parse import parse_qs, urlsplit


class FrameSource:
    """Renders JPEG frames on demand at most at ``fps`` (wall clock), shared by every client.

    ``render`` returns (emulator time ms, JPEG bytes) for the current world state.
    """

    def __init__(self, render: Callable[[], tuple[int, bytes]], fps: float) -> None:
        self._render = render
        self.period = 1.0 / max(0.1, fps)
        self._cv = threading.Condition()
        self._frame: tuple[int, int, bytes] | None = None   # (index, t_ms, jpeg)
        self._n = 0
        self._wanted = 0
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="camera", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        next_t = time.monotonic()
        while True:
            with self._cv:
                while not self._stop and self._wanted == 0:
                    self._cv.wait(0.5)
                if self._stop:
                    return
            now = time.monotonic()
            if now < next_t:
                time.sleep(next_t - now)
            next_t = max(next_t + self.period, time.monotonic())
            t_ms, jpg = self._render()
            with self._cv:
                self._n += 1
                self._frame = (self._n, t_ms, jpg)
                self._cv.notify_all()

    def want(self, delta: int) -> None:
        with self._cv:
            self._wanted += delta
            self._cv.notify_all()

    def next_frame(self, after: int, timeout: float = 5.0) -> tuple[int, int, bytes] | None:
        """The first frame with index > ``after`` (blocks up to ``timeout`` s)."""
        with self._cv:
            self._cv.wait_for(lambda: self._stop or (self._frame is not None
                                                     and self._frame[0] > after), timeout)
            return self._frame if self._frame is not None and self._frame[0] > after else None

    def latest_index(self) -> int:
        with self._cv:
            return self._frame[0] if self._frame is not None else -1

    @property
    def stopped(self) -> bool:
        return self._stop

    def stop(self) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify_all()
        self._thread.join(timeout=2.0)


class CameraServer:
    """The tiny HTTP server (one thread per client)."""

    def __init__(self, source: FrameSource | None, truth: Callable[[], dict[str, Any]],
                 place: Callable[[float, float, float], dict[str, Any]], port: int = 0) -> None:
        self.source = source
        server = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.0"

            def log_message(self, format: str, *args: Any) -> None:
                return

            def _json(self, code: int, obj: Any) -> None:
                body = json.dumps(obj).encode()
                self.send_response(code)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def do_GET(self) -> None:
                path = urlsplit(self.path).path
                if path == "/truth":
                    self._json(200, truth())
                elif path in ("/frame.jpg", "/stream.mjpg") and server.source is None:
                    self._json(404, {"error": "no camera (firmware-sim --no-camera)"})
                elif path == "/frame.jpg":
                    src = server.source
                    assert src is not None
                    src.want(1)
                    try:
                        fr = src.next_frame(src.latest_index())
                    finally:
                        src.want(-1)
                    if fr is None:
                        self._json(503, {"error": "no frame"})
                        return
                    self.send_response(200)
                    self.send_header("Content-Type", "image/jpeg")
                    self.send_header("Content-Length", str(len(fr[2])))
                    self.send_header("X-Timestamp-Ms", str(fr[1]))
                    self.end_headers()
                    self.wfile.write(fr[2])
                elif path == "/stream.mjpg":
                    self._stream()
                else:
                    self._json(404, {"error": f"no such path {path}"})

            def _stream(self) -> None:
                self.send_response(200)
                self.send_header("Content-Type", "multipart/x-mixed-replace; boundary=frame")
                self.send_header("Cache-Control", "no-cache")
                self.end_headers()
                src = server.source
                assert src is not None
                src.want(1)
                last = -1
                try:
                    while True:
                        fr = src.next_frame(last)
                        if fr is None:
                            if src.stopped:
                                return
                            continue
                        last, t_ms, jpg = fr
                        self.wfile.write(
                            b"--frame\r\nContent-Type: image/jpeg\r\n"
                            + f"Content-Length: {len(jpg)}\r\nX-Timestamp-Ms: {t_ms}\r\n"
                              f"X-Frame: {last}\r\n\r\n".encode() + jpg + b"\r\n")
                        self.wfile.flush()
                except (BrokenPipeError, ConnectionResetError, OSError):
                    return
                finally:
                    src.want(-1)

            def do_POST(self) -> None:
                parts = urlsplit(self.path)
                if parts.path != "/place":
                    self._json(404, {"error": f"no such path {parts.path}"})
                    return
                q = {k: v[-1] for k, v in parse_qs(parts.query).items()}
                try:
                    x, y = float(q["x"]), float(q["y"])
                    th = float(q.get("theta_deg", "0"))
                    if not all(math.isfinite(v) for v in (x, y, th)):
                        raise ValueError("not finite")
                except (KeyError, ValueError) as e:
                    self._json(400, {"error": f"/place needs numeric x, y[, theta_deg]: {e}"})
                    return
                try:
                    self._json(200, place(x, y, th))
                except ValueError as e:
                    self._json(400, {"error": str(e)})

        self.httpd = ThreadingHTTPServer(("127.0.0.1", port), Handler)
        self.httpd.daemon_threads = True
        self.port = self.httpd.server_address[1]
        self.base = f"http://127.0.0.1:{self.port}"
        self.url = f"{self.base}/stream.mjpg"
        self._thread = threading.Thread(target=self.httpd.serve_forever, name="http",
                                        daemon=True)
        self._thread.start()

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


class ZenohCamera:
    """Publishes frames from a :class:`FrameSource` on ``PREFIX/camera`` while matched."""

    def __init__(self, source: FrameSource, prefix: str, connect: list[str],
                 listen: list[str]) -> None:
        import zenoh

        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("connect/endpoints", json.dumps(connect))
        conf.insert_json5("listen/endpoints", json.dumps(listen))
        self.key = f"{prefix}/camera"
        self._session = zenoh.open(conf)
        self._pub = self._session.declare_publisher(
            self.key, congestion_control=zenoh.CongestionControl.DROP)
        self.source = source
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="zenoh-camera", daemon=True)
        self._thread.start()

    def _matched(self) -> bool:
        st: Any = self._pub.matching_status     # bool in the stubs, MatchingStatus in 1.x
        return bool(getattr(st, "matching", st))

    def _run(self) -> None:
        last = -1
        wanting = False
        while not self._stop:
            m = self._matched()
            if m != wanting:
                self.source.want(1 if m else -1)
                wanting = m
            if not m:
                time.sleep(0.1)
                continue
            fr = self.source.next_frame(last, timeout=0.5)
            if fr is None:
                continue
            last, t_ms, jpg = fr
            self._pub.put(jpg, attachment=f"t_ms={t_ms}".encode())
        if wanting:
            self.source.want(-1)

    def close(self) -> None:
        self._stop = True
        self._thread.join(timeout=2.0)
        try:
            self._pub.undeclare()
        finally:
            self._session.close()
