"""``/dev/videoN`` and ``v4l2://N`` as live sources, tested at the ``cv2.VideoCapture``
boundary: the only fake is :class:`FakeCapture`, a stand-in for ``cv2.VideoCapture`` (there is
no camera here) that serves frames rendered by the emulator's camera and records every
``set()`` and ``get()``. Everything above it (URL parsing, capture settings and read-back,
the grabber thread, retries, reopening, time stamps, the tracker) is the real code."""

from __future__ import annotations

import math
import threading
import time
from typing import Any, ClassVar

import cv2
import numpy as np
import pytest

from firmware_sim.camera import Camera
from firmware_sim.config import Floor
from firmware_sim.config import load_testbed as emulator_testbed
from groundstation.clock import RealClock
from groundstation.vision.sources import SourceError, VideoCaptureSource, open_source
from groundstation.vision.testbed import load_testbed
from groundstation.vision.tracker import TagTracker

STAMP_AGE_S = 0.030      # the fake driver's buffers were captured this long before read()


class FakeCapture:
    """Stands in for ``cv2.VideoCapture(target, api)``: a V4L2 device that only does
    1280 x 720, refuses autofocus, and delivers one frame per :meth:`allow` (failed reads are
    scripted with ``fail``)."""

    instances: ClassVar[list[FakeCapture]] = []
    frames: ClassVar[list[np.ndarray]] = []
    refuse: ClassVar[set[int]] = {cv2.CAP_PROP_AUTOFOCUS}

    def __init__(self, target: Any, api: int = cv2.CAP_ANY) -> None:
        self.target, self.api = target, api
        self.props: dict[int, float] = {cv2.CAP_PROP_FRAME_WIDTH: 640.0,
                                        cv2.CAP_PROP_FRAME_HEIGHT: 480.0,
                                        cv2.CAP_PROP_FPS: 30.0, cv2.CAP_PROP_AUTOFOCUS: 1.0}
        self.calls: list[tuple[str, int, float]] = []
        self.released = threading.Event()
        self.gate = threading.Semaphore(0)
        self.script: list[bool] = []          # False: that read fails
        self.served = 0
        self.last_stamp_ms = 0.0
        FakeCapture.instances.append(self)

    # -- what the tests drive
    def allow(self, n: int = 1, fail: bool = False) -> None:
        for _ in range(n):
            self.script.append(not fail)
            self.gate.release()

    # -- the cv2.VideoCapture interface
    def isOpened(self) -> bool:
        return True

    def set(self, prop: int, value: float) -> bool:
        self.calls.append(("set", prop, float(value)))
        if prop in self.refuse:
            return False
        if prop in (cv2.CAP_PROP_FRAME_WIDTH, cv2.CAP_PROP_FRAME_HEIGHT):
            value = {cv2.CAP_PROP_FRAME_WIDTH: 1280.0, cv2.CAP_PROP_FRAME_HEIGHT: 720.0}[prop]
        self.props[prop] = float(value)
        return True

    def get(self, prop: int) -> float:
        self.calls.append(("get", prop, 0.0))
        if prop == cv2.CAP_PROP_POS_MSEC:
            return self.last_stamp_ms
        return self.props.get(prop, 0.0)

    def read(self) -> tuple[bool, np.ndarray | None]:
        # blocks until a frame is allowed; like V4L2's select(), gives up after a while
        if not self.gate.acquire(timeout=2.0):
            return False, None
        ok = self.script.pop(0)
        if not ok:
            return False, None
        img = self.frames[self.served % len(self.frames)]
        self.served += 1
        self.last_stamp_ms = (time.monotonic() - STAMP_AGE_S) * 1000.0
        return True, img.copy()

    def release(self) -> None:
        self.released.set()


POSES = [(30.0 + 10 * i, 40.0 + 7 * i, 0.3 * i) for i in range(8)]


@pytest.fixture(scope="module")
def rendered() -> list[np.ndarray]:
    yy, xx = np.mgrid[0:700, 0:700]
    floor = np.clip(60 + 120 * np.exp(-((xx - 350) ** 2 + (yy - 350) ** 2) / 6e4), 0, 255)
    cam = Camera(Floor(floor.astype(np.uint8), (140.0, 140.0)), emulator_testbed(), seed=2)
    return [cam.render(x, y, th, 0.1 * i, color=True) for i, (x, y, th) in enumerate(POSES)]


@pytest.fixture
def fake(monkeypatch: pytest.MonkeyPatch, rendered: list[np.ndarray]) -> type[FakeCapture]:
    FakeCapture.instances = []
    FakeCapture.frames = rendered
    monkeypatch.setattr(cv2, "VideoCapture", FakeCapture)
    return FakeCapture


def _wait_instance(fake: type[FakeCapture], n: int = 1) -> FakeCapture:
    deadline = time.monotonic() + 10
    while len(fake.instances) < n:
        assert time.monotonic() < deadline, "the source never opened the device"
        time.sleep(0.005)
    return fake.instances[n - 1]


