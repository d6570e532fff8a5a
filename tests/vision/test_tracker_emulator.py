"""Acceptance: the tracker on the emulator's camera frames (firmware_sim.camera), over more
than 500 frames across the arena: median position error <= 3 mm, heading <= 0.5 deg.

The emulator renders with its own camera model (unknown tilt, roll, principal point and focal
length, supersampled anti-aliasing, lighting, blur, noise); the tracker knows only
config/testbed.toml. Run with ``-s`` to see the numbers.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from firmware_sim.camera import Camera
from firmware_sim.config import Floor
from firmware_sim.config import load_testbed as emulator_testbed
from groundstation.vision.testbed import load_testbed
from groundstation.vision.tracker import TagTracker


def _floor_image(n: int = 700) -> np.ndarray:
    """Printed-floor-like gray: bright around a source, dark towards the walls, texture."""
    yy, xx = np.mgrid[0:n, 0:n]
    r = np.hypot(xx - 0.5 * n, yy - 0.5 * n) / n
    g = 30 + 200 * np.exp(-r / 0.18) + 6.0 * (((xx // 23) + (yy // 23)) % 2)
    return np.clip(g, 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def camera() -> Camera:
    return Camera(Floor(_floor_image(), (140.0, 140.0)), emulator_testbed(), seed=11)


def _tracks(n_segments: int, steps: int, seed: int) -> list[list[tuple[float, float, float, float]]]:
    """Short drives (15 cm/s, 30 fps, gently turning) starting at random poses across the
    arena; 10 s between segments, so that each starts as a fresh full-frame detection."""
    rng = np.random.default_rng(seed)
    out, t = [], 0.0
    for _ in range(n_segments):
        x, y = rng.uniform(4.0, 136.0, 2)
        th = rng.uniform(-math.pi, math.pi)
        turn = rng.uniform(-1.0, 1.0)  # rad/s (|curvature| <= 1/15 at 15 cm/s)
        seg = []
        for _ in range(steps):
            seg.append((t, x, y, th))
            t += 1 / 30
            x = min(max(x + 0.5 * math.cos(th), 2.0), 138.0)
            y = min(max(y + 0.5 * math.sin(th), 2.0), 138.0)
            th = math.atan2(math.sin(th + turn / 30), math.cos(th + turn / 30))
        out.append(seg)
        t += 10.0
    return out


def _run(camera: Camera, tracks: list[list[tuple[float, float, float, float]]], *,
         jpeg: bool = False) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    tr = TagTracker(load_testbed())
    pos, head = [], []
    for seg in tracks:
        for t, x, y, th in seg:
            img = camera.render(x, y, th, t)
            if jpeg:
                dec = cv2.imdecode(np.frombuffer(camera.encode_jpeg(img), np.uint8),
                                   cv2.IMREAD_UNCHANGED)
                assert dec is not None
                img = dec
            res = tr.process(img, t)
            if res.pose is None:
                continue
            pos.append(math.hypot(res.pose.x - x, res.pose.y - y))
            d = res.pose.theta - th
            head.append(abs(math.degrees(math.atan2(math.sin(d), math.cos(d)))))
    return np.array(pos), np.array(head), tr.counts


def test_tracker_accuracy_on_500_emulator_frames(camera: Camera) -> None:
    tracks = _tracks(n_segments=50, steps=11, seed=7)
    n = sum(len(s) for s in tracks)
    assert n >= 500
    pos, head, counts = _run(camera, tracks)
    print(f"\n[tracker/emulator] frames={n} tracked={len(pos)} counts={counts} "
          f"position mm: median={10 * np.median(pos):.3f} p95={10 * np.percentile(pos, 95):.3f} "
          f"max={10 * pos.max():.3f}; heading deg: median={np.median(head):.4f} "
          f"p95={np.percentile(head, 95):.4f} max={head.max():.4f}")
    assert len(pos) == n, counts                # every frame gives a pose
    assert counts.get("full", 0) == 50 and counts.get("roi", 0) == n - 50
    assert np.median(pos) * 10 <= 3.0           # mm
    assert np.median(head) <= 0.5               # degrees
    assert np.percentile(pos, 95) * 10 <= 6.0
    assert np.percentile(head, 95) <= 1.0


def test_tracker_accuracy_on_jpeg_frames(camera: Camera) -> None:
    """The same on frames as the emulator's stream sends them (JPEG, quality 90)."""
    tracks = _tracks(n_segments=20, steps=6, seed=8)
    pos, head, counts = _run(camera, tracks, jpeg=True)
    print(f"\n[tracker/emulator jpeg] tracked={len(pos)} position mm median="
          f"{10 * np.median(pos):.3f}; heading deg median={np.median(head):.4f}")
    assert len(pos) == 120, counts
    assert np.median(pos) * 10 <= 3.0
    assert np.median(head) <= 0.5


def test_hidden_tag_is_lost_then_found_again(camera: Camera) -> None:
    tr = TagTracker(load_testbed())
    assert tr.process(camera.render(50.0, 60.0, 0.3, 0.0), 0.0).status == "full"
    res = tr.process(camera.render(50.2, 60.1, 0.3, 1 / 30, tag_visible=False), 1 / 30)
    assert res.status == "lost" and res.pose is None
    res = tr.process(camera.render(50.4, 60.2, 0.3, 2 / 30), 2 / 30)
    assert res.pose is not None and abs(res.pose.x - 50.4) < 0.3
