"""Camera sources chosen by URL; every frame is stamped by the injected clock.

``open_source(url, clock)``:

- ``0``, ``1``, ... (a device index), or ``device:0``: a local camera (``cv2.VideoCapture``);
- a video file path (or ``file:PATH``): played once, frame by frame, in order
  (``?loop=1`` restarts it at the end; ``?live=1`` treats it like a stream);
- ``http://...``, ``https://...``, ``rtsp://...``: a network stream (``cv2.VideoCapture``
  through FFmpeg);
- ``zenoh://KEY?mode=peer&connect=tcp/127.0.0.1:7447`` (or ``&listen=...``): JPEG (or PNG)
  images, one per Zenoh sample on key ``KEY`` (same query conventions as the protocol's Zenoh
  transport: multicast scouting off; a peer without ``listen`` listens on ``tcp/127.0.0.1:0``
  so that publishers learnt through gossip can connect to it);
- ``push://`` (or ``push://NAME``): frames handed in by the caller with
  :meth:`PushSource.push` (lockstep simulation, tests).

Live sources (devices, streams, Zenoh) are read on a background thread that keeps only the
newest frame, so a slow consumer never works on stale images; ``read`` returns each frame at
most once. When a live source drops (read fails, stream ends, no frame for ``stall_s``), it is
released and reopened every ``reconnect_s`` until it delivers again; ``reconnects`` counts it.

``read(timeout_s)`` returns a :class:`CameraFrame` or ``None`` (nothing new within the
timeout, or the end of a file: then ``ended`` is True).
"""

from __future__ import annotations

import contextlib
import json
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol
from urllib.parse import parse_qs, urlsplit

import cv2
import numpy as np

from groundstation.clock import Clock, RealClock
from groundstation.errors import InputError

__all__ = [
    "CameraFrame",
    "FrameSource",
    "PushSource",
    "SourceError",
    "VideoCaptureSource",
    "ZenohImageSource",
    "decode_image",
    "open_source",
]


class SourceError(InputError):
    """A malformed camera URL."""


@dataclass(frozen=True)
class CameraFrame:
    """One image (H, W) gray or (H, W, 3) BGR uint8, received at clock time ``t`` (s);
    ``index`` counts frames delivered by this source since it was opened; ``stamp_ms`` is the
    sender's own time stamp when the source carries one (Zenoh attachment ``t_ms=...``, as
    the emulator's camera sends), else None."""

    image: np.ndarray
    t: float
    index: int
    source: str
    stamp_ms: int | None = None


class FrameSource(Protocol):
    url: str

    def read(self, timeout_s: float = 0.0) -> CameraFrame | None: ...

    def close(self) -> None: ...

    @property
    def ended(self) -> bool: ...


def decode_image(data: bytes) -> np.ndarray | None:
    """JPEG/PNG bytes -> image (gray stays gray, colour is BGR), or None if undecodable."""
    buf = np.frombuffer(data, dtype=np.uint8)
    if buf.size == 0:
        return None
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    if img is None:
        return None
    return np.asarray(img)


def _query(url: str) -> dict[str, str]:
    return {k: v[-1] for k, v in parse_qs(urlsplit(url).query, keep_blank_values=True).items()}


def _flag(q: dict[str, str], name: str, default: bool = False) -> bool:
    v = q.get(name)
    if v is None:
        return default
    if v.lower() in ("", "1", "true", "yes", "on"):
        return True
    if v.lower() in ("0", "false", "no", "off"):
        return False
    raise SourceError(f"camera URL parameter {name}={v!r}: expected 1 or 0")


# ------------------------------------------------------------------------------------- push

class PushSource:
    """Frames handed in by the caller, delivered in order (no background thread)."""

    def __init__(self, url: str = "push://", clock: Clock | None = None,
                 maxlen: int = 0) -> None:
        self.url = url
        self.clock: Clock = clock if clock is not None else RealClock()
        self._q: queue.Queue[CameraFrame | None] = queue.Queue(maxsize=maxlen)
        self._index = 0
        self._ended = False
        self._closed = False
        self.reconnects = 0

    def push(self, image: np.ndarray, t: float | None = None) -> CameraFrame:
        """Queue one frame, captured at clock time ``t`` (default: now)."""
        if self._closed:
            raise ValueError("push to a closed PushSource")
        frame = CameraFrame(image=image, t=self.clock.monotonic() if t is None else float(t),
                            index=self._index, source=self.url)
        self._index += 1
        self._q.put(frame)
        return frame

    def push_jpeg(self, data: bytes, t: float | None = None) -> CameraFrame | None:
        img = decode_image(data)
        return None if img is None else self.push(img, t)

    def end(self) -> None:
        """No more frames: ``read`` returns None and ``ended`` is True once drained."""
        self._q.put(None)

    def read(self, timeout_s: float = 0.0) -> CameraFrame | None:
        if self._ended:
            return None
        try:
            item = self._q.get(timeout=timeout_s) if timeout_s > 0 else self._q.get_nowait()
        except queue.Empty:
            return None
        if item is None:
            self._ended = True
        return item

    @property
    def ended(self) -> bool:
        return self._ended

    def close(self) -> None:
        self._closed = True


