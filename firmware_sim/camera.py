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

import copy
import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from firmware_sim.config import DEFAULT_TESTBED, Floor, Marker, Testbed, load_floor, load_testbed

BODY_HEIGHT = 3.6      # cm, top of the car's body under the tag
BODY_GRAY = 45.0
SURROUND_GRAY = 95.0   # the table around the printed floor


@dataclass(frozen=True)
class CameraModel:
    """Parameters of the simulated camera that are *not* in testbed.toml (its true intrinsics
    and imperfections; the ground station must work without knowing them).

    The defaults are an ideal camera (no lens distortion, global shutter, no motion blur,
    fixed exposure, no delay, every frame delivered) so that the tracker's own accuracy can be
    measured; :data:`WEBCAM` is a typical USB webcam with every imperfection on."""

    focal_px: float = 760.0         # pinhole focal length in pixels
    principal_offset: tuple[float, float] = (6.0, -4.0)   # from the image centre, px
    tilt_deg: tuple[float, float] = (1.0, -0.7)   # rotation about camera x and y axes
    roll_deg: float = 0.8           # rotation about the optical axis
    blur_sigma: float = 0.6         # px, Gaussian optics blur
    noise_sigma: float = 2.0        # gray levels, per pixel
    vignetting: float = 0.15        # relative darkening at the frame corners
    gradient: tuple[float, float] = (0.06, -0.04)  # relative lighting change across x and y
    jpeg_quality: int = 90
    #: Brown-Conrady lens distortion (k1, k2, p1, p2, k3) on normalized image coordinates
    #: (the same convention as OpenCV's, implemented here on its own)
    distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    #: rolling shutter: time from the top row's exposure to the bottom row's, s
    rolling_shutter_s: float = 0.0
    #: exposure time, s: a moving car is smeared over the distance it covers meanwhile
    exposure_s: float = 0.0
    #: auto-exposure drift: relative amplitude and period (s) of the slow gain wander
    ae_drift: float = 0.0
    ae_period_s: float = 7.0
    #: capture -> delivery delay, ms, uniform in [min, max] per frame (jitter)
    latency_ms: tuple[float, float] = (0.0, 0.0)
    #: probability that a captured frame never reaches the ground station
    drop_rate: float = 0.0
    #: the floor point the optical axis aims at (cm; None: straight down), for a camera not
    #: mounted over the centre of the floor
    aim: tuple[float, float] | None = None
    #: where the camera truly is minus where testbed.toml says (the user's measuring error), cm
    nadir_error: tuple[float, float] = (0.0, 0.0)
    covered_markers: tuple[int, ...] = ()
    """Corner marker ids hidden under something (a sheet of paper the table's colour): not
    drawn, so the ground station cannot see them (``firmware-sim --cover-marker ID``)."""

    @property
    def has_lens(self) -> bool:
        return any(v != 0.0 for v in self.distortion)


#: A typical 720p USB webcam mounted beside the floor's centre, looking at it: barrel
#: distortion and a little decentering, 25 ms rolling-shutter readout, 8 ms exposure, a 4 %
#: auto-exposure wander, JPEG at quality 80, 60-120 ms from exposure to the ground station,
#: 5 % of the frames lost. Use it with a testbed.toml whose ``camera.nadir`` is off-centre.
WEBCAM = CameraModel(distortion=(-0.25, 0.08, 0.0008, -0.0005, 0.0), rolling_shutter_s=0.025,
                     exposure_s=0.008, ae_drift=0.04, jpeg_quality=80,
                     latency_ms=(60.0, 120.0), drop_rate=0.05, aim=(70.0, 70.0),
                     nadir_error=(0.4, -0.3))

_MODEL_FIELDS = {f for f in CameraModel.__dataclass_fields__}


