"""The roof-tag tracker on frames drawn here (pinhole renderer in render.py)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from groundstation.vision.testbed import (
    CameraCalibration,
    load_calibration,
    load_testbed,
    square_corners,
)
from groundstation.vision.tracker import (
    TagTracker,
    fit_pose,
    homography_from_markers,
    parallax_correct,
)
from tests.vision.render import overhead_camera, render

TESTBED = load_testbed()


def _err(pose_xyt: tuple[float, float, float], x: float, y: float, th: float
         ) -> tuple[float, float]:
    px, py, pt = pose_xyt
    dpos = math.hypot(px - x, py - y)
    dth = abs(math.degrees(math.atan2(math.sin(pt - th), math.cos(pt - th))))
    return dpos, dth


def test_testbed_file_is_read() -> None:
    tb = TESTBED
    assert tb.dictionary == "DICT_4X4_50"
    assert [m.id for m in tb.corner_markers] == [0, 1, 2, 3]
    assert tb.roof_tag.id == 10 and tb.roof_tag.height == 4.6
    assert tb.camera.height == 200.0 and tb.camera.nadir == (70.0, 70.0)
    np.testing.assert_allclose(tb.corner_markers[0].corners(),
                               [[-12, -2], [-2, -2], [-2, -12], [-12, -12]])


def test_fit_pose_and_parallax_are_exact_on_exact_points() -> None:
    pts = square_corners((30.0, 40.0), 5.0, 2.5)
    x, y, th, rms = fit_pose(pts, 5.0)
    assert (x, y, th) == pytest.approx((30.0, 40.0, 2.5), abs=1e-12)
    assert rms < 1e-12
    # a point at height h, seen on the floor plane along the ray from the camera centre
    c, big_h, h = np.array([70.0, 70.0]), 200.0, 4.6
    p = np.array([[10.0, 130.0], [70.0, 70.0], [140.0, 0.0]])
    p_floor = c + (p - c) * big_h / (big_h - h)   # similar triangles
    np.testing.assert_allclose(parallax_correct(p_floor, (70.0, 70.0), big_h, h), p)


@pytest.mark.parametrize("tilt", [(0.0, 0.0), (1.0, -1.5)])
def test_poses_across_the_floor_are_accurate(tilt: tuple[float, float]) -> None:
    cam = overhead_camera(TESTBED, tilt_deg=tilt)
    rng = np.random.default_rng(4)
    errs, herrs = [], []
    for i in range(40):
        x, y = rng.uniform(5, 135, 2)
        th = rng.uniform(-math.pi, math.pi)
        tr = TagTracker(TESTBED)
        img = render(TESTBED, cam, (x, y, th), noise=2.0, blur=0.6, rng=rng)
        res = tr.process(img, float(i))
        assert res.status == "full" and res.pose is not None and res.homography_updated
        dp, dh = _err((res.pose.x, res.pose.y, res.pose.theta), x, y, th)
        errs.append(dp)
        herrs.append(dh)
    assert np.median(errs) < 0.1          # cm: 1 mm
    assert np.max(errs) < 0.3
    assert np.median(herrs) < 0.2         # degrees
    assert np.max(herrs) < 1.0


def test_parallax_correction_matters() -> None:
    """Near the floor's corner the tag's height shifts it by ~(p - c) h / (H - h) ~ 1.5 cm;
    the corrected pose is within 1 mm, the uncorrected one is off by that shift."""
    cam = overhead_camera(TESTBED)
    x, y, th = 10.0, 130.0, 0.4
    img = render(TESTBED, cam, (x, y, th))
    tr = TagTracker(TESTBED)
    res = tr.process(img, 0.0)
    assert res.pose is not None
    assert _err((res.pose.x, res.pose.y, res.pose.theta), x, y, th)[0] < 0.1
    corners = tr.image_to_floor(tr.floor_to_image(square_corners((x, y), 5.0, th), 4.6))
    naive = fit_pose(corners, 5.0 * 200.0 / (200.0 - 4.6))
    shift = math.hypot(naive[0] - x, naive[1] - y)
    expect = math.hypot(x - 70.0, y - 70.0) * 4.6 / (200.0 - 4.6)
    assert shift == pytest.approx(expect, rel=1e-6)
    assert shift > 1.5


def test_roi_tracking_keeps_the_homography_and_falls_back_to_full_frame() -> None:
    cam = overhead_camera(TESTBED, tilt_deg=(0.5, 0.5))
    tr = TagTracker(TESTBED)
    rng = np.random.default_rng(1)
    x, y, th, t = 30.0, 30.0, 0.5, 0.0
    statuses = []
    for i in range(30):
        t += 1 / 30
        x += 0.4 * math.cos(th)
        y += 0.4 * math.sin(th)
        th += 0.01
        hide = (0, 1, 2, 3) if i >= 2 else ()   # after two frames, the corner markers vanish
        img = render(TESTBED, cam, (x, y, th), noise=2.0, rng=rng, hide_corners=hide)
        res = tr.process(img, t)
        statuses.append(res.status)
        assert res.pose is not None
        assert _err((res.pose.x, res.pose.y, res.pose.theta), x, y, th)[0] < 0.2
        if res.status == "roi":
            assert res.roi is not None
            x0, y0, x1, y1 = res.roi
            assert (x1 - x0) * (y1 - y0) < 0.02 * 1280 * 720
    assert statuses[0] == "full" and statuses[1:] == ["roi"] * 29
    # tag hidden: lost, and the next frame with the tag is found in the full frame
    t += 1 / 30
    res = tr.process(render(TESTBED, cam, None, hide_corners=(0, 1, 2, 3)), t)
    assert res.status == "lost" and res.pose is None
    t += 1.0   # older than roi_max_age: full-frame search, the kept homography still serves
    res = tr.process(render(TESTBED, cam, (x, y, th), hide_corners=(0, 1, 2, 3)), t)
    assert res.status == "full" and res.pose is not None and not res.homography_updated
    assert tr.counts == {"full": 2, "roi": 29, "lost": 1}


def test_no_homography_until_all_four_corner_markers_are_seen() -> None:
    cam = overhead_camera(TESTBED)
    tr = TagTracker(TESTBED)
    res = tr.process(render(TESTBED, cam, (70.0, 70.0, 0.0), hide_corners=(2,)), 0.0)
    assert res.status == "no_homography" and tr.homography is None
    res = tr.process(render(TESTBED, cam, (70.0, 70.0, 0.0)), 0.1)
    assert res.status == "full" and tr.homography is not None


def test_impossible_jumps_are_rejected() -> None:
    cam = overhead_camera(TESTBED)
    tr = TagTracker(TESTBED)
    assert tr.process(render(TESTBED, cam, (40.0, 40.0, 0.0)), 0.0).status == "full"
    # 20 cm in 0.1 s is 200 cm/s, far above max_speed 15 (+ margin 10)
    res = tr.process(render(TESTBED, cam, (60.0, 40.0, 0.0)), 0.1)
    assert res.status == "rejected" and res.pose is None and res.candidate is not None
    assert res.candidate.x == pytest.approx(60.0, abs=0.1)
    assert tr.last_pose is not None and tr.last_pose.x == pytest.approx(40.0, abs=0.1)
    # a heading flip of 90 degrees in 0.1 s is far above max_speed / min_turning_radius
    res = tr.process(render(TESTBED, cam, (40.2, 40.0, math.pi / 2)), 0.1)
    assert res.status == "rejected"
    # 2 cm in 0.1 s is fine (20 cm/s < 25)
    res = tr.process(render(TESTBED, cam, (42.0, 40.0, 0.05)), 0.1)
    assert res.status in ("roi", "full") and res.pose is not None
    # after a long time without poses the same distance is reachable
    res = tr.process(render(TESTBED, cam, (62.0, 40.0, 0.05)), 1.5)
    assert res.pose is not None


def _write_cal(path: Path, K: np.ndarray, D: tuple[float, ...]) -> None:
    rows = ", ".join("[" + ", ".join(repr(float(v)) for v in r) + "]" for r in K)
    path.write_text("format = 1\nresolution = [1280, 720]\n"
                    f"camera_matrix = [{rows}]\n"
                    f"dist_coeffs = [{', '.join(repr(v) for v in D)}]\n")


def test_lens_undistortion_from_a_calibration_file(tmp_path: Path) -> None:
    D = (-0.12, 0.03, 0.0005, -0.0004, 0.0)
    cam = overhead_camera(TESTBED, dist=D)
    cal_path = tmp_path / "camera.toml"
    _write_cal(cal_path, cam.K, D)
    cal = load_calibration(cal_path)
    assert isinstance(cal, CameraCalibration) and cal.resolution == (1280, 720)
    pts = np.array([[5.0, 5.0], [640.0, 360.0], [1270.0, 700.0]])
    np.testing.assert_allclose(cal.distort(cal.undistort(pts)), pts, atol=1e-6)
    rng = np.random.default_rng(2)
    with_cal: list[float] = []
    without: list[float] = []
    for _ in range(12):
        x, y = rng.uniform(5, 135, 2)
        th = rng.uniform(-math.pi, math.pi)
        img = render(TESTBED, cam, (x, y, th))
        for tracker, out in ((TagTracker(TESTBED, cal), with_cal), (TagTracker(TESTBED), without)):
            res = tracker.process(img, 0.0)
            assert res.pose is not None
            out.append(_err((res.pose.x, res.pose.y, res.pose.theta), x, y, th)[0])
    assert np.median(with_cal) < 0.1
    assert np.median(without) > 3 * np.median(with_cal)
    # ROI tracking with the calibration: the region is placed in distorted pixels
    tr = TagTracker(TESTBED, cal)
    assert tr.process(render(TESTBED, cam, (20.0, 120.0, 1.0)), 0.0).status == "full"
    res = tr.process(render(TESTBED, cam, (20.3, 120.2, 1.01)), 1 / 30)
    assert res.status == "roi" and res.pose is not None
    assert _err((res.pose.x, res.pose.y, res.pose.theta), 20.3, 120.2, 1.01)[0] < 0.1


def test_calibration_file_errors(tmp_path: Path) -> None:
    p = tmp_path / "bad.toml"
    p.write_text("format = 1\nresolution = [1280, 720]\ncamera_matrix = [[1, 0], [0, 1]]\n"
                 "dist_coeffs = [0, 0, 0, 0]\n")
    with pytest.raises(ValueError, match="3x3"):
        load_calibration(p)
    p.write_text("format = 2\n")
    with pytest.raises(ValueError, match="format"):
        load_calibration(p)


def test_homography_needs_all_corner_markers() -> None:
    from groundstation.vision.tracker import Detection

    det = Detection(ids=np.array([0, 1, 2]), corners=np.zeros((3, 4, 2)))
    assert homography_from_markers(TESTBED, det) is None


def test_thorough_detector_takes_over_when_the_fast_one_misses() -> None:
    """A fast full-frame detector that accepts only huge markers finds nothing, and a fast ROI
    detector of another dictionary neither: the thorough detector still tracks."""
    import cv2

    from groundstation.vision.tracker import TrackerSettings, detect_markers, make_detector

    cam = overhead_camera(TESTBED)
    tr = TagTracker(TESTBED, settings=TrackerSettings(fast_min_perimeter_rate=0.5))
    tr.roi_detector = make_detector(cv2.aruco.DICT_6X6_50)
    img = render(TESTBED, cam, (50.0, 80.0, -0.7), noise=2.0)
    assert len(detect_markers(tr.fast_detector, img).ids) == 0
    res = tr.process(img, 0.0)
    assert res.status == "full" and res.pose is not None
    assert _err((res.pose.x, res.pose.y, res.pose.theta), 50.0, 80.0, -0.7)[0] < 0.1
    res = tr.process(render(TESTBED, cam, (50.3, 79.8, -0.69), noise=2.0), 1 / 30)
    assert res.status == "roi" and res.pose is not None
    assert _err((res.pose.x, res.pose.y, res.pose.theta), 50.3, 79.8, -0.69)[0] < 0.1


def test_a_second_copy_of_the_tag_does_not_capture_the_track() -> None:
    """Another tag with the car's id (a spare, a printout) far away: the tracker keeps the
    copy consistent with the car's motion, in full frame and in the region of interest."""
    cam = overhead_camera(TESTBED)
    spare = ((110.0, 110.0, 2.0),)
    tr = TagTracker(TESTBED)
    x, y, th = 30.0, 40.0, 0.2
    res = tr.process(render(TESTBED, cam, (x, y, th)), 0.0)
    assert res.pose is not None and abs(res.pose.x - x) < 0.1
    for i in range(1, 8):
        x += 0.5
        t = i / 30 if i < 5 else 5.0 + i   # the last frames: too old for the ROI
        res = tr.process(render(TESTBED, cam, (x, y, th), extra_tags=spare), t)
        assert res.pose is not None, res.status
        assert math.hypot(res.pose.x - x, res.pose.y - y) < 0.1
    assert tr.counts["roi"] >= 3 and tr.counts["full"] >= 2
