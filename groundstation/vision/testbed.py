"""What the tracker needs from ``config/testbed.toml`` and from a camera calibration file.

The ground station's own reader (the emulator has its own parser on purpose). Lengths in cm
in the floor frame (origin at the floor's lower-left corner, +y up), angles in radians here.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from groundstation import resources
from groundstation.errors import InputError
from groundstation.geometry import CarGeometry

__all__ = [
    "DEFAULT_TESTBED",
    "CameraCalibration",
    "CameraPlacement",
    "CornerMarker",
    "RoofTag",
    "Testbed",
    "TestbedError",
    "load_calibration",
    "load_testbed",
    "square_corners",
]

class TestbedError(InputError):
    """A ``testbed.toml`` or camera calibration file that cannot be used (names the file)."""


#: ``config/testbed.toml`` as the package ships it.
DEFAULT_TESTBED = resources.testbed()


def square_corners(center: tuple[float, float], size: float, theta: float = 0.0) -> np.ndarray:
    """The four corners of a marker in OpenCV order, shape (4, 2), cm.

    With ``theta = 0`` the marker's +x axis is the floor's +x: corner 0 is top-left (seen with
    +y up), then top-right, bottom-right, bottom-left. ``theta`` rotates counter-clockwise about
    the centre, so corner 0 -> 1 points along ``theta``.
    """
    h = size / 2.0
    local = np.array([[-h, h], [h, h], [h, -h], [-h, -h]], dtype=np.float64)
    c, s = math.cos(theta), math.sin(theta)
    rot = np.array([[c, -s], [s, c]])
    return local @ rot.T + np.asarray(center, dtype=np.float64)


@dataclass(frozen=True)
class CornerMarker:
    id: int
    center: tuple[float, float]
    size: float

    def corners(self) -> np.ndarray:
        """Floor corners (4, 2) in OpenCV order (markers lie axis-aligned on the floor)."""
        return square_corners(self.center, self.size)


@dataclass(frozen=True)
class RoofTag:
    id: int
    size: float     # black outer square side, cm
    height: float   # tag plane above the floor, cm


@dataclass(frozen=True)
class CameraPlacement:
    height: float                   # camera centre above the floor, cm
    nadir: tuple[float, float]      # floor point directly below the camera centre, cm
    resolution: tuple[int, int]     # width, height in pixels
    fps: float
    #: the lens calibration file (``calibrate camera fit``), resolved against testbed.toml's
    #: folder; None: no lens correction
    calibration: str | None = None
    #: exposure -> arrival at the ground station, ms (``groundstation camera-latency``);
    #: None: not measured
    latency_ms: float | None = None


@dataclass(frozen=True)
class Testbed:
    dictionary: str
    corner_markers: tuple[CornerMarker, ...]
    roof_tag: RoofTag
    camera: CameraPlacement
    max_speed: float                # cm/s
    min_turning_radius: float       # cm
    floor_size: tuple[float, float] = (140.0, 140.0)
    car: CarGeometry = field(default_factory=CarGeometry)
    """The car as planner, controller and discovery see it (``[car]``); its
    ``sensor_offset`` places every sample at the floor sensor, not at the tag."""

    @property
    def aruco_dictionary_id(self) -> int:
        import cv2

        try:
            return int(getattr(cv2.aruco, self.dictionary))
        except AttributeError:
            raise ValueError(f"unknown ArUco dictionary {self.dictionary!r}") from None


def _offset(path: str | Path, v: object) -> tuple[float, float]:
    if (not isinstance(v, list) or len(v) != 2
            or not all(isinstance(x, (int, float)) and not isinstance(x, bool)
                       and math.isfinite(x) for x in v)):
        raise TestbedError(f"{path}: field 'car.sensor_offset' must be [forward, left] in cm, "
                           f"got {v!r}")
    return (float(v[0]), float(v[1]))


def _read_toml(path: str | Path) -> dict[str, Any]:
    """The TOML document at ``path``; TestbedError naming the file when it cannot be read,
    is not UTF-8 or is not TOML (testbed.toml and camera.toml alike)."""
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except OSError as exc:
        raise TestbedError(f"{path}: cannot read ({exc.strerror or exc})") from None
    except UnicodeDecodeError as exc:
        raise TestbedError(f"{path}: not UTF-8 text (byte {exc.start})") from None
    except tomllib.TOMLDecodeError as exc:
        raise TestbedError(f"{path}: not valid TOML: {exc}") from None


def load_testbed(path: str | Path = DEFAULT_TESTBED) -> Testbed:
    """Read ``config/testbed.toml`` (format 1)."""
    doc = _read_toml(path)
    if doc.get("format") != 1:
        raise TestbedError(f"{path}: unsupported testbed format {doc.get('format')!r}")
    try:
        markers = tuple(
            CornerMarker(id=int(m["id"]), center=(float(m["center"][0]), float(m["center"][1])),
                         size=float(m["size"]))
            for m in doc["corner_markers"])
        tag = doc["roof_tag"]
        cam = doc["camera"]
        car = doc["car"]
        cal = cam.get("calibration")
        if cal is not None and not isinstance(cal, str):
            raise TestbedError(f"{path}: field 'camera.calibration' must be a file name")
        lat = cam.get("latency_ms")
        if lat is not None and (isinstance(lat, bool) or not isinstance(lat, int | float)
                                or not 0 <= lat < 5000):
            raise TestbedError(f"{path}: field 'camera.latency_ms' must be a number of ms in "
                             "[0, 5000)")
        testbed = Testbed(
            dictionary=str(doc["aruco"]["dictionary"]),
            corner_markers=markers,
            roof_tag=RoofTag(id=int(tag["id"]), size=float(tag["size"]),
                             height=float(tag["height"])),
            camera=CameraPlacement(height=float(cam["height"]),
                                   nadir=(float(cam["nadir"][0]), float(cam["nadir"][1])),
                                   resolution=(int(cam["resolution"][0]),
                                               int(cam["resolution"][1])),
                                   fps=float(cam["fps"]),
                                   calibration=None if cal is None else
                                   str(Path(path).parent / cal),
                                   latency_ms=None if lat is None else float(lat)),
            max_speed=float(car["max_speed"]),
            min_turning_radius=float(car["min_turning_radius"]),
            car=CarGeometry(
                turning_radius=float(car["min_turning_radius"]),
                speed_limit=float(car["max_speed"]),
                half_width=float(car.get("half_width", 1.9)),
                length=float(car.get("length", 7.0)),
                sensor_offset=_offset(path, car.get("sensor_offset", [0.0, 0.0])),
                inflation=float(car.get("inflation", 6.0)),
                min_clearance=float(car.get("min_clearance", 4.0))),
        )
    except (KeyError, TypeError, IndexError) as exc:
        raise TestbedError(f"{path}: missing or malformed testbed field: {exc}") from exc
    except ValueError as exc:   # CarGeometry's checks name the field
        raise TestbedError(f"{path}: [car]: {exc}") from exc
    if len(markers) < 4:
        raise TestbedError(f"{path}: need four corner markers, found {len(markers)}")
    if testbed.roof_tag.id in {m.id for m in markers}:
        raise TestbedError(f"{path}: the roof tag id is also a corner marker id")
    if not 0.0 <= testbed.roof_tag.height < testbed.camera.height:
        raise TestbedError(f"{path}: the roof tag must be below the camera")
    return testbed


@dataclass(frozen=True)
class CameraCalibration:
    """OpenCV's pinhole model: camera matrix K (3, 3) and distortion coefficients
    (k1, k2, p1, p2[, k3[, k4, k5, k6]]), for images of ``resolution`` (width, height)."""

    camera_matrix: tuple[tuple[float, ...], ...]
    dist_coeffs: tuple[float, ...]
    resolution: tuple[int, int]
    path: str = ""                  # the file it was read from (for error messages)

    def check_frame(self, width: int, height: int) -> None:
        """TestbedError (one line naming the file) unless frames are ``resolution``."""
        if (int(width), int(height)) != tuple(self.resolution):
            raise TestbedError(
                f"{self.path or 'camera calibration'}: field 'resolution': calibrated for "
                f"{self.resolution[0]}x{self.resolution[1]} but the camera gives "
                f"{width}x{height} frames (calibrate this resolution, or set the camera "
                f"URL's width/height)")

    @property
    def K(self) -> np.ndarray:
        return np.asarray(self.camera_matrix, dtype=np.float64)

    @property
    def D(self) -> np.ndarray:
        return np.asarray(self.dist_coeffs, dtype=np.float64)

    def undistort(self, pixels: np.ndarray) -> np.ndarray:
        """Distorted pixel coordinates (N, 2) -> ideal (undistorted) pixels (N, 2), same K."""
        import cv2

        pts = np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-9)
        out = cv2.undistortPoints(pts, self.K, self.D, R=None, P=self.K, criteria=crit)
        return np.asarray(out, dtype=np.float64).reshape(-1, 2)

    def distort(self, pixels: np.ndarray) -> np.ndarray:
        """Ideal pixels (N, 2) -> distorted pixels (N, 2) (the forward lens model)."""
        import cv2

        K = self.K
        pts = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        normalized = (pts - K[:2, 2]) / np.array([K[0, 0], K[1, 1]])
        obj = np.column_stack([normalized, np.ones(len(normalized))]).reshape(-1, 1, 3)
        img, _ = cv2.projectPoints(obj, np.zeros(3), np.zeros(3), K, self.D)
        return np.asarray(img, dtype=np.float64).reshape(-1, 2)


def load_calibration(path: str | Path) -> CameraCalibration:
    """Read a camera calibration file (TOML, format 1; see docs/groundstation.md)::

        format = 1
        resolution = [1280, 720]
        camera_matrix = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]
        dist_coeffs = [k1, k2, p1, p2, k3]

    The values are OpenCV's ``cv2.calibrateCamera`` outputs for that resolution.
    """
    doc = _read_toml(path)
    if doc.get("format") != 1:
        raise TestbedError(f"{path}: unsupported calibration format {doc.get('format')!r}")
    try:
        K = np.asarray(doc["camera_matrix"], dtype=np.float64)
        D = np.asarray(doc["dist_coeffs"], dtype=np.float64).ravel()
        res = (int(doc["resolution"][0]), int(doc["resolution"][1]))
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise TestbedError(f"{path}: malformed calibration: {exc}") from exc
    if K.shape != (3, 3) or D.size not in (4, 5, 8, 12, 14):
        raise TestbedError(f"{path}: camera_matrix must be 3x3 and dist_coeffs 4, 5, 8, 12 or 14 "
                         "values")
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise TestbedError(f"{path}: focal lengths must be positive")
    return CameraCalibration(camera_matrix=tuple(tuple(float(v) for v in row) for row in K),
                             dist_coeffs=tuple(float(v) for v in D), resolution=res,
                             path=str(path))
