"""The simulated overhead camera: renders what a real camera above the testbed would see.

Camera model (see docs/emulator.md): an ideal pinhole (no lens distortion) whose centre is at
``config/testbed.toml`` [camera] ``height`` above the floor point ``nadir``, looking down with a
small tilt and roll that the ground station does not know; focal length chosen so the floor and
its four corner markers fill most of the 1280 x 720 frame (~3.8 px/cm). The floor image is
drawn in the plane z = 0, the corner markers flat on the floor, the car's body as a dark box
top at ``BODY_HEIGHT`` and the roof tag (white quiet zone of one module around the black
marker) in the plane z = roof tag ``height``: the tag shows parallax. Then uneven lighting
(vignetting and a gradient), a Gaussian blur and Gaussian pixel noise. Frames are uint8, gray
by default (BGR on request).

Rendering is anti-aliased by supersampling (static background 2x, the car 4x, then area
averaging), so marker edges lie where geometry says to a small fraction of a pixel.

The ground-truth helpers (:meth:`Camera.project`, :meth:`Camera.tag_corners_px`,
:meth:`Camera.floor_homography`) are for tests; the ground station must not use them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from firmware_sim.config import DEFAULT_TESTBED, Floor, Marker, Testbed, load_floor, load_testbed

BODY_HEIGHT = 3.6      # cm, top of the car's body under the tag
BODY_GRAY = 45.0
SURROUND_GRAY = 95.0   # the table around the printed floor


@dataclass(frozen=True)
class CameraModel:
    """Parameters of the simulated camera that are *not* in testbed.toml (its true intrinsics
    and imperfections; the ground station must work without knowing them)."""

    focal_px: float = 760.0         # pinhole focal length in pixels
    principal_offset: tuple[float, float] = (6.0, -4.0)   # from the image centre, px
    tilt_deg: tuple[float, float] = (1.0, -0.7)   # rotation about camera x and y axes
    roll_deg: float = 0.8           # rotation about the optical axis
    blur_sigma: float = 0.6         # px, Gaussian optics/motion blur
    noise_sigma: float = 2.0        # gray levels, per pixel
    vignetting: float = 0.15        # relative darkening at the frame corners
    gradient: tuple[float, float] = (0.06, -0.04)  # relative lighting change across x and y
    jpeg_quality: int = 90
    covered_markers: tuple[int, ...] = ()
    """Corner marker ids hidden under something (a sheet of paper the table's colour): not
    drawn, so the ground station cannot see them (``firmware-sim --cover-marker ID``)."""


def _rot(axis: str, deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=np.float64)
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=np.float64)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float64)


def _supersample(s: int) -> np.ndarray:
    """Low-res pixel coordinates -> coordinates in an s-times supersampled image."""
    return np.array([[s, 0, 0.5 * s - 0.5], [0, s, 0.5 * s - 0.5], [0, 0, 1]], dtype=np.float64)


def _marker_image(dictionary: cv2.aruco.Dictionary, marker_id: int, px_per_module: int
                  ) -> np.ndarray:
    """The marker (black border of one module) inside a white quiet zone of one module."""
    n_mod = dictionary.markerSize + 2
    img = cv2.aruco.generateImageMarker(dictionary, marker_id, n_mod * px_per_module)
    return cv2.copyMakeBorder(img, px_per_module, px_per_module, px_per_module, px_per_module,
                              cv2.BORDER_CONSTANT, value=255)


class Camera:
    """Renders frames for a given true car pose. Thread-safe for concurrent ``render`` calls."""

    def __init__(self, floor: Floor, testbed: Testbed, model: CameraModel | None = None,
                 seed: int = 0) -> None:
        self.floor = floor
        self.testbed = testbed
        self.model = model or CameraModel()
        self.seed = seed
        m = self.model
        w, h = testbed.camera.resolution
        self.size = (w, h)
        self.K = np.array([[m.focal_px, 0, (w - 1) / 2 + m.principal_offset[0]],
                           [0, m.focal_px, (h - 1) / 2 + m.principal_offset[1]],
                           [0, 0, 1]], dtype=np.float64)
        r0 = np.diag([1.0, -1.0, -1.0])   # camera x = floor x, camera y = -floor y, looking down
        self.R = _rot("z", m.roll_deg) @ _rot("x", m.tilt_deg[0]) @ _rot("y", m.tilt_deg[1]) @ r0
        nx, ny = testbed.camera.nadir
        self.center = np.array([nx, ny, testbed.camera.height], dtype=np.float64)
        self.dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco,
                                                                    testbed.dictionary))
        self._n_mod = self.dictionary.markerSize + 2
        self._tag_img = _marker_image(self.dictionary, testbed.roof_tag.id, 16)
        self._build_background()
        rng = np.random.default_rng(seed)
        pad = 64
        self._noise = [np.rint(rng.normal(0.0, m.noise_sigma, (h + pad, w + pad))
                               ).astype(np.int16) for _ in range(4)]
        self._pad = pad

    # ------------------------------------------------------------------------ geometry
    def plane_homography(self, z: float) -> np.ndarray:
        """3x3 map from floor coordinates (x, y, 1) in cm on the plane at height z (cm) to
        image pixels (pixel centres at integers)."""
        t = -self.R @ self.center
        m = np.column_stack([self.R[:, 0], self.R[:, 1], self.R[:, 2] * z + t])
        return self.K @ m

    def floor_homography(self) -> np.ndarray:
        """Ground truth: floor cm (z = 0) -> image pixels."""
        return self.plane_homography(0.0)

    def project(self, pts: np.ndarray) -> np.ndarray:
        """Ground truth: (N, 3) floor-frame points in cm -> (N, 2) image pixels."""
        p = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
        c = (self.R @ (p - self.center).T).T
        uv = (self.K @ c.T).T
        return uv[:, :2] / uv[:, 2:3]

    def tag_corners_world(self, x: float, y: float, theta: float) -> np.ndarray:
        """The roof tag's four black-square corners (OpenCV order 0..3) as (4, 3) cm."""
        s = self.testbed.roof_tag.size / 2
        local = np.array([[-s, s], [s, s], [s, -s], [-s, -s]])   # (forward, left)
        c, si = math.cos(theta), math.sin(theta)
        wx = x + local[:, 0] * c - local[:, 1] * si
        wy = y + local[:, 0] * si + local[:, 1] * c
        return np.column_stack([wx, wy, np.full(4, self.testbed.roof_tag_height)])

    def tag_corners_px(self, x: float, y: float, theta: float) -> np.ndarray:
        """Ground truth: where the roof tag's corners 0..3 appear in the image, (4, 2)."""
        return self.project(self.tag_corners_world(x, y, theta))

    def marker_corners_px(self, marker: Marker) -> np.ndarray:
        """Ground truth: a floor corner marker's corners 0..3 in the image, (4, 2)."""
        s = marker.size / 2
        cx, cy = marker.center
        pts = np.array([[cx - s, cy + s, 0], [cx + s, cy + s, 0], [cx + s, cy - s, 0],
                        [cx - s, cy - s, 0]], dtype=np.float64)
        return self.project(pts)

    # ----------------------------------------------------------------------- rendering
    def _marker_to_plane(self, marker_px: int, side_cm: float, cx: float, cy: float,
                         theta: float) -> np.ndarray:
        """Marker image pixel (col, row) -> plane coordinates (x, y, 1): the quiet-zone image
        of ``marker_px`` pixels spans ``side_cm * (n+2)/n`` centred on (cx, cy), its top edge
        towards +left of ``theta`` (towards +y at theta = 0)."""
        full = side_cm * (self._n_mod + 2) / self._n_mod
        k = full / marker_px
        # pixel -> local (forward a, left b)
        a = np.array([[k, 0, -full / 2 + 0.5 * k], [0, -k, full / 2 - 0.5 * k], [0, 0, 1]])
        c, s = math.cos(theta), math.sin(theta)
        rt = np.array([[c, -s, cx], [s, c, cy], [0, 0, 1]])
        return rt @ a

    def _build_background(self) -> None:
        w, h = self.size
        s = 2
        ss = _supersample(s)
        hw, hh = w * s, h * s
        canvas = np.full((hh, hw), SURROUND_GRAY, dtype=np.float32)
        # floor image, pre-reduced to about the supersampled resolution
        gray = self.floor.gray
        fw_cm, fh_cm = self.floor.size
        target = 1.3 * s * self.model.focal_px / self.testbed.camera.height  # px per cm
        if gray.shape[1] / fw_cm > 1.5 * target:
            nw = max(2, round(fw_cm * target))
            nh = max(2, round(fh_cm * target))
            gray = cv2.resize(gray, (nw, nh), interpolation=cv2.INTER_AREA)
        ph, pw = gray.shape
        sx, sy = fw_cm / pw, fh_cm / ph
        a_floor = np.array([[sx, 0, 0.5 * sx], [0, -sy, fh_cm - 0.5 * sy], [0, 0, 1]])
        h0 = self.plane_homography(0.0)
        cv2.warpPerspective(gray.astype(np.float32), ss @ h0 @ a_floor, (hw, hh), dst=canvas,
                            flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_TRANSPARENT)
        for mk in self.testbed.corner_markers:
            if mk.id in self.model.covered_markers:
                continue
            ppm = max(4, math.ceil(mk.size / self._n_mod * target))
            img = _marker_image(self.dictionary, mk.id, ppm).astype(np.float32)
            m = ss @ h0 @ self._marker_to_plane(img.shape[0], mk.size, *mk.center, 0.0)
            cv2.warpPerspective(img, m, (hw, hh), dst=canvas, flags=cv2.INTER_LINEAR,
                                borderMode=cv2.BORDER_TRANSPARENT)
        raw = cv2.resize(canvas, (w, h), interpolation=cv2.INTER_AREA)
        u = (np.arange(w, dtype=np.float32) - (w - 1) / 2) / (w / 2)
        v = (np.arange(h, dtype=np.float32) - (h - 1) / 2) / (h / 2)
        uu, vv = np.meshgrid(u, v)
        r2 = (uu ** 2 + vv ** 2) / 2.0
        md = self.model
        gain = (1.0 - md.vignetting * r2 + md.gradient[0] * uu / 2
                - md.gradient[1] * vv / 2).astype(np.float32)
        self._bg_raw = raw
        self._gain = gain
        self._bg_final = self._blur(raw * gain)
        self._bg16 = np.rint(self._bg_final).astype(np.int16)

    def _blur(self, img: np.ndarray) -> np.ndarray:
        if self.model.blur_sigma <= 0:
            return img
        return cv2.GaussianBlur(img, (0, 0), self.model.blur_sigma)

    def _car_layer(self, x: float, y: float, theta: float
                   ) -> tuple[int, int, np.ndarray, np.ndarray] | None:
        """The car (body + roof tag) rendered into a small region: returns the region's
        top-left (x0, y0), premultiplied intensity and coverage (float32, low-res)."""
        w, h = self.size
        car = self.testbed.car
        half_len = car.length / 2
        full = self.testbed.roof_tag.size * (self._n_mod + 2) / self._n_mod / 2
        c, si = math.cos(theta), math.sin(theta)
        body_local = [(half_len, car.half_width), (-half_len, car.half_width),
                      (-half_len, -car.half_width), (half_len, -car.half_width)]
        body = np.array([[x + a * c - b * si, y + a * si + b * c, BODY_HEIGHT]
                         for a, b in body_local])
        tag = np.array([[x + a * c - b * si, y + a * si + b * c, self.testbed.roof_tag_height]
                        for a, b in [(-full, full), (full, full), (full, -full), (-full, -full)]])
        body_px = self.project(body)
        tag_px = self.project(tag)
        allpx = np.vstack([body_px, tag_px])
        margin = math.ceil(3 * self.model.blur_sigma) + 4
        x0 = math.floor(allpx[:, 0].min()) - margin
        y0 = math.floor(allpx[:, 1].min()) - margin
        x1 = math.ceil(allpx[:, 0].max()) + margin + 1
        y1 = math.ceil(allpx[:, 1].max()) + margin + 1
        x0, y0, x1, y1 = max(0, x0), max(0, y0), min(w, x1), min(h, y1)
        if x1 - x0 < 4 or y1 - y0 < 4:
            return None
        s = 4
        rw, rh = (x1 - x0) * s, (y1 - y0) * s
        to_roi = _supersample(s) @ np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1]], dtype=float)
        # body: filled polygon with 1/16 px precision
        cov = np.zeros((rh, rw), dtype=np.float32)
        bp = (to_roi @ np.column_stack([body_px, np.ones(4)]).T).T[:, :2]
        cv2.fillConvexPoly(cov, np.rint(bp * 16).astype(np.int32), 1.0, lineType=cv2.LINE_8,
                           shift=4)
        lum = cov * BODY_GRAY
        m = to_roi @ self.plane_homography(self.testbed.roof_tag_height) @ self._marker_to_plane(
            self._tag_img.shape[0], self.testbed.roof_tag.size, x, y, theta)
        tag_l = cv2.warpPerspective(self._tag_img.astype(np.float32), m, (rw, rh),
                                    flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                                    borderValue=0)
        tag_a = cv2.warpPerspective(np.ones(self._tag_img.shape, np.float32), m, (rw, rh),
                                    flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                                    borderValue=0)
        lum = lum * (1 - tag_a) + tag_l          # tag_l is already premultiplied (0 outside)
        cov = cov * (1 - tag_a) + tag_a
        lo = (x1 - x0, y1 - y0)
        return (x0, y0, cv2.resize(lum, lo, interpolation=cv2.INTER_AREA),
                cv2.resize(cov, lo, interpolation=cv2.INTER_AREA))

    def render(self, x: float, y: float, theta: float, t: float = 0.0, *,
               tag_visible: bool = True, color: bool = False) -> np.ndarray:
        """A frame with the car's reference point at (x, y) cm and heading ``theta`` (rad,
        counter-clockwise from +x) at time ``t`` (s; selects the pixel noise
        deterministically). ``tag_visible=False`` leaves the car (and its tag) out of
        the frame, as when a hand or a cable hides it (occlusion). Returns (720, 1280) uint8, or (720, 1280, 3) BGR if ``color``."""
        w, h = self.size
        frame = self._bg16.copy()
        if tag_visible:
            layer = self._car_layer(x, y, theta)
            if layer is not None:
                x0, y0, lum, cov = layer
                lh, lw = cov.shape
                comp = self._bg_raw[y0:y0 + lh, x0:x0 + lw] * (1 - cov) + lum
                comp = self._blur(comp * self._gain[y0:y0 + lh, x0:x0 + lw])
                frame[y0:y0 + lh, x0:x0 + lw] = np.rint(comp).astype(np.int16)
        rng = np.random.default_rng((self.seed, round(t * 1000.0) & 0xFFFFFFFF))
        k = int(rng.integers(0, len(self._noise)))
        dx, dy = (int(v) for v in rng.integers(0, self._pad, 2))
        frame += self._noise[k][dy:dy + h, dx:dx + w]
        out = np.clip(frame, 0, 255).astype(np.uint8)
        return cv2.cvtColor(out, cv2.COLOR_GRAY2BGR) if color else out

    def render_frame(self, pose_xy_theta: tuple[float, float, float], t: float = 0.0,
                     tag_visible: bool = True) -> np.ndarray:
        """``render`` with the pose as one (x_cm, y_cm, theta_rad) tuple; gray uint8."""
        x, y, th = pose_xy_theta
        return self.render(x, y, th, t, tag_visible=tag_visible)

    def encode_jpeg(self, frame: np.ndarray) -> bytes:
        ok, buf = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY,
                                               self.model.jpeg_quality])
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        return buf.tobytes()

    def render_jpeg(self, pose_xy_theta: tuple[float, float, float], t: float = 0.0,
                    tag_visible: bool = True) -> bytes:
        return self.encode_jpeg(self.render_frame(pose_xy_theta, t, tag_visible))


def make_camera(floor_toml: str | Path, testbed_toml: str | Path = DEFAULT_TESTBED,
                model: CameraModel | None = None, seed: int = 0) -> Camera:
    """A camera over the floor described by ``floor_toml`` (image + placement)."""
    return Camera(load_floor(floor_toml), load_testbed(testbed_toml), model, seed)
