"""The print kit prints at true scale: checked from the PNG's pHYs and the PDF's MediaBox and
image placement matrices (what a printer at 100 % follows), for the floor and its tiles."""

from __future__ import annotations

import re
import tomllib
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from groundstation.cli import main
from groundstation.io.printkit import (
    PAPERS,
    PT_PER_CM,
    KitSettings,
    png_dpi,
    png_set_dpi,
    tile_layout,
    write_print_kit,
)
from groundstation.vision.testbed import DEFAULT_TESTBED, load_testbed

ROOT = Path(__file__).resolve().parents[2]


def pdf_pages(path: Path) -> list[dict]:
    """Each page of a PDF written by matplotlib: its MediaBox (pt), and for each image drawn
    (``/Ix Do``) its pixel size and placement matrix (a, b, c, d, e, f in pt), and the line
    segments drawn (pt)."""
    data = path.read_bytes()
    objs = {int(m.group(1)): m.group(2)
            for m in re.finditer(rb"(\d+) 0 obj\n(.*?)endobj", data, re.S)}

    def stream(num: int) -> bytes:
        body = objs[num]
        m = re.search(rb"stream\n(.*)\nendstream", body, re.S)
        assert m is not None
        return zlib.decompress(m.group(1))

    def find(pattern: bytes, text: bytes) -> bytes:
        m = re.search(pattern, text)
        assert m is not None, pattern
        return m.group(1)

    xobj_names: dict[bytes, int] = {}
    for body in objs.values():
        if body.lstrip().startswith(b"<< /I1 "):
            xobj_names = {m.group(1): int(m.group(2))
                          for m in re.finditer(rb"/(I\d+) (\d+) 0 R", body)}
    pages = []
    for body in objs.values():
        if b"/Type /Page " not in body and not body.startswith(b"<< /Type /Page\n"):
            continue
        if b"/MediaBox" not in body:
            continue
        box = [float(v) for v in find(rb"/MediaBox \[ ([^\]]*) \]", body).split()]
        content = stream(int(find(rb"/Contents (\d+) 0 R", body)))
        images = []
        for m in re.finditer(rb"([-\d.\s]+) cm\s+([-\d.\s]+) cm\s*/(I\d+) Do", content):
            t1 = [float(v) for v in m.group(1).split()[-6:]]
            t2 = [float(v) for v in m.group(2).split()]
            img = objs[xobj_names[m.group(3)]]
            w = int(find(rb"/Width (\d+)", img))
            h = int(find(rb"/Height (\d+)", img))
            # translation then scale: x = e1 + a2 * u, y = f1 + f2 + d2 * v (u, v in 0..1)
            images.append({"px": (w, h), "x0": t1[4] + t2[4], "width": t2[0],
                           "y_top": t1[5] + t2[5], "height": t2[3]})
        lines = [tuple(float(v) for v in m.groups())
                 for m in re.finditer(rb"([-\d.]+) ([-\d.]+) m\n([-\d.]+) ([-\d.]+) l", content)]
        pages.append({"box": box, "images": images, "lines": lines})
    return pages


