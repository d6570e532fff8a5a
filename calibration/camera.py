"""Where is the car? The overhead camera's view of the roof tag, for ``collect --camera``.

Calibration's own small tracker (it may not import the ground station's): ArUco detection of
the four corner markers and the roof tag described in ``config/testbed.toml``, a floor
homography from the markers' corners, and the parallax correction for the tag's height:
the camera centre is ``camera.height`` above ``camera.nadir``, so a point seen on the floor at
P through the homography lies, at height h, at ``N + (P - N) * (H - h) / H``.
"""

from __future__ import annotations

import math
import threading
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from calibration.errors import CalibrationError
from calibration.strip import Patch, Strip

DEFAULT_TESTBED = Path(__file__).resolve().parents[1] / "config" / "testbed.toml"


@dataclass(frozen=True)
class Geometry:
    """What the tracker needs of ``testbed.toml`` (lengths in cm, floor frame)."""

    dictionary: str
    markers: dict[int, tuple[float, float, float]]  # id -> (centre x, centre y, side)
    tag_id: int
    tag_height: float
    camera_height: float
    nadir: tuple[float, float]
    sensor_offset: tuple[float, float]  # [forward, left] from the tag centre


def load_geometry(path: str | Path = DEFAULT_TESTBED) -> Geometry:
    """Read the parts of ``testbed.toml`` the tracker uses; errors name file and field."""
    p = str(path)
    try:
        doc = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise CalibrationError(f"cannot read: {exc.strerror or exc}", path=p) from None
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise CalibrationError(f"invalid TOML: {exc}", path=p) from None

    def get(dotted: str) -> Any:
        t: Any = doc
        for k in dotted.split("."):
            if not isinstance(t, dict) or k not in t:
                raise CalibrationError("missing", path=p, field=dotted)
            t = t[k]
        return t

    def num(v: Any, name: str) -> float:
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise CalibrationError("expected a finite number", path=p, field=name)
        return float(v)

    def pair(v: Any, name: str) -> tuple[float, float]:
        if not isinstance(v, list) or len(v) != 2:
            raise CalibrationError("expected two numbers", path=p, field=name)
        return num(v[0], name), num(v[1], name)

    dictionary = get("aruco.dictionary")
    if not isinstance(dictionary, str) or not hasattr(cv2.aruco, dictionary):
        raise CalibrationError("unknown ArUco dictionary", path=p, field="aruco.dictionary")
    markers = {}
    raw = get("corner_markers")
    if not isinstance(raw, list) or len(raw) < 3:
        raise CalibrationError("expected at least three markers", path=p, field="corner_markers")
    for i, m in enumerate(raw):
        name = f"corner_markers[{i}]"
        if not isinstance(m, dict) or not isinstance(m.get("id"), int):
            raise CalibrationError("expected a table with an integer id", path=p, field=name)
        cx, cy = pair(m.get("center"), f"{name}.center")
        markers[int(m["id"])] = (cx, cy, num(m.get("size"), f"{name}.size"))
    tag_id = get("roof_tag.id")
    if not isinstance(tag_id, int):
        raise CalibrationError("expected an integer", path=p, field="roof_tag.id")
    car = doc.get("car", {})
    offset = pair(car.get("sensor_offset", [0.0, 0.0]), "car.sensor_offset")
    return Geometry(
        dictionary=dictionary,
        markers=markers,
        tag_id=tag_id,
        tag_height=num(get("roof_tag.height"), "roof_tag.height"),
        camera_height=num(get("camera.height"), "camera.height"),
        nadir=pair(get("camera.nadir"), "camera.nadir"),
        sensor_offset=offset,
    )


def _marker_corners(cx: float, cy: float, side: float) -> npt.NDArray[np.float64]:
    """A corner marker's corners in OpenCV order (top-left first, clockwise with +y up)."""
    h = side / 2
    return np.array([[cx - h, cy + h], [cx + h, cy + h], [cx + h, cy - h], [cx - h, cy - h]])


@dataclass(frozen=True)
class Fix:
    """The sensor's floor position (cm) and the car's heading (rad) seen in one frame."""

    x: float
    y: float
    theta: float
    t_ms: float  # our clock when the frame arrived


