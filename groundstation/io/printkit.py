"""The print kit: everything to print for a testbed, at true scale.

``groundstation arena render`` writes ``floor.png`` with its resolution in the PNG's ``pHYs``
chunk (pixels per metre), so that "print at 100 %" gives the floor's true size; with
``--print-kit DIR`` it also writes, into ``DIR``:

- ``floor.pdf``: one page the size of the floor (140 x 140 cm for the paper-like arena), the
  image placed pixel for pixel (no resampling), for a plotter or a print shop;
- ``floor-a4.pdf``, ``floor-a3.pdf``, ``floor-letter.pdf``: the floor tiled on portrait pages
  a desktop printer can print: a ``margin`` left blank on every side (printers cannot print to
  the edge), neighbouring tiles sharing ``overlap`` cm of the floor, a registration cross in
  the middle of every shared strip (the same floor point on both tiles: lay one over the
  other until the crosses coincide) and a label on each page (row, column, the floor window
  it covers, "print at 100 %");
- ``marker-<id>.png`` / ``markers.pdf``: the four corner markers at their ``size`` in
  ``testbed.toml`` with a white quiet zone, one per page, with the floor coordinates where
  their centre goes; ``roof-tag.png`` / ``roof-tag.pdf`` the car's roof tag likewise;
- ``strip.png`` / ``strip.toml`` / ``strip.pdf`` / ``strip-a4.pdf`` ...: the calibration strip
  (``calibrate strip``'s sheet) at the floor's resolution, tiled the same way;
- ``kit.toml``: the manifest: every file, its pages and the floor window (cm) of each page.

PNG files carry ``pHYs`` (:func:`png_set_dpi`, :func:`png_dpi`); PDF pages are drawn by
matplotlib's PDF backend with the images embedded unsampled (``interpolation="none"``), so a
page's ``MediaBox`` is the paper in points (1/72 in) and each image's placement matrix is its
true size. Lengths are in cm, the floor frame's origin at its lower-left corner, +y up.
"""

from __future__ import annotations

import math
import struct
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "PAPERS",
    "KitSettings",
    "Page",
    "Tile",
    "png_dpi",
    "png_set_dpi",
    "tile_layout",
    "write_png",
    "write_print_kit",
]

#: Portrait paper sizes, (width, height) cm.
PAPERS: dict[str, tuple[float, float]] = {
    "a4": (21.0, 29.7),
    "a3": (29.7, 42.0),
    "letter": (21.59, 27.94),
}

CM_PER_INCH = 2.54
PT_PER_CM = 72.0 / CM_PER_INCH


@dataclass(frozen=True)
class KitSettings:
    """How the kit is laid out.

    Attributes:
        papers: paper names of :data:`PAPERS` to tile for.
        margin: blank border on every side of a page, cm.
        overlap: floor shared by neighbouring tiles, cm.
        cross: registration cross arm length, cm.
    """

    papers: tuple[str, ...] = ("a4", "a3", "letter")
    margin: float = 1.0
    overlap: float = 1.5
    cross: float = 0.6


@dataclass(frozen=True)
class Tile:
    """One page of a tiled sheet.

    Attributes:
        row, col: position in the grid (row 0 at the top of the sheet, col 0 at its left).
        window: (x0, y0, x1, y1) sheet cm printed on this page (pixel-aligned).
        crosses: registration crosses on this page, sheet cm, shape (k, 2).
    """

    row: int
    col: int
    window: tuple[float, float, float, float]
    crosses: tuple[tuple[float, float], ...]


@dataclass
class Page:
    """A PDF page: ``size`` (w, h) cm; ``images``: (array uint8 (rows, cols), extent
    (x0, x1, y0, y1) page cm); ``lines``: polylines in page cm; ``texts``: (x, y, text,
    size pt)."""

    size: tuple[float, float]
    images: list[tuple[np.ndarray, tuple[float, float, float, float]]] = field(
        default_factory=list)
    lines: list[np.ndarray] = field(default_factory=list)
    texts: list[tuple[float, float, str, float]] = field(default_factory=list)


