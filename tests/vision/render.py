"""A small pinhole-camera renderer of the testbed for the tracker's tests.

Independent of the tracker's geometry: a 3D camera (centre, rotation, intrinsics, optional
lens distortion) projects the marker squares, drawn with ``cv2.aruco.generateImageMarker``
and warped into the frame. Lengths cm, floor frame, z up.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from groundstation.vision.testbed import Testbed

MARKER_PX = 240  # pixels of the marker template per side (with one-module white border)


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=np.float64)


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=np.float64)


@dataclass(frozen=True)
class Camera:
    """World -> camera rotation R (3, 3), centre C (3,), intrinsics K, distortion D."""

    R: np.ndarray
    C: np.ndarray
    K: np.ndarray
    D: np.ndarray
    size: tuple[int, int]  # width, height

    def project(self, pts3: np.ndarray) -> np.ndarray:
        rvec, _ = cv2.Rodrigues(self.R)
        tvec = -self.R @ self.C
        img, _ = cv2.projectPoints(np.asarray(pts3, dtype=np.float64).reshape(-1, 1, 3),
                                   rvec, tvec, self.K, self.D)
        return np.asarray(img).reshape(-1, 2)


def overhead_camera(testbed: Testbed, *, tilt_deg: tuple[float, float] = (0.0, 0.0),
                    focal: float = 760.0, dist: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
                    ) -> Camera:
    """A camera at the testbed's measured height above its nadir, looking down (image +x =
    floor +x, image +y = floor -y), tilted by small angles about its own axes."""
    cam = testbed.camera
    w, h = cam.resolution
    # base: camera z axis points down (-z world), camera x = world x, camera y = world -y
    R0 = np.array([[1, 0, 0], [0, -1, 0], [0, 0, -1]], dtype=np.float64)
    R = rot_x(math.radians(tilt_deg[0])) @ rot_y(math.radians(tilt_deg[1])) @ R0
    C = np.array([cam.nadir[0], cam.nadir[1], cam.height])
    K = np.array([[focal, 0, w / 2 - 0.5 + 3.0], [0, focal, h / 2 - 0.5 - 2.0], [0, 0, 1]])
    return Camera(R=R, C=C, K=K, D=np.asarray(dist, dtype=np.float64), size=(w, h))


def marker_template(testbed: Testbed, marker_id: int) -> np.ndarray:
    d = cv2.aruco.getPredefinedDictionary(testbed.aruco_dictionary_id)
    inner = MARKER_PX * 6 // 8  # DICT_4X4: 4 data modules + a black border module each side
    img = cv2.aruco.generateImageMarker(d, marker_id, inner, borderBits=1)
    pad = (MARKER_PX - inner) // 2
    return cv2.copyMakeBorder(img, pad, MARKER_PX - inner - pad, pad, MARKER_PX - inner - pad,
                              cv2.BORDER_CONSTANT, value=255)


def _paste(frame: np.ndarray, template: np.ndarray, dst_quad: np.ndarray) -> None:
    """Warp ``template`` (square) so that its corners land on ``dst_quad`` (4, 2) px."""
    n = template.shape[0]
    side = float(np.mean(np.linalg.norm(np.roll(dst_quad, -1, axis=0) - dst_quad, axis=1)))
    sigma = 0.5 * n / max(side, 1.0)  # anti-aliasing: about half an output pixel
    if sigma > 0.5:
        template = cv2.GaussianBlur(template, (0, 0), sigma)
    src = np.array([[0, 0], [n, 0], [n, n], [0, n]], dtype=np.float32) - 0.5
    h, w = frame.shape
    x0 = int(max(0, np.floor(dst_quad[:, 0].min()) - 2))
    y0 = int(max(0, np.floor(dst_quad[:, 1].min()) - 2))
    x1 = int(min(w, np.ceil(dst_quad[:, 0].max()) + 3))
    y1 = int(min(h, np.ceil(dst_quad[:, 1].max()) + 3))
    if x1 <= x0 or y1 <= y0:
        return
    local = (dst_quad - np.array([x0, y0])).astype(np.float32)
    M = cv2.getPerspectiveTransform(src, local)
    size = (x1 - x0, y1 - y0)
    warped = cv2.warpPerspective(template, M, size, flags=cv2.INTER_LINEAR,
                                 borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    mask = cv2.warpPerspective(np.full_like(template, 255), M, size, flags=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    a = mask.astype(np.float32) / 255.0
    roi = frame[y0:y1, x0:x1]
    roi[:] = np.clip(roi * (1 - a) + warped * a, 0, 255).astype(np.uint8)


def _marker_quad_3d(center: tuple[float, float], size: float, theta: float, z: float
                    ) -> np.ndarray:
    """3D corners of a marker's template square (black square + one-module quiet zone), in
    template order (top-left, top-right, bottom-right, bottom-left as seen with +y up)."""
    half = size * 8.0 / 6.0 / 2.0  # template = black square (6 modules) + 1 module each side
    local = np.array([[-half, half], [half, half], [half, -half], [-half, -half]])
    c, s = math.cos(theta), math.sin(theta)
    pts = local @ np.array([[c, -s], [s, c]]).T + np.asarray(center)
    return np.column_stack([pts, np.full(4, z)])


def render(testbed: Testbed, camera: Camera, pose: tuple[float, float, float] | None, *,
           background: int = 160, noise: float = 0.0, blur: float = 0.0,
           rng: np.random.Generator | None = None, hide_corners: tuple[int, ...] = (),
           extra_tags: tuple[tuple[float, float, float], ...] = ()) -> np.ndarray:
    """A gray frame of the corner markers and (if ``pose`` = (x, y, theta rad)) the roof tag.

    Each marker is warped through the projection of its 3D corners (exact for an
    undistorted camera; with distortion, the quad corners are distorted and the warp is
    locally projective, good to a small fraction of a pixel over a marker)."""
    w, h = camera.size
    frame: np.ndarray = np.full((h, w), background, dtype=np.uint8)
    for m in testbed.corner_markers:
        if m.id in hide_corners:
            continue
        quad = camera.project(_marker_quad_3d(m.center, m.size, 0.0, 0.0))
        _paste(frame, marker_template(testbed, m.id), quad)
    tag = testbed.roof_tag
    for p in ((pose,) if pose is not None else ()) + tuple(extra_tags):
        quad = camera.project(_marker_quad_3d((p[0], p[1]), tag.size, p[2], tag.height))
        _paste(frame, marker_template(testbed, tag.id), quad)
    if blur > 0:
        frame = cv2.GaussianBlur(frame, (0, 0), blur)
    if noise > 0:
        rng = rng or np.random.default_rng(0)
        frame = np.clip(frame + rng.normal(0, noise, frame.shape), 0, 255).astype(np.uint8)
    return frame
