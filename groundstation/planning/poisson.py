"""Poisson problem (1) and its adjoint (3) on the masked grid: factor once, solve often.

``-Δu = c δ(x − S)`` in the free region, ``u = 0`` on walls and obstacles, discretized by the
5-point Laplacian on the free nodes of a :class:`groundstation.planning.arena.Grid` (spacing ``h`` cm,
node (i, j) at x = j*h, y = i*h). Non-free neighbours are Dirichlet nodes holding 0. The point
source is a discrete delta: weight ``c / h**2`` at the nearest free node (``spread="nearest"``)
or split bilinearly over the four nodes of the cell that contains S (``spread="bilinear"``,
the default: u then depends smoothly on S).

The matrix ``A = -Δ_h`` is symmetric positive definite, so the discrete Green's function
``G(x, z) = (A^{-1})[x, z] / h**2`` is symmetric: the adjoint problem (3) is the same solve,
and ``v_k = solve(z_k)`` gives ``G(z_k, y) = u_y(z_k)`` for *every* candidate source y at once
(one solve per measurement, not one per candidate). :meth:`PoissonSolver.solve_many` batches
several points into one call.

Two backends give the same discrete solution (to round-off, checked in the tests):

``"superlu"``
    the sparse direct baseline: ``scipy.sparse.linalg.splu`` with the ``MMD_AT_PLUS_A``
    column ordering in symmetric mode; each solve is a pair of triangular solves.
``"capacitance"``
    the capacitance-matrix method (Buzbee, Dorr, George & Golub 1971; Proskurowski &
    Widlund 1976). On the bounding rectangle R of the free nodes the Dirichlet Laplacian is
    diagonalized by the 2-D sine transform (``scipy.fft.dstn``, type I), so a solve on R
    costs two FFTs. The obstacles are imposed by unknown point charges ``σ`` on the set B of
    non-free nodes of R next to a free node: ``u = A_R^{-1} (b + S σ)`` with ``u = 0`` on
    B, i.e. ``C σ = −(A_R^{-1} b)|_B`` where ``C = S^T A_R^{-1} S`` (|B| x |B|, symmetric
    positive definite) is formed once, exactly, from the 1-D Green's functions of the
    sine modes (a single matrix product, :class:`_RectangleGreen`) and Cholesky-factored. At
    the free nodes u then satisfies the masked problem (their neighbours are free, in B, or
    outside R, all of which hold 0). For a point source ``(A_R^{-1} b)|_B`` is evaluated from
    the same 1-D Green's functions, so a solve is one capacitance back-substitution and one
    FFT pair.

``"cholmod"``
    the sparse Cholesky factorization ``A = L L^T`` of CHOLMOD (SuiteSparse, through
    scikit-sparse's ``sksparse.cholmod``; optional: it needs the SuiteSparse library), with
    the AMD fill-reducing ordering and a simplicial LDL^T factor (``cholmod_mode``,
    ``cholmod_ordering``); a solve is CHOLMOD's pair of triangular solves. On the 141 x 141
    paper-like grid the simplicial factor has 0.30 M nonzeros (SuperLU's and CHOLMOD's
    supernodal ~0.49 M) and solves in ~0.4 ms against ~1.0 ms (``docs/benchmarks.md``).

``"auto"`` (the default) takes CHOLMOD when ``sksparse`` imports, else the capacitance method
when |B| is at most ``max_capacitance``, and SuperLU otherwise.

Pure: numpy and scipy only. See ``docs/numerics.md`` for timings and why.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
import scipy.fft as sfft
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import threadpoolctl

__all__ = ["BACKENDS", "PoissonSettings", "PoissonSolver", "sample"]

BACKENDS = ("auto", "capacitance", "cholmod", "superlu")


def _cholmod() -> object | None:
    """The ``sksparse.cholmod`` module, or None when scikit-sparse (or SuiteSparse) is
    missing: the ``"auto"`` backend then falls back to the capacitance method or SuperLU."""
    try:
        import sksparse.cholmod as cholmod
    except ImportError:
        return None
    return cholmod


@dataclass(frozen=True)
class PoissonSettings:
    """Factorization settings.

    Attributes:
        backend: ``"auto"``, ``"capacitance"``, ``"cholmod"`` or ``"superlu"`` (see the
            module docstring).
        cholmod_mode: CHOLMOD's ``mode``: ``"simplicial"`` (measured fastest for these
            solves: docs/benchmarks.md) or ``"supernodal"``.
        cholmod_ordering: CHOLMOD's fill-reducing ``ordering_method`` (``"amd"``,
            ``"metis"``, ``"nesdis"``, ``"colamd"``, ``"best"``).
        permc_spec: SuperLU column ordering (``MMD_AT_PLUS_A``; why: docs/numerics.md).
        symmetric_mode: SuperLU's symmetric mode with diagonal pivoting (A is SPD).
        max_capacitance: largest capacitance system |B| the ``"auto"`` backend accepts
            (memory 8 |B|^2 bytes; 6000 -> 288 MB).
        fft_workers: threads for the sine transforms (``scipy.fft`` ``workers``).
        blas_threads: BLAS threads during factor and solves (``threadpoolctl``; the
            products here are small, and OpenBLAS's default of one thread per core costs
            4-20x on a loaded or pinned 2-core machine); None leaves BLAS alone.
    """

    backend: str = "auto"
    cholmod_mode: str = "simplicial"
    cholmod_ordering: str = "amd"
    permc_spec: str = "MMD_AT_PLUS_A"
    symmetric_mode: bool = True
    max_capacitance: int = 6000
    fft_workers: int = 1
    blas_threads: int | None = 1


_CONTROLLER: threadpoolctl.ThreadpoolController | None = None


@contextlib.contextmanager
def _blas(threads: int | None) -> Iterator[None]:
    """Limit the BLAS libraries numpy and scipy loaded to ``threads`` inside the block."""
    global _CONTROLLER
    if threads is None:
        yield
        return
    if _CONTROLLER is None:
        _CONTROLLER = threadpoolctl.ThreadpoolController()
    with _CONTROLLER.limit(limits=int(threads), user_api="blas"):
        yield


class _RectangleGreen:
    """Green's function of the 5-point Dirichlet Laplacian (stencil 4, -1) on a rectangle of
    ``ny`` x ``nx`` interior nodes (zero outside), evaluated without forming it.

    Along x the operator is diagonalized by the orthonormal sine vectors
    ``φ_k(c) = sqrt(2/(nx+1)) sin(π (k+1)(c+1)/(nx+1))`` (eigenvalue ``μ_k = 2 − 2 cos(π
    (k+1)/(nx+1))``); mode k along y is the tridiagonal ``(2 + μ_k) I − shifts`` with
    Dirichlet ends at y = 0 and y = M = ny + 1 (node row r sits at y = r + 1), whose Green's
    function is ``g_k(y, y') = sinh(a y_<) sinh(a (M − y_>)) / (sinh a sinh(a M))``,
    ``cosh a = 1 + μ_k / 2``, i.e. ``e^{a (y_< − y_>)} L(y_<) R(y_>) D`` with ``L(y) = 1 −
    e^{−2 a y}``, ``R(y) = 1 − e^{−2 a (M − y)}`` and ``D = 1 / (2 sinh a (1 − e^{−2 a M}))``.
    For any centre c it splits as ``p_c(y_<) q_c(y_>)`` with ``p_c(y) = e^{a (y − c)} L(y)``
    and ``q_c(y) = e^{a (c − y)} R(y) D``; the callers pick c within ``BAND`` rows of the
    nodes so that no factor overflows, and factors below ``1e-250`` (whose products could
    only be negligible) are set to 0 so that the products never become subnormal numbers
    (which cost ~100x on x86).
    Then ``G((r, c), (r', c')) = Σ_k φ_k(c) φ_k(c') p(y_<) q(y_>)``.
    """

    #: rows per band of B nodes sharing one centre (a W <= 1.77 * 40: factors within e^±71)
    BAND = 40
    _TINY_EXP = -575.0  # exp(-575) ~ 1e-250

    def __init__(self, ny: int, nx: int):
        self.ny, self.nx = ny, nx
        k = np.arange(1, nx + 1)
        self.mu = 2.0 - 2.0 * np.cos(np.pi * k / (nx + 1))  # (nx,)
        self.a = np.arccosh(1.0 + 0.5 * self.mu)  # (nx,)
        self.M = float(ny + 1)
        self.D = 1.0 / (2.0 * np.sinh(self.a) * -np.expm1(-2.0 * self.a * self.M))
        self.norm = math.sqrt(2.0 / (nx + 1))

    def phi(self, cols: np.ndarray) -> np.ndarray:
        """(m, nx) sine vectors at node columns ``cols`` (m,)."""
        k = np.arange(1, self.nx + 1)
        return self.norm * np.sin(np.pi * np.outer(np.asarray(cols) + 1, k) / (self.nx + 1))

    def _scaled(self, e: np.ndarray, f: np.ndarray) -> np.ndarray:
        return np.where(e < self._TINY_EXP, 0.0, np.exp(np.maximum(e, self._TINY_EXP)) * f)

    def p(self, rows: np.ndarray, centre: float) -> np.ndarray:
        """(m, nx): ``p_c`` at node rows (m,) for the centre row ``centre``."""
        y = (np.asarray(rows, dtype=float) + 1.0)[:, None]
        a = self.a[None, :]
        return self._scaled(a * (y - (centre + 1.0)), -np.expm1(-2.0 * a * y))

    def q(self, rows: np.ndarray, centre: float) -> np.ndarray:
        """(m, nx): ``q_c`` at node rows (m,) for the centre row ``centre``."""
        y = (np.asarray(rows, dtype=float) + 1.0)[:, None]
        a = self.a[None, :]
        return self._scaled(a * ((centre + 1.0) - y),
                            -np.expm1(-2.0 * a * (self.M - y)) * self.D[None, :])

    def eigenvalues(self) -> np.ndarray:
        """(ny, nx) eigenvalues of the rectangle's operator in the DST-I basis."""
        kk = np.arange(1, self.ny + 1)
        nu = 2.0 - 2.0 * np.cos(np.pi * kk / (self.ny + 1))
        return nu[:, None] + self.mu[None, :]


class PoissonSolver:
    """The 5-point Dirichlet Laplacian on ``free`` (ny, nx) with spacing ``h`` cm, factored.

    Construction factors once (the expensive part); every solve afterwards is cheap (see the
    module docstring for the two backends; ``backend`` says which one is in use). Instances
    are immutable after construction.
    """

    def __init__(self, free: np.ndarray, h: float, settings: PoissonSettings | None = None):
        free = np.asarray(free, dtype=bool)
        if free.ndim != 2:
            raise ValueError("free must be a 2-D (ny, nx) mask")
        if not h > 0:
            raise ValueError("h must be > 0")
        self.settings = settings or PoissonSettings()
        if self.settings.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, "
                             f"not {self.settings.backend!r}")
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
        self._fflat = np.flatnonzero(free.ravel())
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
        #: A = -Δ_h * h**2 (integer stencil 4, -1) on the free nodes; u = A^{-1} (h**2 f).
        self.matrix = A
        self._lu: spla.SuperLU | None = None
        self._cap: _Capacitance | _Transposed | None = None
        self._chol: object | None = None
        backend = self.settings.backend
        cholmod = _cholmod() if backend in ("auto", "cholmod") else None
        if backend == "cholmod" and cholmod is None:
            raise ValueError("backend 'cholmod' needs scikit-sparse (pip install "
                             "scikit-sparse; it builds against libsuitesparse-dev)")
        with _blas(self.settings.blas_threads):
            if cholmod is not None:
                self._chol = cholmod.cholesky(  # type: ignore[attr-defined]
                    A, mode=self.settings.cholmod_mode,
                    ordering_method=self.settings.cholmod_ordering)
            elif backend in ("auto", "capacitance"):
                self._cap = _Capacitance.build(free, self.settings,
                                               strict=backend == "capacitance")
            if self._cap is None and self._chol is None:
                opts = {"SymmetricMode": True} if self.settings.symmetric_mode else {}
                self._lu = spla.splu(
                    A,
                    permc_spec=self.settings.permc_spec,
                    diag_pivot_thresh=0.0 if self.settings.symmetric_mode else 1.0,
                    options=opts,
                )
        #: the backend in use: "cholmod", "capacitance" or "superlu"
        self.backend = ("cholmod" if self._chol is not None else
                        "capacitance" if self._cap is not None else "superlu")

    # -- right-hand sides -------------------------------------------------------------------
    def delta_nodes(
        self, point_xy: Sequence[float] | np.ndarray, spread: str = "bilinear"
    ) -> list[tuple[int, int, float]]:
        """The discrete unit delta at ``point_xy`` (cm) as ``(i, j, weight)`` on the free
        nodes it touches (weights on non-free nodes are dropped; they sum to at most 1)."""
        x, y = float(point_xy[0]), float(point_xy[1])
        ny, nx = self.shape
        h = self.h
        if spread == "nearest":
            i = min(max(round(y / h), 0), ny - 1)
            j = min(max(round(x / h), 0), nx - 1)
            if self.index[i, j] < 0:
                raise ValueError(f"point ({x:g}, {y:g}) is not at a free node")
            return [(i, j, 1.0)]
        if spread != "bilinear":
            raise ValueError("spread must be 'bilinear' or 'nearest'")
        fx, fy = x / h, y / h
        j0 = min(max(int(np.floor(fx)), 0), nx - 2)
        i0 = min(max(int(np.floor(fy)), 0), ny - 2)
        tx, ty = fx - j0, fy - i0
        if not (-1e-9 <= tx <= 1 + 1e-9 and -1e-9 <= ty <= 1 + 1e-9):
            raise ValueError(f"point ({x:g}, {y:g}) is outside the grid")
        out: list[tuple[int, int, float]] = []
        for di, dj, wt in ((0, 0, (1 - tx) * (1 - ty)), (0, 1, tx * (1 - ty)),
                           (1, 0, (1 - tx) * ty), (1, 1, tx * ty)):
            if self.index[i0 + di, j0 + dj] >= 0 and wt > 0:
                out.append((i0 + di, j0 + dj, float(wt)))
        if not out:
            raise ValueError(f"point ({x:g}, {y:g}) is not in the free region")
        return out

    def delta(self, point_xy: Sequence[float] | np.ndarray, spread: str = "bilinear") -> np.ndarray:
        """Discrete unit delta at ``point_xy`` (cm) as node weights (n,) summing to 1 over
        the free nodes it touches (weights on non-free nodes are dropped)."""
        w = np.zeros(self.n)
        for i, j, wt in self.delta_nodes(point_xy, spread):
            w[self.index[i, j]] += wt
        return w

    # -- solves -----------------------------------------------------------------------------
    def _to_grid(self, x: np.ndarray) -> np.ndarray:
        """Free-node vector(s) (n,) or (n, m) -> grid (ny, nx) or (m, ny, nx), 0 elsewhere."""
        ny, nx = self.shape
        if x.ndim == 1:
            out = np.zeros(ny * nx)
            out[self._fflat] = x
            return out.reshape(ny, nx)
        m = x.shape[1]
        out = np.zeros((m, ny * nx))
        out[:, self._fflat] = x.T
        return out.reshape(m, ny, nx)

    def solve_rhs(self, f: np.ndarray) -> np.ndarray:
        """Solve ``-Δu = f`` for a grid right-hand side ``f`` (ny, nx) (values on non-free
        nodes ignored); returns u (ny, nx), 0 off the free region."""
        f = np.asarray(f, dtype=float)
        if f.shape != self.shape:
            raise ValueError(f"f must have the grid's shape {self.shape}, not {f.shape}")
        with _blas(self.settings.blas_threads):
            if self._cap is not None:
                b = np.where(self.free, f * (self.h * self.h), 0.0)
                return self._cap.solve_grid(b[None])[0]
            return self._to_grid(self._factor_solve(f[self.free] * (self.h * self.h)))

    def _factor_solve(self, b: np.ndarray) -> np.ndarray:
        """``A^{-1} b`` for free-node vectors (n,) or (n, m) with the sparse factor in use."""
        if self._chol is not None:
            return np.asarray(self._chol(b))  # type: ignore[operator]
        assert self._lu is not None
        return np.asarray(self._lu.solve(b))

    def solve(
        self, point_xy: Sequence[float] | np.ndarray, strength: float = 1.0, spread: str = "bilinear"
    ) -> np.ndarray:
        """u (ny, nx) for a point source of ``strength`` at ``point_xy`` (cm): (1), or the
        adjoint (3) with the observation point as ``point_xy``. 0 on walls and obstacles."""
        return self.solve_many(np.asarray(point_xy, dtype=float).reshape(1, 2), strength,
                               spread)[0]

    def solve_many(
        self, points_xy: np.ndarray, strength: float = 1.0, spread: str = "bilinear"
    ) -> np.ndarray:
        """Green's functions for several points (m, 2) in one batched solve: (m, ny, nx)."""
        pts = np.asarray(points_xy, dtype=float).reshape(-1, 2)
        nodes = [self.delta_nodes(p, spread) for p in pts]
        with _blas(self.settings.blas_threads):
            if self._cap is not None:
                return self._cap.solve_points(nodes, float(strength))
            B = np.zeros((self.n, len(nodes)))
            for col, nd in enumerate(nodes):
                for i, j, wt in nd:
                    B[self.index[i, j], col] += wt
            return self._to_grid(self._factor_solve(B * float(strength)))

    def u_at(self, u: np.ndarray, points_xy: np.ndarray) -> np.ndarray:
        """Bilinear samples of a grid field ``u`` (ny, nx) at points (m, 2) cm: (m,)."""
        return sample(u, self.h, points_xy)


class _Capacitance:
    """The capacitance-matrix solver for one free mask (see the module docstring).

    Attributes (grid index units): ``r0, c0`` the rectangle's first row and column, ``ny,
    nx`` its size; ``b_rows, b_cols`` (m,) the nodes of B in rectangle coordinates, sorted by
    row and cut into bands of at most ``_RectangleGreen.BAND`` rows (``bands``: (start,
    stop) index ranges, ``centres``: each band's top row); ``P_b, Q_b`` (m, nx) their
    sine-weighted 1-D factors about their band's centre; ``chol`` the Cholesky factor of C
    (m, m).
    """

    def __init__(self, free: np.ndarray, box: tuple[int, int, int, int],
                 b_rows: np.ndarray, b_cols: np.ndarray, settings: PoissonSettings):
        r0, r1, c0, c1 = box
        self.grid_shape = free.shape
        self.r0, self.c0 = r0, c0
        self.ny, self.nx = r1 - r0, c1 - c0
        self.free_rect = free[r0:r1, c0:c1]
        self.workers = max(1, int(settings.fft_workers))
        g = self.green = _RectangleGreen(self.ny, self.nx)
        self.lam = g.eigenvalues()
        order = np.lexsort((b_cols, b_rows))
        self.b_rows, self.b_cols = b_rows[order], b_cols[order]
        m = self.b_rows.size
        self.bands: list[tuple[int, int]] = []
        self.centres: list[float] = []
        s = 0
        while s < m:
            e = int(np.searchsorted(self.b_rows, self.b_rows[s] + g.BAND, side="left"))
            self.bands.append((s, e))
            self.centres.append(float(self.b_rows[e - 1]))
            s = e
        self.phi_b = g.phi(self.b_cols)
        self.P_b = np.empty((m, self.nx))
        self.Q_b = np.empty((m, self.nx))
        for (s, e), c in zip(self.bands, self.centres, strict=True):
            self.P_b[s:e] = self.phi_b[s:e] * g.p(self.b_rows[s:e], c)
            self.Q_b[s:e] = self.phi_b[s:e] * g.q(self.b_rows[s:e], c)
        if m:
            C = np.empty((m, m))
            for (s, e), c in zip(self.bands, self.centres, strict=True):
                # diagonal block: both orders occur inside the band
                K = self.P_b[s:e] @ self.Q_b[s:e].T
                low = self.b_rows[s:e, None] <= self.b_rows[None, s:e]
                C[s:e, s:e] = np.where(low, K, K.T)
                if e < m:  # every later band lies above: y_< in this band
                    Qe = self.phi_b[e:] * g.q(self.b_rows[e:], c)
                    blk = self.P_b[s:e] @ Qe.T
                    C[s:e, e:] = blk
                    C[e:, s:e] = blk.T
            self.chol = sla.cho_factor(C, lower=False, check_finite=False)

    @classmethod
    def build(cls, free: np.ndarray, settings: PoissonSettings, strict: bool
              ) -> _Capacitance | _Transposed | None:
        """The solver, or None (``strict``: a ValueError saying why) when it does not apply."""
        rows = np.flatnonzero(free.any(axis=1))
        cols = np.flatnonzero(free.any(axis=0))
        r0, r1, c0, c1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
        if c1 - c0 > r1 - r0:  # sine modes along the shorter side: fewer of them
            t = cls.build(free.T, settings, strict)
            return _Transposed(t) if t is not None else None
        sub = free[r0:r1, c0:c1]
        nb = np.zeros_like(sub)
        nb[1:, :] |= sub[:-1, :]
        nb[:-1, :] |= sub[1:, :]
        nb[:, 1:] |= sub[:, :-1]
        nb[:, :-1] |= sub[:, 1:]
        br, bc = np.nonzero(~sub & nb)
        if br.size > settings.max_capacitance:
            if strict:
                raise ValueError(f"capacitance backend does not apply: {br.size} obstacle "
                                 f"boundary nodes > max_capacitance {settings.max_capacitance}")
            return None
        return cls(free, (r0, r1, c0, c1), br, bc, settings)

    def _rect_solve(self, F: np.ndarray) -> np.ndarray:
        """A_R^{-1} applied to (k, ny, nx) right-hand sides on the rectangle."""
        w = self.workers
        return np.asarray(sfft.idstn(sfft.dstn(F, type=1, axes=(1, 2), workers=w) / self.lam,
                                     type=1, axes=(1, 2), workers=w))

    def _correct(self, F: np.ndarray, uB: np.ndarray) -> np.ndarray:
        """Add the charges that zero u on B: F (k, ny, nx) in place, uB (k, m)."""
        if self.b_rows.size:
            sigma = -sla.cho_solve(self.chol, uB.T, check_finite=False).T  # (k, m)
            F[:, self.b_rows, self.b_cols] += sigma
        return F

    def _finish(self, U: np.ndarray) -> np.ndarray:
        """(k, ny, nx) on the rectangle -> (k, grid) with zeros off the free region."""
        out = np.zeros((U.shape[0], *self.grid_shape))
        out[:, self.r0:self.r0 + self.ny, self.c0:self.c0 + self.nx] = np.where(
            self.free_rect[None], U, 0.0)
        return out

    def green_at_b(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """(m, s): ``G_R(b, (r, c))`` for every node b of B and each of s source nodes
        (rows, cols) (s,), rectangle coordinates."""
        g = self.green
        rows = np.asarray(rows, dtype=np.int64)
        ph = g.phi(np.asarray(cols))  # (s, nx)
        out = np.empty((self.b_rows.size, rows.size))
        for (s, e), cen in zip(self.bands, self.centres, strict=True):
            # y_b <= y: p(y_b) q(y), q about the band's centre is at most e^(a BAND);
            # y_b > y: p(y) q(y_b), p(y) about the centre is at most 1
            # (sources outside the half a product serves are clamped into it: finite, unused)
            below = self.P_b[s:e] @ (ph * g.q(np.maximum(rows, self.b_rows[s]), cen)).T
            above = self.Q_b[s:e] @ (ph * g.p(np.minimum(rows, int(cen)), cen)).T
            out[s:e] = np.where(self.b_rows[s:e, None] <= rows[None, :], below, above)
        return out

    def solve_points(self, nodes: list[list[tuple[int, int, float]]], strength: float
                     ) -> np.ndarray:
        """Point sources given as (grid i, grid j, weight) lists: (k, ny_grid, nx_grid)."""
        k = len(nodes)
        F = np.zeros((k, self.ny, self.nx))
        flat = [(s, i - self.r0, j - self.c0, wt * strength)
                for s, nd in enumerate(nodes) for i, j, wt in nd]
        src = np.array([f[0] for f in flat], dtype=np.int64)
        r = np.array([f[1] for f in flat], dtype=np.int64)
        c = np.array([f[2] for f in flat], dtype=np.int64)
        w = np.array([f[3] for f in flat])
        np.add.at(F, (src, r, c), w)
        uB = np.zeros((k, self.b_rows.size))
        if self.b_rows.size:
            np.add.at(uB, src, (self.green_at_b(r, c) * w[None, :]).T)
        return self._finish(self._rect_solve(self._correct(F, uB)))

    def solve_grid(self, b: np.ndarray) -> np.ndarray:
        """General right-hand sides (k, ny_grid, nx_grid), already scaled by h**2."""
        F = np.ascontiguousarray(b[:, self.r0:self.r0 + self.ny, self.c0:self.c0 + self.nx])
        F = np.where(self.free_rect[None], F, 0.0)
        U0 = self._rect_solve(F)
        return self._finish(self._rect_solve(self._correct(F, U0[:, self.b_rows, self.b_cols])))


class _Transposed:
    """A :class:`_Capacitance` built on the transposed mask, seen in the original layout."""

    def __init__(self, inner: _Capacitance | _Transposed):
        self.inner = inner

    def solve_points(self, nodes: list[list[tuple[int, int, float]]], strength: float
                     ) -> np.ndarray:
        swapped = [[(j, i, w) for i, j, w in nd] for nd in nodes]
        return np.ascontiguousarray(np.swapaxes(self.inner.solve_points(swapped, strength), 1, 2))

    def solve_grid(self, b: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(
            np.swapaxes(self.inner.solve_grid(np.swapaxes(b, 1, 2)), 1, 2))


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
