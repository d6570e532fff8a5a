"""Serving the simulated camera: MJPEG over HTTP on 127.0.0.1, JPEG samples on Zenoh.

HTTP endpoints (``http://127.0.0.1:PORT``):

- ``GET /stream.mjpg``: ``multipart/x-mixed-replace`` MJPEG stream (``cv2.VideoCapture`` opens
  it); each part carries the headers ``X-Timestamp-Ms`` (emulator time) and ``X-Frame``.
- ``GET /frame.jpg``: one fresh JPEG frame.
- ``GET /truth``: the current true state as JSON (pose in cm and degrees, mode, counters).
- ``POST /place?x=..&y=..&theta_deg=..``: teleport the car (the user's hand); answers the new
  truth as JSON. 400 with a one-line reason on bad parameters.
- ``POST /fault?blackout=S``: a radio blackout (both directions) from now for ``S`` s of
  emulator time, as ``--blackout`` but at a moment of the caller's choosing (the truth log
  records it like the scheduled ones); answers ``{"blackout": [start_s, end_s], ...truth}``.

- ``POST /NAME?...``: an action of the server's owner (``actions``; the shared camera's
  ``/occlude``, ``firmware_sim.scene``); 400 with its one-line reason on bad parameters.

- ``GET /stream.mjpg?scene=charuco[&hold=N]``: instead of the floor, the calibration board
  (testbed.toml [charuco]) held in front of the camera at a new pose every ``N`` frames
  (default 8), as a user moves it to calibrate the lens (:meth:`Camera.charuco_views`).
- ``GET /charuco.jpg?view=K``: one frame of the board at pose ``K`` of that sequence.

Zenoh: with a ``zenoh://PREFIX`` link, every frame is also published as a JPEG sample on
``PREFIX/camera`` with the attachment ``t_ms=<emulator time of the capture>,n=<frame
number>,wall_ns=<time.time_ns() at the capture>`` (while someone subscribes).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import random
import threading
import time
from collections import deque
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any
from urllib.parse import parse_qs, urlsplit


class FrameSource:
    """Renders JPEG frames on demand at most at ``fps`` (wall clock), shared by every client.

    ``render`` returns (emulator time ms, JPEG bytes) for the current world state: the
    capture. With ``latency_ms`` = (min, max) a frame is handed out that long after its
    capture (uniform per frame, never overtaking the previous one), and with ``drop_rate``
    a captured frame is lost; frame numbers count captures, so a drop leaves a gap.
    ``wall_ns`` of each frame is ``time.time_ns()`` at its capture. ``nice`` > 0: the
    rendering thread's niceness, at least (Linux, per thread; a camera is hardware of its
    own, its emulation yields the CPU to the ground station under test).
    """

    def __init__(self, render: Callable[[], tuple[int, bytes]], fps: float,
                 latency_ms: tuple[float, float] = (0.0, 0.0), drop_rate: float = 0.0,
                 seed: int = 0, nice: int = 0) -> None:
        self._render = render
        self.nice = nice
        self.period = 1.0 / max(0.1, fps)
        self.latency_ms = latency_ms
        self.drop_rate = drop_rate
        self._rng = random.Random(seed)
        self._cv = threading.Condition()
        self._frame: tuple[int, int, bytes] | None = None   # (index, t_ms, jpeg)
        self.wall_ns: dict[int, int] = {}
        self._n = 0
        self.dropped = 0
        self._wanted = 0
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="camera", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        if self.nice > 0:
            with contextlib.suppress(OSError, AttributeError):   # Linux: this thread only
                tid = threading.get_native_id()      # never above the process's priority
                os.setpriority(os.PRIO_PROCESS, tid,
                               max(self.nice, os.getpriority(os.PRIO_PROCESS, tid)))
        next_t = time.monotonic()
        pending: deque[tuple[float, int, int, bytes, int]] = deque()
        last_due = 0.0
        while True:
            with self._cv:
                while not self._stop and self._wanted == 0 and not pending:
                    self._cv.wait(0.5)
                if self._stop:
                    return
            now = time.monotonic()
            wake = next_t if not pending else min(next_t, pending[0][0])
            if now < wake:
                time.sleep(wake - now)
                now = time.monotonic()
            while pending and pending[0][0] <= now:
                _, n, t_ms, jpg, wall = pending.popleft()
                with self._cv:
                    self._frame = (n, t_ms, jpg)
                    self.wall_ns[n] = wall
                    while len(self.wall_ns) > 64:
                        del self.wall_ns[min(self.wall_ns)]
                    self._cv.notify_all()
            if now < next_t or self._wanted == 0:
                continue
            next_t = max(next_t + self.period, now)
            wall = time.time_ns()
            t_ms, jpg = self._render()
            self._n += 1
            if self.drop_rate > 0 and self._rng.random() < self.drop_rate:
                self.dropped += 1
                continue
            due = now + self._rng.uniform(*self.latency_ms) / 1000.0
            last_due = max(due, last_due)
            pending.append((last_due, self._n, t_ms, jpg, wall))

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
                 place: Callable[[float, float, float], dict[str, Any]], port: int = 0,
                 charuco: Callable[[int], bytes] | None = None, fps: float = 30.0,
                 blackout: Callable[[float], dict[str, Any]] | None = None,
                 actions: dict[str, Callable[[dict[str, str]], dict[str, Any]]] | None = None
                 ) -> None:
        self.source = source
        self.charuco = charuco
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
                parts = urlsplit(self.path)
                path = parts.path
                q = {k: v[-1] for k, v in parse_qs(parts.query).items()}
                if path == "/truth":
                    self._json(200, truth())
                elif path in ("/charuco.jpg", "/stream.mjpg") and (
                        path == "/charuco.jpg" or q.get("scene") == "charuco"):
                    self._charuco(path, q)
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

            def _charuco(self, path: str, q: dict[str, str]) -> None:
                if server.charuco is None:
                    self._json(404, {"error": "no camera (firmware-sim --no-camera)"})
                    return
                try:
                    view = int(q.get("view", "0"))
                    hold = int(q.get("hold", "8"))
                    if view < 0 or hold < 1:
                        raise ValueError("view >= 0 and hold >= 1")
                except ValueError as e:
                    self._json(400, {"error": f"charuco: bad view or hold: {e}"})
                    return
                if path == "/charuco.jpg":
                    jpg = server.charuco(view)
                    self.send_response(200)
                    self.send_header("Content-Type", "image/jpeg")
                    self.send_header("Content-Length", str(len(jpg)))
                    self.end_headers()
                    self.wfile.write(jpg)
                    return
                self.send_response(200)
                self.send_header("Content-Type", "multipart/x-mixed-replace; boundary=frame")
                self.send_header("Cache-Control", "no-cache")
                self.end_headers()
                k = 0
                next_t = time.monotonic()
                try:
                    while True:
                        jpg = server.charuco(k // hold)
                        k += 1
                        next_t += 1.0 / fps
                        time.sleep(max(0.0, next_t - time.monotonic()))
                        self.wfile.write(
                            b"--frame\r\nContent-Type: image/jpeg\r\n"
                            + f"Content-Length: {len(jpg)}\r\nX-Frame: {k}\r\n\r\n".encode()
                            + jpg + b"\r\n")
                        self.wfile.flush()
                except (BrokenPipeError, ConnectionResetError, OSError):
                    return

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
                q = {k: v[-1] for k, v in parse_qs(parts.query).items()}
                act = (actions or {}).get(parts.path.lstrip("/"))
                if act is not None:        # POST /NAME?...: the caller's own action
                    try:
                        self._json(200, act(q))
                    except ValueError as e:
                        self._json(400, {"error": str(e)})
                    return
                if parts.path == "/fault" and blackout is not None:
                    try:
                        s = float(q["blackout"])
                        self._json(200, blackout(s))
                    except (KeyError, ValueError) as e:
                        self._json(400, {"error": f"/fault needs blackout=SECONDS in (0, 3600]:"
                                                  f" {e}"})
                    return
                if parts.path != "/place":
                    self._json(404, {"error": f"no such path {parts.path}"})
                    return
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
    """Publishes frames from a :class:`FrameSource` on ``PREFIX/camera`` while matched
    (``mode``: the Zenoh session's, ``peer`` or ``client`` of a router)."""

    def __init__(self, source: FrameSource, prefix: str, connect: list[str],
                 listen: list[str], mode: str = "peer") -> None:
        import zenoh

        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(mode))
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
            wall = self.source.wall_ns.get(last, 0)
            self._pub.put(jpg, attachment=f"t_ms={t_ms},n={last},wall_ns={wall}".encode())
        if wanting:
            self.source.want(-1)

    def close(self) -> None:
        self._stop = True
        self._thread.join(timeout=2.0)
        try:
            self._pub.undeclare()
        finally:
            self._session.close()
