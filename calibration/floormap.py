"""The printed floor's u <-> gray map and the ``floor.toml`` file format.

The floor is printed in gray levels that encode the signal ``u`` (the solution of (1)), the
lightest gray for the strongest signal. This module holds the *invertible* map between the two
and the reader/writer of ``floor.toml`` (written beside ``floor.png`` by
``groundstation arena render``). It imports only the standard library, numpy and tomli_w.

Maps (``[map] kind = ...`` in ``floor.toml``):

``kind = "log"`` (the default the renderer writes): gray is linear in ``log u``::

    s    = clip((ln u - ln u_lo) / (ln u_hi - ln u_lo), 0, 1)      (u <= 0 gives s = 0)
    gray = gray_lo + (gray_hi - gray_lo) * s

so ``u_lo`` prints as ``gray_lo`` (black by default) and ``u_hi`` as ``gray_hi`` (white).
Inverse, for ``gray_lo <= g <= gray_hi``: ``u = u_lo * (u_hi / u_lo) ** ((g - gray_lo) /
(gray_hi - gray_lo))``; gray outside the range is clipped first, so ``u_from_gray`` returns
``u_lo`` for every gray at or below ``gray_lo`` (the map is invertible on ``[u_lo, u_hi]``
only; values outside print as the end grays). ``du/dgray = u * ln(u_hi / u_lo) / (gray_hi -
gray_lo)``: a gray noise ``sigma_g`` becomes a *relative* noise on ``u`` that is the same
everywhere on the floor, which is why the log map carries information from the source to the
far corners where a linear map prints everything near black.

``kind = "linear"``: ``gray = gray_lo + (gray_hi - gray_lo) * clip((u - u_lo) / (u_hi - u_lo),
0, 1)``; kept for comparison.

How the renderer picks ``u_lo`` and ``u_hi`` is in :func:`choose_log_map` and
``docs/numerics.md``.
"""

from __future__ import annotations

import contextlib
import math
import os
import tempfile
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

__all__ = [
    "FloorFileError",
    "FloorMap",
    "FloorSpec",
    "choose_log_map",
    "load_floor",
    "write_floor",
]

#: Map kinds this module understands.
KINDS = ("log", "linear")


class FloorFileError(ValueError):
    """A ``floor.toml`` that cannot be used; the message names the file and the field."""


