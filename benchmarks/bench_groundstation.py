"""Ground station pieces: tracker time per frame (full frame and region of interest) on the
emulator's camera frames, the MCAP logger's cost per received frame, and the link manager's
receive path, each against a baseline measured in the same run."""

from __future__ import annotations

import io
import math
import statistics
import time
import uuid
from collections.abc import Callable

import numpy as np

from firmware_sim.camera import Camera
from firmware_sim.config import Floor
from firmware_sim.config import load_testbed as emulator_testbed
from groundstation.clock import VirtualClock
from groundstation.io.link import LinkManager
from groundstation.io.log import LogWriter
from groundstation.vision.testbed import load_testbed
from groundstation.vision.tracker import TagTracker, detect_markers, make_detector
from protocol.codec import Encoder, StreamDecoder
from protocol.messages import AdcBatch
from protocol.transports import open_transport

RUNS = 5
N_FRAMES = 40


def _median_time(f: Callable[[], None], n: int, runs: int = RUNS) -> float:
    """Median time per call (seconds) over ``runs`` x ``n`` timed calls: robust to the load
    bursts of a shared machine."""
    out = []
    for _ in range(runs):
        for _ in range(n):
            t0 = time.perf_counter()
            f()
            out.append(time.perf_counter() - t0)
    return statistics.median(out)


def _frames() -> tuple[list[np.ndarray], list[tuple[float, float, float]]]:
    n = 700
    yy, xx = np.mgrid[0:n, 0:n]
    r = np.hypot(xx - 0.5 * n, yy - 0.5 * n) / n
    gray = np.clip(30 + 200 * np.exp(-r / 0.18), 0, 255).astype(np.uint8)
    cam = Camera(Floor(gray, (140.0, 140.0)), emulator_testbed(), seed=3)
    rng = np.random.default_rng(0)
    poses, frames = [], []
    x, y, th = 20.0, 20.0, 0.6
    for i in range(N_FRAMES):
        x = min(max(x + 0.5 * math.cos(th), 5), 135)
        y = min(max(y + 0.5 * math.sin(th), 5), 135)
        th += float(rng.normal(0, 0.03))
        poses.append((x, y, th))
        frames.append(cam.render(x, y, th, i / 30))
    return frames, poses


def _tracker_rows() -> list[tuple[str, str, float, str, float]]:
    tb = load_testbed()
    frames, _ = _frames()
    shape = f"{frames[0].shape[1]}x{frames[0].shape[0]} gray"

    # full frame: the tracker forgets everything before each frame (corner markers + tag)
    it = iter(range(10**9))
    trackers: list[TagTracker] = []

    def full_only() -> None:
        i = next(it) % N_FRAMES
        if not trackers:
            trackers.append(TagTracker(tb))
        tr = trackers[0]
        tr.reset(keep_homography=False)
        tr.process(frames[i], i / 30)

    t_full = _median_time(full_only, N_FRAMES)

    # ROI: one tracker following the drive
    roi_tracker = TagTracker(tb)
    roi_tracker.process(frames[0], 0.0)
    k = [0]

    def roi() -> None:
        k[0] += 1
        i = k[0] % N_FRAMES
        if i == 0:
            roi_tracker.reset()
            roi_tracker.process(frames[0], k[0] / 30)
            return
        res = roi_tracker.process(frames[i], k[0] / 30)
        assert res.status == "roi", res.status

    t_roi = _median_time(roi, N_FRAMES)

    # baseline: OpenCV's detector alone on the full frame, default parameters
    import cv2

    plain = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(tb.aruco_dictionary_id))
    j = iter(range(10**9))

    def baseline() -> None:
        plain.detectMarkers(frames[next(j) % N_FRAMES])

    t_base = _median_time(baseline, N_FRAMES)
    det = make_detector(tb.aruco_dictionary_id)
    m = iter(range(10**9))

    def ours_detect() -> None:
        detect_markers(det, frames[next(m) % N_FRAMES])

    t_det = _median_time(ours_detect, N_FRAMES)
    return [
        ("tracker, full frame (target <= 10 ms)", shape, t_full, "cv2 detectMarkers, defaults",
         t_base),
        ("tracker, region of interest (target <= 2 ms)", shape, t_roi,
         "cv2 detectMarkers, defaults", t_base),
        ("thorough (fallback) detector + edge refinement, full frame", shape, t_det,
         "cv2 detectMarkers, defaults",
         t_base),
    ]


def _log_rows() -> list[tuple[str, str, float, str, float]]:
    import json

    enc = Encoder()
    msg = AdcBatch(t0_ms=1000, period_us=33_333, samples=(512, 513, 514))
    raw = enc.encode(msg, 0)
    n = 2000
    clock = VirtualClock()

    def log_run() -> None:
        buf = io.BytesIO()
        log = LogWriter(buf, clock, flush_interval_s=0.5)
        for _ in range(n):
            clock.advance(1 / 30)
            log.log_rx(raw, msg, seq=1)
        log.close()

    def json_only() -> None:
        for _ in range(n):
            json.dumps({"t": 0.0, "seq": 1, "type": "AdcBatch", "raw_b64": raw.hex(),
                        "len": len(raw), "msg": {"t0_ms": 1000, "period_us": 33_333,
                                                 "samples": [512, 513, 514]}})

    t_log = _median_time(log_run, 1) / n
    t_json = _median_time(json_only, 1) / n
    return [("MCAP log of one received frame (raw + decoded)", f"{n} frames", t_log,
             "json.dumps of the same record", t_json)]


def _link_rows() -> list[tuple[str, str, float, str, float]]:
    enc = Encoder()
    msg = AdcBatch(t0_ms=1000, period_us=33_333, samples=(512, 513, 514))
    frames = [enc.encode(msg, i) for i in range(3000)]
    clock = VirtualClock()
    url = f"memory://bench-{uuid.uuid4().hex}"
    got: list[object] = []
    link = LinkManager(url, clock, on_frame=got.append)
    car = open_transport(url, role="car")
    it = iter(range(10**9))

    def through_link() -> None:
        car.write(frames[next(it) % len(frames)])
        clock.advance(0.001)
        link.poll(0.0)

    dec = StreamDecoder()
    jt = iter(range(10**9))

    def decoder_only() -> None:
        dec.feed(frames[next(jt) % len(frames)], 0)

    t_link = _median_time(through_link, 1000)
    t_dec = _median_time(decoder_only, 1000)
    link.close()
    car.close()
    return [("link manager: write + poll one frame (memory pair)", "AdcBatch, 3 samples",
             t_link, "StreamDecoder.feed alone", t_dec)]


def _fmt(s: float) -> str:
    if s >= 1e-3:
        return f"{s * 1e3:.2f} ms"
    return f"{s * 1e6:.1f} us"


def run() -> str:
    rows = _tracker_rows() + _log_rows() + _link_rows()
    lines = [
        "## Ground station: tracker, log, link",
        "",
        f"Tracker on the emulator's camera frames ({N_FRAMES} frames of a drive; full frame = "
        "corner markers + tag with a fresh homography; region of interest = the tag only, "
        "around the last pose). Median of the per-call times over "
        f"{RUNS} runs (the log row: median of {RUNS} batches of 2000 frames).",
        "",
        "| what | size | median | baseline | baseline median | ratio |",
        "|---|---|---|---|---|---|",
    ]
    for what, size, t, base, tb in rows:
        lines.append(f"| {what} | {size} | {_fmt(t)} | {base} | {_fmt(tb)} | {t / tb:.2f} |")
    return "\n".join(lines)


if __name__ == "__main__":
    print(run())