# ------------------------------------------------------------------------------- PNG pHYs

def png_set_dpi(data: bytes, px_per_cm: float) -> bytes:
    """``data`` (a PNG file's bytes) with a ``pHYs`` chunk saying ``px_per_cm`` (stored as
    pixels per metre, unit 1), replacing any it had; inserted right after ``IHDR``."""
    sig = b"\x89PNG\r\n\x1a\n"
    if not data.startswith(sig):
        raise ValueError("not a PNG file")
    ppm = round(px_per_cm * 100.0)
    body = b"pHYs" + struct.pack(">IIB", ppm, ppm, 1)
    phys = struct.pack(">I", 9) + body + struct.pack(">I", zlib.crc32(body) & 0xFFFFFFFF)
    out = [sig]
    pos = len(sig)
    while pos < len(data):
        (n,) = struct.unpack(">I", data[pos:pos + 4])
        kind = data[pos + 4:pos + 8]
        chunk = data[pos:pos + 12 + n]
        pos += 12 + n
        if kind == b"pHYs":
            continue
        out.append(chunk)
        if kind == b"IHDR":
            out.append(phys)
    return b"".join(out)


def png_dpi(path: str | Path) -> tuple[float, float] | None:
    """The resolution in ``path``'s ``pHYs`` chunk, (x, y) pixels per cm; None without one
    (or with unit 0, an aspect ratio only)."""
    data = Path(path).read_bytes()
    pos = 8
    while pos + 8 <= len(data):
        (n,) = struct.unpack(">I", data[pos:pos + 4])
        kind = data[pos + 4:pos + 8]
        if kind == b"pHYs" and n == 9:
            x, y, unit = struct.unpack(">IIB", data[pos + 8:pos + 17])
            return (x / 100.0, y / 100.0) if unit == 1 else None
        if kind == b"IDAT":
            return None
        pos += 12 + n
    return None


def write_png(path: str | Path, image: np.ndarray, px_per_cm: float) -> None:
    """Write ``image`` (uint8, (rows, cols) gray or (rows, cols, 3) BGR) as a PNG that says
    ``px_per_cm``; atomic (a temporary file renamed)."""
    import cv2

    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise OSError(f"cannot encode {path}")
    _write_atomic(Path(path), png_set_dpi(buf.tobytes(), px_per_cm))


def stamp_png(path: str | Path, px_per_cm: float) -> None:
    """Add (or replace) the ``pHYs`` chunk of the PNG file at ``path``, atomically."""
    p = Path(path)
    _write_atomic(p, png_set_dpi(p.read_bytes(), px_per_cm))


def _write_atomic(path: Path, data: bytes) -> None:
    import os
    import tempfile

    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


# ------------------------------------------------------------------------------- tiling