def imread(path: Path, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray:
    img = cv2.imread(str(path), flags)
    assert img is not None, path
    return np.asarray(img)


def test_png_phys_round_trip() -> None:
    _, buf = cv2.imencode(".png", np.zeros((3, 4), np.uint8))
    data = png_set_dpi(png_set_dpi(buf.tobytes(), 7.5), 10.0)
    assert data.count(b"pHYs") == 1
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    assert img is not None and img.shape == (3, 4)          # still a valid PNG (CRCs right)


def test_cli_floor_png_says_its_true_size(tmp_path: Path) -> None:
    out = tmp_path / "floor.png"
    assert main(["arena", "render", "--arena", str(ROOT / "arenas/paper-like.toml"),
                 "--source", "70,70", "--out", str(out), "--dpi", "50.8"]) == 0
    ppc = png_dpi(out)
    assert ppc == (20.0, 20.0)                          # 50.8 dpi = 20 px/cm
    img = imread(out)
    floor = tomllib.loads((tmp_path / "floor.toml").read_text())
    # printed at 100 %: pixels / (pixels per cm) = the arena's size
    assert img.shape[1] / ppc[0] == pytest.approx(floor["size"][0], abs=1e-9)
    assert img.shape[0] / ppc[1] == pytest.approx(floor["size"][1], abs=1e-9)
    assert floor["size"] == [140.0, 140.0]


@pytest.fixture(scope="module")
def kit(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict, np.ndarray]:
    out = tmp_path_factory.mktemp("kit")
    rng = np.random.default_rng(1)
    sheet = (36.0, 37.0)                   # a small floor: 2 x 2 A4 tiles
    ppc = 5.0
    gray = rng.integers(0, 256, (round(sheet[1] * ppc), round(sheet[0] * ppc)), dtype=np.uint8)
    manifest = write_print_kit(out, floor_gray=gray, floor_size=sheet, px_per_cm=ppc,
                               testbed=load_testbed(DEFAULT_TESTBED),
                               settings=KitSettings(papers=("a4", "letter")),
                               arena_name="small", strip_levels="200")
    return out, manifest, gray


def test_floor_pdf_is_true_size(kit: tuple[Path, dict, np.ndarray]) -> None:
    out, _, gray = kit
    (page,) = pdf_pages(out / "floor.pdf")
    assert page["box"][2] / PT_PER_CM == pytest.approx(36.0, abs=1e-6)
    assert page["box"][3] / PT_PER_CM == pytest.approx(37.0, abs=1e-6)
    (img,) = page["images"]
    assert img["px"] == (gray.shape[1], gray.shape[0])
    assert img["width"] / PT_PER_CM == pytest.approx(36.0, abs=1e-4)
    assert abs(img["height"]) / PT_PER_CM == pytest.approx(37.0, abs=1e-4)
    assert png_dpi(out / "floor.png") == (5.0, 5.0)


@pytest.mark.parametrize("paper", ["a4", "letter"])
def test_tiles_print_at_true_scale_and_register(kit: tuple[Path, dict, np.ndarray],
                                                paper: str) -> None:
    out, manifest, _ = kit
    entry = next(f for f in manifest["files"] if f["file"] == f"floor-{paper}.pdf")
    pages = pdf_pages(out / entry["file"])
    assert len(pages) == len(entry["pages"]) == 4
    pw, ph = PAPERS[paper]
    margin = entry["margin_cm"]
    covered = np.zeros((37 * 10, 36 * 10), bool)     # 1 mm cells of the floor
    cross_points: dict[tuple[float, float], int] = {}
    for page, meta in zip(pages, entry["pages"], strict=True):
        assert page["box"][2] / PT_PER_CM == pytest.approx(pw, abs=1e-6)
        assert page["box"][3] / PT_PER_CM == pytest.approx(ph, abs=1e-6)
        (img,) = page["images"]
        x0, y0, x1, y1 = meta["window"]
        w_cm = img["width"] / PT_PER_CM
        h_cm = abs(img["height"]) / PT_PER_CM
        # a floor tile printed at 100 %: its image is as wide as the floor window it shows,
        # at the floor's resolution, and starts at the margin
        assert w_cm == pytest.approx(x1 - x0, abs=1e-4)
        assert h_cm == pytest.approx(y1 - y0, abs=1e-4)
        assert img["px"][0] / w_cm == pytest.approx(5.0, rel=1e-6)
        assert img["px"][1] / h_cm == pytest.approx(5.0, rel=1e-6)
        assert img["x0"] / PT_PER_CM == pytest.approx(margin, abs=1e-4)
        assert w_cm <= pw - 2 * margin + 1e-9 and h_cm <= ph - 2 * margin + 1e-9
        covered[round(y0 * 10):round(y1 * 10), round(x0 * 10):round(x1 * 10)] = True
        # crosses drawn on the page, mapped back to floor cm through the page's placement
        top = ph - margin
        segs = [tuple(v / PT_PER_CM for v in s) for s in page["lines"]]
        horiz = [s for s in segs if abs(s[1] - s[3]) < 1e-6
                 and abs(abs(s[2] - s[0]) - 2 * KitSettings().cross) < 1e-6]
        for s in horiz:
            cx = (s[0] + s[2]) / 2 - margin + x0
            cy = y1 - (top - s[1])
            cross_points[(round(cx, 3), round(cy, 3))] = \
                cross_points.get((round(cx, 3), round(cy, 3)), 0) + 1
        assert len(horiz) == len(meta["crosses"]) > 0
    assert covered.all(), "the tiles leave part of the floor unprinted"
    # every cross is printed on at least two tiles at the same floor point
    assert cross_points and all(n >= 2 for n in cross_points.values()), cross_points


def test_markers_and_tag_sizes(kit: tuple[Path, dict, np.ndarray]) -> None:
    out, _, _ = kit
    tb = load_testbed(DEFAULT_TESTBED)
    pages = pdf_pages(out / "markers.pdf")
    assert len(pages) == 4
    d = cv2.aruco.getPredefinedDictionary(tb.aruco_dictionary_id)
    n = d.markerSize + 2
    for page, mk in zip(pages, tb.corner_markers, strict=True):
        (img,) = page["images"]
        assert img["px"] == (n + 2, n + 2)        # one cell per pixel, quiet zone included
        black_cm = img["width"] / PT_PER_CM * n / (n + 2)
        assert black_cm == pytest.approx(mk.size, abs=1e-4)
    for mk in tb.corner_markers:
        png = out / f"marker-{mk.id}.png"
        ppc = png_dpi(png)
        im = imread(png, cv2.IMREAD_GRAYSCALE)
        assert ppc is not None
        assert im.shape[1] / ppc[0] * n / (n + 2) == pytest.approx(mk.size, rel=2e-3)
        det = cv2.aruco.ArucoDetector(d)
        _, ids, _ = det.detectMarkers(cv2.copyMakeBorder(im, 40, 40, 40, 40,
                                                         cv2.BORDER_CONSTANT, value=255))
        assert ids is not None and ids.ravel().tolist() == [mk.id]
    (tag_page,) = pdf_pages(out / "roof-tag.pdf")
    (img,) = tag_page["images"]
    assert img["width"] / PT_PER_CM * n / (n + 2) == pytest.approx(tb.roof_tag.size, abs=1e-4)


def test_strip_at_floor_dpi(kit: tuple[Path, dict, np.ndarray]) -> None:
    out, _, _ = kit
    assert png_dpi(out / "strip.png") == (5.0, 5.0)
    strip = tomllib.loads((out / "strip.toml").read_text())
    im = imread(out / "strip.png", cv2.IMREAD_GRAYSCALE)
    assert im.shape[1] / 5.0 == pytest.approx(strip["size"][0])
    # a patch's gray is where strip.toml says it is, at that scale
    p = strip["patches"][0]
    cx, cy = p["center"]
    assert int(im[round((strip["size"][1] - cy) * 5.0), round(cx * 5.0)]) == p["gray"]


def test_tile_layout_covers_the_paper_like_floor() -> None:
    tiles = tile_layout((140.0, 140.0), PAPERS["a4"], 10.0)
    cols = max(t.col for t in tiles) + 1
    rows = max(t.row for t in tiles) + 1
    assert (cols, rows) == (8, 6)     # 19 x 27.7 cm printable, 1.5 cm overlap
    assert tiles[0].window[3] == 140.0 and tiles[-1].window[1] == 0.0
