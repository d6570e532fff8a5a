"""The simulated overhead camera, checked with OpenCV directly (not the ground station's
tracker): ArucoDetector finds the roof tag across the arena, and the corner-marker homography
with the parallax correction recovers the true position within 3 mm."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from firmware_sim.camera import Camera, make_camera


@pytest.fixture(scope="module")
def cam(floor_toml: Path) -> Camera:
    return make_camera(floor_toml, seed=3)


def _detector(cam: Camera) -> cv2.aruco.ArucoDetector:
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    return cv2.aruco.ArucoDetector(cam.dictionary, params)


def _pose_from_frame(cam: Camera, det: cv2.aruco.ArucoDetector, frame: np.ndarray
                     ) -> tuple[float, float, float] | None:
    corners, ids, _ = det.detectMarkers(frame)
    if ids is None:
        return None
    found = {int(i): c.reshape(4, 2) for i, c in zip(ids.ravel(), corners, strict=True)}
    src: list[np.ndarray] = []
    dst: list[list[float]] = []
    for mk in cam.testbed.corner_markers:
        assert mk.id in found, f"corner marker {mk.id} not detected"
        s = mk.size / 2
        cx, cy = mk.center
        src.extend(found[mk.id])
        dst.extend([[cx - s, cy + s], [cx + s, cy + s], [cx + s, cy - s], [cx - s, cy - s]])
    hom, _ = cv2.findHomography(np.array(src, np.float64), np.array(dst, np.float64))
    tag_id = cam.testbed.roof_tag.id
    if tag_id not in found:
        return None
    apparent = cv2.perspectiveTransform(found[tag_id].reshape(-1, 1, 2).astype(np.float64),
                                        hom).reshape(4, 2)
    nadir = np.array(cam.testbed.camera.nadir)
    big_h = cam.testbed.camera.height
    k = (big_h - cam.testbed.roof_tag_height) / big_h
    true_plane = nadir + (apparent - nadir) * k        # parallax: scale towards the nadir
    centre = true_plane.mean(axis=0)
    d = (true_plane[1] - true_plane[0]) + (true_plane[2] - true_plane[3])
    return float(centre[0]), float(centre[1]), math.atan2(d[1], d[0])


def test_frame_format(cam: Camera) -> None:
    f = cam.render(70.0, 70.0, 0.0, 0.0)
    assert f.shape == (720, 1280) and f.dtype == np.uint8
    c = cam.render(70.0, 70.0, 0.0, 0.0, color=True)
    assert c.shape == (720, 1280, 3)
    # noise: same t gives the same frame, another t another one
    assert np.array_equal(f, cam.render(70.0, 70.0, 0.0, 0.0))
    assert not np.array_equal(f, cam.render(70.0, 70.0, 0.0, 1 / 30))
    jpg = cam.render_jpeg((70.0, 70.0, 0.0), 0.0)
    assert jpg[:2] == b"\xff\xd8"
    dec = cv2.imdecode(np.frombuffer(jpg, np.uint8), cv2.IMREAD_GRAYSCALE)
    assert dec is not None and dec.shape == (720, 1280)


@pytest.mark.parametrize("model", ["ideal", "webcam"])
def test_a_frame_rendered_into_a_prefilled_buffer_is_the_same_frame(floor_toml: Path,
                                                                    model: str) -> None:
    """The lockstep server's two slots: the background, lighting, gain and noise of the next
    frame prefilled ahead of time, the car drawn at the STEP; byte for byte the frame rendered
    at once (moving, still, hidden car; a prefill for another time is rendered whole)."""
    from firmware_sim.camera import camera_model_from

    c = make_camera(floor_toml, model=camera_model_from(model), seed=4)
    slots = [np.zeros((720, 1280), np.uint8) for _ in range(2)]
    for i, (x, y, th, v, vis) in enumerate([(40.0, 50.0, 0.3, 15.0, True),
                                             (41.0, 50.5, 0.35, 15.0, True),
                                             (90.0, 100.0, -2.0, 0.0, True),
                                             (90.0, 100.0, -2.0, 0.0, False),
                                             (20.0, 120.0, 1.5, 8.0, True)]):
        t = i / 30
        want = c.render(x, y, th, t, v=v, kappa=0.01, tag_visible=vis)
        buf = slots[i % 2]
        c.prefill(buf, t if i != 4 else t + 1 / 30)        # the last one guessed wrong
        got = c.render(x, y, th, t, v=v, kappa=0.01, tag_visible=vis, out=buf)
        assert got is buf and np.array_equal(got, want), i
    # a car standing still: its region is kept from the frame before (only gain and noise
    # are new), byte for byte the frame drawn whole (the reference camera draws another pose
    # in between, so it never reuses a region); with the tag hidden in between, too
    ref = make_camera(floor_toml, model=camera_model_from(model), seed=4)
    still = (55.0, 65.0, 0.8)
    for i, vis in enumerate([True, True, False, True]):
        t = 2.0 + i / 30
        c.prefill(slots[i % 2], t)
        got = c.render(*still, t, tag_visible=vis, out=slots[i % 2])
        ref.render(30.0, 30.0, 0.0, t)
        assert np.array_equal(got, ref.render(*still, t, tag_visible=vis)), i
        assert i == 0 or not np.array_equal(got, slots[(i + 1) % 2])    # new noise each frame
    c.prefill(slots[0], 1.0)
    other = slots[0].copy()                  # another object over other memory: all of it
    assert np.array_equal(c.render(60.0, 60.0, 0.0, 1.0, out=other), c.render(60.0, 60.0, 0.0,
                                                                               1.0))
    with pytest.raises(ValueError, match="uint8"):
        c.prefill(np.zeros((720, 1280), np.int16), 0.0)


def test_pose_recovered_within_3mm_across_arena(cam: Camera) -> None:
    det = _detector(cam)
    rng = np.random.default_rng(11)
    poses = [(4.0, 4.0, 0.7), (136.0, 4.0, 2.2), (136.0, 136.0, -2.4), (4.0, 136.0, -0.8),
             (70.0, 70.0, 0.0)]
    poses += [(float(rng.uniform(3, 137)), float(rng.uniform(3, 137)),
               float(rng.uniform(-math.pi, math.pi))) for _ in range(20)]
    worst = 0.0
    worst_heading = 0.0
    for i, (x, y, th) in enumerate(poses):
        got = _pose_from_frame(cam, det, cam.render(x, y, th, i / 30))
        assert got is not None, f"roof tag not found at {(x, y, th)}"
        err = math.hypot(got[0] - x, got[1] - y)
        worst = max(worst, err)
        dth = (got[2] - th + math.pi) % (2 * math.pi) - math.pi
        worst_heading = max(worst_heading, abs(dth))
    print(f"camera: {len(poses)} poses, worst position error {worst * 10:.2f} mm, "
          f"worst heading error {math.degrees(worst_heading):.2f} deg")
    assert worst < 0.3, f"worst position error {worst * 10:.2f} mm"
    assert math.degrees(worst_heading) < 5.0


def test_parallax_is_present(cam: Camera) -> None:
    """Without the height correction the far corners are off by ~2 cm: the tag is raised."""
    det = _detector(cam)
    x, y, th = 130.0, 130.0, 0.5
    corners, ids, _ = det.detectMarkers(cam.render(x, y, th, 0.0))
    assert ids is not None
    got = _pose_from_frame(cam, det, cam.render(x, y, th, 0.0))
    assert got is not None
    truth = cam.tag_corners_px(x, y, th)
    found = {int(i): c.reshape(4, 2) for i, c in zip(ids.ravel(), corners, strict=True)}
    assert np.abs(found[10] - truth).max() < 1.5
    # the tag seen as if it were on the floor: farther from the nadir than the truth
    floor_pt = cv2.perspectiveTransform(
        found[10].mean(axis=0).reshape(1, 1, 2).astype(np.float64),
        np.linalg.inv(cam.floor_homography())).ravel()
    shift = math.hypot(floor_pt[0] - x, floor_pt[1] - y)
    expected = math.hypot(x - 70, y - 70) * 4.6 / (200 - 4.6)
    assert abs(shift - expected) < 0.3


def test_tag_hidden_when_occluded(cam: Camera) -> None:
    det = _detector(cam)
    _c, ids, _ = det.detectMarkers(cam.render(50.0, 50.0, 1.0, 0.0, tag_visible=False))
    assert ids is not None and 10 not in ids.ravel().tolist()
    assert len(ids) == 4
