"""Arena geometry: the TOML file, its rasterization onto a grid, clearance and inflation.

Pure: numpy and the standard library only (the file is read here, but nothing is written).

Conventions (see ``docs/numerics.md``):

* lengths in cm, origin at the floor's lower-left corner, the floor is ``[0, W] x [0, H]``;
* a :class:`Grid` of spacing ``h`` has nodes ``(i, j)`` at ``x = j * h``, ``y = i * h`` for
  ``0 <= i < ny``, ``0 <= j < nx``; arrays over the grid have shape ``(ny, nx)`` and are
  indexed ``[i, j]`` (row = y);
* walls are the border nodes (``i in {0, ny-1}`` or ``j in {0, nx-1}``), never free;
* obstacles are closed sets: a node on an obstacle's boundary is not free.
"""

from __future__ import annotations

import math
import os
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from groundstation.errors import InputError

__all__ = [
    "MAX_SOURCES",
    "Arena",
    "ArenaError",
    "Circle",
    "Grid",
    "Polygon",
    "Source",
    "clearance",
    "clearance_at",
    "free_mask",
    "inflate",
    "is_free_point",
    "load_arena",
    "parse_arena",
]


#: Limits that keep a bad arena file from exhausting memory or time: the side (cm; the
#: testbed's floor is 140 cm; a 1 cm grid of 1000 x 1000 cm is 10^6 nodes), the number of
#: obstacles and of a polygon's vertices (the simplicity check is quadratic).
MAX_ARENA_CM = 1000.0
MAX_OBSTACLES = 200
MAX_POLYGON_POINTS = 500


class ArenaError(InputError):
    """An arena file that cannot be used; the message names the file and the field."""


@dataclass(frozen=True)
class Polygon:
    """A simple polygon, convex or not, either orientation; ``points`` (n, 2) in cm."""

    points: tuple[tuple[float, float], ...]

    @property
    def kind(self) -> str:
        return "polygon"


@dataclass(frozen=True)
class Circle:
    """A disk of ``radius`` cm around ``center`` (cm)."""

    center: tuple[float, float]
    radius: float

    @property
    def kind(self) -> str:
        return "circle"


Obstacle = Polygon | Circle


@dataclass(frozen=True)
class Source:
    """The optional ``[source]`` table (world-building tools only)."""

    position: tuple[float, float]
    strength: float = 1.0


#: at most this many sources in an arena file's ``[[sources]]``
MAX_SOURCES = 10


@dataclass(frozen=True)
class Arena:
    """An arena: ``size`` = (width, height) cm, obstacles, optional source(s).

    ``sources`` lists every source (``[source]`` or ``[[sources]]`` in the file); ``source``
    is the first of them (None without any), as tools that know one source read it. An
    arena built with ``source`` alone gets ``sources = (source,)``."""

    name: str
    size: tuple[float, float]
    obstacles: tuple[Obstacle, ...] = ()
    source: Source | None = None
    sources: tuple[Source, ...] = ()

    def __post_init__(self) -> None:
        if self.source is not None and not self.sources:
            object.__setattr__(self, "sources", (self.source,))

    @property
    def width(self) -> float:
        return self.size[0]

    @property
    def height(self) -> float:
        return self.size[1]


