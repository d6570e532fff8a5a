"""Camera sources chosen by URL; every frame is stamped by the injected clock.

``open_source(url, clock)``:

- ``0``, ``1``, ... (a device index), or ``device:0``: a local camera (``cv2.VideoCapture``);
- ``/dev/videoN`` or ``v4l2://N`` (``v4l2:///dev/videoN``): a live V4L2 device. Query
  parameters ``width``, ``height``, ``fps``, ``fourcc`` (e.g. ``MJPG``), ``exposure``
  (``auto`` or the driver's units: manual exposure), ``autofocus`` (0/1), ``buffersize``
  (frames the driver queues; 1 keeps the latency low) are set after every open and read back;
  a value the device does not take is a warning (``warnings``, and the ``camera`` logger),
  not an error. A failed read is retried (``read_retries`` in a row) before the device is
  reopened; the frame's capture time is the driver's buffer time stamp when it has one;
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
import logging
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


_LOG = logging.getLogger("groundstation.camera")

#: URL parameter -> cv2 capture property, for live devices
_PROPS = {"width": cv2.CAP_PROP_FRAME_WIDTH, "height": cv2.CAP_PROP_FRAME_HEIGHT,
          "fps": cv2.CAP_PROP_FPS, "fourcc": cv2.CAP_PROP_FOURCC,
          "exposure": cv2.CAP_PROP_EXPOSURE, "autofocus": cv2.CAP_PROP_AUTOFOCUS,
          "buffersize": cv2.CAP_PROP_BUFFERSIZE}


def _fourcc_text(v: float) -> str:
    n = int(v)
    return "".join(chr((n >> (8 * i)) & 0xFF) for i in range(4)).strip("\0") or f"{v:g}"


def _capture_settings(q: dict[str, str], url: str) -> list[tuple[str, int, float]]:
    """(name, cv2 property, value) to set, in an order drivers accept: format and size
    before the rate, auto exposure off before a manual exposure."""
    out: list[tuple[str, int, float]] = []
    for name in ("fourcc", "width", "height", "fps", "buffersize", "autofocus", "exposure"):
        if name not in q:
            continue
        text = q[name].strip()
        if name == "fourcc":
            if len(text) != 4:
                raise SourceError(f"{url}: fourcc={text!r}: expected four characters, e.g. MJPG")
            out.append((name, _PROPS[name], float(cv2.VideoWriter.fourcc(*text))))
            continue
        if name == "exposure" and text.lower() == "auto":
            out.append(("auto_exposure", cv2.CAP_PROP_AUTO_EXPOSURE, 3.0))   # V4L2 aperture
            continue
        try:
            value = float(text)
        except ValueError:
            raise SourceError(f"{url}: {name}={text!r}: expected a number") from None
        if name in ("width", "height", "fps", "buffersize") and not value > 0:
            raise SourceError(f"{url}: {name}={text!r}: must be > 0")
        if name == "autofocus" and value not in (0.0, 1.0):
            raise SourceError(f"{url}: autofocus={text!r}: expected 0 or 1")
        if name == "exposure":
            out.append(("auto_exposure", cv2.CAP_PROP_AUTO_EXPOSURE, 1.0))   # V4L2 manual
        out.append((name, _PROPS[name], value))
    return out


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
    #: when the image was captured, on the same clock as ``t`` (s): the backend's buffer
    #: time stamp (V4L2) or the sender's wall-clock stamp (Zenoh ``wall_ns=``); None when
    #: the source gives none (then subtract the configured camera latency from ``t``)
    capture_t: float | None = None
    #: the camera's own frame number when it sends one (gaps are frames lost on the way)
    frame_n: int | None = None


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

    def _deliver(self, image: np.ndarray, stamp_ms: int | None = None,
                 age_s: float | None = None, frame_n: int | None = None) -> None:
        """A frame that arrived now; ``age_s``: how long ago (wall s) it was captured."""
        t = self.clock.monotonic()
        cap = None
        if age_s is not None and 0.0 <= age_s < 5.0:
            cap = t - age_s * float(getattr(self.clock, "rate", 1.0))
        with self._cv:
            if self._latest is not None:
                self.frames_dropped += 1
            self._latest = CameraFrame(image=image, t=t, index=self._index, source=self.url,
                                       stamp_ms=stamp_ms, capture_t=cap, frame_n=frame_n)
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
                 opener: Callable[[str | int, int], Any] | None = None,
                 props: dict[str, str] | None = None, read_retries: int = 0,
                 buffer_stamps: bool = False) -> None:
        super().__init__(url if url is not None else str(target), clock, reconnect_s, stall_s)
        self.target = target
        self.api = api
        self.loop = loop
        self.props = dict(props or {})
        self._settings = _capture_settings(self.props, self.url)
        self.read_retries = int(read_retries)
        self.buffer_stamps = buffer_stamps
        self.failed_reads = 0
        self._fails_in_row = 0
        self.warnings: list[str] = []
        self.readback: dict[str, float] = {}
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
        self._apply(cap)
        return True

    def _apply(self, cap: Any) -> None:
        """Set the URL's capture settings on a freshly opened device and read them back."""
        for name, prop, value in self._settings:
            ok = bool(cap.set(prop, value))
            got = float(cap.get(prop))
            self.readback[name] = got
            if not ok or abs(got - value) > max(0.5, 0.01 * abs(value)):
                shown = _fourcc_text(got) if prop == cv2.CAP_PROP_FOURCC else f"{got:g}"
                want = self.props.get(name, f"{value:g}")
                msg = (f"camera {self.url.split('?')[0]}: the device did not take {name}={want} "
                       f"(reads back {shown})")
                if msg not in self.warnings:
                    self.warnings.append(msg)
                    _LOG.warning(msg)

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
                self.failed_reads += 1
                self._fails_in_row += 1
                if self._fails_in_row <= self.read_retries:
                    self._stop.wait(0.01)      # a device hiccup: try the next read
                    continue
                self.last_error = "read failed or stream ended"
                self._fails_in_row = 0
                self._release()
                self._stop.wait(self.reconnect_s)
                continue
            self._fails_in_row = 0
            age = None
            if self.buffer_stamps:
                ms = float(self._cap.get(cv2.CAP_PROP_POS_MSEC))
                if ms > 0:     # V4L2: the buffer's CLOCK_MONOTONIC time stamp, ms
                    age = time.monotonic() - ms / 1000.0
            self._deliver(np.asarray(img), age_s=age)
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