# ------------------------------------------------------------------------------ live (base)

class _LiveSource:
    """A background grabber keeping only the newest frame, with reconnection."""

    def __init__(self, url: str, clock: Clock, reconnect_s: float, stall_s: float) -> None:
        self.url = url
        self.clock = clock
        self.reconnect_s = float(reconnect_s)
        self.stall_s = float(stall_s)
        self._cv = threading.Condition()
        self._latest: CameraFrame | None = None
        self._index = 0
        self._stop = threading.Event()
        self._ended = False
        self.reconnects = 0
        self.frames_dropped = 0     # grabbed but replaced by a newer one before being read
        self.connected = False
        self.last_error = ""

    def _deliver(self, image: np.ndarray, stamp_ms: int | None = None) -> None:
        t = self.clock.monotonic()
        with self._cv:
            if self._latest is not None:
                self.frames_dropped += 1
            self._latest = CameraFrame(image=image, t=t, index=self._index, source=self.url,
                                       stamp_ms=stamp_ms)
            self._index += 1
            self._cv.notify_all()

    def read(self, timeout_s: float = 0.0) -> CameraFrame | None:
        with self._cv:
            if self._latest is None and timeout_s > 0:
                self._cv.wait_for(lambda: self._latest is not None or self._stop.is_set(),
                                  timeout=timeout_s)
            frame, self._latest = self._latest, None
            return frame

    @property
    def ended(self) -> bool:
        return self._ended

    def close(self) -> None:
        self._stop.set()
        with self._cv:
            self._cv.notify_all()


# ---------------------------------------------------------------------------- VideoCapture

class VideoCaptureSource(_LiveSource):
    """``cv2.VideoCapture`` on a device index, a file or a network stream.

    ``live`` (default: everything but files) reads on a background thread and keeps the newest
    frame; otherwise (a file) ``read`` decodes the next frame in order on the caller's thread.
    """

    def __init__(self, target: str | int, clock: Clock, *, url: str | None = None,
                 live: bool | None = None, loop: bool = False, reconnect_s: float = 1.0,
                 stall_s: float = 2.0, api: int = cv2.CAP_ANY,
                 opener: Callable[[str | int, int], Any] | None = None) -> None:
        super().__init__(url if url is not None else str(target), clock, reconnect_s, stall_s)
        self.target = target
        self.api = api
        self.loop = loop
        self.live = (not isinstance(target, str) or "://" in target) if live is None else live
        self._opener = opener or (lambda tgt, a: cv2.VideoCapture(tgt, a))
        self._cap: Any = None
        self._thread: threading.Thread | None = None
        if self.live:
            self._thread = threading.Thread(target=self._run, name=f"camera {self.url}",
                                            daemon=True)
            self._thread.start()
        else:
            self._open()
            if self._cap is None:
                raise SourceError(f"cannot open video {target!r}: {self.last_error}")

    def _open(self) -> bool:
        cap = self._opener(self.target, self.api)
        if cap is None or not cap.isOpened():
            if cap is not None:
                cap.release()
            self.last_error = "open failed"
            self.connected = False
            return False
        self._cap = cap
        self.connected = True
        return True

    def _release(self) -> None:
        cap, self._cap = self._cap, None
        self.connected = False
        if cap is not None:
            cap.release()

    def _run(self) -> None:
        first = True
        while not self._stop.is_set():
            if self._cap is None:
                if not self._open():
                    self._stop.wait(self.reconnect_s)
                    continue
                if not first:
                    self.reconnects += 1
                first = False
            ok, img = self._cap.read()
            if self._stop.is_set():
                break
            if not ok or img is None:
                self.last_error = "read failed or stream ended"
                self._release()
                self._stop.wait(self.reconnect_s)
                continue
            self._deliver(np.asarray(img))
        self._release()

    def read(self, timeout_s: float = 0.0) -> CameraFrame | None:
        if self.live:
            return super().read(timeout_s)
        if self._ended or self._cap is None:
            return None
        ok, img = self._cap.read()
        if not ok and self.loop:
            self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
            self.reconnects += 1
            ok, img = self._cap.read()
        if not ok or img is None:
            self._ended = True
            self._release()
            return None
        frame = CameraFrame(image=np.asarray(img), t=self.clock.monotonic(),
                            index=self._index, source=self.url)
        self._index += 1
        return frame

    def close(self) -> None:
        super().close()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        else:
            self._release()


# ------------------------------------------------------------------------------------ Zenoh

def _zenoh_config(q: dict[str, str]) -> Any:
    import zenoh

    mode = q.get("mode", "peer")
    if mode not in ("peer", "client"):
        raise SourceError(f"zenoh camera: mode must be peer or client, got {mode!r}")
    listen = [e for e in q.get("listen", "").split(",") if e]
    connect = [e for e in q.get("connect", "").split(",") if e]
    if not listen and mode == "peer":
        # Zenoh peers do not route for each other: the camera's publisher (another peer of the
        # same session) must be able to connect to us directly, which gossip arranges only
        # if we listen somewhere.
        listen = ["tcp/127.0.0.1:0"]
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    return conf


