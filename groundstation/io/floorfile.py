"""Write the printed floor: ``floor.png`` (8-bit gray, pixel row 0 = the top edge y = H) and
``floor.toml`` beside it, atomically (both go to temporary files first and are renamed only
when both are complete). The image comes from :func:`groundstation.planning.floor.render_floor`.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import cv2

from calibration.floormap import FloorSpec, write_floor
from groundstation.planning.floor import FloorImage

__all__ = ["write_floor_files"]


def write_floor_files(out_png: str | os.PathLike[str], image: FloorImage, arena_name: str) -> Path:
    """Write ``out_png`` and ``floor.toml`` beside it, atomically; returns the toml's path."""
    png = Path(out_png)
    png.parent.mkdir(parents=True, exist_ok=True)
    toml_path = png.parent / "floor.toml"
    fd, tmp_png = tempfile.mkstemp(prefix=f".{png.stem}.", suffix=".png", dir=png.parent)
    os.close(fd)
    try:
        if not cv2.imwrite(tmp_png, image.gray):
            raise OSError(f"cannot write {png}")
        rows, cols = image.gray.shape
        spec = FloorSpec(image=png.resolve(), arena=arena_name, size=image.size,
                         pixels=(int(cols), int(rows)), map=image.map)
        tmp_toml = png.parent / f".floor.toml.{os.getpid()}.tmp"
        write_floor(tmp_toml, spec)
        for t in (tmp_png, tmp_toml):
            os.chmod(t, 0o644)
        os.replace(tmp_png, png)
        os.replace(tmp_toml, toml_path)
    except BaseException:
        for t in (tmp_png, png.parent / f".floor.toml.{os.getpid()}.tmp"):
            if os.path.exists(t):
                os.unlink(t)
        raise
    return toml_path