def tile_layout(sheet: tuple[float, float], paper: tuple[float, float], px_per_cm: float,
                settings: KitSettings = KitSettings()) -> list[Tile]:
    """Cut a ``sheet`` (w, h cm) into tiles for ``paper`` (w, h cm): each page prints
    ``paper - 2 margin`` of the sheet, neighbours share ``overlap`` cm, windows start on
    whole pixels of a ``px_per_cm`` image. Row 0 is the top of the sheet. A registration
    cross sits in the middle of every strip two tiles share, at each crossing of such
    strips' centre lines with the tile (all crosses at the same sheet points on every tile
    that shows them)."""
    W, H = sheet
    cw = paper[0] - 2 * settings.margin
    ch = paper[1] - 2 * settings.margin
    if cw <= settings.overlap or ch <= settings.overlap:
        raise ValueError("the margins and the overlap leave no room on the paper")

    def cuts(length: float, content: float) -> list[tuple[float, float]]:
        step = content - settings.overlap
        n = max(1, math.ceil((length - settings.overlap) / step - 1e-9))
        out = []
        for i in range(n):
            a = math.floor(i * step * px_per_cm) / px_per_cm
            b = min(length, math.floor((i * step + content) * px_per_cm) / px_per_cm)
            out.append((a, b))
        return out

    xs = cuts(W, cw)
    ys_from_top = cuts(H, ch)
    # cross lines: the middles of the shared strips (+ the sheet's own edges' insides)
    xl = [(xs[i + 1][0] + xs[i][1]) / 2 for i in range(len(xs) - 1)]
    yl_top = [(ys_from_top[i + 1][0] + ys_from_top[i][1]) / 2
              for i in range(len(ys_from_top) - 1)]
    xl_all = [settings.overlap / 2, *xl, W - settings.overlap / 2]
    yl_all = [H - settings.overlap / 2, *[H - v for v in yl_top], settings.overlap / 2]
    tiles = []
    for r, (t0, t1) in enumerate(ys_from_top):
        y0, y1 = H - t1, H - t0
        for c, (x0, x1) in enumerate(xs):
            crosses = tuple((cx, cy) for cx in xl_all for cy in yl_all
                            if x0 + 0.5 * settings.cross <= cx <= x1 - 0.5 * settings.cross
                            and y0 + 0.5 * settings.cross <= cy <= y1 - 0.5 * settings.cross
                            and (cx in xl or cy in yl_all[1:-1]))
            tiles.append(Tile(r, c, (x0, y0, x1, y1), crosses))
    return tiles


def _cross(x: float, y: float, arm: float) -> list[np.ndarray]:
    return [np.array([[x - arm, y], [x + arm, y]]), np.array([[x, y - arm], [x, y + arm]])]


def tiled_pages(name: str, image: np.ndarray, sheet: tuple[float, float], px_per_cm: float,
                paper_name: str, settings: KitSettings = KitSettings()
                ) -> tuple[list[Page], list[Tile]]:
    """The pages of ``image`` (uint8 (rows, cols), row 0 = the sheet's top, covering
    ``sheet`` cm at ``px_per_cm``) tiled on ``paper_name``."""
    paper = PAPERS[paper_name]
    tiles = tile_layout(sheet, paper, px_per_cm, settings)
    H = sheet[1]
    m = settings.margin
    ncols = max(t.col for t in tiles) + 1
    nrows = max(t.row for t in tiles) + 1
    pages = []
    for k, t in enumerate(tiles):
        x0, y0, x1, y1 = t.window
        c0, c1 = round(x0 * px_per_cm), round(x1 * px_per_cm)
        r0, r1 = round((H - y1) * px_per_cm), round((H - y0) * px_per_cm)
        crop = image[r0:r1, c0:c1]
        page = Page(size=paper)
        # page cm of sheet point (x, y): the window's top-left at (m, paper_h - m)
        def to_page(x: float, y: float, x0: float = x0, y1: float = y1) -> tuple[float, float]:
            return m + (x - x0), paper[1] - m - (y1 - y)
        px0, py1 = to_page(x0, y1)
        page.images.append((crop, (px0, px0 + crop.shape[1] / px_per_cm,
                                   py1 - crop.shape[0] / px_per_cm, py1)))
        for cx, cy in t.crosses:
            page.lines.extend(_cross(*to_page(cx, cy), settings.cross))
        page.texts.append((m, paper[1] - 0.7 * m,
                           f"{name}  {paper_name.upper()} page {k + 1}/{len(tiles)}: row "
                           f"{t.row + 1}/{nrows} (from the top), column {t.col + 1}/{ncols}",
                           7.0))
        page.texts.append((m, 0.35 * m,
                           f"floor x {x0:.2f}-{x1:.2f} cm, y {y0:.2f}-{y1:.2f} cm; overlap "
                           f"{settings.overlap:g} cm, align the crosses; print at 100 % "
                           f"(no fit to page)", 6.0))
        pages.append(page)
    return pages, tiles


