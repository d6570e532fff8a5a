"""The emulator's own readers for the shared data files: ``config/testbed.toml``, arena TOML
files and ``floor.toml`` + its image.

The ground station has its own readers; the two implementations meet only in the files. Every
reader raises :class:`ConfigError` with a one-line message naming the file and the field.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

DEFAULT_TESTBED = Path(__file__).resolve().parents[1] / "config" / "testbed.toml"


class ConfigError(ValueError):
    """A data file is missing, malformed or inconsistent (message names file and field)."""


def _load_toml(path: Path) -> dict[str, Any]:
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text (byte {exc.start})") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror})") from None


def _num(path: Path, field: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ConfigError(f"{path}: field '{field}' must be a finite number, got {value!r}")
    return float(value)


def _pair(path: Path, field: str, value: Any) -> tuple[float, float]:
    if not isinstance(value, list) or len(value) != 2:
        raise ConfigError(f"{path}: field '{field}' must be a list of two numbers")
    return (_num(path, field, value[0]), _num(path, field, value[1]))


def _req(path: Path, table: dict[str, Any], key: str, prefix: str = "") -> Any:
    if not isinstance(table, dict):
        raise ConfigError(f"{path}: field '{prefix.rstrip('.') or key}' must be a table")
    if key not in table:
        raise ConfigError(f"{path}: missing field '{prefix}{key}'")
    return table[key]


# ----------------------------------------------------------------------------------- testbed
@dataclass(frozen=True)
class Marker:
    """A square ArUco marker lying in a horizontal plane; ``center`` in floor cm."""

    id: int
    center: tuple[float, float]
    size: float


@dataclass(frozen=True)
class CameraPlacement:
    height: float
    nadir: tuple[float, float]
    resolution: tuple[int, int]
    fps: float


@dataclass(frozen=True)
class CarLimits:
    min_turning_radius: float = 15.0
    max_speed: float = 15.0
    half_width: float = 1.9
    length: float = 7.0
    sensor_offset: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True)
class CharucoBoard:
    """The camera-calibration board (testbed.toml [charuco]): squares (columns, rows), the
    chessboard square and the marker inside it (cm), an ArUco dictionary name."""

    squares: tuple[int, int] = (9, 6)
    square_size: float = 4.0
    marker_size: float = 3.0
    dictionary: str = "DICT_5X5_100"


@dataclass(frozen=True)
class Testbed:
    dictionary: str
    corner_markers: tuple[Marker, ...]
    roof_tag: Marker
    roof_tag_height: float
    camera: CameraPlacement
    car: CarLimits
    charuco: CharucoBoard = CharucoBoard()


def load_testbed(path: str | Path = DEFAULT_TESTBED) -> Testbed:
    p = Path(path)
    d = _load_toml(p)
    aruco = _req(p, d, "aruco")
    dictionary = _req(p, aruco, "dictionary", "aruco.")
    if not isinstance(dictionary, str) or not hasattr(cv2.aruco, dictionary):
        raise ConfigError(f"{p}: field 'aruco.dictionary' is not a cv2.aruco dictionary name")
    corners = []
    markers = _req(p, d, "corner_markers")
    if not isinstance(markers, list):
        raise ConfigError(f"{p}: field 'corner_markers' must be an array of tables")
    for i, m in enumerate(markers):
        f = f"corner_markers[{i}]."
        corners.append(Marker(int(_num(p, f + "id", _req(p, m, "id", f))),
                              _pair(p, f + "center", _req(p, m, "center", f)),
                              _num(p, f + "size", _req(p, m, "size", f))))
    if len(corners) != 4:
        raise ConfigError(f"{p}: field 'corner_markers' must list four markers")
    tag = _req(p, d, "roof_tag")
    roof = Marker(int(_num(p, "roof_tag.id", _req(p, tag, "id", "roof_tag."))), (0.0, 0.0),
                  _num(p, "roof_tag.size", _req(p, tag, "size", "roof_tag.")))
    tag_h = _num(p, "roof_tag.height", _req(p, tag, "height", "roof_tag."))
    cam = _req(p, d, "camera")
    res = _pair(p, "camera.resolution", _req(p, cam, "resolution", "camera."))
    camera = CameraPlacement(_num(p, "camera.height", _req(p, cam, "height", "camera.")),
                             _pair(p, "camera.nadir", _req(p, cam, "nadir", "camera.")),
                             (int(res[0]), int(res[1])),
                             _num(p, "camera.fps", cam.get("fps", 30.0)))
    if camera.height <= tag_h + 1.0:
        raise ConfigError(f"{p}: field 'camera.height' must be well above the roof tag")
    c = d.get("car", {})
    if not isinstance(c, dict):
        raise ConfigError(f"{p}: field 'car' must be a table")
    car = CarLimits(
        min_turning_radius=_num(p, "car.min_turning_radius", c.get("min_turning_radius", 15.0)),
        max_speed=_num(p, "car.max_speed", c.get("max_speed", 15.0)),
        half_width=_num(p, "car.half_width", c.get("half_width", 1.9)),
        length=_num(p, "car.length", c.get("length", 7.0)),
        sensor_offset=_pair(p, "car.sensor_offset", c.get("sensor_offset", [0.0, 0.0])),
    )
    if car.min_turning_radius <= 0 or car.max_speed <= 0:
        raise ConfigError(f"{p}: fields 'car.min_turning_radius' and 'car.max_speed' must be > 0")
    ch = d.get("charuco", {})
    sq = _pair(p, "charuco.squares", ch.get("squares", [9, 6]))
    board = CharucoBoard((int(sq[0]), int(sq[1])),
                         _num(p, "charuco.square_size", ch.get("square_size", 4.0)),
                         _num(p, "charuco.marker_size", ch.get("marker_size", 3.0)),
                         str(ch.get("dictionary", "DICT_5X5_100")))
    if not hasattr(cv2.aruco, board.dictionary):
        raise ConfigError(f"{p}: field 'charuco.dictionary' is not a cv2.aruco dictionary name")
    if not 0 < board.marker_size < board.square_size or min(board.squares) < 2:
        raise ConfigError(f"{p}: field 'charuco': need >= 2x2 squares and "
                          "0 < marker_size < square_size")
    return Testbed(dictionary, tuple(corners), roof, tag_h, camera, car, board)


# ------------------------------------------------------------------------------------- arena
@dataclass(frozen=True)
class Polygon:
    points: tuple[tuple[float, float], ...]


@dataclass(frozen=True)
class Circle:
    center: tuple[float, float]
    radius: float


@dataclass(frozen=True)
class Arena:
    name: str
    size: tuple[float, float]
    obstacles: tuple[Polygon | Circle, ...]


#: Limits that keep a bad arena file from exhausting memory or time: the side (cm; the
#: testbed's floor is 140 cm, the camera and the floor image scale with it), the number of
#: obstacles and of a polygon's vertices.
MAX_ARENA_CM = 1000.0
MAX_OBSTACLES = 200
MAX_POLYGON_POINTS = 500


def _proper_cross(a: tuple[float, float], b: tuple[float, float], c: tuple[float, float],
                  d: tuple[float, float]) -> bool:
    def orient(p: tuple[float, float], q: tuple[float, float], r: tuple[float, float]) -> float:
        return (q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0])

    return (orient(c, d, a) * orient(c, d, b) < 0) and (orient(a, b, c) * orient(a, b, d) < 0)


def _check_polygon(p: Path, f: str, pts: tuple[tuple[float, float], ...]) -> None:
    """A simple polygon, as the ground station requires: no repeated vertex, non-zero area,
    no two edges crossing."""
    n = len(pts)
    if len(set(pts)) != n:
        raise ConfigError(f"{p}: field '{f}points' has a repeated vertex")
    area2 = sum(pts[k][0] * pts[(k + 1) % n][1] - pts[(k + 1) % n][0] * pts[k][1]
                for k in range(n))
    if abs(area2) < 1e-12:
        raise ConfigError(f"{p}: field '{f}points' has zero area")
    for a in range(n):
        for b in range(a + 2, n):
            if a == 0 and b == n - 1:
                continue
            if _proper_cross(pts[a], pts[(a + 1) % n], pts[b], pts[(b + 1) % n]):
                raise ConfigError(f"{p}: field '{f}points': edges {a} and {b} cross "
                                  "(not a simple polygon)")


def load_arena(path: str | Path) -> Arena:
    p = Path(path)
    d = _load_toml(p)
    size = _pair(p, "size", _req(p, d, "size"))
    if size[0] <= 0 or size[1] <= 0:
        raise ConfigError(f"{p}: field 'size' must be positive")
    if max(size) > MAX_ARENA_CM:
        raise ConfigError(f"{p}: field 'size' {size[0]:g} x {size[1]:g} cm: at most "
                          f"{MAX_ARENA_CM:g} cm a side")
    obs = d.get("obstacles", [])
    if not isinstance(obs, list):
        raise ConfigError(f"{p}: field 'obstacles' must be an array of tables [[obstacles]]")
    if len(obs) > MAX_OBSTACLES:
        raise ConfigError(f"{p}: field 'obstacles': {len(obs)} obstacles, at most "
                          f"{MAX_OBSTACLES}")
    obstacles: list[Polygon | Circle] = []
    for i, o in enumerate(obs):
        f = f"obstacles[{i}]."
        if not isinstance(o, dict):
            raise ConfigError(f"{p}: field 'obstacles[{i}]' must be a table")
        kind = _req(p, o, "kind", f)
        if kind == "polygon":
            pts = _req(p, o, "points", f)
            if not isinstance(pts, list) or len(pts) < 3:
                raise ConfigError(f"{p}: field '{f}points' needs at least three points")
            if len(pts) > MAX_POLYGON_POINTS:
                raise ConfigError(f"{p}: field '{f}points': {len(pts)} points, at most "
                                  f"{MAX_POLYGON_POINTS}")
            poly = tuple(_pair(p, f"{f}points[{j}]", q) for j, q in enumerate(pts))
            _check_polygon(p, f, poly)
            lo = (min(q[0] for q in poly), min(q[1] for q in poly))
            hi = (max(q[0] for q in poly), max(q[1] for q in poly))
            obstacles.append(Polygon(poly))
        elif kind == "circle":
            r = _num(p, f + "radius", _req(p, o, "radius", f))
            if r <= 0:
                raise ConfigError(f"{p}: field '{f}radius' must be > 0")
            c = _pair(p, f + "center", _req(p, o, "center", f))
            lo, hi = (c[0] - r, c[1] - r), (c[0] + r, c[1] + r)
            obstacles.append(Circle(c, r))
        else:
            raise ConfigError(f"{p}: field '{f}kind' must be 'polygon' or 'circle', got {kind!r}")
        if hi[0] <= 0 or hi[1] <= 0 or lo[0] >= size[0] or lo[1] >= size[1]:
            raise ConfigError(f"{p}: field 'obstacles[{i}]' lies wholly outside the "
                              f"{size[0]:g} x {size[1]:g} cm arena")
    return Arena(str(d.get("name", p.stem)), size, tuple(obstacles))


# ------------------------------------------------------------------------------------- floor
@dataclass(frozen=True)
class Floor:
    """The printed floor: ``gray[row, col]`` uint8, row 0 at the top edge y = size[1]."""

    gray: np.ndarray
    size: tuple[float, float]
    arena: str | None = None
    """The name of the arena the floor was rendered for (``arena`` in floor.toml)."""

    @property
    def px_per_cm(self) -> tuple[float, float]:
        h, w = self.gray.shape
        return (w / self.size[0], h / self.size[1])


def load_floor(path: str | Path) -> Floor:
    p = Path(path)
    d = _load_toml(p)
    fmt = _req(p, d, "format")
    if fmt != 1:
        raise ConfigError(f"{p}: field 'format' must be 1, got {fmt!r}")
    image = _req(p, d, "image")
    if not isinstance(image, str):
        raise ConfigError(f"{p}: field 'image' must be a file name")
    size = _pair(p, "size", _req(p, d, "size"))
    pixels = _pair(p, "pixels", _req(p, d, "pixels"))
    img_path = (p.parent / image)
    img = cv2.imread(str(img_path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise ConfigError(f"{p}: field 'image': cannot read {image!r}")
    if (img.shape[1], img.shape[0]) != (int(pixels[0]), int(pixels[1])):
        raise ConfigError(f"{p}: field 'pixels' says {int(pixels[0])}x{int(pixels[1])} but "
                          f"{image} is {img.shape[1]}x{img.shape[0]}")
    if size[0] <= 0 or size[1] <= 0:
        raise ConfigError(f"{p}: field 'size' must be positive")
    arena = d.get("arena")
    if arena is not None and not isinstance(arena, str):
        raise ConfigError(f"{p}: field 'arena' must be the arena's name")
    return Floor(np.ascontiguousarray(img, dtype=np.uint8), size, arena)


def check_floor_matches(floor: Floor, arena: Arena, floor_path: str | Path,
                        arena_path: str | Path) -> None:
    """Refuse a floor rendered for another arena or of another size than the arena."""
    if floor.arena is not None and floor.arena != arena.name:
        raise ConfigError(f"{floor_path}: field 'arena' is {floor.arena!r}, but {arena_path} "
                          f"is {arena.name!r}")
    if any(abs(a - b) > 1e-6 * max(1.0, b) for a, b in zip(floor.size, arena.size,
                                                            strict=True)):
        raise ConfigError(f"{floor_path}: field 'size' {floor.size[0]:g} x {floor.size[1]:g} "
                          f"cm differs from {arena_path}'s {arena.size[0]:g} x "
                          f"{arena.size[1]:g} cm")


def write_floor(path: str | Path, gray: np.ndarray, size: tuple[float, float],
                arena: str = "test") -> Path:
    """Write ``gray`` as ``<stem>.png`` beside a ``floor.toml`` (tests and tools)."""
    p = Path(path)
    png = p.with_suffix(".png")
    cv2.imwrite(str(png), gray)
    p.write_text(f'format = 1\nimage = "{png.name}"\narena = "{arena}"\n'
                 f"size = [{size[0]}, {size[1]}]\npixels = [{gray.shape[1]}, {gray.shape[0]}]\n")
    return p