class Tracker:
    """Finds the car's floor sensor in camera frames."""

    def __init__(self, geometry: Geometry, lens: str | Path | None = None) -> None:
        """``lens``: a ``camera.toml`` (``calibrate camera fit``); marker corners are then
        undistorted before the homography, and frames of another resolution are an error."""
        self.g = geometry
        self.lens: tuple[npt.NDArray[np.float64], npt.NDArray[np.float64],
                         tuple[int, int]] | None = None
        self.lens_path = None if lens is None else str(lens)
        if lens is not None:
            self.lens = load_lens(lens)
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, geometry.dictionary))
        self.detector = cv2.aruco.ArucoDetector(dictionary, cv2.aruco.DetectorParameters())

    def locate(self, frame: npt.NDArray[np.uint8], t_ms: float = 0.0) -> Fix | None:
        """The fix in ``frame`` (BGR or gray), or None when the tag or three corner markers
        are not all seen."""
        gray = frame if frame.ndim == 2 else cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
        if self.lens is not None and (gray.shape[1], gray.shape[0]) != self.lens[2]:
            raise CalibrationError(
                f"calibrated for {self.lens[2][0]}x{self.lens[2][1]} but the camera gives "
                f"{gray.shape[1]}x{gray.shape[0]} frames", path=self.lens_path,
                field="resolution")
        corners, ids, _ = self.detector.detectMarkers(gray)
        if ids is None:
            return None
        if self.lens is not None:
            K, D, _ = self.lens
            crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-9)
            corners = tuple(cv2.undistortPoints(np.asarray(c, np.float64).reshape(-1, 1, 2), K,
                                                D, R=None, P=K, criteria=crit).reshape(1, 4, 2)
                            for c in corners)
        img_pts: list[npt.NDArray[np.float64]] = []
        floor_pts: list[npt.NDArray[np.float64]] = []
        tag: npt.NDArray[np.float64] | None = None
        for c, i in zip(corners, ids.ravel(), strict=True):
            pts = np.asarray(c, dtype=np.float64).reshape(4, 2)
            if int(i) == self.g.tag_id:
                tag = pts
            elif int(i) in self.g.markers:
                img_pts.append(pts)
                floor_pts.append(_marker_corners(*self.g.markers[int(i)]))
        if tag is None or len(img_pts) < 3:
            return None
        hom, _ = cv2.findHomography(np.vstack(img_pts), np.vstack(floor_pts))
        if hom is None:
            return None
        # the tag's centre is where its diagonals cross
        p0, p1, p2, p3 = tag
        d1, d2 = p2 - p0, p3 - p1
        den = d1[0] * d2[1] - d1[1] * d2[0]
        s = ((p1[0] - p0[0]) * d2[1] - (p1[1] - p0[1]) * d2[0]) / den if den else 0.5
        centre = p0 + s * d1
        on_floor = cv2.perspectiveTransform(
            np.array([[centre, p0, p1]], dtype=np.float64), hom).reshape(3, 2)
        n = np.asarray(self.g.nadir)
        k = (self.g.camera_height - self.g.tag_height) / self.g.camera_height
        c_xy, a_xy, b_xy = (n + (q - n) * k for q in on_floor)
        theta = math.atan2(b_xy[1] - a_xy[1], b_xy[0] - a_xy[0])
        fwd, left = self.g.sensor_offset
        x = c_xy[0] + fwd * math.cos(theta) - left * math.sin(theta)
        y = c_xy[1] + fwd * math.sin(theta) + left * math.cos(theta)
        return Fix(float(x), float(y), theta, t_ms)


def load_lens(path: str | Path) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """(K (3, 3), D (n,), resolution) of a ``camera.toml``; errors name file and field."""
    p = str(path)
    try:
        doc = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise CalibrationError(f"cannot read: {exc.strerror or exc}", path=p) from None
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise CalibrationError(f"invalid TOML: {exc}", path=p) from None
    if doc.get("format") != 1:
        raise CalibrationError("expected 1", path=p, field="format")
    try:
        K = np.asarray(doc["camera_matrix"], np.float64)
        D = np.asarray(doc["dist_coeffs"], np.float64).ravel()
        res = (int(doc["resolution"][0]), int(doc["resolution"][1]))
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise CalibrationError(f"missing or malformed ({exc})", path=p) from None
    if K.shape != (3, 3) or D.size not in (4, 5, 8, 12, 14):
        raise CalibrationError("camera_matrix must be 3x3 and dist_coeffs 4, 5, 8, 12 or 14 "
                               "numbers", path=p)
    return K, D, res


def patch_at(strip: Strip, x: float, y: float, margin: float = 1.5) -> Patch | None:
    """The patch whose rectangle, shrunk by ``margin`` cm, contains (x, y)."""
    for p in strip.patches:
        x0, y0, x1, y1 = p.rect
        if x0 + margin <= x <= x1 - margin and y0 + margin <= y <= y1 - margin:
            return p
    return None


class FrameGrabber(threading.Thread):
    """Reads a camera (any ``cv2.VideoCapture`` source: an MJPEG URL, a device) continuously
    and keeps the newest frame with its arrival time, so that a slow reader never sees a
    stale, buffered frame."""

    def __init__(self, url: str) -> None:
        super().__init__(name="calibrate-camera", daemon=True)
        self.url = url
        self.cap = cv2.VideoCapture(int(url) if url.isdigit() else url)
        if not self.cap.isOpened():
            raise CalibrationError(f"cannot open camera {url!r}")
        self._cv = threading.Condition()
        self._frame: tuple[int, float, npt.NDArray[np.uint8]] | None = None
        self._n = 0
        self.stop = threading.Event()
        self.error: str | None = None

    def run(self) -> None:
        try:
            while not self.stop.is_set():
                ok, frame = self.cap.read()
                if not ok:
                    self.error = f"camera {self.url!r} stopped delivering frames"
                    return
                with self._cv:
                    self._n += 1
                    self._frame = (self._n, time.monotonic() * 1000.0, np.asarray(frame, np.uint8))
                    self._cv.notify_all()
        finally:
            with self._cv:
                self._cv.notify_all()

    def next_frame(
        self, after: int, timeout_s: float
    ) -> tuple[int, float, npt.NDArray[np.uint8]] | None:
        """The newest frame numbered above ``after`` (waiting up to ``timeout_s``), or None."""
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while self._frame is None or self._frame[0] <= after:
                left = deadline - time.monotonic()
                if left <= 0 or self.error or not self.is_alive():
                    return None
                self._cv.wait(left)
            return self._frame

    def close(self) -> None:
        self.stop.set()
        self.join(timeout=2.0)
        self.cap.release()