def write_pdf(path: str | Path, pages: Sequence[Page], title: str) -> None:
    """Write ``pages`` as one PDF; each page's MediaBox is its size, images embedded
    unsampled at their extent."""
    from matplotlib.backends.backend_pdf import PdfPages
    from matplotlib.figure import Figure

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.tmp")
    with PdfPages(tmp, metadata={"Title": title, "Creator": "groundstation arena render"}) \
            as pdf:
        for page in pages:
            w, h = page.size
            fig = Figure(figsize=(w / CM_PER_INCH, h / CM_PER_INCH))
            ax = fig.add_axes((0.0, 0.0, 1.0, 1.0))
            ax.set_axis_off()
            ax.set_xlim(0.0, w)
            ax.set_ylim(0.0, h)
            for img, extent in page.images:
                ax.imshow(img, cmap="gray", vmin=0, vmax=255, interpolation="none",
                          extent=extent, origin="upper", aspect="auto")
            for line in page.lines:
                ax.plot(line[:, 0], line[:, 1], color="#d01010", lw=0.4)
            for x, y, text, size in page.texts:
                ax.text(x, y, text, fontsize=size, va="center", ha="left")
            pdf.savefig(fig)
    tmp.replace(p)


# ------------------------------------------------------------------------------- markers

def _marker_modules(dictionary_id: int, marker_id: int) -> np.ndarray:
    """The marker's cells, one pixel each, black border included: uint8 (n, n)."""
    import cv2

    d = cv2.aruco.getPredefinedDictionary(dictionary_id)
    n = d.markerSize + 2
    return np.asarray(cv2.aruco.generateImageMarker(d, marker_id, n), dtype=np.uint8)


def marker_page(dictionary_id: int, marker_id: int, size: float, label: str,
                paper: tuple[float, float] = PAPERS["a4"]) -> tuple[Page, np.ndarray, float]:
    """A page with the marker (black square side ``size`` cm) in its middle, a one-module
    white quiet zone, cut marks at the quiet zone's corners, centre ticks outside it and
    ``label``; also the marker with its quiet zone as an image and that image's px/cm."""
    cells = _marker_modules(dictionary_id, marker_id)
    n = cells.shape[0]
    module = size / n
    quiet = np.full((n + 2, n + 2), 255, dtype=np.uint8)
    quiet[1:-1, 1:-1] = cells
    w, h = paper
    cx, cy = w / 2, h / 2
    page = Page(size=paper)
    half = size / 2 + module
    page.images.append((quiet, (cx - half, cx + half, cy - half, cy + half)))
    tick = 1.0
    for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
        x, y = cx + sx * half, cy + sy * half
        page.lines.append(np.array([[x + sx * 0.2, y], [x + sx * (0.2 + tick), y]]))
        page.lines.append(np.array([[x, y + sy * 0.2], [x, y + sy * (0.2 + tick)]]))
    for d in (-1, 1):   # centre lines, outside the quiet zone
        page.lines.append(np.array([[cx, cy + d * (half + 0.5)], [cx, cy + d * (half + 2.5)]]))
        page.lines.append(np.array([[cx + d * (half + 0.5), cy], [cx + d * (half + 2.5), cy]]))
    page.texts.append((1.0, h - 1.5, label, 9.0))
    page.texts.append((1.0, h - 2.2, f"black square {size:g} cm, quiet zone {module:.3g} cm; "
                       "print at 100 % (no fit to page); the top of this page is +y", 7.0))
    # the PNG: at least 20 px per module
    k = max(20, math.ceil(20 * module))
    png = np.kron(quiet, np.ones((k, k), dtype=np.uint8))
    return page, png, k / module


# ------------------------------------------------------------------------------- the kit

