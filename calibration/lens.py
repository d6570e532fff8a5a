"""Camera (lens) calibration with a ChArUco board: print it, collect views, fit, ``camera.toml``.

- :func:`write_board`: the board of ``testbed.toml`` [charuco] at true size, as a PNG whose
  metadata carries its DPI and as a PDF (print either at 100 %).
- :func:`collect_views`: reads a live camera, keeps views in which the board is held still
  (sharp: its corners moved < ``still_px`` since the previous frame) and that add to the
  image's coverage (an 8 x 6 grid of cells) or show the board at another place or size.
- :func:`fit_views`: OpenCV's ChArUco calibration: ``cv2.aruco.CharucoDetector`` finds the
  inner corners, ``CharucoBoard.matchImagePoints`` pairs them with the board's 3-D points,
  ``cv2.calibrateCameraExtended`` fits K and (k1, k2, p1, p2[, k3]) and gives each view's
  reprojection RMS; views with too few corners or an error far above the others are rejected
  (with the reason) and the fit repeated.
- :func:`save_camera_toml`: the file ``groundstation run --camera-calibration`` reads
  (format 1: ``resolution``, ``camera_matrix``, ``dist_coeffs``; see docs/calibration.md).

The calibration package may not import the ground station: the format is written here and
read there, and both are tested against each other.
"""

from __future__ import annotations

import math
import sys
import time
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import tomli_w

from calibration.atomic import write_text_atomic
from calibration.camera import FrameGrabber, load_lens
from calibration.errors import CalibrationError

__all__ = ["BoardDetector", "BoardSpec", "BoardView", "FitResult", "ViewReport", "camera_toml",
           "collect_views", "coverage_cells", "coverage_map", "fit_views", "load_board",
           "load_lens", "save_camera_toml", "view_files", "write_board"]

DEFAULT_TESTBED = Path(__file__).resolve().parents[1] / "config" / "testbed.toml"
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
MIN_CORNERS = 12
COVERAGE_GRID = (8, 6)


@dataclass(frozen=True)
class BoardSpec:
    """testbed.toml [charuco]: squares (columns, rows), square and marker side (cm)."""

    squares: tuple[int, int] = (9, 6)
    square_size: float = 4.0
    marker_size: float = 3.0
    dictionary: str = "DICT_5X5_100"

    def board(self) -> Any:
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard(self.squares, self.square_size, self.marker_size, d)

    @property
    def size_cm(self) -> tuple[float, float]:
        return self.squares[0] * self.square_size, self.squares[1] * self.square_size


def load_board(path: str | Path = DEFAULT_TESTBED) -> BoardSpec:
    """The [charuco] table of ``testbed.toml`` (defaults when it is absent)."""
    p = str(path)
    try:
        doc = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise CalibrationError(f"cannot read: {exc.strerror or exc}", path=p) from None
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise CalibrationError(f"invalid TOML: {exc}", path=p) from None
    t = doc.get("charuco", {})
    try:
        sq = t.get("squares", [9, 6])
        spec = BoardSpec((int(sq[0]), int(sq[1])), float(t.get("square_size", 4.0)),
                         float(t.get("marker_size", 3.0)), str(t.get("dictionary",
                                                                     "DICT_5X5_100")))
    except (TypeError, ValueError, IndexError, KeyError):
        raise CalibrationError("expected squares = [C, R], square_size, marker_size", path=p,
                               field="charuco") from None
    if not hasattr(cv2.aruco, spec.dictionary):
        raise CalibrationError("unknown ArUco dictionary", path=p, field="charuco.dictionary")
    if min(spec.squares) < 2 or not 0 < spec.marker_size < spec.square_size:
        raise CalibrationError("need >= 2 x 2 squares and 0 < marker_size < square_size",
                               path=p, field="charuco")
    return spec


