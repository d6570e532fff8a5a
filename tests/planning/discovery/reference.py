"""Slow, obvious references for the discovery tests: a dense 5-point Laplacian on a tiny grid."""

from __future__ import annotations

import math

import numpy as np


def box_mask(ny: int, nx: int, block: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """Free mask (ny, nx): everything but the border, minus an optional block (i0, i1, j0, j1)."""
    m = np.ones((ny, nx), dtype=bool)
    m[0, :] = m[-1, :] = m[:, 0] = m[:, -1] = False
    if block is not None:
        i0, i1, j0, j1 = block
        m[i0:i1, j0:j1] = False
    return m


def bilinear_weights(shape: tuple[int, int], h: float, xy: tuple[float, float]) -> np.ndarray:
    """(ny, nx) weights of the bilinear spread of a unit point at ``xy``."""
    w = np.zeros(shape)
    fx, fy = xy[0] / h, xy[1] / h
    j0, i0 = math.floor(fx), math.floor(fy)
    tx, ty = fx - j0, fy - i0
    w[i0, j0] += (1 - tx) * (1 - ty)
    w[i0, j0 + 1] += tx * (1 - ty)
    w[i0 + 1, j0] += (1 - tx) * ty
    w[i0 + 1, j0 + 1] += tx * ty
    return w


class DenseGreen:
    """G(z, .) by a dense solve of the 5-point Dirichlet Laplacian (a GreenSolver)."""

    def __init__(self, free: np.ndarray, h: float):
        self.free = free
        self.h = h
        idx = -np.ones(free.shape, dtype=int)
        fi, fj = np.nonzero(free)
        idx[fi, fj] = np.arange(fi.size)
        n = fi.size
        A = np.zeros((n, n))
        for k, (i, j) in enumerate(zip(fi, fj, strict=True)):
            A[k, k] = 4.0
            for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                ii, jj = i + di, j + dj
                if 0 <= ii < free.shape[0] and 0 <= jj < free.shape[1] and idx[ii, jj] >= 0:
                    A[k, idx[ii, jj]] = -1.0
        self.Ainv = np.linalg.inv(A)
        self.solves = 0

    def solve_many(self, points_xy: np.ndarray) -> np.ndarray:
        pts = np.asarray(points_xy, dtype=float).reshape(-1, 2)
        out = np.zeros((len(pts), *self.free.shape))
        for m, p in enumerate(pts):
            w = bilinear_weights(self.free.shape, self.h, (p[0], p[1]))[self.free]
            out[m][self.free] = self.Ainv @ w
            self.solves += 1
        return out

    def field(self, source: tuple[float, float], strength: float = 1.0) -> np.ndarray:
        return strength * self.solve_many(np.array([source]))[0]


def sample(field: np.ndarray, h: float, xy: tuple[float, float]) -> float:
    """Bilinear sample at one point, written out."""
    return float(np.sum(bilinear_weights(field.shape, h, xy) * field))