@dataclass(frozen=True)
class FloorMap:
    """The invertible u <-> gray map (see the module docstring for the formulas).

    Attributes:
        kind: ``"log"`` or ``"linear"``.
        u_lo: signal printed as ``gray_lo`` (> 0 for ``log``), units of u.
        u_hi: signal printed as ``gray_hi`` (> u_lo), units of u.
        gray_lo: darkest gray used (0..255), the weakest signal.
        gray_hi: lightest gray used (0..255, > gray_lo), the strongest signal.
    """

    kind: str
    u_lo: float
    u_hi: float
    gray_lo: float = 0.0
    gray_hi: float = 255.0

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"map kind must be one of {KINDS}, not {self.kind!r}")
        for name in ("u_lo", "u_hi", "gray_lo", "gray_hi"):
            if not math.isfinite(float(getattr(self, name))):
                raise ValueError(f"map {name} must be finite")
        if self.kind == "log" and not self.u_lo > 0.0:
            raise ValueError("map u_lo must be > 0 for kind 'log'")
        if not self.u_hi > self.u_lo:
            raise ValueError("map u_hi must be > u_lo")
        if not (0.0 <= self.gray_lo < self.gray_hi <= 255.0):
            raise ValueError("map needs 0 <= gray_lo < gray_hi <= 255")

    # -- the map ---------------------------------------------------------------------------
    def _s_from_u(self, u: np.ndarray) -> np.ndarray:
        u = np.asarray(u, dtype=float)
        if self.kind == "log":
            with np.errstate(divide="ignore", invalid="ignore"):
                lu = np.log(np.where(u > 0.0, u, self.u_lo))
            s = (lu - math.log(self.u_lo)) / math.log(self.u_hi / self.u_lo)
            s = np.where(u > 0.0, s, 0.0)
        else:
            s = (u - self.u_lo) / (self.u_hi - self.u_lo)
        return np.clip(s, 0.0, 1.0)

    def gray_from_u(self, u: np.ndarray) -> np.ndarray:
        """Gray (float, 0..255, lightest = strongest) for signal ``u`` (any shape)."""
        return self.gray_lo + (self.gray_hi - self.gray_lo) * self._s_from_u(u)

    def u_from_gray(self, g: np.ndarray) -> np.ndarray:
        """Signal for gray ``g`` (any shape); gray outside [gray_lo, gray_hi] is clipped."""
        s = (np.clip(np.asarray(g, dtype=float), self.gray_lo, self.gray_hi) - self.gray_lo) / (
            self.gray_hi - self.gray_lo
        )
        if self.kind == "log":
            return self.u_lo * np.exp(s * math.log(self.u_hi / self.u_lo))
        return self.u_lo + s * (self.u_hi - self.u_lo)

    def du_dgray(self, g: np.ndarray) -> np.ndarray:
        """d u / d gray at gray ``g`` (any shape), to propagate gray noise to u.

        Inside the clipped range this is the map's slope; it is 0 where the map is flat
        (outside [gray_lo, gray_hi]).
        """
        g = np.asarray(g, dtype=float)
        inside = (g >= self.gray_lo) & (g <= self.gray_hi)
        span = self.gray_hi - self.gray_lo
        if self.kind == "log":
            slope = self.u_from_gray(g) * math.log(self.u_hi / self.u_lo) / span
        else:
            slope = np.full_like(g, (self.u_hi - self.u_lo) / span)
        return np.where(inside, slope, 0.0)

    def to_toml(self) -> dict[str, Any]:
        """The ``[map]`` table."""
        return {
            "kind": self.kind,
            "u_lo": float(self.u_lo),
            "u_hi": float(self.u_hi),
            "gray_lo": float(self.gray_lo),
            "gray_hi": float(self.gray_hi),
        }


def choose_log_map(
    u_free: np.ndarray,
    u_ring: float,
    *,
    gray_ring: float = 185.0,
    lo_quantile: float = 0.05,
) -> FloorMap:
    """The renderer's log map: ``gray_ring`` at the signal ``u_ring``, black at a low quantile.

    Args:
        u_free: u at the free nodes of the floor (any shape; values <= 0 are ignored).
        u_ring: the signal at the distance from the source where the print should reach the
            sensor's saturation gray (the renderer uses the mean of u on a 5 cm circle).
        gray_ring: gray printed at ``u_ring`` (the sensor saturates above ~185).
        lo_quantile: fraction of the free floor printed black (below ``u_lo``).

    Returns:
        a ``log`` FloorMap with ``gray_from_u(u_ring) == gray_ring`` and ``u_lo`` the
        ``lo_quantile`` quantile of ``u_free``; ``u_hi`` extrapolates the same log slope to
        gray 255.
    """
    vals = np.asarray(u_free, dtype=float).ravel()
    vals = vals[vals > 0.0]
    if vals.size == 0:
        raise ValueError("no positive u on the free floor")
    u_lo = float(np.quantile(vals, lo_quantile))
    if not u_ring > u_lo:
        raise ValueError("u_ring must exceed the low quantile of u")
    ln_span = math.log(u_ring / u_lo) * 255.0 / gray_ring
    return FloorMap("log", u_lo=u_lo, u_hi=u_lo * math.exp(ln_span))


