"""Acceptance: lens calibration on emulated frames, and the tracker with and without it.

The emulator's camera has barrel distortion k1 = -0.25, k2 = 0.08 (its own Brown-Conrady
model, firmware_sim.camera). ``calibrate camera fit`` on <= 20 rendered ChArUco views (JPEG)
must reach a reprojection RMS <= 0.5 px; with the ``camera.toml`` it writes, the ground
station's tracker must be within 1 mm (median) and 3 mm (p95) of the truth across the
arena. The error without the file is measured beside it. Run with ``-s`` for the numbers.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibration.cli import main as calibrate_main
from firmware_sim.camera import Camera, CameraModel, distort_normalized, undistort_normalized
from firmware_sim.config import Floor
from firmware_sim.config import load_testbed as emulator_testbed
from groundstation.vision.testbed import load_calibration, load_testbed
from groundstation.vision.tracker import TagTracker

LENS = dataclasses.replace(CameraModel(), distortion=(-0.25, 0.08, 0.0, 0.0, 0.0))


def _floor_image(n: int = 700) -> np.ndarray:
    yy, xx = np.mgrid[0:n, 0:n]
    r = np.hypot(xx - 0.5 * n, yy - 0.5 * n) / n
    g = 30 + 200 * np.exp(-r / 0.18) + 6.0 * (((xx // 23) + (yy // 23)) % 2)
    return np.clip(g, 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def camera() -> Camera:
    return Camera(Floor(_floor_image(), (140.0, 140.0)), emulator_testbed(), LENS, seed=5)


@pytest.fixture(scope="module")
def camera_toml(camera: Camera, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    d = tmp_path_factory.mktemp("views")
    for i, (rv, tv) in enumerate(camera.charuco_views(20, seed=1)):
        jpg = camera.encode_jpeg(camera.render_charuco(rv, tv, 0.1 * i))
        img = cv2.imdecode(np.frombuffer(jpg, np.uint8), 0)
        assert img is not None
        cv2.imwrite(str(d / f"view{i:02d}.png"), img)
    out = d / "camera.toml"
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert calibrate_main(["camera", "fit", str(d), "--out", str(out), "--json"]) == 0
    return out, json.loads(buf.getvalue())


def test_lens_model_matches_opencv_and_inverts() -> None:
    """The emulator's own distortion code against cv2.projectPoints (an independent
    implementation of the same model), and its Newton inverse."""
    d = (-0.25, 0.08, 0.0012, -0.0007, 0.01)
    pts = np.random.default_rng(0).uniform(-0.9, 0.9, (200, 2))
    ref, _ = cv2.projectPoints(np.column_stack([pts, np.ones(len(pts))]).reshape(-1, 1, 3),
                               np.zeros(3), np.zeros(3), np.eye(3), np.array(d))
    assert np.abs(distort_normalized(pts, d) - ref.reshape(-1, 2)).max() < 1e-12
    assert np.abs(undistort_normalized(distort_normalized(pts, d), d) - pts).max() < 1e-10


def test_rendered_board_corners_where_the_model_says(camera: Camera) -> None:
    """Corners found by OpenCV in a rendered view lie where the camera's ground truth puts
    them (so the rendering really goes through the lens)."""
    from calibration.lens import BoardDetector, load_board

    rv, tv = camera.charuco_views(20, seed=1)[3]
    view = BoardDetector(load_board()).detect(camera.render_charuco(rv, tv))
    truth = camera.board_corners_px(rv, tv)[view.ids]
    err = np.hypot(*(view.corners - truth).T)
    assert view.n >= 20 and float(np.median(err)) < 0.15, (view.n, np.median(err))


def test_fit_reaches_half_a_pixel_with_20_views(camera_toml: tuple[Path, dict]) -> None:
    path, rep = camera_toml
    used = [v for v in rep["views"] if v["used"]]
    print(f"\nlens fit: RMS {rep['rms_px']:.3f} px over {len(used)} of {len(rep['views'])} "
          f"views, dist {np.round(rep['dist_coeffs'], 4).tolist()}")
    assert len(rep["views"]) <= 20 and len(used) >= 15
    assert rep["rms_px"] <= 0.5
    assert all(v["error_px"] is not None and v["error_px"] < 1.0 for v in used)
    k1, k2 = rep["dist_coeffs"][:2]
    assert abs(k1 + 0.25) < 0.01 and abs(k2 - 0.08) < 0.02
    cal = load_calibration(path)        # the ground station reads what calibrate wrote
    assert cal.resolution == (1280, 720) and cal.K[0, 0] == pytest.approx(760.0, rel=0.01)


def _errors(camera: Camera, tracker: TagTracker, poses: np.ndarray) -> np.ndarray:
    errs = []
    for i, (x, y, th) in enumerate(poses):
        tracker.reset(keep_homography=False)
        res = tracker.process(camera.render(x, y, th, 0.05 * i), 10.0 * i)
        assert res.pose is not None, (x, y, res.status)
        errs.append(math.hypot(res.pose.x - x, res.pose.y - y))
    return np.asarray(errs) * 10.0      # mm


def test_tracker_with_calibration_within_1mm(camera: Camera,
                                             camera_toml: tuple[Path, dict]) -> None:
    rng = np.random.default_rng(7)
    poses = np.column_stack([rng.uniform(5, 135, 120), rng.uniform(5, 135, 120),
                             rng.uniform(-math.pi, math.pi, 120)])
    tb = load_testbed()
    with_cal = _errors(camera, TagTracker(tb, load_calibration(camera_toml[0])), poses)
    without = _errors(camera, TagTracker(tb), poses)
    print(f"\ntracker, k1=-0.25 k2=0.08, {len(poses)} poses across the arena: with camera.toml "
          f"median {np.median(with_cal):.2f} mm, p95 {np.percentile(with_cal, 95):.2f} mm, max "
          f"{with_cal.max():.2f} mm; without: median {np.median(without):.1f} mm, p95 "
          f"{np.percentile(without, 95):.1f} mm, max {without.max():.1f} mm")
    assert np.median(with_cal) <= 1.0
    assert np.percentile(with_cal, 95) <= 3.0
    assert np.median(without) > 5 * np.median(with_cal)     # the file is what makes it


def test_calibration_for_another_resolution_is_a_clear_error(
        camera: Camera, camera_toml: tuple[Path, dict], tmp_path: Path) -> None:
    text = camera_toml[0].read_text().replace("resolution = [\n    1280,\n    720,\n]",
                                               "resolution = [640, 480]")
    text = text.replace("resolution = [1280, 720]", "resolution = [640, 480]")
    p = tmp_path / "camera-640.toml"
    p.write_text(text)
    tr = TagTracker(load_testbed(), load_calibration(p))
    with pytest.raises(ValueError, match=r"camera-640.toml: field 'resolution': calibrated "
                                         r"for 640x480 but the camera gives 1280x720"):
        tr.process(camera.render(70, 70, 0.0), 0.0)


def test_fit_rejects_bad_views_with_the_reason(camera: Camera, tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    views = camera.charuco_views(8, seed=2)
    for i, (rv, tv) in enumerate(views):
        cv2.imwrite(str(tmp_path / f"v{i}.png"), camera.render_charuco(rv, tv))
    cv2.imwrite(str(tmp_path / "v8-empty.png"), camera.render(70, 70, 0.0))  # no board
    img = camera.render_charuco(*views[0])
    cv2.imwrite(str(tmp_path / "v9-small.png"), cv2.resize(img, (640, 360)))
    out = tmp_path / "camera.toml"
    assert calibrate_main(["camera", "fit", str(tmp_path), "--out", str(out), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    reasons = {Path(v["view"]).name: v["reason"] for v in rep["views"] if not v["used"]}
    assert reasons["v8-empty.png"] == "board not found"
    assert reasons["v9-small.png"].startswith("(640, 360) image") or "640x360" in \
        reasons["v9-small.png"]
    assert rep["views_used"] == 8
    # too few views: exit 2 with one line, nothing written
    few = tmp_path / "few"
    few.mkdir()
    cv2.imwrite(str(few / "a.png"), img)
    assert calibrate_main(["camera", "fit", str(few), "--out", str(few / "c.toml")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "only 1 usable views (need 4)" in err[0]
    assert not (few / "c.toml").exists()
