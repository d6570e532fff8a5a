"""The calibration strip: a printable sheet of labelled gray patches, and its ``strip.toml``.

Layout (all lengths in cm; defaults give the 140 x 140 cm testbed floor at 10 px/cm):

- the sheet is ``size`` = [W, H] cm, white (gray 255), rendered at ``px_per_cm``;
- the patches are squares of side ``patch`` (default 12 cm: the car, 7 x 3.8 cm, fits on one
  with room to spare), laid out in reading order (left to right, top to bottom) on a grid
  centred on the sheet, ``gap`` cm apart, with a ``label`` cm band under each patch that
  carries its text ``#k g=G`` in black; nothing is printed on a patch itself;
- a thin mid-gray outline 0.3 cm outside each patch shows its edge (visible on white);
- a title line in the top margin says the levels and the sheet size: print at 100 %.

``strip.toml`` (written beside the PNG) places the image on the floor exactly like
``floor.toml`` does (``format``, ``image``, ``arena``, ``size``, ``pixels``; pixel row 0 is
the top edge y = H, origin at the lower-left corner) and lists the patches, so that the
emulator can use the strip as its floor and ``calibrate collect`` can say where each patch is::

    format = 1
    image = "strip.png"
    arena = "calibration-strip"
    size = [140.0, 140.0]
    pixels = [1400, 1400]
    patch_size = 12.0
    [[patches]]
    index = 0
    gray = 0
    center = [15.5, 124.5]          # cm, floor frame
    rect = [9.5, 118.5, 21.5, 130.5] # x0, y0, x1, y1 in cm, floor frame
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
import tomli_w

from calibration.atomic import write_bytes_atomic, write_text_atomic
from calibration.errors import CalibrationError

FORMAT = 1
ARENA = "calibration-strip"


def parse_levels(text: str) -> tuple[int, ...]:
    """``START:STOP:STEP`` -> START, START+STEP, ... up to STOP, with STOP itself always
    included (``0:255:8`` gives 0, 8, ..., 248, 255: 33 levels). A comma list
    (``0,64,128``) is taken as is. Levels are integers in 0..255."""
    try:
        if ":" in text:
            parts = [int(p) for p in text.split(":")]
            if len(parts) != 3:
                raise ValueError
            start, stop, step = parts
            if step < 1 or start > stop:
                raise ValueError
            levels = list(range(start, stop + 1, step))
            if levels[-1] != stop:
                levels.append(stop)
        else:
            levels = [int(p) for p in text.split(",")]
    except ValueError:
        raise CalibrationError(
            f"--levels {text!r}: expected START:STOP:STEP (STEP >= 1) or a comma list of integers"
        ) from None
    if not levels or any(not 0 <= g <= 255 for g in levels):
        raise CalibrationError(f"--levels {text!r}: gray levels must lie within 0..255")
    if len(set(levels)) != len(levels):
        raise CalibrationError(f"--levels {text!r}: a level appears twice")
    return tuple(levels)


@dataclass(frozen=True)
class Patch:
    index: int
    gray: int
    rect: tuple[float, float, float, float]  # x0, y0, x1, y1 in cm, floor frame

    @property
    def center(self) -> tuple[float, float]:
        x0, y0, x1, y1 = self.rect
        return ((x0 + x1) / 2, (y0 + y1) / 2)


@dataclass(frozen=True)
class Strip:
    image: str  # as written in strip.toml (relative to it)
    size: tuple[float, float]
    pixels: tuple[int, int]
    patch_size: float
    patches: tuple[Patch, ...]
    arena: str = ARENA


def layout(
    levels: tuple[int, ...],
    *,
    size: tuple[float, float] = (140.0, 140.0),
    patch: float = 12.0,
    gap: float = 2.0,
    label: float = 2.5,
    margin: float = 6.0,
    px_per_cm: float = 10.0,
    image: str = "strip.png",
) -> Strip:
    """Place ``levels`` on the sheet (see the module doc); error if they do not fit."""
    w, h = size
    if min(w, h, patch, px_per_cm) <= 0 or min(gap, label, margin) < 0:
        raise CalibrationError("sizes must be positive")
    pitch_x = patch + gap
    pitch_y = patch + label + gap
    cols = math.floor((w - 2 * margin + gap) / pitch_x + 1e-9)
    rows_fit = math.floor((h - 2 * margin + gap) / pitch_y + 1e-9)
    n = len(levels)
    if cols < 1 or rows_fit < 1 or cols * rows_fit < n:
        raise CalibrationError(
            f"{n} patches of {patch:g} cm do not fit on a {w:g} x {h:g} cm sheet "
            f"({max(cols, 0) * max(rows_fit, 0)} fit): use fewer levels, smaller patches or a bigger sheet"
        )
    cols = min(cols, n)
    rows = math.ceil(n / cols)
    grid_w = cols * pitch_x - gap
    grid_h = rows * pitch_y - gap
    left = (w - grid_w) / 2
    top = h - (h - grid_h) / 2  # y of the grid's top edge (floor frame, y up)
    patches = []
    for k, g in enumerate(levels):
        r, c = divmod(k, cols)
        x0 = left + c * pitch_x
        y1 = top - r * pitch_y
        patches.append(Patch(k, int(g), (x0, y1 - patch, x0 + patch, y1)))
    pixels = (round(w * px_per_cm), round(h * px_per_cm))
    return Strip(image, (float(w), float(h)), pixels, float(patch), tuple(patches))


def render(strip: Strip, title: str = "") -> npt.NDArray[np.uint8]:
    """The strip's image: uint8 gray, shape (pixels[1], pixels[0])."""
    wpx, hpx = strip.pixels
    sx = wpx / strip.size[0]
    sy = hpx / strip.size[1]
    img = np.full((hpx, wpx), 255, dtype=np.uint8)

    def col(x: float) -> int:
        return round(x * sx)

    def row(y: float) -> int:
        return round((strip.size[1] - y) * sy)

    thick = max(1, round(0.1 * sx))
    scale = 0.045 * sx  # text height about 1 cm
    for p in strip.patches:
        x0, y0, x1, y1 = p.rect
        o = 0.3
        cv2.rectangle(img, (col(x0 - o), row(y1 + o)), (col(x1 + o), row(y0 - o)), 160, thick)
        img[row(y1) : row(y0), col(x0) : col(x1)] = p.gray
        cv2.putText(
            img, f"#{p.index} g={p.gray}", (col(x0), row(y0 - 1.6)),
            cv2.FONT_HERSHEY_SIMPLEX, scale, 0, thick, cv2.LINE_AA,
        )
    if title:
        cv2.putText(
            img, title, (col(1.0), row(strip.size[1] - 2.0)),
            cv2.FONT_HERSHEY_SIMPLEX, scale * 0.9, 0, thick, cv2.LINE_AA,
        )
    return img


