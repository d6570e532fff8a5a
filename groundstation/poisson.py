"""Poisson problem (1) and its adjoint (3) on the masked grid: factor once, solve often.

``-Δu = c δ(x − S)`` in the free region, ``u = 0`` on walls and obstacles, discretized by the
5-point Laplacian on the free nodes of a :class:`groundstation.arena.Grid` (spacing ``h`` cm,
node (i, j) at x = j*h, y = i*h). Non-free neighbours are Dirichlet nodes holding 0. The point
source is a discrete delta: weight ``c / h**2`` at the nearest free node (``spread="nearest"``)
or split bilinearly over the four nodes of the cell that contains S (``spread="bilinear"``,
the default: u then depends smoothly on S).

The matrix ``A = -Δ_h`` is symmetric positive definite, so the discrete Green's function
``G(x, z) = (A^{-1})[x, z] / h**2`` is exactly symmetric: the adjoint problem (3) is the same
solve, and ``v_k = solve(z_k)`` gives ``G(z_k, y) = u_y(z_k)`` for *every* candidate source y
at once (one solve per measurement, not one per candidate). :meth:`PoissonSolver.solve_many`
batches several points into one call of the triangular solves.

Pure: numpy and scipy only. SuperLU (``scipy.sparse.linalg.splu``) with the
``MMD_AT_PLUS_A`` column ordering and symmetric mode is the factorization; see
``docs/numerics.md`` for timings and why.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

__all__ = ["PoissonSettings", "PoissonSolver", "sample"]


@dataclass(frozen=True)
class PoissonSettings:
    """Factorization settings.

    Attributes:
        permc_spec: SuperLU column ordering (``MMD_AT_PLUS_A`` measured ~2x faster than the
            default ``COLAMD`` on these grids).
        symmetric_mode: SuperLU's symmetric mode with diagonal pivoting (A is SPD).
    """

    permc_spec: str = "MMD_AT_PLUS_A"
    symmetric_mode: bool = True


class PoissonSolver:
    """The 5-point Dirichlet Laplacian on ``free`` (ny, nx) with spacing ``h`` cm, factored.

    Construction factors ``A`` once (the expensive part); every solve afterwards is a pair of
    triangular solves. Instances are immutable after construction.
    """

    def __init__(self, free: np.ndarray, h: float, settings: PoissonSettings | None = None):
        free = np.asarray(free, dtype=bool)
        if free.ndim != 2:
            raise ValueError("free must be a 2-D (ny, nx) mask")
        if not h > 0:
            raise ValueError("h must be > 0")
        self.settings = settings or PoissonSettings()
        self.free = free.copy()
        self.free.setflags(write=False)
        self.h = float(h)
        self.shape: tuple[int, int] = (int(free.shape[0]), int(free.shape[1]))
        ny, nx = self.shape
        idx = np.full(self.shape, -1, dtype=np.int64)
        fi, fj = np.nonzero(free)
        n = fi.size
        if n == 0:
            raise ValueError("no free nodes")
        idx[fi, fj] = np.arange(n)
        self.index = idx
        self.index.setflags(write=False)
        self.n = n
        rows = [np.arange(n)]
        cols = [np.arange(n)]
        vals = [np.full(n, 4.0)]
        for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            ii, jj = fi + di, fj + dj
            ok = (ii >= 0) & (ii < ny) & (jj >= 0) & (jj < nx)
            nb = np.full(n, -1, dtype=np.int64)
            nb[ok] = idx[ii[ok], jj[ok]]
            m = nb >= 0
            rows.append(np.arange(n)[m])
            cols.append(nb[m])
            vals.append(np.full(int(m.sum()), -1.0))
        A = sp.csc_matrix(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)
        )
        #: A = -Δ_h * h**2 (integer stencil 4, -1); u = A^{-1} (h**2 f).
        self.matrix = A
        opts = {"SymmetricMode": True} if self.settings.symmetric_mode else {}
        self._lu = spla.splu(
            A,
            permc_spec=self.settings.permc_spec,
            diag_pivot_thresh=0.0 if self.settings.symmetric_mode else 1.0,
            options=opts,
        )

    # -- right-hand sides -------------------------------------------------------------------
    def delta(self, point_xy: Sequence[float] | np.ndarray, spread: str = "bilinear") -> np.ndarray:
        """Discrete unit delta at ``point_xy`` (cm) as node weights (n,) summing to 1 over
        the free nodes it touches (weights on non-free nodes are dropped)."""
        x, y = float(point_xy[0]), float(point_xy[1])
        ny, nx = self.shape
        h = self.h
        w = np.zeros(self.n)
        if spread == "nearest":
            i = min(max(round(y / h), 0), ny - 1)
            j = min(max(round(x / h), 0), nx - 1)
            if self.index[i, j] < 0:
                raise ValueError(f"point ({x:g}, {y:g}) is not at a free node")
            w[self.index[i, j]] = 1.0
            return w
        if spread != "bilinear":
            raise ValueError("spread must be 'bilinear' or 'nearest'")
        fx, fy = x / h, y / h
        j0 = min(max(int(np.floor(fx)), 0), nx - 2)
        i0 = min(max(int(np.floor(fy)), 0), ny - 2)
        tx, ty = fx - j0, fy - i0
        if not (-1e-9 <= tx <= 1 + 1e-9 and -1e-9 <= ty <= 1 + 1e-9):
            raise ValueError(f"point ({x:g}, {y:g}) is outside the grid")
        any_free = False
        for di, dj, wt in ((0, 0, (1 - tx) * (1 - ty)), (0, 1, tx * (1 - ty)),
                           (1, 0, (1 - tx) * ty), (1, 1, tx * ty)):
            k = self.index[i0 + di, j0 + dj]
            if k >= 0 and wt > 0:
                w[k] += wt
                any_free = True
        if not any_free:
            raise ValueError(f"point ({x:g}, {y:g}) is not in the free region")
        return w

    # -- solves -----------------------------------------------------------------------------
    def _to_grid(self, x: np.ndarray) -> np.ndarray:
        """Free-node vector(s) (n,) or (n, m) -> grid (ny, nx) or (m, ny, nx), 0 elsewhere."""
        ny, nx = self.shape
        if x.ndim == 1:
            out = np.zeros(ny * nx)
            out[self.index.ravel() >= 0] = x
            return out.reshape(ny, nx)
        m = x.shape[1]
        out = np.zeros((m, ny * nx))
        out[:, self.index.ravel() >= 0] = x.T
        return out.reshape(m, ny, nx)

    def solve_rhs(self, f: np.ndarray) -> np.ndarray:
        """Solve ``-Δu = f`` for a grid right-hand side ``f`` (ny, nx) (values on non-free
        nodes ignored); returns u (ny, nx), 0 off the free region."""
        f = np.asarray(f, dtype=float)
        b = f[self.free] * (self.h * self.h)
        return self._to_grid(self._lu.solve(b))

    def solve(
        self, point_xy: Sequence[float] | np.ndarray, strength: float = 1.0, spread: str = "bilinear"
    ) -> np.ndarray:
        """u (ny, nx) for a point source of ``strength`` at ``point_xy`` (cm): (1), or the
        adjoint (3) with the observation point as ``point_xy``. 0 on walls and obstacles."""
        b = self.delta(point_xy, spread) * float(strength)
        return self._to_grid(self._lu.solve(b))

    def solve_many(
        self, points_xy: np.ndarray, strength: float = 1.0, spread: str = "bilinear"
    ) -> np.ndarray:
        """Green's functions for several points (m, 2) in one batched solve: (m, ny, nx)."""
        pts = np.asarray(points_xy, dtype=float).reshape(-1, 2)
        B = np.stack([self.delta(p, spread) for p in pts], axis=1) * float(strength)
        return self._to_grid(self._lu.solve(B))

    def u_at(self, u: np.ndarray, points_xy: np.ndarray) -> np.ndarray:
        """Bilinear samples of a grid field ``u`` (ny, nx) at points (m, 2) cm: (m,)."""
        return sample(u, self.h, points_xy)


def sample(u: np.ndarray, h: float, points_xy: np.ndarray) -> np.ndarray:
    """Bilinear interpolation of ``u`` (ny, nx) on the grid of spacing ``h`` at points (m, 2)
    cm (clamped to the grid). Returns (m,); a single point (2,) gives shape (1,)."""
    u = np.asarray(u, dtype=float)
    p = np.asarray(points_xy, dtype=float).reshape(-1, 2)
    ny, nx = u.shape
    fx = np.clip(p[:, 0] / h, 0.0, nx - 1.0)
    fy = np.clip(p[:, 1] / h, 0.0, ny - 1.0)
    j0 = np.minimum(np.floor(fx).astype(np.int64), nx - 2)
    i0 = np.minimum(np.floor(fy).astype(np.int64), ny - 2)
    tx, ty = fx - j0, fy - i0
    return (
        u[i0, j0] * (1 - tx) * (1 - ty)
        + u[i0, j0 + 1] * tx * (1 - ty)
        + u[i0 + 1, j0] * (1 - tx) * ty
        + u[i0 + 1, j0 + 1] * tx * ty
    )
