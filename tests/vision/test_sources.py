"""Camera sources by URL: push, video file, HTTP stream (FFmpeg), Zenoh JPEG samples, device."""

from __future__ import annotations

import functools
import http.server
import socket
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest

from groundstation.clock import RealClock, VirtualClock
from groundstation.vision.sources import (
    CameraFrame,
    PushSource,
    SourceError,
    VideoCaptureSource,
    ZenohImageSource,
    decode_image,
    open_source,
)

N_FRAMES = 12


def _frame(i: int) -> np.ndarray:
    """A frame whose brightness says its number (survives MJPG compression)."""
    img = np.full((96, 128, 3), 20 + 15 * i, dtype=np.uint8)
    cv2.putText(img, str(i), (10, 60), cv2.FONT_HERSHEY_SIMPLEX, 1.5, (255, 255, 255), 2)
    return img


def _number(img: np.ndarray) -> int:
    return round((float(np.median(img[80:, :])) - 20) / 15)


@pytest.fixture(scope="module")
def video(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("video") / "clip.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 30.0, (128, 96))
    assert w.isOpened()
    for i in range(N_FRAMES):
        w.write(_frame(i))
    w.release()
    return path


def test_push_source_delivers_in_order_with_clock_times() -> None:
    clock = VirtualClock(start=3.0)
    src = open_source("push://", clock)
    assert isinstance(src, PushSource)
    img = np.zeros((4, 4), np.uint8)
    src.push(img)
    clock.advance(0.5)
    src.push(img + 1)
    src.push(img + 2, t=10.0)
    ok, jpg = cv2.imencode(".jpg", np.full((8, 8), 200, np.uint8))
    assert ok
    got = src.push_jpeg(jpg.tobytes())
    assert got is not None and abs(int(got.image.mean()) - 200) <= 2
    assert src.push_jpeg(b"not an image") is None
    src.end()
    frames = []
    while (f := src.read()) is not None:
        frames.append(f)
    assert [f.t for f in frames] == [3.0, 3.5, 10.0, 3.5]
    assert [f.index for f in frames] == [0, 1, 2, 3]
    assert int(frames[1].image[0, 0]) == 1
    assert src.ended and src.read() is None


def test_video_file_plays_in_order_then_ends(video: Path) -> None:
    clock = VirtualClock()
    src = open_source(str(video), clock)
    assert isinstance(src, VideoCaptureSource) and not src.live
    frames: list[CameraFrame] = []
    while (f := src.read()) is not None:
        frames.append(f)
        clock.advance(1 / 30)
    assert [_number(f.image) for f in frames] == list(range(N_FRAMES))
    assert [f.t for f in frames] == pytest.approx([i / 30 for i in range(N_FRAMES)])
    assert src.ended
    src.close()


def test_video_file_loop(video: Path) -> None:
    src = open_source(f"{video}?loop=1", VirtualClock())
    nums: list[int] = []
    for _ in range(2 * N_FRAMES + 3):
        f = src.read()
        assert f is not None
        nums.append(_number(f.image))
    assert nums == (list(range(N_FRAMES)) * 3)[: 2 * N_FRAMES + 3]
    assert isinstance(src, VideoCaptureSource) and src.reconnects == 2
    src.close()


def test_missing_file_and_bad_urls(tmp_path: Path) -> None:
    with pytest.raises(SourceError):
        open_source(str(tmp_path / "nope.avi"), VirtualClock())
    with pytest.raises(SourceError):
        open_source("ftp://example/x", VirtualClock())
    with pytest.raises(SourceError):
        open_source("device:x", VirtualClock())
    with pytest.raises(SourceError):
        open_source("", VirtualClock())
    assert decode_image(b"") is None


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, format: str, *args: object) -> None:
        pass


@pytest.fixture()
def http_server(video: Path) -> Iterator[str]:
    handler = functools.partial(_QuietHandler, directory=str(video.parent))
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    th = threading.Thread(target=srv.serve_forever, daemon=True)
    th.start()
    try:
        yield f"http://127.0.0.1:{srv.server_address[1]}/{video.name}"
    finally:
        srv.shutdown()
        srv.server_close()


@pytest.mark.timeout(90)
def test_http_stream_reconnects_when_it_drops(http_server: str) -> None:
    """An HTTP stream that ends (the server closes it after the clip) is reopened; frames keep
    coming, stamped by the injected clock, with indices counting on."""
    clock = RealClock()
    src = open_source(http_server, clock, reconnect_s=0.05)
    assert isinstance(src, VideoCaptureSource) and src.live
    got: list[CameraFrame] = []
    deadline = time.monotonic() + 60
    try:
        while time.monotonic() < deadline and not (src.reconnects >= 2 and len(got) > 3):
            f = src.read(0.5)
            if f is not None:
                got.append(f)
    finally:
        src.close()
    assert src.reconnects >= 2
    assert len(got) > 3
    assert all(0 <= _number(f.image) < N_FRAMES for f in got)
    assert [f.index for f in got] == sorted({f.index for f in got})
    ts = [f.t for f in got]
    assert ts == sorted(ts) and ts[-1] <= clock.monotonic()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.timeout(90)
def test_zenoh_jpeg_source_and_publisher_coming_back() -> None:
    import zenoh

    from protocol.transports.zenoh_link import zenoh_config

    port = _free_port()
    key = f"gs-cam-test-{uuid.uuid4().hex[:8]}/camera"
    clock = RealClock()
    src = open_source(f"zenoh://{key}?mode=peer&listen=tcp/127.0.0.1:{port}", clock,
                      stall_s=0.3)
    assert isinstance(src, ZenohImageSource)
    img = np.zeros((72, 128), np.uint8)
    cv2.rectangle(img, (20, 20), (60, 50), 255, -1)
    ok, jpg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok

    def publish_until_seen(n_before: int) -> CameraFrame:
        sess = zenoh.open(zenoh_config("peer", [], [f"tcp/127.0.0.1:{port}"], 1000))
        pub = sess.declare_publisher(key)
        try:
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline:
                pub.put(jpg.tobytes(), attachment=b"t_ms=1234")
                pub.put(b"garbage")
                f = src.read(0.05)
                if f is not None and f.index >= n_before:
                    return f
            raise AssertionError("no frame over Zenoh")
        finally:
            pub.undeclare()
            sess.close()

    try:
        f = publish_until_seen(0)
        assert f.image.shape == (72, 128)
        assert np.abs(f.image.astype(int) - img.astype(int)).mean() < 3
        assert src.connected and src.undecodable >= 1 and f.stamp_ms == 1234
        # the publisher is gone: after stall_s without a sample the source says so
        deadline = time.monotonic() + 30
        while src.connected and time.monotonic() < deadline:
            src.read(0.05)
        assert not src.connected
        f2 = publish_until_seen(f.index + 1)
        assert f2.index > f.index and f2.t > f.t
        assert src.connected and src.reconnects == 1
    finally:
        src.close()


@pytest.mark.timeout(60)
def test_missing_device_keeps_retrying_without_raising() -> None:
    src = open_source("device:97", RealClock(), reconnect_s=0.05)
    try:
        assert isinstance(src, VideoCaptureSource) and src.live
        assert src.read(0.3) is None
        assert not src.connected and src.last_error
    finally:
        src.close()