def strip_to_dict(strip: Strip) -> dict[str, Any]:
    return {
        "format": FORMAT,
        "image": strip.image,
        "arena": strip.arena,
        "size": list(strip.size),
        "pixels": list(strip.pixels),
        "patch_size": strip.patch_size,
        "patches": [
            {"index": p.index, "gray": p.gray, "center": list(p.center), "rect": list(p.rect)}
            for p in strip.patches
        ],
    }


def write_strip(png_path: str | Path, toml_path: str | Path, strip: Strip, title: str = "") -> None:
    """Write the PNG and the ``strip.toml``, each atomically. ``strip.image`` must be the
    PNG's path relative to the TOML's directory."""
    ok, buf = cv2.imencode(".png", render(strip, title))
    if not ok:
        raise CalibrationError("PNG encoding failed", path=png_path)
    write_bytes_atomic(png_path, buf.tobytes())
    write_text_atomic(toml_path, tomli_w.dumps(strip_to_dict(strip)))


def load_strip(path: str | Path) -> Strip:
    """Read and validate a ``strip.toml``; errors name the file and field."""
    p = str(path)
    try:
        doc = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise CalibrationError(f"cannot read: {exc.strerror or exc}", path=p) from None
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise CalibrationError(f"invalid TOML: {exc}", path=p) from None

    def err(name: str, msg: str) -> CalibrationError:
        return CalibrationError(msg, path=p, field=name)

    def num(v: Any, name: str) -> float:
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise err(name, "expected a finite number")
        return float(v)

    def pair(v: Any, name: str, n: int = 2) -> list[float]:
        if not isinstance(v, list) or len(v) != n:
            raise err(name, f"expected an array of {n} numbers")
        return [num(x, f"{name}[{i}]") for i, x in enumerate(v)]

    for key in ("format", "image", "size", "pixels", "patches"):
        if key not in doc:
            raise err(key, "missing")
    if doc["format"] != FORMAT:
        raise err("format", f"unsupported format {doc['format']!r} (this program reads {FORMAT})")
    if not isinstance(doc["image"], str):
        raise err("image", "expected a string")
    size = pair(doc["size"], "size")
    pixels = pair(doc["pixels"], "pixels")
    if not isinstance(doc["patches"], list) or not doc["patches"]:
        raise err("patches", "expected a non-empty array of tables")
    patches = []
    for i, t in enumerate(doc["patches"]):
        pre = f"patches[{i}]"
        if not isinstance(t, dict):
            raise err(pre, "expected a table")
        for key in ("gray", "rect"):
            if key not in t:
                raise err(f"{pre}.{key}", "missing")
        g = t["gray"]
        if isinstance(g, bool) or not isinstance(g, int) or not 0 <= g <= 255:
            raise err(f"{pre}.gray", "expected an integer in 0..255")
        rect = pair(t["rect"], f"{pre}.rect", 4)
        if not (rect[0] < rect[2] and rect[1] < rect[3]):
            raise err(f"{pre}.rect", "expected x0 < x1 and y0 < y1")
        idx = t.get("index", i)
        if isinstance(idx, bool) or not isinstance(idx, int) or idx < 0:
            raise err(f"{pre}.index", "expected a non-negative integer")
        patches.append(Patch(idx, g, (rect[0], rect[1], rect[2], rect[3])))
    ps = doc.get("patch_size", min(r.rect[2] - r.rect[0] for r in patches))
    return Strip(
        image=doc["image"],
        size=(size[0], size[1]),
        pixels=(int(pixels[0]), int(pixels[1])),
        patch_size=num(ps, "patch_size"),
        patches=tuple(patches),
        arena=str(doc.get("arena", ARENA)),
    )
