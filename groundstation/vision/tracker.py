"""Roof-tag tracker: camera image -> timestamped car pose on the floor.

Geometry (details and derivations in ``docs/groundstation.md``):

1. ``cv2.aruco.ArucoDetector`` finds the markers, corners refined to sub-pixel
   (``CORNER_REFINE_SUBPIX``). With a camera calibration the corner pixels are undistorted
   (points only, never the whole image).
2. The image-to-floor homography is fitted (least squares, 16 points) to the four corners of
   each of the four corner markers, which lie flat on the floor. It is kept until the next
   full-frame detection of all four, so that a frame searched only in a region of interest
   needs only the roof tag.
3. The homography maps an image point to where its ray meets the floor plane. The tag is at
   height ``h`` above the floor: a tag point p seen at floor-plane point p' lies at
   ``p = c + (p' - c) (H - h) / H`` (c the nadir, H the camera height; the central projection
   between two parallel planes through the camera centre is a homothety about the nadir).
4. The pose is the least-squares similarity fit of the tag's model corners to the four
   corrected corners: position = tag centre, heading = the tag's +x axis (corner 0 -> 1).
5. Poses the car cannot have reached since the last accepted one (speed above
   ``max_speed + speed_margin``, yaw rate above ``max_speed / min_turning_radius`` plus margin)
   are rejected.

The tracker searches a region of interest around the last pose; when the tag is not there
(or there is no last pose), it searches the full frame.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import cv2
import numpy as np

from groundstation.geometry import Pose
from groundstation.vision.testbed import CameraCalibration, Testbed, square_corners

__all__ = [
    "Detection",
    "MultiTagTracker",
    "TagTracker",
    "TrackResult",
    "TrackerSettings",
    "detect_markers",
    "fit_pose",
    "homography_from_markers",
    "make_detector",
    "parallax_correct",
    "refine_edges",
]

Status = Literal["roi", "full", "lost", "rejected", "no_homography"]


@dataclass(frozen=True)
class TrackerSettings:
    """Tunables of :class:`TagTracker` (lengths cm, times s, speeds cm/s)."""

    #: extra speed allowed above the car's max_speed before a pose is rejected
    speed_margin: float = 10.0
    #: allowed position jump independent of elapsed time (corner noise, latency jitter)
    position_tolerance: float = 1.0
    #: extra yaw rate (rad/s) and absolute heading tolerance (rad) before rejection
    yaw_rate_margin: float = 1.0
    heading_tolerance: float = math.radians(10.0)
    #: ROI half-size around the predicted tag centre, beyond the tag's own half-diagonal
    roi_margin: float = 3.0
    #: use the ROI only if the last accepted pose is at most this old
    roi_max_age: float = 0.5
    #: re-detect the corner markers (full frame) at least this often while tracking in ROI
    homography_refresh: float = 5.0
    #: sub-pixel corner refinement window (half size, px) and iterations
    subpix_window: int = 3
    subpix_iterations: int = 50
    subpix_accuracy: float = 0.01
    #: adaptive-threshold window sizes (min, max, step), px, of the thorough detector that
    #: runs when the fast one misses a marker it should have seen
    threshold_windows: tuple[int, int, int] = (5, 25, 10)
    #: the fast detectors' single adaptive-threshold window, px (full frame, ROI), and the
    #: fast full-frame detector's smallest marker perimeter (fraction of the image's size)
    fast_window: int = 9
    roi_window: int = 7
    fast_min_perimeter_rate: float = 0.04


@dataclass(frozen=True)
class Detection:
    """Detected markers: ids (N,) and corner pixels (N, 4, 2) (undistorted if calibrated)."""

    ids: np.ndarray
    corners: np.ndarray

    def all(self, marker_id: int) -> list[np.ndarray]:
        """Every detection of ``marker_id`` (a printed copy or a reflection adds more)."""
        return [self.corners[int(i)] for i in np.flatnonzero(self.ids == marker_id)]

    def get(self, marker_id: int) -> np.ndarray | None:
        hit = np.flatnonzero(self.ids == marker_id)
        return None if hit.size == 0 else self.corners[int(hit[0])]


@dataclass(frozen=True)
class TrackResult:
    """What one frame gave: ``pose`` (``None`` unless ``status`` is ``"roi"`` or ``"full"``),
    ``status``: ``roi``/``full`` (where the tag was found), ``lost`` (tag not seen),
    ``rejected`` (seen at an impossible pose: ``candidate`` holds it), ``no_homography``
    (corner markers never seen). ``homography_updated`` says the corner markers were
    re-fitted on this frame; ``roi`` is the searched region (x0, y0, x1, y1) in pixels."""

    t: float
    status: Status
    pose: Pose | None = None
    candidate: Pose | None = None
    homography_updated: bool = False
    roi: tuple[int, int, int, int] | None = None
    markers_seen: int = 0


def make_detector(dictionary_id: int, settings: TrackerSettings = TrackerSettings(), *,
                  windows: tuple[int, int, int] | None = None,
                  min_perimeter_rate: float | None = None) -> cv2.aruco.ArucoDetector:
    """An ``ArucoDetector`` with sub-pixel corner refinement (``CORNER_REFINE_SUBPIX``);
    ``windows`` (min, max, step) defaults to ``settings.threshold_windows``."""
    params = cv2.aruco.DetectorParameters()
    if min_perimeter_rate is not None:
        params.minMarkerPerimeterRate = float(min_perimeter_rate)
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    params.cornerRefinementWinSize = int(settings.subpix_window)
    params.relativeCornerRefinmentWinSize = 0.3
    params.cornerRefinementMaxIterations = int(settings.subpix_iterations)
    params.cornerRefinementMinAccuracy = float(settings.subpix_accuracy)
    wmin, wmax, wstep = windows if windows is not None else settings.threshold_windows
    params.adaptiveThreshWinSizeMin = int(wmin)
    params.adaptiveThreshWinSizeMax = int(wmax)
    params.adaptiveThreshWinSizeStep = int(wstep)
    dictionary = cv2.aruco.getPredefinedDictionary(dictionary_id)
    return cv2.aruco.ArucoDetector(dictionary, params)


def _gray(image: np.ndarray) -> np.ndarray:
    if image.ndim == 2:
        return image
    if image.ndim == 3 and image.shape[2] == 1:
        return image[:, :, 0]
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.ndim == 3 and image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY)
    raise ValueError(f"unsupported image shape {image.shape}")


def refine_edges(gray: np.ndarray, quads: np.ndarray, *, samples: int = 12,
                 reach: float = 0.75) -> np.ndarray:
    """Sub-pixel corners of markers' black squares from their four outer edges.

    ``quads`` (N, 4, 2): corners from the detector (pixels of ``gray``). Along each side, the
    intensity profile across the edge is sampled (bilinear) at ``samples`` points between
    15 % and 85 % of the side, over +-``reach`` modules (one module = side / 6 for a 4x4
    dictionary with its one-module black border, so that the profile stays inside the black
    border and the white quiet zone); the edge is the centroid of the profile's dark-to-light
    gradient. A weighted total-least-squares line is fitted to each side's edge points and the
    corners are the intersections of adjacent lines. A marker whose refined corners move more
    than half a module keeps the detector's corners. Returns (N, 4, 2).
    """
    q = np.asarray(quads, dtype=np.float64).reshape(-1, 4, 2)
    n_m = q.shape[0]
    if n_m == 0:
        return q
    unit, fr = _profile_grid(samples)
    n_off = unit.size
    side = q[:, _NEXT] - q                                               # (N, 4, 2)
    length = np.sqrt((side * side).sum(axis=2))                          # (N, 4)
    d = side / np.maximum(length, 1e-9)[..., None]
    n = np.empty_like(d)
    n[..., 0] = d[..., 1]
    n[..., 1] = -d[..., 0]
    mid = q + 0.5 * side - q.mean(axis=1, keepdims=True)
    n *= np.where((n * mid).sum(axis=2) < 0, -1.0, 1.0)[..., None]      # outward normals
    module = length.mean(axis=1) / 6.0                                   # (N,)
    r = np.maximum(reach * module, 1.0)                                  # (N,)
    offs = r[:, None] * unit[None, :]                                    # (N, O)
    base = q[:, :, None, :] + fr[None, None, :, None] * side[:, :, None, :]  # (N, 4, S, 2)
    pts = (base[:, :, :, None, :]
           + offs[:, None, None, :, None] * n[:, :, None, None, :])     # (N, 4, S, O, 2)
    flat = pts.reshape(-1, n_off, 2).astype(np.float32)
    prof = cv2.remap(gray, flat[..., 0], flat[..., 1], cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE).astype(np.float64)
    prof = prof.reshape(n_m, 4, samples, n_off)
    g = np.maximum(prof[..., 1:] - prof[..., :-1], 0.0)                  # dark -> light
    mids = 0.5 * (offs[:, 1:] + offs[:, :-1])                            # (N, O-1)
    wsum = g.sum(axis=3)                                                 # (N, 4, S)
    sh = (g * mids[:, None, None, :]).sum(axis=3) / np.maximum(wsum, 1e-9)
    edge = base + sh[..., None] * n[:, :, None, :]                       # (N, 4, S, 2)
    w = wsum / np.maximum(wsum.sum(axis=2, keepdims=True), 1e-9)
    mean = (w[..., None] * edge).sum(axis=2)                             # (N, 4, 2)
    e = edge - mean[:, :, None, :]
    ex, ey = e[..., 0], e[..., 1]
    cxx = (w * ex * ex).sum(axis=2)
    cyy = (w * ey * ey).sum(axis=2)
    cxy = (w * ex * ey).sum(axis=2)
    ang = 0.5 * np.arctan2(2 * cxy, cxx - cyy)                           # principal direction
    dx, dy = np.cos(ang), np.sin(ang)                                    # (N, 4)
    # corner i = intersection of side i-1 (p1 + u d1) and side i (p2 + v d2)
    p1, d1x, d1y = mean[:, _PREV], dx[:, _PREV], dy[:, _PREV]
    rx, ry = mean[..., 0] - p1[..., 0], mean[..., 1] - p1[..., 1]
    det = dx * d1y - d1x * dy
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (dx * ry - dy * rx) / np.where(np.abs(det) < 1e-9, np.nan, -det)
    out = p1 - u[..., None] * np.stack([d1x, d1y], axis=-1)
    bad = (~np.isfinite(out).all(axis=(1, 2))
           | (np.sqrt(((out - q) ** 2).sum(axis=2)).max(axis=1) > 0.5 * module + 1.0)
           | ((wsum > 1e-6).sum(axis=2).min(axis=1) < 3))
    out[bad] = q[bad]
    return out


_NEXT = np.array([1, 2, 3, 0])
_PREV = np.array([3, 0, 1, 2])


@functools.lru_cache(maxsize=8)
def _profile_grid(samples: int, n_off: int = 13) -> tuple[np.ndarray, np.ndarray]:
    """Offsets across an edge (in units of the reach) and positions along it (fractions)."""
    return np.linspace(-1.0, 1.0, n_off), np.linspace(0.15, 0.85, samples)


def detect_markers(detector: cv2.aruco.ArucoDetector, gray: np.ndarray,
                   offset: tuple[int, int] = (0, 0),
                   calibration: CameraCalibration | None = None,
                   edge_refine: bool = True) -> Detection:
    """Run the detector on ``gray`` (a crop at ``offset`` = (x0, y0) of the full image);
    corners refined from the markers' edges (:func:`refine_edges`), shifted by ``offset``
    and undistorted if ``calibration`` is given."""
    corners, ids, _ = detector.detectMarkers(gray)
    if ids is None or len(ids) == 0:
        return Detection(ids=np.zeros(0, dtype=np.int64), corners=np.zeros((0, 4, 2)))
    pts = np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2)
    if edge_refine:
        pts = refine_edges(gray, pts)
    pts = pts + np.asarray(offset, dtype=np.float64)
    if calibration is not None:
        pts = calibration.undistort(pts.reshape(-1, 2)).reshape(-1, 4, 2)
    return Detection(ids=np.asarray(ids, dtype=np.int64).ravel(), corners=pts)


def homography_from_markers(testbed: Testbed, detection: Detection) -> np.ndarray | None:
    """Image -> floor homography (3, 3) from all four corner markers' 16 corners, or ``None``
    if any corner marker is missing."""
    img, floor = [], []
    for marker in testbed.corner_markers:
        c = detection.get(marker.id)
        if c is None:
            return None
        img.append(c)
        floor.append(marker.corners())
    src = np.concatenate(img).astype(np.float64)
    dst = np.concatenate(floor).astype(np.float64)
    H, _ = cv2.findHomography(src, dst, 0)
    if H is None or not np.all(np.isfinite(H)):
        return None
    return np.asarray(H / H[2, 2], dtype=np.float64)


def _apply_h(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    p = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
    q = np.column_stack([p, np.ones(len(p))]) @ H.T
    return q[:, :2] / q[:, 2:3]


def parallax_correct(floor_pts: np.ndarray, nadir: tuple[float, float], camera_height: float,
                     height: float) -> np.ndarray:
    """Floor-plane points p' (N, 2) of points at ``height`` -> their true positions
    ``p = c + (p' - c) (H - h) / H``."""
    c = np.asarray(nadir, dtype=np.float64)
    return c + (np.asarray(floor_pts, dtype=np.float64) - c) * (
        (camera_height - height) / camera_height)


@functools.lru_cache(maxsize=8)
def _model_corners(size: float) -> np.ndarray:
    m = square_corners((0.0, 0.0), size)
    m.flags.writeable = False
    return m


def _fit_xy_theta(q: np.ndarray, size: float) -> tuple[float, float, float]:
    """:func:`fit_pose` without the residual (x, y, theta): the same arithmetic."""
    m = _model_corners(size)
    mean = q.mean(axis=0)
    qc = q - mean
    cross = float(np.sum(m[:, 0] * qc[:, 1] - m[:, 1] * qc[:, 0]))
    dot = float(np.sum(m[:, 0] * qc[:, 0] + m[:, 1] * qc[:, 1]))
    return float(mean[0]), float(mean[1]), math.atan2(cross, dot)


def fit_pose(points: np.ndarray, size: float) -> tuple[float, float, float, float]:
    """Least-squares similarity fit of a square tag's model corners (OpenCV order, side
    ``size``) to observed floor corners (4, 2). Returns (x, y, theta, rms residual cm)."""
    q = np.asarray(points, dtype=np.float64).reshape(4, 2)
    cx, cy, theta = _fit_xy_theta(q, size)
    fitted = square_corners((float(cx), float(cy)), size, theta)
    rms = float(np.sqrt(np.mean(np.sum((fitted - q) ** 2, axis=1))))
    return float(cx), float(cy), theta, rms


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


@dataclass
class _State:
    H: np.ndarray | None = None
    H_inv: np.ndarray | None = None
    H_time: float = -math.inf
    last: Pose | None = None
    counts: dict[str, int] = field(default_factory=dict)


class TagTracker:
    """Tracks the roof tag frame by frame (not thread-safe; one tracker per camera).

    ``process(image, t)`` takes a BGR or gray frame and its capture time ``t`` (s, the
    injected clock's time) and returns a :class:`TrackResult`. ``homography`` is the current
    image -> floor map (undistorted pixels -> cm).
    """

    def __init__(self, testbed: Testbed, calibration: CameraCalibration | None = None,
                 settings: TrackerSettings = TrackerSettings(), *,
                 tag_id: int | None = None) -> None:
        self.testbed = testbed
        self.calibration = calibration
        self.settings = settings
        #: the roof tag followed (default: testbed.toml's; a team's cars wear distinct ones)
        self.tag_id = testbed.roof_tag.id if tag_id is None else int(tag_id)
        d = testbed.aruco_dictionary_id
        self.detector = make_detector(d, settings)
        self.fast_detector = make_detector(d, settings, windows=(settings.fast_window,) * 2 + (10,),
                                           min_perimeter_rate=settings.fast_min_perimeter_rate)
        self.roi_detector = make_detector(d, settings, windows=(settings.roi_window,) * 2 + (10,))
        self._expected = {m.id for m in testbed.corner_markers} | {self.tag_id}
        self._state = _State()

    # -- state -----------------------------------------------------------------------------

    @property
    def homography(self) -> np.ndarray | None:
        return None if self._state.H is None else self._state.H.copy()

    @property
    def last_pose(self) -> Pose | None:
        return self._state.last

    @property
    def counts(self) -> dict[str, int]:
        """How many frames ended in each status."""
        return dict(self._state.counts)

    def reset(self, keep_homography: bool = True) -> None:
        """Forget the last pose (the next frame is searched in full and accepted as is)."""
        H, Ht = self._state.H, self._state.H_time
        self._state = _State()
        if keep_homography and H is not None:
            self._set_h(H, Ht)

    def _set_h(self, H: np.ndarray, t: float) -> None:
        self._state.H = H
        self._state.H_inv = np.linalg.inv(H)
        self._state.H_time = t

    # -- geometry helpers ------------------------------------------------------------------

    def image_to_floor(self, pixels: np.ndarray, height: float = 0.0) -> np.ndarray:
        """Undistorted pixels (N, 2) of points at ``height`` -> floor positions (N, 2) cm."""
        if self._state.H is None:
            raise RuntimeError("no homography yet: the corner markers have not been seen")
        cam = self.testbed.camera
        return parallax_correct(_apply_h(self._state.H, pixels), cam.nadir, cam.height, height)

    def floor_to_image(self, points: np.ndarray, height: float = 0.0) -> np.ndarray:
        """Floor positions (N, 2) of points at ``height`` -> undistorted pixels (N, 2)."""
        if self._state.H_inv is None:
            raise RuntimeError("no homography yet: the corner markers have not been seen")
        cam = self.testbed.camera
        c = np.asarray(cam.nadir)
        p_floor = c + (np.asarray(points, dtype=np.float64) - c) * (
            cam.height / (cam.height - height))
        return _apply_h(self._state.H_inv, p_floor)

    def _roi(self, pred: Pose, dt: float, shape: tuple[int, int]) -> tuple[int, int, int, int]:
        tag = self.testbed.roof_tag
        # half-diagonal of the tag with its one-module quiet zone, plus travel and margin
        half = (tag.size * (1.0 + 2.0 / 6.0)) * math.sqrt(0.5) + self.settings.roi_margin
        half += (self.testbed.max_speed + self.settings.speed_margin) * max(dt, 0.0)
        box = np.array([[pred.x - half, pred.y - half], [pred.x + half, pred.y - half],
                        [pred.x + half, pred.y + half], [pred.x - half, pred.y + half]])
        px = self.floor_to_image(box, tag.height)
        if self.calibration is not None:
            px = self.calibration.distort(px)
        h, w = shape
        x0 = int(max(0, math.floor(px[:, 0].min()) - 2))
        y0 = int(max(0, math.floor(px[:, 1].min()) - 2))
        x1 = int(min(w, math.ceil(px[:, 0].max()) + 3))
        y1 = int(min(h, math.ceil(px[:, 1].max()) + 3))
        return x0, y0, x1, y1

    # -- the per-frame work ----------------------------------------------------------------

    def _pose_from(self, corners: np.ndarray, t: float) -> Pose:
        tag = self.testbed.roof_tag
        pts = self.image_to_floor(corners, tag.height)
        x, y, theta = _fit_xy_theta(pts.reshape(4, 2), tag.size)    # the residual unused
        return Pose(t=t, x=x, y=y, theta=theta)

    def _choose(self, det: Detection, t: float) -> tuple[Pose | None, Pose | None]:
        """(the plausible tag pose nearest the last one or None, the first candidate or
        None when the tag is not in ``det``)."""
        poses = [self._pose_from(c, t) for c in det.all(self.tag_id)]
        if not poses:
            return None, None
        ok = [p for p in poses if self._plausible(p)]
        if not ok:
            return None, poses[0]
        last = self._state.last
        if last is None or len(ok) == 1:
            return ok[0], ok[0]
        return min(ok, key=lambda p: math.hypot(p.x - last.x, p.y - last.y)), ok[0]

    def _plausible(self, pose: Pose) -> bool:
        last = self._state.last
        if last is None:
            return True
        s = self.settings
        dt = max(pose.t - last.t, 0.0)
        dist = math.hypot(pose.x - last.x, pose.y - last.y)
        if dist > (self.testbed.max_speed + s.speed_margin) * dt + s.position_tolerance:
            return False
        yaw_rate = self.testbed.max_speed / self.testbed.min_turning_radius + s.yaw_rate_margin
        return abs(_wrap(pose.theta - last.theta)) <= yaw_rate * dt + s.heading_tolerance

    def _count(self, status: str) -> None:
        self._state.counts[status] = self._state.counts.get(status, 0) + 1

    def _finish(self, result: TrackResult) -> TrackResult:
        self._count(result.status)
        if result.pose is not None:
            self._state.last = result.pose
        return result

    def _search_roi(self, gray: np.ndarray, t: float, refresh_due: bool, roi_detector: Any,
                    detector: Any, calibration: Any
                    ) -> tuple[tuple[int, int, int, int] | None, TrackResult | None]:
        """The tag searched in the region around its last pose (when the homography is
        fresh and the pose recent): (the region or None, the finished ``roi`` result or None
        when the tag was not found there; the caller then searches the full frame)."""
        st, s = self._state, self.settings
        last = st.last
        if (st.H is None or last is None or refresh_due or t - last.t > s.roi_max_age):
            return None, None
        roi = self._roi(last, t - last.t, gray.shape[:2])
        x0, y0, x1, y1 = roi
        if x1 - x0 < 8 or y1 - y0 < 8:
            return roi, None
        crop = gray[y0:y1, x0:x1]
        det = detect_markers(roi_detector, crop, (x0, y0), calibration)
        if not det.all(self.tag_id):
            det = detect_markers(detector, crop, (x0, y0), calibration)
        pose, _ = self._choose(det, t)
        if pose is None:
            return roi, None
        return roi, self._finish(TrackResult(t=t, status="roi", pose=pose, roi=roi,
                                             markers_seen=len(det.ids)))

    def process(self, image: np.ndarray, t: float) -> TrackResult:
        """Track the tag in one frame captured at clock time ``t``. ValueError when the
        camera calibration is for another resolution than ``image``."""
        gray = _gray(image)
        if self.calibration is not None:
            self.calibration.check_frame(gray.shape[1], gray.shape[0])
        st, s = self._state, self.settings
        refresh_due = t - st.H_time >= s.homography_refresh
        roi, found = self._search_roi(gray, t, refresh_due, self.roi_detector, self.detector,
                                      self.calibration)
        if found is not None:
            return found
        # full frame: corner markers and tag
        det = detect_markers(self.fast_detector, gray, (0, 0), self.calibration)
        if not self._expected <= set(det.ids.tolist()):
            slow = detect_markers(self.detector, gray, (0, 0), self.calibration)
            if len(set(slow.ids.tolist()) & self._expected) >= len(
                    set(det.ids.tolist()) & self._expected):
                det = slow
        H = homography_from_markers(self.testbed, det)
        updated = H is not None
        if H is not None:
            self._set_h(H, t)
        if st.H is None:
            return self._finish(TrackResult(t=t, status="no_homography", roi=roi,
                                            markers_seen=len(det.ids)))
        pose, candidate = self._choose(det, t)
        if candidate is None:
            return self._finish(TrackResult(t=t, status="lost", homography_updated=updated,
                                            roi=roi, markers_seen=len(det.ids)))
        if pose is None:
            return self._finish(TrackResult(t=t, status="rejected", candidate=candidate,
                                            homography_updated=updated, roi=roi,
                                            markers_seen=len(det.ids)))
        return self._finish(TrackResult(t=t, status="full", pose=pose,
                                        homography_updated=updated, roi=roi,
                                        markers_seen=len(det.ids)))


class MultiTagTracker:
    """Follows several roof tags in one camera's frames (a team's cars, one tag each; not
    thread-safe; one per camera).

    ``process(image, t)`` returns one :class:`TrackResult` per tag of ``tags`` (a dict keyed
    by tag id), each as a :class:`TagTracker` of that tag alone would have made it: a tag
    tracked in the last ``roi_max_age`` s is searched first in its own region of interest;
    the whole frame is searched once, for every tag not found there (and for the corner
    markers, whose homography all the tags share), only when some tag was not found in its
    region or the homography is due for a refresh. A lost tag leaves the others' results
    alone. ``trackers[tag]`` keeps each tag's last pose, counts and plausibility limits."""

    def __init__(self, testbed: Testbed, tags: Sequence[int],
                 calibration: CameraCalibration | None = None,
                 settings: TrackerSettings = TrackerSettings()) -> None:
        if not tags or len(set(tags)) != len(tags):
            raise ValueError(f"tags {list(tags)}: give one distinct tag id per car")
        corners = {m.id for m in testbed.corner_markers}
        if corners & set(tags):
            raise ValueError(f"tags {list(tags)}: a corner marker's id is not a roof tag")
        self.testbed = testbed
        self.calibration = calibration
        self.settings = settings
        self.tags = tuple(int(t) for t in tags)
        self.trackers = {t: TagTracker(testbed, calibration, settings, tag_id=t)
                         for t in self.tags}
        first = self.trackers[self.tags[0]]
        self.detector, self.fast_detector = first.detector, first.fast_detector
        self.roi_detector = first.roi_detector
        self._corners = corners
        self.full_searches = 0

    @property
    def homography(self) -> np.ndarray | None:
        return self.trackers[self.tags[0]].homography

    def process(self, image: np.ndarray, t: float) -> dict[int, TrackResult]:
        """Track every tag in one frame captured at clock time ``t``. ValueError when the
        camera calibration is for another resolution than ``image``."""
        gray = _gray(image)
        if self.calibration is not None:
            self.calibration.check_frame(gray.shape[1], gray.shape[0])
        s = self.settings
        first = self.trackers[self.tags[0]]._state
        refresh_due = t - first.H_time >= s.homography_refresh
        out: dict[int, TrackResult] = {}
        todo: list[tuple[int, tuple[int, int, int, int] | None]] = []
        for tag in self.tags:
            roi, found = self.trackers[tag]._search_roi(gray, t, refresh_due, self.roi_detector,
                                                        self.detector, self.calibration)
            if found is not None:
                out[tag] = found
            else:
                todo.append((tag, roi))
        if not todo:
            return out
        # the full frame, once, for the corner markers and every tag still missing
        self.full_searches += 1
        expected = self._corners | {tag for tag, _ in todo}
        det = detect_markers(self.fast_detector, gray, (0, 0), self.calibration)
        if not expected <= set(det.ids.tolist()):
            slow = detect_markers(self.detector, gray, (0, 0), self.calibration)
            if len(set(slow.ids.tolist()) & expected) >= len(set(det.ids.tolist()) & expected):
                det = slow
        H = homography_from_markers(self.testbed, det)
        if H is not None:
            for tr in self.trackers.values():
                tr._set_h(H, t)
        updated = H is not None
        for tag, roi in todo:
            tr = self.trackers[tag]
            seen = len(det.ids)
            if tr._state.H is None:
                res = TrackResult(t=t, status="no_homography", roi=roi, markers_seen=seen)
            else:
                pose, candidate = tr._choose(det, t)
                status: Status = ("lost" if candidate is None else
                                  "rejected" if pose is None else "full")
                res = TrackResult(t=t, status=status, pose=pose,
                                  candidate=candidate if status == "rejected" else None,
                                  homography_updated=updated, roi=roi, markers_seen=seen)
            out[tag] = tr._finish(res)
        return {tag: out[tag] for tag in self.tags}