# ------------------------------------------------------------------------------- board
def board_image(spec: BoardSpec, dpi: float, margin_cm: float = 1.5) -> np.ndarray:
    """The board at ``dpi`` with a white margin and a caption below: (H, W) uint8."""
    ppc = dpi / 2.54
    w_cm, h_cm = spec.size_cm
    bw, bh = round(w_cm * ppc), round(h_cm * ppc)
    img = spec.board().generateImage((bw, bh), marginSize=0, borderBits=1)
    m = round(margin_cm * ppc)
    out = cv2.copyMakeBorder(img, m, m + round(1.0 * ppc), m, m, cv2.BORDER_CONSTANT, value=255)
    text = (f"ChArUco {spec.squares[0]}x{spec.squares[1]} {spec.dictionary}  square "
            f"{spec.square_size * 10:g} mm  marker {spec.marker_size * 10:g} mm  print at 100 %")
    scale = 0.35 * ppc / 12.0
    cv2.putText(out, text, (m, m + bh + round(0.9 * ppc)), cv2.FONT_HERSHEY_SIMPLEX, scale, 0,
                max(1, round(scale * 1.5)), cv2.LINE_AA)
    return out


def write_board(out: str | Path, spec: BoardSpec, dpi: float = 300.0) -> tuple[Path, Path]:
    """``out`` (PNG with its DPI in the pHYs chunk) and the same name with ``.pdf``, both at
    true size. Returns the two paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not dpi > 0:
        raise CalibrationError(f"--dpi {dpi}: must be > 0")
    png = Path(out)
    pdf = png.with_suffix(".pdf")
    img = board_image(spec, dpi)
    plt.imsave(png, img, cmap="gray", vmin=0, vmax=255, dpi=dpi)
    h, w = img.shape
    fig = plt.figure(figsize=(w / dpi, h / dpi), dpi=dpi)
    ax = fig.add_axes((0.0, 0.0, 1.0, 1.0))
    ax.imshow(img, cmap="gray", vmin=0, vmax=255, interpolation="nearest")
    ax.set_axis_off()
    fig.savefig(pdf, dpi=dpi)
    plt.close(fig)
    return png, pdf


# ----------------------------------------------------------------------------- detection
@dataclass(frozen=True)
class BoardView:
    """The board's inner corners found in one image: ``corners`` (N, 2) px, ``ids`` (N,)."""

    corners: np.ndarray
    ids: np.ndarray
    size: tuple[int, int]        # image width, height

    @property
    def n(self) -> int:
        return len(self.ids)


class BoardDetector:
    """``cv2.aruco.CharucoDetector`` for one board."""

    def __init__(self, spec: BoardSpec) -> None:
        self.spec = spec
        self.board = spec.board()
        params = cv2.aruco.CharucoParameters()
        det = cv2.aruco.DetectorParameters()
        det.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE
        self.detector = cv2.aruco.CharucoDetector(self.board, params, det)

    def detect(self, image: np.ndarray) -> BoardView:
        gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        corners, ids, _, _ = self.detector.detectBoard(gray)
        h, w = gray.shape[:2]
        if ids is None or corners is None or len(ids) == 0:
            return BoardView(np.zeros((0, 2)), np.zeros(0, np.int32), (w, h))
        return BoardView(np.asarray(corners, np.float64).reshape(-1, 2),
                         np.asarray(ids, np.int32).ravel(), (w, h))


def coverage_cells(view: BoardView, grid: tuple[int, int] = COVERAGE_GRID) -> set[int]:
    """The cells of a ``grid`` (columns, rows) over the image that the view's corners touch."""
    w, h = view.size
    if view.n == 0:
        return set()
    cx = np.clip((view.corners[:, 0] / w * grid[0]).astype(int), 0, grid[0] - 1)
    cy = np.clip((view.corners[:, 1] / h * grid[1]).astype(int), 0, grid[1] - 1)
    return set((cy * grid[0] + cx).tolist())


def coverage_map(cells: set[int], grid: tuple[int, int] = COVERAGE_GRID) -> str:
    """The grid as text rows: ``#`` covered, ``.`` not yet."""
    return "\n".join("".join("#" if r * grid[0] + c in cells else "." for c in range(grid[0]))
                     for r in range(grid[1]))


# ----------------------------------------------------------------------------------- fit
@dataclass
class ViewReport:
    name: str
    corners: int = 0
    error_px: float | None = None
    used: bool = False
    reason: str = ""

    def as_dict(self) -> dict[str, Any]:
        return {"view": self.name, "corners": self.corners, "error_px": self.error_px,
                "used": self.used, "reason": self.reason}


