"""The emulated camera's webcam imperfections, each checked against what it should do:
rolling shutter shifts a moving tag by the motion during its row's delay, exposure smears it
symmetrically, the capture pipeline delays frames by 60-120 ms and drops ~5 %, and the model
file is validated field by field."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from firmware_sim.camera import WEBCAM, Camera, CameraModel, advance_pose, camera_model_from
from firmware_sim.config import ConfigError, Floor, load_floor, load_testbed
from firmware_sim.world import World, WorldSettings
from tests.firmware_sim.conftest import ARENA


def _floor() -> Floor:
    return Floor(np.full((350, 350), 170, np.uint8), (140.0, 140.0))


def _tag_centre(cam: Camera, img: np.ndarray) -> np.ndarray:
    det = cv2.aruco.ArucoDetector(cam.dictionary, cv2.aruco.DetectorParameters())
    corners, ids, _ = det.detectMarkers(img)
    assert ids is not None
    k = [int(i) for i in ids.ravel()].index(cam.testbed.roof_tag.id)
    c0 = np.asarray(corners[k], np.float32).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 0.001)
    c = cv2.cornerSubPix(img, c0, (3, 3), (-1, -1), crit)
    return np.asarray(c, np.float64).reshape(4, 2).mean(axis=0)


def test_rolling_shutter_shifts_a_moving_tag_by_its_rows_delay() -> None:
    model = dataclasses.replace(CameraModel(), rolling_shutter_s=0.1, noise_sigma=0.0)
    cam = Camera(_floor(), load_testbed(), model)
    x, y, th, v = 70.0, 128.0, 0.0, 15.0            # near the top of the image, moving +x
    still = _tag_centre(cam, cam.render(x, y, th))
    moving = _tag_centre(cam, cam.render(x, y, th, v=v, kappa=0.0))
    h = cam.size[1]
    row = float(still[1])
    dt = (row - h / 2) / h * 0.1                    # the tag's rows are exposed this early
    expect = cam.tag_corners_px(*advance_pose(x, y, th, v, 0.0, dt)).mean(axis=0)
    base = cam.tag_corners_px(x, y, th).mean(axis=0)
    assert dt < -0.03 and abs(expect[0] - base[0]) > 1.5      # a visible shift
    assert np.hypot(*(moving - still - (expect - base))) < 0.3


def test_exposure_smears_symmetrically() -> None:
    model = dataclasses.replace(CameraModel(), exposure_s=0.05, noise_sigma=0.0)
    cam = Camera(_floor(), load_testbed(), model)
    still_img = cam.render(70.0, 70.0, 0.0)
    blur_img = cam.render(70.0, 70.0, 0.0, v=15.0)
    cx, cy = (int(v) for v in cam.tag_corners_px(70.0, 70.0, 0.0).mean(axis=0))
    box = np.s_[cy - 30:cy + 30, cx - 30:cx + 30]            # around the car only
    gx_still = np.abs(np.diff(still_img[box].astype(float), axis=1)).max()
    gx_blur = np.abs(np.diff(blur_img[box].astype(float), axis=1)).max()
    assert gx_blur < 0.7 * gx_still                # edges across the motion are softer
    assert np.hypot(*(_tag_centre(cam, blur_img) - _tag_centre(cam, still_img))) < 0.3


def test_capture_pipeline_delays_and_drops(floor_toml: Path) -> None:
    model = dataclasses.replace(CameraModel(), latency_ms=(60.0, 120.0), drop_rate=0.05)
    from firmware_sim.config import load_arena

    w = World(load_arena(ARENA), load_floor(floor_toml), load_testbed(), (70.0, 70.0, 0.0),
              WorldSettings(seed=4, camera_model=model))
    ages, numbers = [], []
    for _ in range(400):
        w.step(50)
        got = w.camera_frame()
        if got is not None:
            img, t_ms, n = got
            assert img.shape == (720, 1280)
            ages.append(w.t_ms - t_ms)
            numbers.append(n)
    assert numbers == sorted(numbers) and len(set(numbers)) == len(numbers)
    assert min(ages) >= 60 and 60 <= float(np.median(ages)) <= 125
    frac = w.frames_dropped / w.frames_captured
    assert w.frames_captured == pytest.approx(20 * 30, abs=2)
    assert 0.025 <= frac <= 0.085, frac
    # a frame whose stamp says t shows the car where it was at t (the truth log's frame)
    frames = [r for r in w.truth_records if r.get("type") == "frame"]
    assert frames and all(r["delivered_ms"] - r["t_ms"] >= 60 for r in frames)
    w.close()


def test_camera_model_files(tmp_path: Path) -> None:
    assert camera_model_from("webcam") is WEBCAM and camera_model_from("ideal") == CameraModel()
    p = tmp_path / "cam.toml"
    p.write_text('preset = "webcam"\ndistortion = [-0.1, 0.01, 0, 0, 0]\ndrop_rate = 0.0\n')
    m = camera_model_from(p)
    assert m.distortion == (-0.1, 0.01, 0.0, 0.0, 0.0) and m.drop_rate == 0.0
    assert m.rolling_shutter_s == WEBCAM.rolling_shutter_s
    for text, msg in [("zoom = 2\n", "unknown field 'zoom'"),
                      ("distortion = [0.1, 0.2]\n", "field 'distortion' has the wrong type"),
                      ("drop_rate = 1.5\n", "field 'drop_rate' must be in [0, 1)"),
                      ("latency_ms = [100, 50]\n", "field 'latency_ms' must be [min, max]")]:
        p.write_text(text)
        with pytest.raises(ConfigError) as ei:
            camera_model_from(p)
        assert msg in str(ei.value) and str(p) in str(ei.value)


def test_webcam_off_centre_sees_the_whole_floor() -> None:
    """The webcam hung beside the centre, aimed at it, still sees all four corner markers
    and a tag in every arena corner."""
    text = load_testbed()
    tb = dataclasses.replace(text, camera=dataclasses.replace(text.camera, nadir=(52.0, 80.0)))
    cam = Camera(_floor(), tb, WEBCAM)
    w, h = cam.size
    for mk in tb.corner_markers:
        px = cam.marker_corners_px(mk)
        assert (px[:, 0] > 2).all() and (px[:, 0] < w - 3).all()
        assert (px[:, 1] > 2).all() and (px[:, 1] < h - 3).all()
    for x, y in [(5, 5), (135, 5), (5, 135), (135, 135)]:
        img = cam.render(x, y, math.pi / 4)
        assert np.hypot(*(_tag_centre(cam, img) - cam.tag_corners_px(x, y, math.pi / 4)
                          .mean(axis=0))) < 0.5