def write_print_kit(out_dir: str | Path, *, floor_gray: np.ndarray,
                    floor_size: tuple[float, float], px_per_cm: float, testbed: Any,
                    settings: KitSettings = KitSettings(), arena_name: str = "",
                    strip_levels: str = "0:255:8") -> dict[str, Any]:
    """Write the whole kit (module docstring) into ``out_dir``; returns the manifest (also
    written as ``kit.toml``). ``floor_gray``: uint8 (rows, cols), row 0 at y = H;
    ``testbed``: a :class:`groundstation.vision.testbed.Testbed`."""
    import tomli_w

    from calibration.strip import layout, parse_levels, render, strip_to_dict

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files: list[dict[str, Any]] = []

    def sheet(name: str, gray: np.ndarray, size: tuple[float, float], title: str) -> None:
        write_png(out / f"{name}.png", gray, px_per_cm)
        files.append({"file": f"{name}.png", "px_per_cm": px_per_cm, "size_cm": list(size)})
        full = Page(size=size)
        full.images.append((gray, (0.0, size[0], 0.0, size[1])))
        write_pdf(out / f"{name}.pdf", [full], title)
        files.append({"file": f"{name}.pdf", "pages": [{"size_cm": list(size),
                                                          "window": [0.0, 0.0, *size]}]})
        for paper in settings.papers:
            pages, tiles = tiled_pages(name, gray, size, px_per_cm, paper, settings)
            write_pdf(out / f"{name}-{paper}.pdf", pages, f"{title} ({paper.upper()} tiles)")
            files.append({"file": f"{name}-{paper}.pdf", "paper": paper,
                          "overlap_cm": settings.overlap, "margin_cm": settings.margin,
                          "pages": [{"row": t.row, "col": t.col, "size_cm": list(PAPERS[paper]),
                                     "window": list(t.window),
                                     "crosses": [list(c) for c in t.crosses]} for t in tiles]})

    sheet("floor", floor_gray, floor_size, f"floor {arena_name}".strip())

    levels = parse_levels(strip_levels)
    strip = layout(levels, size=floor_size, px_per_cm=px_per_cm, image="strip.png")
    strip_img = render(strip, f"calibration strip {strip_levels}: print at 100 %")
    sheet("strip", strip_img, strip.size, "calibration strip")
    (out / "strip.toml").write_text(tomli_w.dumps(strip_to_dict(strip)))
    files.append({"file": "strip.toml"})

    did = testbed.aruco_dictionary_id
    mpages = []
    for mk in testbed.corner_markers:
        label = (f"corner marker {mk.id} ({testbed.dictionary}): centre at floor "
                 f"({mk.center[0]:g}, {mk.center[1]:g}) cm")
        page, png, ppc = marker_page(did, mk.id, mk.size, label)
        mpages.append(page)
        write_png(out / f"marker-{mk.id}.png", png, ppc)
        files.append({"file": f"marker-{mk.id}.png", "px_per_cm": ppc, "id": mk.id,
                      "black_square_cm": mk.size, "center": list(mk.center)})
    write_pdf(out / "markers.pdf", mpages, "corner markers")
    files.append({"file": "markers.pdf", "pages": [{"size_cm": list(PAPERS["a4"])}] * len(mpages)})
    tag = testbed.roof_tag
    page, png, ppc = marker_page(did, tag.id, tag.size,
                                 f"roof tag {tag.id} ({testbed.dictionary}): its +x (corner 0 "
                                 f"-> 1, left to right here) along the car's heading")
    write_png(out / "roof-tag.png", png, ppc)
    write_pdf(out / "roof-tag.pdf", [page], "roof tag")
    files.append({"file": "roof-tag.png", "px_per_cm": ppc, "id": tag.id,
                  "black_square_cm": tag.size})
    files.append({"file": "roof-tag.pdf", "pages": [{"size_cm": list(PAPERS["a4"])}]})
    manifest = {"format": 1, "arena": arena_name, "px_per_cm": px_per_cm,
                "floor_size_cm": list(floor_size), "files": files}
    (out / "kit.toml").write_text(tomli_w.dumps(manifest))
    return manifest