@dataclass(frozen=True)
class Grid:
    """A uniform node grid of spacing ``h`` cm: node (i, j) at (x, y) = (j*h, i*h).

    ``nx = floor(W/h) + 1`` and ``ny = floor(H/h) + 1`` nodes cover ``[0, W] x [0, H]`` (the
    last node lies at or just below W when W/h is not an integer).
    """

    h: float
    nx: int
    ny: int

    @classmethod
    def for_arena(cls, arena: Arena, h: float) -> Grid:
        if not (h > 0 and math.isfinite(h)):
            raise ValueError("grid spacing h must be finite and > 0")
        nx = math.floor(arena.width / h + 1e-9) + 1
        ny = math.floor(arena.height / h + 1e-9) + 1
        if nx < 3 or ny < 3:
            raise ValueError("grid spacing too coarse for the arena (needs >= 3 nodes a side)")
        return cls(h=float(h), nx=nx, ny=ny)

    @property
    def shape(self) -> tuple[int, int]:
        """(ny, nx)."""
        return (self.ny, self.nx)

    @property
    def x(self) -> np.ndarray:
        """Node x coordinates, shape (nx,), cm."""
        return np.arange(self.nx) * self.h

    @property
    def y(self) -> np.ndarray:
        """Node y coordinates, shape (ny,), cm."""
        return np.arange(self.ny) * self.h

    def mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """(X, Y), each (ny, nx), cm."""
        return np.meshgrid(self.x, self.y)

    def nearest(self, xy: tuple[float, float]) -> tuple[int, int]:
        """(i, j) of the node nearest to the point ``xy`` (clamped to the grid)."""
        j = min(max(round(xy[0] / self.h), 0), self.nx - 1)
        i = min(max(round(xy[1] / self.h), 0), self.ny - 1)
        return int(i), int(j)


# -- loading -------------------------------------------------------------------------------


def _err(path: str, field: str, why: str) -> ArenaError:
    return ArenaError(f"{path}: {field}: {why}")


