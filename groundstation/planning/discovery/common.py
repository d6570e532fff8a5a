"""Grid helpers shared by the strategies: bilinear sampling, reachable mask, primitives,
geodesic distances. Pure numpy/scipy."""

from __future__ import annotations

import math

import numpy as np
import scipy.ndimage as ndi
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph

from groundstation.planning.discovery.api import DiscoveryProblem, Primitive

__all__ = [
    "Geodesic",
    "away_from",
    "bilinear",
    "earlier_nearby",
    "integrate_primitive",
    "node_xy",
    "primitive_free",
    "primitive_points",
    "reachable_mask",
]


def node_xy(shape: tuple[int, int], h: float) -> tuple[np.ndarray, np.ndarray]:
    """Node coordinates (X, Y), each (ny, nx) cm: node (i, j) at (j*h, i*h)."""
    ny, nx = shape
    return np.meshgrid(np.arange(nx) * h, np.arange(ny) * h)


def bilinear(field: np.ndarray, h: float, points_xy: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``field`` (..., ny, nx) at points (m, 2) cm -> (..., m).

    Points are clamped to the grid.
    """
    f = np.asarray(field, dtype=float)
    p = np.asarray(points_xy, dtype=float).reshape(-1, 2)
    ny, nx = f.shape[-2:]
    fx = np.clip(p[:, 0] / h, 0.0, nx - 1.0)
    fy = np.clip(p[:, 1] / h, 0.0, ny - 1.0)
    j0 = np.minimum(np.floor(fx).astype(np.int64), nx - 2)
    i0 = np.minimum(np.floor(fy).astype(np.int64), ny - 2)
    tx, ty = fx - j0, fy - i0
    return (
        f[..., i0, j0] * (1 - tx) * (1 - ty)
        + f[..., i0, j0 + 1] * tx * (1 - ty)
        + f[..., i0 + 1, j0] * (1 - tx) * ty
        + f[..., i0 + 1, j0 + 1] * tx * ty
    )


def away_from(
    X: np.ndarray, Y: np.ndarray, points: list[tuple[float, float]], radius: float
) -> np.ndarray:
    """(ny, nx) bool: the nodes (coordinates ``X``, ``Y`` cm) at least ``radius`` cm from
    every point of ``points`` (all True when there are none)."""
    out = np.ones(X.shape, dtype=bool)
    for px, py in points:
        out &= (X - px) ** 2 + (Y - py) ** 2 >= radius * radius
    return out


def earlier_nearby(points_xy: np.ndarray, radius: float) -> np.ndarray:
    """For each stop k of ``points_xy`` (m, 2) cm: how many earlier stops lie within
    ``radius`` cm of it, (m,) int. A stop with 2 or more measures a point for the third time
    (the no-stall rule, ``docs/discovery.md``)."""
    p = np.asarray(points_xy, dtype=float).reshape(-1, 2)
    out = np.zeros(p.shape[0], dtype=np.int64)
    for k in range(1, p.shape[0]):
        d = np.hypot(p[:k, 0] - p[k, 0], p[:k, 1] - p[k, 1])
        out[k] = int(np.sum(d < radius))
    return out


def reachable_mask(problem: DiscoveryProblem) -> np.ndarray:
    """Where targets may be placed: ``problem.reachable`` or ``free`` eroded by
    ``problem.clearance_cm`` (Euclidean distance to the nearest non-free node). (ny, nx) bool.
    """
    if problem.reachable is not None:
        r = np.asarray(problem.reachable, dtype=bool)
        if r.shape != problem.free.shape:
            raise ValueError("reachable must have the shape of free")
        return r & problem.free
    dist = ndi.distance_transform_edt(problem.free) * problem.h
    return np.asarray(dist > problem.clearance_cm, dtype=bool)


def integrate_primitive(
    pose: tuple[float, float, float], prim: Primitive
) -> tuple[float, float, float]:
    """End pose (x, y, theta) after ``prim`` from ``pose``: an exact arc of curvature
    ``prim.curvature`` (heading changes by curvature * signed length)."""
    x, y, th = pose
    ell = prim.direction * prim.distance
    k = prim.curvature
    th1 = th + k * ell
    if abs(k) < 1e-12:
        return (x + ell * math.cos(th), y + ell * math.sin(th), th1)
    return (x + (math.sin(th1) - math.sin(th)) / k, y - (math.cos(th1) - math.cos(th)) / k, th1)


def primitive_points(
    pose: tuple[float, float, float], prim: Primitive, step: float = 0.5
) -> np.ndarray:
    """Points (m, 2) cm along ``prim`` from ``pose``, every ``step`` cm, both ends included."""
    n = max(2, math.ceil(prim.distance / step) + 1)
    out = np.empty((n, 2))
    for i, s in enumerate(np.linspace(0.0, prim.distance, n)):
        q = integrate_primitive(pose, Primitive(prim.curvature, prim.direction, float(s)))
        out[i] = q[:2]
    return out


def primitive_free(
    mask: np.ndarray, h: float, pose: tuple[float, float, float], prim: Primitive
) -> bool:
    """Does the arc of ``prim`` from ``pose`` stay on ``mask`` (nearest node test)?"""
    pts = primitive_points(pose, prim)
    ny, nx = mask.shape
    j = np.rint(pts[:, 0] / h).astype(np.int64)
    i = np.rint(pts[:, 1] / h).astype(np.int64)
    if np.any((i < 0) | (i >= ny) | (j < 0) | (j >= nx)):
        return False
    return bool(np.all(mask[i, j]))


class Geodesic:
    """Shortest-path distances on a mask (8-connected grid graph, edge lengths h and h*sqrt 2).

    A cheap travel-distance proxy for the car: it ignores the turning radius (callers add a
    heading penalty).
    """

    def __init__(self, mask: np.ndarray, h: float):
        mask = np.asarray(mask, dtype=bool)
        self.mask = mask
        self.h = float(h)
        ny, nx = mask.shape
        idx = np.full(mask.shape, -1, dtype=np.int64)
        fi, fj = np.nonzero(mask)
        idx[fi, fj] = np.arange(fi.size)
        self.index = idx
        rows, cols, vals = [], [], []
        for di, dj in ((0, 1), (1, 0), (1, 1), (1, -1)):
            ii, jj = fi + di, fj + dj
            ok = (ii >= 0) & (ii < ny) & (jj >= 0) & (jj < nx)
            a = idx[fi[ok], fj[ok]]
            b = idx[ii[ok], jj[ok]]
            m = b >= 0
            rows.append(a[m])
            cols.append(b[m])
            vals.append(np.full(int(m.sum()), self.h * math.hypot(di, dj)))
        n = fi.size
        g = sp.coo_matrix(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)
        )
        self.graph = g.tocsr()

    def nearest_node(self, xy: tuple[float, float]) -> int:
        """Index (into the mask's nodes) of the mask node nearest to ``xy``."""
        fi, fj = np.nonzero(self.mask)
        d2 = (fj * self.h - xy[0]) ** 2 + (fi * self.h - xy[1]) ** 2
        return int(np.argmin(d2))

    def from_point(self, xy: tuple[float, float]) -> np.ndarray:
        """Geodesic distance (ny, nx) cm from ``xy`` (via its nearest mask node, plus the
        straight hop to it); ``inf`` off the mask or unreachable."""
        k = self.nearest_node(xy)
        d = csgraph.dijkstra(self.graph, directed=False, indices=k)
        fi, fj = np.nonzero(self.mask)
        hop = math.hypot(fj[k] * self.h - xy[0], fi[k] * self.h - xy[1])
        out = np.full(self.mask.shape, np.inf)
        out[fi, fj] = d + hop
        return out