@dataclass(frozen=True)
class FloorSpec:
    """What ``floor.toml`` says.

    Attributes:
        image: path of the image (absolute once loaded: resolved against the toml's folder;
            written relative to it when possible).
        arena: arena name.
        size: (width, height) in cm covered by the image; pixel row 0 is the edge y = height.
        pixels: (width, height) of the image in pixels.
        map: the u <-> gray map.
    """

    image: Path
    arena: str
    size: tuple[float, float]
    pixels: tuple[int, int]
    map: FloorMap


def _fail(path: Path, field: str, why: str) -> FloorFileError:
    return FloorFileError(f"{path}: {field}: {why}")


def _pair(path: Path, doc: dict[str, Any], field: str, typ: type) -> tuple[Any, Any]:
    v = doc.get(field)
    if v is None:
        raise _fail(path, field, "missing")
    if not isinstance(v, list) or len(v) != 2:
        raise _fail(path, field, "must be a list of two numbers")
    out = []
    for x in v:
        if isinstance(x, bool) or not isinstance(x, int | float):
            raise _fail(path, field, "must be a list of two numbers")
        if typ is int and not (isinstance(x, int) or float(x).is_integer()):
            raise _fail(path, field, "must be integers")
        xv = typ(x)
        if not (math.isfinite(xv) and xv > 0):
            raise _fail(path, field, "must be finite and > 0")
        out.append(xv)
    return out[0], out[1]


def load_floor(path: str | os.PathLike[str]) -> FloorSpec:
    """Read and validate ``floor.toml``; raises :class:`FloorFileError` naming file and field."""
    p = Path(path)
    try:
        doc = tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise FloorFileError(f"{p}: cannot read: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise FloorFileError(f"{p}: not UTF-8 text (byte {exc.start})") from None
    except tomllib.TOMLDecodeError as exc:
        raise FloorFileError(f"{p}: not valid TOML: {exc}") from exc
    fmt = doc.get("format")
    if fmt != 1:
        raise _fail(p, "format", f"must be 1, got {fmt!r}")
    image = doc.get("image")
    if not isinstance(image, str) or not image:
        raise _fail(p, "image", "must be a non-empty string")
    arena = doc.get("arena")
    if not isinstance(arena, str):
        raise _fail(p, "arena", "must be a string")
    size = _pair(p, doc, "size", float)
    pixels = _pair(p, doc, "pixels", int)
    m = doc.get("map")
    if not isinstance(m, dict):
        raise _fail(p, "map", "missing table [map]")
    kind = m.get("kind")
    if kind not in KINDS:
        raise _fail(p, "map.kind", f"must be one of {KINDS}, got {kind!r}")
    vals: dict[str, float] = {}
    for name, default in (("u_lo", None), ("u_hi", None), ("gray_lo", 0.0), ("gray_hi", 255.0)):
        v = m.get(name, default)
        if v is None:
            raise _fail(p, f"map.{name}", "missing")
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise _fail(p, f"map.{name}", "must be a number")
        vals[name] = float(v)
    try:
        fmap = FloorMap(kind, **vals)
    except ValueError as exc:
        raise _fail(p, "map", str(exc)) from exc
    img = Path(image)
    if not img.is_absolute():
        img = p.parent / img
    return FloorSpec(image=img, arena=arena, size=size, pixels=pixels, map=fmap)


def write_floor(path: str | os.PathLike[str], spec: FloorSpec) -> None:
    """Write ``floor.toml`` atomically (temporary file in the same folder, then rename).

    ``spec.image`` is written relative to the toml's folder when it lies inside it.
    """
    p = Path(path)
    img = Path(spec.image)
    try:
        rel = img.resolve().relative_to(p.parent.resolve()) if img.is_absolute() else img
    except ValueError:
        rel = img
    doc = {
        "format": 1,
        "image": rel.as_posix(),
        "arena": spec.arena,
        "size": [float(spec.size[0]), float(spec.size[1])],
        "pixels": [int(spec.pixels[0]), int(spec.pixels[1])],
        "map": spec.map.to_toml(),
    }
    data = tomli_w.dumps(doc)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(data)
        os.replace(tmp, p)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