def _attachment(sample: Any) -> dict[str, int]:
    """The integer ``key=value`` fields of a sample's attachment (``t_ms``, ``n``,
    ``wall_ns``), if any."""
    att = getattr(sample, "attachment", None)
    if att is None:
        return {}
    try:
        text = att.to_bytes().decode("ascii", "replace")
    except AttributeError:
        return {}
    out = {}
    for part in text.replace(";", ",").split(","):
        k, _, v = part.strip().partition("=")
        if v.strip().lstrip("-").isdigit():
            out[k.strip()] = int(v)
    return out


def _attachment_ms(sample: Any) -> int | None:
    """``t_ms=<int>`` from a sample's attachment, if any."""
    return _attachment(sample).get("t_ms")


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
        att = _attachment(sample)
        wall = att.get("wall_ns")
        age = None if not wall else (time.time_ns() - wall) / 1e9
        self._deliver(img, att.get("t_ms"), age_s=age, frame_n=att.get("n"))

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
    base = u.split("?", 1)[0]
    dev = None
    if base.startswith("/dev/video"):
        dev = base
    elif base.lower().startswith("v4l2://"):
        rest = base[7:]
        if rest.isdigit():
            dev = f"/dev/video{rest}"
        elif rest.startswith("/dev/"):
            dev = rest
        else:
            raise SourceError(f"{url}: expected v4l2://N or v4l2:///dev/videoN")
    if dev is not None:
        q = _query(u)
        unknown = sorted(set(q) - set(_PROPS))
        if unknown:
            raise SourceError(f"{url}: unknown parameter(s) {', '.join(unknown)} (known: "
                              f"{', '.join(_PROPS)})")
        kwargs.setdefault("read_retries", 30)
        target: str | int = int(dev[10:]) if dev[10:].isdigit() else dev
        return VideoCaptureSource(target, clk, url=u, live=True, api=cv2.CAP_V4L2, props=q,
                                  buffer_stamps=True, **kwargs)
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


class FrameStats:
    """Per-source bookkeeping of frames as the tracker gets them: the latency from capture to
    arrival (median of the last 31, s), frames the camera numbered but that never arrived
    (gaps in the frame numbers) and frames replaced by newer ones before being read; drops
    are reported on the log's ``/log`` channel (at most once a second of the clock) and in
    :meth:`summary`."""

    def __init__(self, log: Any = None, default_latency_s: float = 0.0) -> None:
        self.log = log
        self.default_latency_s = float(default_latency_s)
        self.frames = 0
        self.missing = 0          # numbered by the camera, never arrived
        self.replaced = 0         # arrived, but a newer one was read first
        self._last_n: int | None = None
        self._lat: list[float] = []
        self._reported = (0, 0)
        self._t_report = -float("inf")

    def arrived(self, now: float, t_capture: float | None, n: int | None = None,
                replaced: int | None = None) -> float:
        """One frame read at clock time ``now`` that was captured at ``t_capture`` (None: not
        stamped), the camera's frame number ``n``; ``replaced`` is the source's running count
        of overwritten frames. Returns the current latency estimate (s)."""
        self.frames += 1
        if n is not None:
            if self._last_n is not None and n > self._last_n + 1:
                self.missing += n - self._last_n - 1
            self._last_n = n
        if replaced is not None:
            self.replaced = int(replaced)
        if t_capture is not None:
            self._lat.append(max(0.0, now - t_capture))
            del self._lat[:-31]
        dropped = (self.missing, self.replaced)
        if dropped != self._reported and now - self._t_report >= 1.0:
            if self.log is not None:
                self.log.log_text(
                    f"camera: {self.missing - self._reported[0]} frame(s) missing, "
                    f"{self.replaced - self._reported[1]} replaced before being read "
                    f"(totals {self.missing}, {self.replaced} of {self.frames})",
                    level="warning")
            self._reported = dropped
            self._t_report = now
        return self.latency_s

    @property
    def latency_s(self) -> float:
        if not self._lat:
            return self.default_latency_s
        return float(np.median(self._lat))

    def summary(self) -> dict[str, Any]:
        return {"frames": self.frames, "missing": self.missing, "replaced": self.replaced,
                "latency_ms_median": None if not self._lat else 1000.0 * self.latency_s}