def test_dev_video_is_a_live_device_with_settings_applied_and_read_back(
        fake: type[FakeCapture], caplog: pytest.LogCaptureFixture) -> None:
    url = ("/dev/video2?width=1920&height=1080&fps=30&fourcc=MJPG&exposure=150&autofocus=0"
           "&buffersize=1")
    src = open_source(url, RealClock())
    try:
        assert isinstance(src, VideoCaptureSource) and src.live
        dev = _wait_instance(fake)
        dev.allow(1)
        f = src.read(5.0)
        assert f is not None and f.image.shape == (720, 1280, 3)
        assert (dev.target, dev.api) == (2, cv2.CAP_V4L2)
        sets = [(p, v) for kind, p, v in dev.calls if kind == "set"]
        assert sets == [(cv2.CAP_PROP_FOURCC, float(cv2.VideoWriter.fourcc(*"MJPG"))),
                        (cv2.CAP_PROP_FRAME_WIDTH, 1920.0), (cv2.CAP_PROP_FRAME_HEIGHT, 1080.0),
                        (cv2.CAP_PROP_FPS, 30.0), (cv2.CAP_PROP_BUFFERSIZE, 1.0),
                        (cv2.CAP_PROP_AUTOFOCUS, 0.0), (cv2.CAP_PROP_AUTO_EXPOSURE, 1.0),
                        (cv2.CAP_PROP_EXPOSURE, 150.0)]
        assert src.readback["width"] == 1280.0 and src.readback["fps"] == 30.0
        # every setting is read back; what the device changed or refused is a warning
        assert any(w.endswith("did not take width=1920 (reads back 1280)") for w in src.warnings)
        assert any("did not take autofocus=0 (reads back 1)" in w for w in src.warnings)
        assert not any("fourcc" in w or "fps" in w for w in src.warnings)
        assert "did not take autofocus=0" in caplog.text
    finally:
        src.close()


def test_failed_reads_are_retried_and_frames_carry_the_driver_time_stamp(
        fake: type[FakeCapture]) -> None:
    clock = RealClock()
    src = open_source("v4l2://0?width=1280&height=720", clock)
    assert isinstance(src, VideoCaptureSource)
    tracker = TagTracker(load_testbed())
    try:
        dev = _wait_instance(fake)
        seen = []
        for i in range(len(POSES)):
            if i == 3:
                dev.allow(5, fail=True)        # a burst of failed reads (USB hiccup)
            dev.allow(1)
            f = src.read(5.0)
            assert f is not None, f"frame {i} never came"
            assert f.capture_t is not None
            assert f.t - f.capture_t == pytest.approx(STAMP_AGE_S, abs=0.02)
            tracker.reset()                    # the poses are far apart in time
            res = tracker.process(f.image, f.capture_t)
            assert res.pose is not None
            seen.append((res.pose.x, res.pose.y))
        assert not src.ended and src.reconnects == 0 and len(fake.instances) == 1
        assert src.failed_reads == 5
        err = [math.hypot(px - x, py - y) for (px, py), (x, y, _) in zip(seen, POSES,
                                                                       strict=True)]
        assert max(err) < 0.3       # cm: the tracker works on what the device delivered
    finally:
        src.close()
    assert dev.released.is_set()


def test_a_device_that_keeps_failing_is_reopened(fake: type[FakeCapture]) -> None:
    src = open_source("/dev/video1", RealClock(), read_retries=3, reconnect_s=0.01)
    assert isinstance(src, VideoCaptureSource)
    try:
        dev = _wait_instance(fake)
        dev.allow(1)
        assert src.read(5.0) is not None
        dev.allow(4, fail=True)            # more than read_retries in a row
        dev2 = _wait_instance(fake, 2)
        assert dev.released.is_set() and dev2.target == 1
        dev2.allow(1)
        f = src.read(5.0)
        assert f is not None and src.reconnects == 1 and not src.ended
    finally:
        src.close()


@pytest.mark.parametrize("url, msg", [
    ("/dev/video0?zoom=2", "unknown parameter(s) zoom"),
    ("v4l2://0?fourcc=MJPEG", "fourcc='MJPEG': expected four characters"),
    ("v4l2://0?fps=fast", "fps='fast': expected a number"),
    ("v4l2://0?autofocus=2", "autofocus='2': expected 0 or 1"),
    ("v4l2://cam", "expected v4l2://N or v4l2:///dev/videoN"),
])
def test_bad_device_urls_are_one_line_errors(fake: type[FakeCapture], url: str,
                                             msg: str) -> None:
    with pytest.raises(SourceError, match=r".*") as ei:
        open_source(url, RealClock())
    assert msg in str(ei.value) and "\n" not in str(ei.value)
    assert fake.instances == []