def _num(path: str, field: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(float(v)):
        raise _err(path, field, "must be a finite number")
    return float(v)


def _point(path: str, field: str, v: Any) -> tuple[float, float]:
    if not isinstance(v, list) or len(v) != 2:
        raise _err(path, field, "must be a list [x, y]")
    return _num(path, field, v[0]), _num(path, field, v[1])


def _segments_cross(p: np.ndarray, q: np.ndarray, r: np.ndarray, s: np.ndarray) -> bool:
    """Do segments pq and rs properly intersect or touch (excluding shared endpoints)?"""

    def orient(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> float:
        return float((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))

    d1, d2 = orient(r, s, p), orient(r, s, q)
    d3, d4 = orient(p, q, r), orient(p, q, s)
    return (d1 * d2 < 0) and (d3 * d4 < 0)


def _check_simple(path: str, field: str, pts: np.ndarray) -> None:
    n = len(pts)
    area2 = float(np.sum(pts[:, 0] * np.roll(pts[:, 1], -1) - np.roll(pts[:, 0], -1) * pts[:, 1]))
    if abs(area2) < 1e-12:
        raise _err(path, field, "polygon has zero area")
    for a in range(n):
        for b in range(a + 2, n):
            if a == 0 and b == n - 1:
                continue
            if _segments_cross(pts[a], pts[(a + 1) % n], pts[b], pts[(b + 1) % n]):
                raise _err(path, field, f"polygon edges {a} and {b} cross (not simple)")


def parse_arena(doc: dict[str, Any], path: str = "<arena>") -> Arena:
    """Validate an arena TOML document (already parsed); ``path`` names it in errors."""
    name = doc.get("name")
    if not isinstance(name, str) or not name:
        raise _err(path, "name", "must be a non-empty string")
    if "size" not in doc:
        raise _err(path, "size", "missing")
    w, hgt = _point(path, "size", doc["size"])
    if not (w > 0 and hgt > 0):
        raise _err(path, "size", "width and height must be > 0")
    if max(w, hgt) > MAX_ARENA_CM:
        raise _err(path, "size", f"{w:g} x {hgt:g} cm: at most {MAX_ARENA_CM:g} cm a side "
                   "(the grids of a larger floor do not fit in memory)")
    obs_doc = doc.get("obstacles", [])
    if not isinstance(obs_doc, list):
        raise _err(path, "obstacles", "must be an array of tables [[obstacles]]")
    if len(obs_doc) > MAX_OBSTACLES:
        raise _err(path, "obstacles", f"{len(obs_doc)} obstacles, at most {MAX_OBSTACLES}")
    obstacles: list[Obstacle] = []
    for k, o in enumerate(obs_doc):
        f = f"obstacles[{k}]"
        if not isinstance(o, dict):
            raise _err(path, f, "must be a table")
        kind = o.get("kind")
        if kind == "polygon":
            pts_doc = o.get("points")
            if not isinstance(pts_doc, list) or len(pts_doc) < 3:
                raise _err(path, f"{f}.points", "must list at least 3 points [x, y]")
            if len(pts_doc) > MAX_POLYGON_POINTS:
                raise _err(path, f"{f}.points", f"{len(pts_doc)} points, at most "
                           f"{MAX_POLYGON_POINTS}")
            pts = tuple(_point(path, f"{f}.points[{m}]", p) for m, p in enumerate(pts_doc))
            arr = np.asarray(pts, dtype=float)
            if len({p for p in pts}) != len(pts):
                raise _err(path, f"{f}.points", "repeated vertex")
            _check_simple(path, f"{f}.points", arr)
            lo, hi = tuple(arr.min(axis=0)), tuple(arr.max(axis=0))
            obstacles.append(Polygon(points=pts))
        elif kind == "circle":
            if "center" not in o:
                raise _err(path, f"{f}.center", "missing")
            c = _point(path, f"{f}.center", o["center"])
            if "radius" not in o:
                raise _err(path, f"{f}.radius", "missing")
            r = _num(path, f"{f}.radius", o["radius"])
            if not r > 0:
                raise _err(path, f"{f}.radius", "must be > 0")
            lo, hi = (c[0] - r, c[1] - r), (c[0] + r, c[1] + r)
            obstacles.append(Circle(center=c, radius=r))
        else:
            raise _err(path, f"{f}.kind", f"must be 'polygon' or 'circle', got {kind!r}")
        if hi[0] <= 0 or hi[1] <= 0 or lo[0] >= w or lo[1] >= hgt:
            raise _err(path, f, f"lies wholly outside the {w:g} x {hgt:g} cm arena")
    sources: list[Source] = []
    if "source" in doc and "sources" in doc:
        raise _err(path, "sources", "give either [source] or [[sources]], not both")
    if "source" in doc:
        sources.append(_source(path, "source", doc["source"], w, hgt))
    if "sources" in doc:
        sd = doc["sources"]
        if not isinstance(sd, list) or not sd:
            raise _err(path, "sources", "must be a non-empty array of tables [[sources]]")
        if len(sd) > MAX_SOURCES:
            raise _err(path, "sources", f"{len(sd)} sources, at most {MAX_SOURCES}")
        sources += [_source(path, f"sources[{k}]", t, w, hgt) for k, t in enumerate(sd)]
    return Arena(name=name, size=(w, hgt), obstacles=tuple(obstacles),
                 source=sources[0] if sources else None, sources=tuple(sources))


def _source(path: str, f: str, s: Any, w: float, hgt: float) -> Source:
    """One ``[source]`` / ``[[sources]]`` table (``f`` names it in errors)."""
    if not isinstance(s, dict):
        raise _err(path, f, "must be a table")
    if "position" not in s:
        raise _err(path, f"{f}.position", "missing")
    pos = _point(path, f"{f}.position", s["position"])
    strength = _num(path, f"{f}.strength", s.get("strength", 1.0))
    if not strength > 0:
        raise _err(path, f"{f}.strength", "must be > 0")
    if not (0 < pos[0] < w and 0 < pos[1] < hgt):
        raise _err(path, f"{f}.position", "outside the arena")
    return Source(position=pos, strength=strength)


def load_arena(path: str | os.PathLike[str]) -> Arena:
    """Read and validate an arena TOML file; raises :class:`ArenaError` naming file and field."""
    p = str(path)
    try:
        doc = tomllib.loads(Path(p).read_text(encoding="utf-8"))
    except OSError as exc:
        raise ArenaError(f"{p}: cannot read: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise ArenaError(f"{p}: not UTF-8 text (byte {exc.start})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ArenaError(f"{p}: not valid TOML: {exc}") from exc
    return parse_arena(doc, p)


# -- geometry ------------------------------------------------------------------------------


def _inside_polygon(px: np.ndarray, py: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Even-odd test for points (any shape) against polygon ``pts`` (n, 2); any orientation."""
    inside = np.zeros(px.shape, dtype=bool)
    n = len(pts)
    for a in range(n):
        x1, y1 = pts[a]
        x2, y2 = pts[(a + 1) % n]
        if y1 == y2:
            continue
        cond = (py >= min(y1, y2)) & (py < max(y1, y2))
        xc = x1 + (py - y1) * (x2 - x1) / (y2 - y1)
        inside ^= cond & (px < xc)
    return inside


def _dist_segments(px: np.ndarray, py: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Distance (cm) from points (any shape) to the closed polyline of ``pts`` (n, 2)."""
    d = np.full(px.shape, np.inf)
    n = len(pts)
    for a in range(n):
        ax, ay = pts[a]
        bx, by = pts[(a + 1) % n]
        ex, ey = bx - ax, by - ay
        ll = ex * ex + ey * ey
        t = np.clip(((px - ax) * ex + (py - ay) * ey) / ll, 0.0, 1.0)
        d = np.minimum(d, np.hypot(px - ax - t * ex, py - ay - t * ey))
    return d


def obstacle_distance(arena: Arena, px: np.ndarray, py: np.ndarray) -> np.ndarray:
    """Signed-free distance (cm) from points to the nearest obstacle, 0 inside obstacles.

    Walls are not included (see :func:`clearance_at`). Shape of ``px``.
    """
    px = np.asarray(px, dtype=float)
    py = np.asarray(py, dtype=float)
    d = np.full(px.shape, np.inf)
    for ob in arena.obstacles:
        if isinstance(ob, Circle):
            r = np.hypot(px - ob.center[0], py - ob.center[1]) - ob.radius
            d = np.minimum(d, np.maximum(r, 0.0))
        else:
            pts = np.asarray(ob.points, dtype=float)
            dist = _dist_segments(px, py, pts)
            dist[_inside_polygon(px, py, pts)] = 0.0
            d = np.minimum(d, dist)
    return d


def clearance_at(arena: Arena, points: np.ndarray) -> np.ndarray:
    """Clearance (cm) at points (m, 2): distance to the nearest obstacle or wall, 0 inside.

    Exact geometric distance (not a distance transform of the raster). Returns (m,).
    """
    p = np.asarray(points, dtype=float).reshape(-1, 2)
    px, py = p[:, 0], p[:, 1]
    walls = np.minimum.reduce([px, arena.width - px, py, arena.height - py])
    return np.maximum(np.minimum(obstacle_distance(arena, px, py), walls), 0.0)


def clearance(arena: Arena, h: float) -> np.ndarray:
    """Clearance field (ny, nx) in cm on the grid of spacing ``h``: exact distance from each
    node to the nearest obstacle or wall, 0 inside obstacles and on walls."""
    g = Grid.for_arena(arena, h)
    X, Y = g.mesh()
    return clearance_at(arena, np.stack([X.ravel(), Y.ravel()], axis=1)).reshape(g.shape)


def free_mask(arena: Arena, h: float, inflation: float = 0.0) -> np.ndarray:
    """Free nodes (ny, nx) bool on the grid of spacing ``h``.

    A node is free when its clearance exceeds ``inflation`` cm (0: merely outside every closed
    obstacle and off the walls). Border nodes are walls and never free. Non-convex polygons
    are resolved exactly by an even-odd test at each node.
    """
    if inflation < 0:
        raise ValueError("inflation must be >= 0")
    c = clearance(arena, h)
    m = c > inflation + 1e-9
    m[0, :] = m[-1, :] = False
    m[:, 0] = m[:, -1] = False
    return m


def inflate(arena: Arena, h: float, half_width: float) -> np.ndarray:
    """Free mask for the car's reference point when the car is ``half_width`` cm wide on
    each side: nodes whose clearance exceeds ``half_width``. Shape (ny, nx)."""
    return free_mask(arena, h, inflation=half_width)


def is_free_point(arena: Arena, xy: tuple[float, float], margin: float = 0.0) -> bool:
    """Is the point strictly inside the floor and outside every obstacle (by ``margin`` cm)?"""
    return bool(clearance_at(arena, np.array([xy], dtype=float))[0] > margin)
