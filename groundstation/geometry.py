"""Geometry every layer of the ground station shares: the car's pose, angle wrap, arcs,
polylines, the clearance lookup, and the car's own geometry (:class:`CarGeometry`).

Units: cm, s, radians (counter-clockwise from +x); curvature in 1/cm (+ = left). Pure: numpy
and the standard library only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["CarGeometry", "ClearanceMap", "Pose", "arc_points", "polyline_length",
           "polyline_prefix", "wrap_angle"]


@dataclass(frozen=True, slots=True, kw_only=True)
class Pose:
    """Pose of the car's reference point (the roof tag's centre): ``x``, ``y`` cm in the floor
    frame, ``theta`` rad counter-clockwise from +x, ``t`` s (capture time, the clock of whoever
    made it). Keyword fields only, so that no two call sites can disagree on the order."""

    x: float
    y: float
    theta: float
    t: float

    @property
    def xytheta(self) -> tuple[float, float, float]:
        """``(x, y, theta)``: the pose as the planner and the strategies take it."""
        return (self.x, self.y, self.theta)


@dataclass(frozen=True, kw_only=True)
class CarGeometry:
    """What the planner, the controller and discovery must agree on about the car (read from
    ``testbed.toml`` ``[car]`` and handed to each of them).

    Attributes:
        turning_radius: the car's minimum turning radius, cm (|curvature| <= 1/turning_radius).
        inflation: clearance the planner keeps between the reference point and obstacles or
            walls, cm (the car's corners are sqrt(3.5^2 + 1.9^2) = 4 cm from it, plus margin).
        min_clearance: smallest clearance of the reference point the controller allows along
            the arc it is about to drive, cm.
        speed_limit: the car's top speed, cm/s.
        sensor_offset: the floor sensor relative to the reference point, (forward, left) cm.
        half_width: half the car's width, cm.
        length: the car's length, cm.
    """

    turning_radius: float = 15.0
    inflation: float = 6.0
    min_clearance: float = 4.0
    speed_limit: float = 15.0
    sensor_offset: tuple[float, float] = (0.0, 0.0)
    half_width: float = 1.9
    length: float = 7.0

    def __post_init__(self) -> None:
        for name in ("turning_radius", "speed_limit", "half_width", "length"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"CarGeometry.{name} must be finite and > 0, got {v!r}")
        for name in ("inflation", "min_clearance"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"CarGeometry.{name} must be finite and >= 0, got {v!r}")


def wrap_angle(a: float) -> float:
    """``a`` wrapped into [-pi, pi), rad."""
    return (a + math.pi) % (2 * math.pi) - math.pi


def polyline_length(points: object) -> float:
    """Length (cm) of the polyline through ``points`` ((n, 2+) cm, or a list of (x, y));
    0 for fewer than two points."""
    p = np.asarray(points, dtype=float)
    if len(p) < 2:
        return 0.0
    return float(np.hypot(np.diff(p[:, 0]), np.diff(p[:, 1])).sum())


def polyline_prefix(points: np.ndarray, length: float) -> np.ndarray:
    """The points of the polyline ``points`` ((n, 2+) cm) whose distance along it from the
    first is at most ``length`` cm (the first always)."""
    p = np.asarray(points, dtype=float)
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(p[:, 0]), np.diff(p[:, 1])))])
    return p[cum <= length]


def arc_points(x: float, y: float, theta: float, curvature: float, length: float,
               step: float = 1.0) -> np.ndarray:
    """Points ``[n, 2]`` along the arc of signed ``length`` (negative = reverse) from the pose,
    at most ``step`` apart, the start included."""
    n = max(1, math.ceil(abs(length) / step))
    s = np.linspace(0.0, length, n + 1)
    k = curvature
    if abs(k) < 1e-9:
        px = x + s * math.cos(theta)
        py = y + s * math.sin(theta)
    else:
        th = theta + k * s
        px = x + (np.sin(th) - math.sin(theta)) / k
        py = y - (np.cos(th) - math.cos(theta)) / k
    return np.stack([px, py], axis=1)


class ClearanceMap:
    """Distance to the nearest obstacle or wall, cm, looked up at arbitrary floor points.

    ``clearance[iy, ix]`` is the value at ``(x0 + ix * h, y0 + iy * h)`` (row 0 at the bottom);
    points outside the grid have clearance 0. Built from a free mask with
    :meth:`from_free_mask` (exact Euclidean distance transform).
    """

    def __init__(self, clearance: np.ndarray, h: float, origin: tuple[float, float] = (0.0, 0.0)
                 ) -> None:
        if clearance.ndim != 2:
            raise ValueError("clearance must be a 2-D array [ny, nx]")
        self.clearance = np.ascontiguousarray(clearance, dtype=np.float64)
        self.h = float(h)
        self.origin = (float(origin[0]), float(origin[1]))

    @classmethod
    def from_free_mask(cls, free: np.ndarray, h: float,
                       origin: tuple[float, float] = (0.0, 0.0)) -> ClearanceMap:
        """``free[iy, ix]`` True where the floor is free (nodes at ``origin + (ix, iy) * h``).
        The grid's outer border counts as wall."""
        from scipy.ndimage import distance_transform_edt

        padded = np.zeros((free.shape[0] + 2, free.shape[1] + 2), dtype=bool)
        padded[1:-1, 1:-1] = free
        dist = distance_transform_edt(padded) * h
        # Distance to the nearest non-free node minus half a cell: the wall lies between nodes.
        clr = np.maximum(dist[1:-1, 1:-1] - 0.5 * h, 0.0)
        clr[~free] = 0.0
        return cls(clr, h, origin)

    def __call__(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinear clearance at points ``(x, y)`` (same-shape arrays), cm."""
        c = self.clearance
        ny, nx = c.shape
        fx = (np.asarray(x, dtype=np.float64) - self.origin[0]) / self.h
        fy = (np.asarray(y, dtype=np.float64) - self.origin[1]) / self.h
        inside = (fx >= 0) & (fy >= 0) & (fx <= nx - 1) & (fy <= ny - 1)
        fx = np.clip(fx, 0, nx - 1)
        fy = np.clip(fy, 0, ny - 1)
        ix = np.minimum(fx.astype(np.int64), nx - 2) if nx > 1 else np.zeros_like(fx, np.int64)
        iy = np.minimum(fy.astype(np.int64), ny - 2) if ny > 1 else np.zeros_like(fy, np.int64)
        ax = fx - ix
        ay = fy - iy
        ix1 = np.minimum(ix + 1, nx - 1)
        iy1 = np.minimum(iy + 1, ny - 1)
        v = ((1 - ax) * (1 - ay) * c[iy, ix] + ax * (1 - ay) * c[iy, ix1]
             + (1 - ax) * ay * c[iy1, ix] + ax * ay * c[iy1, ix1])
        return np.where(inside, v, 0.0)