@dataclass
class FitResult:
    camera_matrix: np.ndarray
    dist_coeffs: np.ndarray
    resolution: tuple[int, int]
    rms_px: float
    views: list[ViewReport] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return {"rms_px": self.rms_px, "resolution": list(self.resolution),
                "camera_matrix": self.camera_matrix.tolist(),
                "dist_coeffs": self.dist_coeffs.ravel().tolist(),
                "views_used": sum(v.used for v in self.views),
                "views": [v.as_dict() for v in self.views]}


def view_files(paths: Sequence[str | Path]) -> list[Path]:
    """Image files named or inside the folders named (sorted within each folder)."""
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            out += sorted(q for q in p.iterdir() if q.suffix.lower() in IMAGE_SUFFIXES)
        elif p.exists():
            out.append(p)
        else:
            raise CalibrationError("no such file or folder", path=p)
    if not out:
        raise CalibrationError("no images (" + ", ".join(IMAGE_SUFFIXES) + ") in "
                               + ", ".join(map(str, paths)))
    return out


def fit_views(images: Sequence[tuple[str, np.ndarray | None]], spec: BoardSpec, *,
              k3: bool = False, max_view_error_px: float = 1.0,
              outlier_factor: float = 3.0) -> FitResult:
    """Calibrate from named images ``(name, image)`` of the board.

    Rejected views: no board, fewer than :data:`MIN_CORNERS` corners, another resolution
    than the first readable view, a reprojection RMS above ``max(outlier_factor * median,
    max_view_error_px)`` (fit repeated without them). ``k3``: fit the sixth-order radial term
    too (default: fixed at 0, steadier with few views). Raises CalibrationError when fewer
    than 4 views remain."""
    det = BoardDetector(spec)
    reports: list[ViewReport] = []
    data: list[tuple[ViewReport, np.ndarray, np.ndarray]] = []
    size: tuple[int, int] | None = None
    for name, img in images:
        rep = ViewReport(name)
        reports.append(rep)
        if img is None:
            rep.reason = "unreadable image"
            continue
        v = det.detect(img)
        rep.corners = v.n
        if size is None and v.n >= MIN_CORNERS:
            size = v.size
        if v.n == 0:
            rep.reason = "board not found"
        elif v.n < MIN_CORNERS:
            rep.reason = f"only {v.n} corners (need {MIN_CORNERS})"
        elif v.size != size:
            rep.reason = f"{v.size[0]}x{v.size[1]} image, the others are {size}"
        else:
            obj, imgp = det.board.matchImagePoints(v.corners.reshape(-1, 1, 2).astype(
                np.float32), v.ids.reshape(-1, 1))
            data.append((rep, np.asarray(obj, np.float32).reshape(-1, 1, 3),
                         np.asarray(imgp, np.float32).reshape(-1, 1, 2)))
    flags = 0 if k3 else cv2.CALIB_FIX_K3
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    while True:
        if len(data) < 4 or size is None:
            raise CalibrationError(f"only {len(data)} usable views (need 4): "
                                   + "; ".join(f"{r.name}: {r.reason}" for r in reports
                                               if r.reason) if reports else "no views")
        k0, d0 = np.eye(3), np.zeros(5)
        rms, K, D, _, _, _, _, per_view = cv2.calibrateCameraExtended(
            [d[1] for d in data], [d[2] for d in data], size, k0, d0, flags=flags,
            criteria=crit)
        errs = np.asarray(per_view, np.float64).ravel()
        limit = max(outlier_factor * float(np.median(errs)), max_view_error_px)
        bad = [i for i, e in enumerate(errs) if e > limit]
        for (rep, _, _), e in zip(data, errs, strict=True):
            rep.error_px = float(e)
        if not bad:
            break
        worst = max(bad, key=lambda i: errs[i])
        rep = data[worst][0]
        rep.reason = f"reprojection RMS {errs[worst]:.2f} px > {limit:.2f} px"
        rep.used = False
        del data[worst]
    for rep, _, _ in data:
        rep.used = True
    return FitResult(np.asarray(K, np.float64), np.asarray(D, np.float64).ravel(), size,
                     float(rms), reports)