def _attachment_ms(sample: Any) -> int | None:
    """``t_ms=<int>`` from a sample's attachment, if any."""
    att = getattr(sample, "attachment", None)
    if att is None:
        return None
    try:
        text = att.to_bytes().decode("ascii", "replace")
    except AttributeError:
        return None
    for part in text.replace(";", ",").split(","):
        k, _, v = part.strip().partition("=")
        if k == "t_ms" and v.strip().lstrip("-").isdigit():
            return int(v)
    return None


class ZenohImageSource(_LiveSource):
    """Images published as JPEG/PNG samples on a Zenoh key (newest kept).

    The Zenoh session reconnects by itself when the publisher comes back; ``connected`` is
    False after ``stall_s`` without a sample, and ``reconnects`` counts the returns.
    """

    _ALLOWED = frozenset({"mode", "listen", "connect"})

    def __init__(self, url: str, clock: Clock, *, stall_s: float = 2.0,
                 reconnect_s: float = 0.0) -> None:
        # reconnect_s is accepted for a uniform open_source() but unused: Zenoh reconnects
        super().__init__(url, clock, reconnect_s=reconnect_s, stall_s=stall_s)
        import zenoh

        rest = url.split("://", 1)[1]
        key = rest.split("?", 1)[0].strip("/")
        if not key:
            raise SourceError(f"{url}: zenoh camera URL needs a key, e.g. zenoh://testbed/camera")
        q = _query(url)
        unknown = sorted(set(q) - self._ALLOWED)
        if unknown:
            raise SourceError(f"{url}: unknown parameter(s) {', '.join(unknown)}")
        self.key = key
        self.undecodable = 0
        self._last_rx = -float("inf")
        self._session = zenoh.open(_zenoh_config(q))
        self._sub = self._session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: Any) -> None:
        img = decode_image(sample.payload.to_bytes())
        if img is None:
            self.undecodable += 1
            return
        now = self.clock.monotonic()
        if not self.connected:
            if self._index > 0:
                self.reconnects += 1
            self.connected = True
        self._last_rx = now
        self._deliver(img, _attachment_ms(sample))

    def read(self, timeout_s: float = 0.0) -> CameraFrame | None:
        frame = super().read(timeout_s)
        if frame is None and self.clock.monotonic() - self._last_rx > self.stall_s:
            self.connected = False
        return frame

    def close(self) -> None:
        super().close()
        with contextlib.suppress(Exception):
            self._sub.undeclare()
        with contextlib.suppress(Exception):
            self._session.close()


# ------------------------------------------------------------------------------------ open

def open_source(url: str, clock: Clock | None = None, **kwargs: Any) -> FrameSource:
    """Open the camera named by ``url`` (see the module docstring); frames are stamped by
    ``clock`` (default: a :class:`~groundstation.clock.RealClock`)."""
    clk: Clock = clock if clock is not None else RealClock()
    if not isinstance(url, str) or not url.strip():
        raise SourceError(f"camera URL must be a non-empty string, got {url!r}")
    u = url.strip()
    if u.isdigit():
        return VideoCaptureSource(int(u), clk, url=u, live=True, **kwargs)
    scheme = urlsplit(u).scheme.lower() if "://" in u or u.startswith(("device:", "file:")) \
        else ""
    if scheme == "device":
        idx = u.split(":", 1)[1]
        if not idx.isdigit():
            raise SourceError(f"{url}: device index must be a number")
        return VideoCaptureSource(int(idx), clk, url=u, live=True, **kwargs)
    if scheme == "push":
        return PushSource(u, clk, maxlen=int(kwargs.get("maxlen", 0)))
    if scheme == "zenoh":
        return ZenohImageSource(u, clk, **kwargs)
    if scheme in ("http", "https", "rtsp", "rtmp", "udp", "tcp"):
        return VideoCaptureSource(u, clk, url=u, live=True, api=cv2.CAP_FFMPEG, **kwargs)
    if scheme in ("", "file"):
        path, q = u, {}
        if scheme == "file":
            path = u.split(":", 1)[1]
            if path.startswith("//"):
                path = path[2:]
        if "?" in path:
            path, query = path.split("?", 1)
            q = {k: v[-1] for k, v in parse_qs(query, keep_blank_values=True).items()}
        return VideoCaptureSource(path, clk, url=u, live=_flag(q, "live"),
                                  loop=_flag(q, "loop"), **kwargs)
    raise SourceError(f"{url}: unknown camera URL scheme {scheme!r}")


def wait_first(source: FrameSource, timeout_s: float) -> CameraFrame | None:
    """Read until a frame arrives or ``timeout_s`` of real time passes (for tools/tests)."""
    deadline = time.monotonic() + timeout_s
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            return None
        f = source.read(min(left, 0.1))
        if f is not None or source.ended:
            return f
