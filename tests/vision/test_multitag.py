"""One camera that sees every car (issue 19): the emulator's scene renderer draws three cars
with distinct roof tags on one floor (firmware_sim.scene), the ground station's
MultiTagTracker follows each tag; a tag that disappears is lost alone and found again."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from firmware_sim.camera import Camera
from firmware_sim.config import Floor
from firmware_sim.config import load_testbed as emulator_testbed
from firmware_sim.scene import CarTruth, CarView, SceneRenderer
from groundstation.vision.testbed import load_testbed
from groundstation.vision.tracker import MultiTagTracker, TagTracker
from tests.vision.test_tracker_emulator import _floor_image

TAGS = (10, 11, 12)


def test_one_frame_many_tags_each_followed_and_lost_alone() -> None:
    scene = SceneRenderer(Floor(_floor_image(), (140.0, 140.0)), emulator_testbed(), seed=3)
    # two cars side by side 11 cm apart (closer than the separation hold), one far off
    cars = [CarView(40.0, 50.0, 0.3, 10, v=15.0), CarView(40.0, 61.0, 0.3, 11, v=15.0),
            CarView(110.0, 100.0, -2.0, 12, v=10.0, kappa=1 / 20)]
    frame = scene.render(cars, 0.0)
    # the composite is each car's own frame inside that car's region, the empty frame outside
    empty = scene.base.render(0, 0, 0, 0.0, tag_visible=False)
    outside = np.ones(frame.shape, bool)
    for c in cars:
        x0, y0, x1, y1 = scene.car_region(c)
        alone = scene.camera(c.tag).render(c.x, c.y, c.theta, 0.0, v=c.v)
        # the car's patch alone (what the composite draws) is its own frame there, and that
        # frame is the empty one everywhere else
        got = scene.camera(c.tag).render_patch(c.x, c.y, c.theta, 0.0, v=c.v)
        assert got is not None
        px0, py0, patch = got
        ph, pw = patch.shape
        assert np.array_equal(patch, alone[py0:py0 + ph, px0:px0 + pw])
        differs = alone != empty
        assert differs[py0:py0 + ph, px0:px0 + pw].sum() == differs.sum()
        if c.tag == 12:
            assert np.array_equal(frame[y0:y1, x0:x1], alone[y0:y1, x0:x1])
        outside[y0:y1, x0:x1] = False
        assert (alone != empty).sum() > 300        # the car is drawn
    assert np.array_equal(frame[outside], empty[outside])
    # a tag's camera shares the first one's background (Camera.with_roof_tag): its frames are
    # those of a camera built for that tag on its own, byte for byte
    tb12 = replace(scene.testbed, roof_tag=replace(scene.testbed.roof_tag, id=12))
    own = Camera(scene.floor, tb12, scene.model, scene.seed)
    c = cars[2]
    assert np.array_equal(own.render(c.x, c.y, c.theta, 0.5, v=c.v, kappa=c.kappa),
                          scene.camera(12).render(c.x, c.y, c.theta, 0.5, v=c.v, kappa=c.kappa))

    tb = load_testbed()
    tr = MultiTagTracker(tb, TAGS)
    errs: dict[int, list[float]] = {t: [] for t in TAGS}
    statuses: dict[int, list[str]] = {t: [] for t in TAGS}
    for k in range(10):
        t = k / 30
        hidden = 5 <= k < 8          # car 12's tag occluded for three frames
        views = [CarView(c.x + 0.5 * k * math.cos(c.theta), c.y + 0.5 * k * math.sin(c.theta),
                         c.theta, c.tag, c.v) for c in cars if not (hidden and c.tag == 12)]
        res = tr.process(scene.render(views, t), t)
        assert set(res) == set(TAGS)
        for v in views:
            r = res[v.tag]
            statuses[v.tag].append(r.status)
            assert r.pose is not None, (k, v.tag, r.status)
            errs[v.tag].append(math.hypot(r.pose.x - v.x, r.pose.y - v.y))
        if hidden:
            assert res[12].status == "lost" and res[12].pose is None
    for tag in TAGS:
        assert np.median(errs[tag]) < 0.3, (tag, errs[tag])
        assert statuses[tag][1:5].count("roi") == 4, statuses[tag]
    # car 12 found again after its occlusion (in its region: it was lost < roi_max_age)
    assert statuses[12][5:] == ["roi", "roi"], statuses[12]
    # one full-frame search per frame at most: frame 0 and the frames car 12 was missing
    assert tr.full_searches == 1 + 3
    # the single-tag tracker, given another car's tag, follows that car only
    one = TagTracker(tb, tag_id=11)
    r1 = one.process(frame, 0.0)
    assert r1.pose is not None and math.hypot(r1.pose.x - 40.0, r1.pose.y - 61.0) < 0.3


def test_car_truth_round_trip_and_extrapolation() -> None:
    t = CarTruth(car=2, tag=11, t_ms=500, wall_ns=10**9, x=10.0, y=20.0, theta=0.0, v=15.0,
                 kappa=0.0, speedup=2.0)
    assert CarTruth.from_bytes(t.to_bytes()) == t
    assert CarTruth.from_bytes(b'{"car": 1}') is None
    assert CarTruth.from_bytes(b"\xff") is None
    x, y, th, v, _ = t.at(10**9 + 100_000_000)          # 0.1 wall s at speedup 2: 3 cm
    assert (round(x, 9), y, th, v) == (13.0, 20.0, 0.0, 15.0)
    x, _, _, v, _ = t.at(10**9 + 2 * 10**9)             # silent for 2 s: at rest where it was
    assert (x, v) == (10.0, 0.0)


def test_frame_source_renders_at_its_niceness() -> None:
    """The shared camera's rendering thread yields the CPU (SceneCamera's nice=5): the
    thread that renders runs at the FrameSource's niceness, frame after frame."""
    import os
    import threading

    from firmware_sim.camserver import FrameSource

    base = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    seen: list[int] = []

    def render() -> tuple[int, bytes]:
        seen.append(os.getpriority(os.PRIO_PROCESS, threading.get_native_id()))
        return len(seen), b"jpeg"

    src = FrameSource(render, fps=200.0, nice=3)
    try:
        src.want(1)
        assert src.next_frame(1, timeout=5.0) is not None      # two frames rendered
    finally:
        src.stop()
    assert len(seen) >= 2 and set(seen) == {max(base, 3)}
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == base
