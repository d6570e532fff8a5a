"""Calibration's own tracker on frames of the emulator's camera (rendered in-process here)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from calibration.camera import Tracker, load_geometry, patch_at
from calibration.errors import CalibrationError
from calibration.strip import layout, parse_levels, write_strip


@pytest.fixture(scope="module")
def strip_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("strip")
    write_strip(d / "strip.png", d / "strip.toml", layout(parse_levels("0:255:32"),
                                                          image="strip.png"))
    return d


@pytest.mark.parametrize(("x", "y", "theta_deg"), [(15.0, 70.0, 0.0), (70.0, 70.0, 135.0),
                                                    (126.0, 55.0, -60.0), (40.0, 20.0, 200.0)])
def test_tracker_finds_the_sensor(strip_dir: Path, x: float, y: float, theta_deg: float) -> None:
    from firmware_sim.camera import make_camera

    cam = make_camera(strip_dir / "strip.toml", seed=1)
    frame = cam.render(x, y, math.radians(theta_deg), t=0.5, color=True)
    fix = Tracker(load_geometry()).locate(frame, t_ms=12.0)
    assert fix is not None and fix.t_ms == 12.0
    assert math.hypot(fix.x - x, fix.y - y) < 0.5  # cm; patches are 12 cm
    dtheta = (fix.theta - math.radians(theta_deg) + math.pi) % (2 * math.pi) - math.pi
    assert abs(dtheta) < math.radians(3)
    # without the car (occluded) there is no fix
    assert Tracker(load_geometry()).locate(cam.render(x, y, 0.0, tag_visible=False)) is None


def test_patch_at(strip_dir: Path) -> None:
    from calibration.strip import load_strip

    strip = load_strip(strip_dir / "strip.toml")
    for p in strip.patches:
        assert patch_at(strip, *p.center) == p
        x0, y0, _x1, y1 = p.rect
        assert patch_at(strip, x0 + 1.0, (y0 + y1) / 2) is None  # too close to the edge
        assert patch_at(strip, x0 + 1.6, y1 - 1.6) == p
    assert patch_at(strip, 1.0, 1.0) is None


def test_geometry_errors(tmp_path: Path) -> None:
    bad = tmp_path / "t.toml"
    bad.write_text('[aruco]\ndictionary = "DICT_4X4_50"\n')
    with pytest.raises(CalibrationError, match="field 'corner_markers': missing"):
        load_geometry(bad)
    g = load_geometry()
    assert g.tag_id == 10 and len(g.markers) == 4 and g.camera_height == 200.0
    assert np.allclose(g.nadir, (70.0, 70.0))