def camera_model_from(spec: str | Path) -> CameraModel:
    """``ideal``, ``webcam`` or a TOML file of :class:`CameraModel` fields (``preset =
    "webcam"`` starts from :data:`WEBCAM`, else from the ideal camera). ConfigError names the
    file and the field."""
    import dataclasses
    import tomllib

    from firmware_sim.config import ConfigError

    if str(spec) == "ideal":
        return CameraModel()
    if str(spec) == "webcam":
        return WEBCAM
    p = Path(spec)
    try:
        doc = tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read ({exc.strerror})") from None
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"{p}: not valid TOML ({exc})") from None
    base = WEBCAM if doc.pop("preset", "ideal") == "webcam" else CameraModel()
    kw: dict[str, object] = {}
    for k, v in doc.items():
        if k not in _MODEL_FIELDS:
            raise ConfigError(f"{p}: unknown field '{k}'")
        cur = getattr(base, k)
        try:
            if k == "covered_markers":
                kw[k] = tuple(int(x) for x in v)
            elif isinstance(cur, tuple) or (k == "aim" and v is not None):
                vals = tuple(float(x) for x in v)
                if cur is not None and len(vals) != len(cur):
                    raise ValueError
                kw[k] = vals
            elif isinstance(cur, int) and not isinstance(cur, bool):
                kw[k] = int(v)
            else:
                kw[k] = float(v)
        except (TypeError, ValueError):
            raise ConfigError(f"{p}: field '{k}' has the wrong type or length") from None
    m = dataclasses.replace(base, **kw)  # type: ignore[arg-type]
    if not 0.0 <= m.drop_rate < 1.0:
        raise ConfigError(f"{p}: field 'drop_rate' must be in [0, 1)")
    if not 0.0 <= m.latency_ms[0] <= m.latency_ms[1]:
        raise ConfigError(f"{p}: field 'latency_ms' must be [min, max] with 0 <= min <= max")
    if m.rolling_shutter_s < 0 or m.exposure_s < 0:
        raise ConfigError(f"{p}: fields 'rolling_shutter_s' and 'exposure_s' must be >= 0")
    return m


# ------------------------------------------------------------------------------------ lens
def distort_normalized(xy: np.ndarray, d: tuple[float, ...]) -> np.ndarray:
    """Brown-Conrady forward model: ideal normalized coordinates (..., 2) -> distorted."""
    k1, k2, p1, p2, k3 = d
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return np.stack([xd, yd], axis=-1)


def undistort_normalized(xy_d: np.ndarray, d: tuple[float, ...], iterations: int = 8
                         ) -> np.ndarray:
    """Inverse of :func:`distort_normalized` by Newton's method (analytic 2x2 Jacobian);
    (..., 2) -> (..., 2). Converges to 1e-12 in a few steps for webcam lenses."""
    k1, k2, p1, p2, k3 = d
    xd, yd = xy_d[..., 0], xy_d[..., 1]
    x, y = xd.copy(), yd.copy()
    for _ in range(iterations):
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dr = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)      # d radial / d r2
        fx = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) - xd
        fy = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y - yd
        a = radial + 2.0 * x * x * dr + 2.0 * p1 * y + 6.0 * p2 * x
        b = 2.0 * x * y * dr + 2.0 * p1 * x + 2.0 * p2 * y
        c = 2.0 * x * y * dr + 2.0 * p1 * x + 2.0 * p2 * y
        e = radial + 2.0 * y * y * dr + 6.0 * p1 * y + 2.0 * p2 * x
        det = a * e - b * c
        x = x - (e * fx - b * fy) / det
        y = y - (a * fy - c * fx) / det
    return np.stack([x, y], axis=-1)