def camera_toml(fit: FitResult, meta: dict[str, Any] | None = None) -> str:
    """The ``camera.toml`` text (format 1)."""
    doc: dict[str, Any] = {
        "format": 1,
        "resolution": [int(fit.resolution[0]), int(fit.resolution[1])],
        "camera_matrix": [[float(v) for v in row] for row in fit.camera_matrix],
        "dist_coeffs": [float(v) for v in fit.dist_coeffs],
        "rms_px": float(fit.rms_px),
        "views": int(sum(v.used for v in fit.views)),
    }
    doc.update(meta or {})
    head = ("# Camera calibration (calibrate camera fit): OpenCV's pinhole model for images of\n"
            "# `resolution`; dist_coeffs = [k1, k2, p1, p2, k3]. Read by groundstation run\n"
            "# --camera-calibration and calibrate collect --camera-calibration.\n")
    return head + tomli_w.dumps(doc)


def save_camera_toml(path: str | Path, fit: FitResult, meta: dict[str, Any] | None = None
                     ) -> None:
    write_text_atomic(path, camera_toml(fit, meta))


# ------------------------------------------------------------------------------- collect
def collect_views(camera: str, spec: BoardSpec, out: str | Path, *, views: int = 20,
                  timeout_s: float = 300.0, still_px: float = 0.5,
                  stderr: Any = sys.stderr) -> list[Path]:
    """Read the live ``camera`` (any ``cv2.VideoCapture`` URL or device) and save up to
    ``views`` good views into the folder ``out`` as PNG; prints ``VIEW``/``SKIP`` lines and
    the coverage grid to ``stderr``. A frame is a candidate when the board shows at least
    :data:`MIN_CORNERS` corners and the same corners moved less than ``still_px`` (median)
    since the previous frame; it is kept when it covers a cell no kept view covers, or its
    centre is 8 % of the image width from every kept one's, or its size differs by 25 %."""
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    det = BoardDetector(spec)
    grab = FrameGrabber(camera)
    grab.start()
    kept: list[tuple[np.ndarray, float]] = []      # (centre, size) of each kept view
    cells: set[int] = set()
    paths: list[Path] = []
    prev: BoardView | None = None
    last = 0
    n_grid = COVERAGE_GRID[0] * COVERAGE_GRID[1]
    deadline = time.monotonic() + timeout_s
    try:
        while len(paths) < views:
            left = deadline - time.monotonic()
            if left <= 0:
                break
            fr = grab.next_frame(last, min(left, 2.0))
            if fr is None:
                if grab.error:
                    raise CalibrationError(grab.error)
                continue
            last, _, img = fr
            v = det.detect(img)
            if v.n < MIN_CORNERS:
                prev = None
                continue
            still = math.inf
            if prev is not None:
                common, ia, ib = np.intersect1d(prev.ids, v.ids, return_indices=True)
                if len(common) >= MIN_CORNERS:
                    still = float(np.median(np.hypot(*(prev.corners[ia] - v.corners[ib]).T)))
            prev = v
            if still > still_px:
                continue
            c = v.corners.mean(axis=0)
            sz = float(np.sqrt(np.prod(v.corners.max(axis=0) - v.corners.min(axis=0))))
            new = coverage_cells(v) - cells
            far = all(np.hypot(*(c - kc)) > 0.08 * v.size[0] or not 0.8 < sz / ks < 1.25
                      for kc, ks in kept)
            if not new and not far:
                continue
            path = folder / f"view{len(paths):03d}.png"
            cv2.imwrite(str(path), img)
            paths.append(path)
            kept.append((c, sz))
            cells |= coverage_cells(v)
            stderr.write(f"VIEW {len(paths)}/{views} corners={v.n} still={still:.2f}px "
                         f"coverage={len(cells)}/{n_grid}\n")
            stderr.flush()
    finally:
        grab.close()
    stderr.write(f"COVERAGE {len(cells)}/{n_grid} cells, {len(paths)} views in {folder}\n"
                 + coverage_map(cells) + "\n")
    if len(paths) < 4:
        raise CalibrationError(f"only {len(paths)} views within {timeout_s:g} s (need 4): "
                               "hold the board still, in different places", path=folder)
    return paths