def advance_pose(x: float, y: float, theta: float, v: float, kappa: float, dt: float
                 ) -> tuple[float, float, float]:
    """The pose after ``dt`` s on an arc of curvature ``kappa`` (1/cm) at ``v`` cm/s."""
    s = v * dt
    if abs(kappa * s) < 1e-9:
        return x + s * math.cos(theta), y + s * math.sin(theta), theta
    th = theta + kappa * s
    return (x + (math.sin(th) - math.sin(theta)) / kappa,
            y - (math.cos(th) - math.cos(theta)) / kappa, th)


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
    """Renders frames for a given true car pose. Thread-safe for concurrent ``render`` calls.

    With lens distortion the scene is first drawn into a larger ideal-pinhole *canvas* (the
    same focal length, the principal point moved by the padding) and then resampled into the
    sensor through the lens model (``cv2.remap`` with maps computed once here)."""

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
        nx, ny = testbed.camera.nadir
        self.center = np.array([nx + m.nadir_error[0], ny + m.nadir_error[1],
                                testbed.camera.height], dtype=np.float64)
        r0 = self._aim_rotation()
        self.R = _rot("z", m.roll_deg) @ _rot("x", m.tilt_deg[0]) @ _rot("y", m.tilt_deg[1]) @ r0
        self._setup_lens()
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
        self._board: tuple[Any, np.ndarray, float] | None = None
        #: buffers prepared by :meth:`prefill`, each with the noise key (ms) it holds
        self._prefilled: list[tuple[np.ndarray, int]] = []
        self._last_noise: tuple[int, np.ndarray] | None = None
        self._tag_f32 = self._tag_img.astype(np.float32)
        self._ones_tag = np.ones(self._tag_img.shape, np.float32)
        #: the car's finished region (before gain and noise, which depend on the time) of the
        #: last frame, with the pose it was drawn at: a car standing still is drawn once
        self._last_patch: tuple[tuple[float, ...], tuple[int, int, np.ndarray] | None] | None \
            = None

    def with_roof_tag(self, tag_id: int) -> Camera:
        """This camera with roof tag ``tag_id`` on the car instead: the same floor, model and
        seed, so the same frames but for the tag's pattern. The background, lens maps and
        noise tiles (read only) are shared with this camera, not built again (~1 ms instead
        of ~0.2 s); the per-frame caches are its own."""
        cam = copy.copy(self)
        cam.testbed = replace(self.testbed,
                              roof_tag=replace(self.testbed.roof_tag, id=int(tag_id)))
        cam._tag_img = _marker_image(self.dictionary, int(tag_id), 16)
        cam._tag_f32 = cam._tag_img.astype(np.float32)
        cam._prefilled = []
        cam._last_noise = None
        cam._last_patch = None
        cam._board = None
        return cam

    def _aim_rotation(self) -> np.ndarray:
        """World -> camera rotation before the small unknown tilt and roll: looking straight
        down (camera x = floor x, camera y = -floor y), or at ``model.aim`` with the image's x
        axis as close to the floor's +x as possible."""
        if self.model.aim is None:
            return np.diag([1.0, -1.0, -1.0])
        z = np.array([self.model.aim[0], self.model.aim[1], 0.0]) - self.center
        z /= np.linalg.norm(z)
        x = np.array([1.0, 0.0, 0.0]) - z[0] * z
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        return np.vstack([x, y, z])

    # --------------------------------------------------------------------------- lens
    def _setup_lens(self) -> None:
        w, h = self.size
        m = self.model
        f, cx, cy = self.K[0, 0], self.K[0, 2], self.K[1, 2]
        if not m.has_lens:
            self.canvas_K = self.K
            self.canvas_size = self.size
            self._lens_pad = (0, 0)
            self._maps: tuple[np.ndarray, np.ndarray] | None = None
            return
        uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        xd = np.stack([(uu - cx) / f, (vv - cy) / f], axis=-1)
        ideal = undistort_normalized(xd, m.distortion) * f + np.array([cx, cy])
        px = math.ceil(max(-ideal[..., 0].min(), ideal[..., 0].max() - (w - 1), 0)) + 6
        py = math.ceil(max(-ideal[..., 1].min(), ideal[..., 1].max() - (h - 1), 0)) + 6
        self._lens_pad = (px, py)
        self.canvas_size = (w + 2 * px, h + 2 * py)
        self.canvas_K = self.K.copy()
        self.canvas_K[0, 2] += px
        self.canvas_K[1, 2] += py
        mx = (ideal[..., 0] + px).astype(np.float32)
        my = (ideal[..., 1] + py).astype(np.float32)
        self._maps = (mx, my)

    def distort_px(self, ideal_px: np.ndarray) -> np.ndarray:
        """Ideal pinhole pixels (N, 2) (of :attr:`K`) -> where the lens puts them (N, 2)."""
        p = np.asarray(ideal_px, dtype=np.float64).reshape(-1, 2)
        if not self.model.has_lens:
            return p.copy()
        f, c = self.K[0, 0], self.K[:2, 2]
        return distort_normalized((p - c) / f, self.model.distortion) * f + c

    # ------------------------------------------------------------------------ geometry
    def plane_homography(self, z: float, K: np.ndarray | None = None) -> np.ndarray:
        """3x3 map from floor coordinates (x, y, 1) in cm on the plane at height z (cm) to
        ideal pinhole pixels of ``K`` (default :attr:`K`; pixel centres at integers)."""
        t = -self.R @ self.center
        m = np.column_stack([self.R[:, 0], self.R[:, 1], self.R[:, 2] * z + t])
        return (self.K if K is None else K) @ m

    def floor_homography(self) -> np.ndarray:
        """Ground truth: floor cm (z = 0) -> image pixels (ideal pinhole; exact only without
        lens distortion)."""
        return self.plane_homography(0.0)

    def project(self, pts: np.ndarray) -> np.ndarray:
        """Ground truth: (N, 3) floor-frame points in cm -> (N, 2) image pixels (through the
        lens)."""
        p = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
        c = (self.R @ (p - self.center).T).T
        uv = (self.K @ c.T).T
        return self.distort_px(uv[:, :2] / uv[:, 2:3])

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
        cw, ch = self.canvas_size
        s = 2
        ss = _supersample(s)
        hw, hh = cw * s, ch * s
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
        h0 = self.plane_homography(0.0, self.canvas_K)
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
        self._canvas_raw = cv2.resize(canvas, (cw, ch), interpolation=cv2.INTER_AREA)
        u = (np.arange(w, dtype=np.float32) - (w - 1) / 2) / (w / 2)
        v = (np.arange(h, dtype=np.float32) - (h - 1) / 2) / (h / 2)
        uu, vv = np.meshgrid(u, v)
        r2 = (uu ** 2 + vv ** 2) / 2.0
        md = self.model
        gain = (1.0 - md.vignetting * r2 + md.gradient[0] * uu / 2
                - md.gradient[1] * vv / 2).astype(np.float32)
        raw = self._lens(self._canvas_raw)
        self._bg_raw = raw
        self._gain = gain
        self._bg_final = self._blur(raw * gain)
        self._bg16 = np.rint(self._bg_final).astype(np.int16)

    def _lens(self, canvas: np.ndarray, roi: tuple[int, int, int, int] | None = None
              ) -> np.ndarray:
        """Canvas image -> sensor image (or the sensor region ``roi`` = (x0, y0, x1, y1))."""
        if self._maps is None:
            if roi is None:
                return canvas
            x0, y0, x1, y1 = roi
            return canvas[y0:y1, x0:x1]
        mx, my = self._maps
        if roi is not None:
            x0, y0, x1, y1 = roi
            mx, my = mx[y0:y1, x0:x1], my[y0:y1, x0:x1]
        return cv2.remap(canvas, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

    def _blur(self, img: np.ndarray) -> np.ndarray:
        if self.model.blur_sigma <= 0:
            return img
        return cv2.GaussianBlur(img, (0, 0), self.model.blur_sigma)

    def _car_roi(self, poses: list[tuple[float, float, float]]) -> tuple[int, int, int, int]:
        """The canvas region (x0, y0, x1, y1) that holds the car at every pose of ``poses``
        (may be empty or partly outside the canvas: clipped)."""
        car = self.testbed.car
        half_len = car.length / 2
        full = self.testbed.roof_tag.size * (self._n_mod + 2) / self._n_mod / 2
        pts = []
        for x, y, theta in poses:
            c, si = math.cos(theta), math.sin(theta)
            for a, b, z in [(half_len, car.half_width, BODY_HEIGHT),
                            (-half_len, car.half_width, BODY_HEIGHT),
                            (-half_len, -car.half_width, BODY_HEIGHT),
                            (half_len, -car.half_width, BODY_HEIGHT),
                            (-full, full, self.testbed.roof_tag_height),
                            (full, full, self.testbed.roof_tag_height),
                            (full, -full, self.testbed.roof_tag_height),
                            (-full, -full, self.testbed.roof_tag_height)]:
                pts.append((x + a * c - b * si, y + a * si + b * c, z))
        allpx = self._project_canvas(np.array(pts))
        cw, ch = self.canvas_size
        margin = 4
        x0 = max(0, math.floor(allpx[:, 0].min()) - margin)
        y0 = max(0, math.floor(allpx[:, 1].min()) - margin)
        x1 = min(cw, math.ceil(allpx[:, 0].max()) + margin + 1)
        y1 = min(ch, math.ceil(allpx[:, 1].max()) + margin + 1)
        return x0, y0, x1, y1

    def _project_canvas(self, pts: np.ndarray) -> np.ndarray:
        c = (self.R @ (np.asarray(pts, dtype=np.float64) - self.center).T).T
        uv = (self.canvas_K @ c.T).T
        return uv[:, :2] / uv[:, 2:3]

    def _car_layer(self, x: float, y: float, theta: float, roi: tuple[int, int, int, int]
                   ) -> tuple[np.ndarray, np.ndarray]:
        """The car (body + roof tag) rendered into the canvas region ``roi``: premultiplied
        intensity and coverage (float32, canvas resolution)."""
        x0, y0, x1, y1 = roi
        car = self.testbed.car
        half_len = car.length / 2
        c, si = math.cos(theta), math.sin(theta)
        body_local = [(half_len, car.half_width), (-half_len, car.half_width),
                      (-half_len, -car.half_width), (half_len, -car.half_width)]
        body = np.array([[x + a * c - b * si, y + a * si + b * c, BODY_HEIGHT]
                         for a, b in body_local])
        body_px = self._project_canvas(body)
        s = 4
        rw, rh = (x1 - x0) * s, (y1 - y0) * s
        to_roi = _supersample(s) @ np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1]], dtype=float)
        # body: filled polygon with 1/16 px precision
        cov = np.zeros((rh, rw), dtype=np.float32)
        bp = (to_roi @ np.column_stack([body_px, np.ones(4)]).T).T[:, :2]
        cv2.fillConvexPoly(cov, np.rint(bp * 16).astype(np.int32), 1.0, lineType=cv2.LINE_8,
                           shift=4)
        lum = cov * BODY_GRAY
        m = to_roi @ self.plane_homography(self.testbed.roof_tag_height, self.canvas_K) \
            @ self._marker_to_plane(self._tag_img.shape[0], self.testbed.roof_tag.size,
                                    x, y, theta)
        tag_l = cv2.warpPerspective(self._tag_f32, m, (rw, rh), flags=cv2.INTER_LINEAR,
                                    borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        tag_a = cv2.warpPerspective(self._ones_tag, m, (rw, rh), flags=cv2.INTER_LINEAR,
                                    borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        keep = 1 - tag_a
        lum = lum * keep + tag_l          # tag_l is already premultiplied (0 outside)
        cov = cov * keep + tag_a
        lo = (x1 - x0, y1 - y0)
        # both reduced in one two-channel pass (area averaging is per channel: the same values)
        both = cv2.resize(cv2.merge([lum, cov]), lo, interpolation=cv2.INTER_AREA)
        return both[..., 0], both[..., 1]

    def _car_canvas(self, x: float, y: float, theta: float, v: float, kappa: float
                    ) -> tuple[tuple[int, int, int, int], np.ndarray, np.ndarray] | None:
        """The car in the canvas with rolling shutter and motion blur: (roi, lum, cov).

        Row r of the sensor is exposed over [t + (r - h/2) / h * readout - exposure / 2,
        ... + exposure / 2]: the region is cut into bands of rows, each rendered at its own
        time; each band is the mean of sub-exposures spaced at most ~0.4 px of travel."""
        md = self.model
        h = self.size[1]
        speed_px = abs(v) * md.focal_px / self.testbed.camera.height     # px/s
        n_exp = 1 if md.exposure_s <= 0 else min(8, max(1, math.ceil(
            speed_px * md.exposure_s / 0.4)))
        t_exp = [0.0] if n_exp == 1 else list(np.linspace(-md.exposure_s / 2, md.exposure_s / 2,
                                                          n_exp))
        guess = self._car_roi([(x, y, theta)])
        rows = max(1, guess[3] - guess[1])
        readout = md.rolling_shutter_s
        n_band = 1 if readout <= 0 or v == 0 else min(8, max(1, math.ceil(
            speed_px * readout * rows / h / 0.25)))
        py = self._lens_pad[1]

        def t_row(row: float) -> float:
            return ((row - py) - h / 2) / h * readout

        edges = np.linspace(guess[1], guess[3], n_band + 1)
        offsets = [t_row(0.5 * (edges[i] + edges[i + 1])) for i in range(n_band)]             if n_band > 1 else [t_row(0.5 * (guess[1] + guess[3])) if readout > 0 else 0.0]
        poses = [[advance_pose(x, y, theta, v, kappa, dt + te) for te in t_exp]
                 for dt in offsets]
        flat = [p for band in poses for p in band]
        roi = guess if flat == [(x, y, theta)] else self._car_roi(flat)
        x0, y0, x1, y1 = roi
        if x1 - x0 < 4 or y1 - y0 < 4:
            return None
        if len(flat) == 1:           # one band, one exposure: the mean of one layer is it
            lb, cb = self._car_layer(*flat[0], roi)
            return roi, lb, cb
        lum = np.zeros((y1 - y0, x1 - x0), np.float32)
        cov = np.zeros_like(lum)
        cuts = np.clip(np.rint(edges).astype(int), y0, y1)
        cuts[0], cuts[-1] = y0, y1
        for b, band in enumerate(poses):
            r0, r1 = cuts[b] - y0, cuts[b + 1] - y0
            if r1 <= r0:
                continue
            for p in band:
                lb, cb = self._car_layer(*p, roi)
                lum[r0:r1] += lb[r0:r1] / len(band)
                cov[r0:r1] += cb[r0:r1] / len(band)
        return roi, lum, cov

    def render(self, x: float, y: float, theta: float, t: float = 0.0, *,
               tag_visible: bool = True, color: bool = False, v: float = 0.0,
               kappa: float = 0.0, out: np.ndarray | None = None) -> np.ndarray:
        """A frame with the car's reference point at (x, y) cm and heading ``theta`` (rad,
        counter-clockwise from +x) at time ``t`` (s; selects the pixel noise
        deterministically, drives the auto-exposure wander). ``v`` (cm/s) and ``kappa`` (1/cm)
        are the car's speed and curvature at ``t`` (for rolling shutter and motion blur; ``t``
        is when the image's middle row is half exposed). ``tag_visible=False`` leaves the car
        (and its tag) out of the frame, as when a hand or a cable hides it (occlusion).
        Returns (720, 1280) uint8, or (720, 1280, 3) BGR if ``color``. ``out`` (gray only): a
        C-contiguous (720, 1280) uint8 buffer the frame is written into (and returned); when
        :meth:`prefill` prepared it for the same ``t``, only the car's region is drawn."""
        patch = self._cached_patch(x, y, theta, v, kappa) if tag_visible else None
        return self._finish(self._bg16, t, color, patch, out)

    def _cached_patch(self, x: float, y: float, theta: float, v: float, kappa: float
                      ) -> tuple[int, int, np.ndarray] | None:
        """:meth:`_car_patch`, drawn once while the car stands at the same pose."""
        key = (float(x), float(y), float(theta), float(v), float(kappa))
        last = self._last_patch
        if last is not None and last[0] == key:
            return last[1]              # the same pose: the same pixels, byte for byte
        patch = self._car_patch(x, y, theta, v, kappa)
        self._last_patch = (key, patch)
        return patch

    def render_patch(self, x: float, y: float, theta: float, t: float = 0.0, *,
                     v: float = 0.0, kappa: float = 0.0) -> tuple[int, int, np.ndarray] | None:
        """Only the car's region of the gray frame ``render(x, y, theta, t, v=v,
        kappa=kappa)``: (x0, y0, uint8 pixels (h, w)), the same bytes as that frame's
        ``[y0:y0 + h, x0:x0 + w]``; outside it the frame is the empty one
        (``render(..., t, tag_visible=False)``), byte for byte. None when the car is outside
        the frame. Costs the car's region, not a frame (a scene with several cars draws each
        car's patch over one empty frame)."""
        patch = self._cached_patch(x, y, theta, v, kappa)
        if patch is None:
            return None
        x0, y0, px = patch
        ph, pw = px.shape
        noise = self._noise_at(t)
        return x0, y0, cv2.add(self._gained(px, t), noise[y0:y0 + ph, x0:x0 + pw],
                               dtype=cv2.CV_8U)

    def _car_patch(self, x: float, y: float, theta: float, v: float, kappa: float
                   ) -> tuple[int, int, np.ndarray] | None:
        """The car's region of a frame, finished but for the gain and the pixel noise (which
        depend on the frame's time, not the pose): (x0, y0, int16 pixels (h, w)), or None
        when the car is outside the frame."""
        w, h = self.size
        patch: tuple[int, int, np.ndarray] | None = None
        layer = self._car_canvas(x, y, theta, v, kappa)
        if layer is not None:
            (cx0, cy0, cx1, cy1), lum, cov = layer
            if self._maps is None:
                sx0, sy0, sx1, sy1 = cx0, cy0, cx1, cy1
                comp = self._bg_raw[cy0:cy1, cx0:cx1] * (1 - cov) + lum
            else:
                pxl, pyl = self._lens_pad
                box = np.array([[cx0, cy0], [cx1, cy0], [cx1, cy1], [cx0, cy1]], float)
                sb = self.distort_px(box - np.array([pxl, pyl]))
                sx0 = max(0, math.floor(sb[:, 0].min()) - 2)
                sy0 = max(0, math.floor(sb[:, 1].min()) - 2)
                sx1 = min(w, math.ceil(sb[:, 0].max()) + 3)
                sy1 = min(h, math.ceil(sb[:, 1].max()) + 3)
                canvas = self._canvas_raw.copy()
                canvas[cy0:cy1, cx0:cx1] = canvas[cy0:cy1, cx0:cx1] * (1 - cov) + lum
                comp = self._lens(canvas, (sx0, sy0, sx1, sy1)) if sx1 > sx0 and \
                    sy1 > sy0 else None
            if comp is not None and comp.size:
                mg = math.ceil(3 * self.model.blur_sigma) + 1
                bx0, by0 = max(0, sx0 - mg), max(0, sy0 - mg)
                bx1, by1 = min(w, sx1 + mg), min(h, sy1 + mg)
                region = self._bg_raw[by0:by1, bx0:bx1].copy()
                region[sy0 - by0:sy1 - by0, sx0 - bx0:sx1 - bx0] = comp
                out_r = self._blur(region * self._gain[by0:by1, bx0:bx1])
                patch = (sx0, sy0, np.rint(
                    out_r[sy0 - by0:sy1 - by0, sx0 - bx0:sx1 - bx0]).astype(np.int16))
        return patch

    @staticmethod
    def _noise_key(t: float) -> int:
        return round(t * 1000.0) & 0xFFFFFFFF

    def _noise_at(self, t: float) -> np.ndarray:
        """The pixel noise of the frame at ``t`` (s): (H, W) int16, a view of a noise tile at
        an offset drawn from (seed, t in ms)."""
        key = self._noise_key(t)
        last = self._last_noise          # the prefill's, asked again when the car is drawn
        if last is not None and last[0] == key:
            return last[1]
        w, h = self.size
        rng = np.random.default_rng((self.seed, key))
        k = int(rng.integers(0, len(self._noise)))
        dx, dy = (int(v) for v in rng.integers(0, self._pad, 2))
        noise = self._noise[k][dy:dy + h, dx:dx + w]
        self._last_noise = (key, noise)
        return noise

    def _gained(self, frame: np.ndarray, t: float) -> np.ndarray:
        """The auto-exposure gain at ``t`` applied to int16 pixels (per pixel; a region gives
        the region of the whole frame's result)."""
        md = self.model
        if md.ae_drift <= 0:
            return frame
        g = 1.0 + md.ae_drift * math.sin(2 * math.pi * t / md.ae_period_s + self.seed)
        return (frame.astype(np.float32) * g).astype(np.int16)

    def _check_out(self, out: np.ndarray) -> None:
        w, h = self.size
        if out.shape != (h, w) or out.dtype != np.uint8 or not out.flags.c_contiguous \
                or not out.flags.writeable:
            raise ValueError(f"out: a writable C-contiguous ({h}, {w}) uint8 buffer, got "
                             f"{out.shape} {out.dtype}")

    def prefill(self, out: np.ndarray, t: float) -> None:
        """Prepare ``out`` for the frame at ``t`` (s) ahead of time: everything of the frame
        that does not depend on the car (the static background with the lighting, the gain
        and the pixel noise of ``t``). A later ``render(..., t, out=out)`` at the same ``t``
        (the same array object, not written meanwhile) then draws only the car's region into
        it: the frame is the same, byte for byte, as one rendered at once. (The lockstep
        server prefills the next frame while the ground station tracks the current one.)"""
        self._check_out(out)
        self._take_prefilled(out)
        cv2.add(self._gained(self._bg16, t), self._noise_at(t), dst=out, dtype=cv2.CV_8U)
        self._prefilled.append((out, self._noise_key(t)))

    def _take_prefilled(self, out: np.ndarray) -> int | None:
        """The noise key ``out`` was prefilled for (forgotten now), or None."""
        for i, (buf, key) in enumerate(self._prefilled):
            if buf is out:
                del self._prefilled[i]
                return key
        return None

    def forget_prefilled(self) -> None:
        """Forget every :meth:`prefill` (call before unmapping or reusing its buffers)."""
        self._prefilled.clear()

    def _finish(self, frame: np.ndarray, t: float, color: bool,
                patch: tuple[int, int, np.ndarray] | None = None,
                out: np.ndarray | None = None) -> np.ndarray:
        """Auto-exposure gain, pixel noise, clipping: int16 (H, W) -> uint8 frame. ``patch``
        (x0, y0, int16 pixels (h, w)) replaces that region of ``frame`` first (``frame``
        itself, the static background, is never written). Gain, noise and clipping act per
        pixel, so the patch is finished on its own over the finished frame. ``out``: the
        uint8 buffer to write (see :meth:`render`); a prefilled one (:meth:`prefill` at the
        same ``t``, ``frame`` the background) is not finished again outside the patch."""
        noise = self._noise_at(t)
        if out is not None:
            if color:
                raise ValueError("out: gray frames only")
            self._check_out(out)
            key = self._take_prefilled(out)
            if key != self._noise_key(t) or frame is not self._bg16:
                # int16 + int16 saturated to uint8: the same as np.clip(a + b, 0, 255)
                cv2.add(self._gained(frame, t), noise, dst=out, dtype=cv2.CV_8U)
        else:
            out = cv2.add(self._gained(frame, t), noise, dtype=cv2.CV_8U)
        if patch is not None:
            x0, y0, px = patch
            ph, pw = px.shape
            out[y0:y0 + ph, x0:x0 + pw] = cv2.add(self._gained(px, t),
                                                  noise[y0:y0 + ph, x0:x0 + pw],
                                                  dtype=cv2.CV_8U)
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

    # ------------------------------------------------------------------------ ChArUco
    def _board_texture(self) -> tuple[Any, np.ndarray, float]:
        if self._board is None:
            b = self.testbed.charuco
            dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, b.dictionary))
            board = cv2.aruco.CharucoBoard(b.squares, b.square_size, b.marker_size, dictionary)
            ppc = 40.0                                      # texture px per cm
            size = (round(b.squares[0] * b.square_size * ppc),
                    round(b.squares[1] * b.square_size * ppc))
            img = board.generateImage(size, marginSize=0, borderBits=1)
            self._board = (board, img, ppc)
        return self._board

    def board_corners_px(self, rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
        """Ground truth: where the board's inner (ChArUco) corners appear, (N, 2), ids 0..N-1.

        The board lies in its own plane z = 0, x along its width, y down its height (cm),
        origin at its top-left corner; (``rvec``, ``tvec``) take it into camera coordinates
        (Rodrigues vector, cm)."""
        board, _, _ = self._board_texture()
        obj = np.asarray(board.getChessboardCorners(), np.float64).reshape(-1, 3)
        rot, _ = cv2.Rodrigues(np.asarray(rvec, np.float64))
        cam = obj @ rot.T + np.asarray(tvec, np.float64).reshape(1, 3)
        uv = (self.K @ cam.T).T
        return self.distort_px(uv[:, :2] / uv[:, 2:3])

    def render_charuco(self, rvec: np.ndarray, tvec: np.ndarray, t: float = 0.0
                       ) -> np.ndarray:
        """The calibration board (``testbed.toml`` [charuco]) held at (``rvec``, ``tvec``)
        (see :meth:`board_corners_px`) in front of a plain wall, through this camera's lens,
        lighting and noise: (H, W) uint8."""
        _, tex, ppc = self._board_texture()
        rot, _ = cv2.Rodrigues(np.asarray(rvec, np.float64))
        tv = np.asarray(tvec, np.float64).reshape(3)
        # texture px -> board cm -> camera -> canvas px (supersampled 2x)
        a = np.array([[1 / ppc, 0, 0.5 / ppc], [0, 1 / ppc, 0.5 / ppc], [0, 0, 1]])
        hmg = self.canvas_K @ np.column_stack([rot[:, 0], rot[:, 1], tv]) @ a
        s = 2
        cw, ch = self.canvas_size
        big = np.full((ch * s, cw * s), 120.0, np.float32)
        cv2.warpPerspective(tex.astype(np.float32), _supersample(s) @ hmg, (cw * s, ch * s),
                            dst=big, flags=cv2.INTER_AREA | cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_TRANSPARENT)
        canvas = cv2.resize(big, (cw, ch), interpolation=cv2.INTER_AREA)
        img = self._blur(self._lens(canvas) * self._gain)
        return self._finish(np.rint(img).astype(np.int16), t, False)

    def charuco_views(self, n: int = 20, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
        """``n`` poses (rvec, tvec) of the board as a user would hold it for calibration:
        spread over the whole image (corners included, where distortion is largest), 45-90 cm
        from the camera, tilted 10-40 degrees in varying directions."""
        b = self.testbed.charuco
        bw, bh = b.squares[0] * b.square_size, b.squares[1] * b.square_size
        rng = np.random.default_rng(seed)
        w, h = self.size
        cols = max(2, round(math.sqrt(n * w / h)))
        rows = max(2, math.ceil(n / cols))
        cells = [(i, j) for j in range(rows) for i in range(cols)]
        rng.shuffle(cells)
        out = []
        for k in range(n):
            i, j = cells[k % len(cells)]
            u = (0.1 + 0.8 * (i + rng.uniform(0.3, 0.7)) / cols) * w
            vv = (0.1 + 0.8 * (j + rng.uniform(0.3, 0.7)) / rows) * h
            z = rng.uniform(45.0, 90.0)
            ray = np.linalg.inv(self.K) @ np.array([u, vv, 1.0])
            centre = ray / ray[2] * z
            tilt = math.radians(rng.uniform(10.0, 40.0))
            phi = rng.uniform(0, 2 * math.pi)
            axis = np.array([math.cos(phi), math.sin(phi), 0.0]) * tilt
            spin = np.array([0.0, 0.0, rng.uniform(-0.3, 0.3)])
            rot, _ = cv2.Rodrigues(axis)
            rz, _ = cv2.Rodrigues(spin)
            r = rot @ rz
            tv = centre - r @ np.array([bw / 2, bh / 2, 0.0])
            rv, _ = cv2.Rodrigues(r)
            out.append((rv.reshape(3), tv))
        return out


def make_camera(floor_toml: str | Path, testbed_toml: str | Path = DEFAULT_TESTBED,
                model: CameraModel | None = None, seed: int = 0) -> Camera:
    """A camera over the floor described by ``floor_toml`` (image + placement)."""
    return Camera(load_floor(floor_toml), load_testbed(testbed_toml), model, seed)
