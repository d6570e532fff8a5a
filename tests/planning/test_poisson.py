"""Poisson (1)/(3) against analytic Green's functions; symmetry; batching; sampling."""

from __future__ import annotations

import numpy as np
import pytest

from groundstation.planning import poisson
from groundstation.planning.arena import Arena, Grid, free_mask, load_arena
from groundstation.planning.poisson import PoissonSettings, PoissonSolver, sample
from tests.planning.greens import green_disk, green_square

L = 140.0
SRC = (50.3, 81.7)


def _square_error(n: int) -> float:
    h = L / (n - 1)
    arena = Arena("square", (L, L))
    free = free_mask(arena, h)
    u = PoissonSolver(free, h).solve(SRC)
    X, Y = Grid.for_arena(arena, h).mesh()
    G = green_square(X, Y, SRC, L)
    far = free & (np.hypot(X - SRC[0], Y - SRC[1]) >= 5.0)
    return float(np.abs(u - G)[far].max())


def test_green_reference_vanishes_on_the_walls() -> None:
    xs = np.array([0.0, L, 30.0, 30.0, 0.0])
    ys = np.array([20.0, 20.0, 0.0, L, L])
    assert np.abs(green_square(xs, ys, SRC, L)).max() < 1e-12


def test_square_matches_image_series_and_converges_second_order() -> None:
    e141 = _square_error(141)
    e281 = _square_error(281)
    assert e141 <= 1e-3
    assert 3.0 <= e141 / e281 <= 5.0


def test_disk_matches_method_of_images_and_converges() -> None:
    c, R, src = (40.0, 40.0), 35.0, (52.2, 33.9)
    errs = []
    for h in (1.0, 0.5):
        n = round(80 / h) + 1
        X, Y = np.meshgrid(np.arange(n) * h, np.arange(n) * h)
        free = np.hypot(X - c[0], Y - c[1]) < R
        u = PoissonSolver(free, h).solve(src)
        G = green_disk(X, Y, src, c, R)
        far = free & (np.hypot(X - src[0], Y - src[1]) >= 5.0)
        errs.append(float(np.abs(u - G)[far].max()))
    # staircase boundary: first order in h
    assert errs[0] < 6e-3
    assert errs[1] < 0.7 * errs[0]


def test_symmetry_to_round_off_on_the_paper_arena() -> None:
    arena = load_arena("arenas/paper-like.toml")
    free = free_mask(arena, 1.0)
    s = PoissonSolver(free, 1.0)
    pts = np.array([[15.0, 15.0], [70.0, 70.0], [120.0, 60.0], [40.0, 110.0], [100.0, 105.0]])
    G = s.solve_many(pts, spread="nearest")
    M = np.array([[G[a][int(pts[b, 1]), int(pts[b, 0])] for b in range(len(pts))]
                  for a in range(len(pts))])
    assert np.abs(M - M.T).max() <= 1e-13 * np.abs(M).max()
    # batched equals one at a time; zero off the free region; positive inside
    np.testing.assert_allclose(G[1], s.solve(pts[1], spread="nearest"), rtol=0, atol=1e-14)
    assert np.all(G[:, ~free] == 0.0)
    assert np.all(G[:, free] > 0.0)


def test_strength_scales_and_bilinear_delta_interpolates_nodes() -> None:
    arena = Arena("square", (40.0, 40.0))
    s = PoissonSolver(free_mask(arena, 1.0), 1.0)
    u1 = s.solve((20.0, 20.0), spread="nearest")
    u2 = s.solve((21.0, 20.0), spread="nearest")
    ub = s.solve((20.25, 20.0))
    np.testing.assert_allclose(ub, 0.75 * u1 + 0.25 * u2, atol=1e-14)
    np.testing.assert_allclose(s.solve((20.25, 20.0), strength=3.0), 3 * ub, atol=1e-13)
    # -Δ_h u = δ_h: the discrete flux balance holds at the source node
    lap = 4 * u1[20, 20] - u1[19, 20] - u1[21, 20] - u1[20, 19] - u1[20, 21]
    assert lap == pytest.approx(1.0, rel=1e-12)


def test_sample_is_bilinear_and_exact_at_nodes() -> None:
    rng = np.random.default_rng(1)
    u = rng.normal(size=(5, 6))
    h = 2.0
    assert sample(u, h, np.array([[4.0, 6.0]]))[0] == pytest.approx(u[3, 2])
    f = lambda x, y: 1.0 + 2 * x - 0.5 * y + 0.1 * x * y  # noqa: E731
    X, Y = np.meshgrid(np.arange(6) * h, np.arange(5) * h)
    pts = rng.uniform([0, 0], [10, 8], size=(20, 2))
    np.testing.assert_allclose(sample(f(X, Y), h, pts), f(pts[:, 0], pts[:, 1]), rtol=1e-12)


def test_point_off_the_free_region_is_rejected() -> None:
    arena = load_arena("arenas/paper-like.toml")
    s = PoissonSolver(free_mask(arena, 2.0), 2.0)
    with pytest.raises(ValueError, match="free region"):
        s.solve((104.0, 34.0))  # inside the round post


# -- the capacitance-matrix backend against the sparse direct baseline -----------------------

def _masks() -> dict[str, tuple[np.ndarray, float]]:
    rng = np.random.default_rng(7)
    out = {
        "paper-like": (free_mask(load_arena("arenas/paper-like.toml"), 1.0), 1.0),
        "maze": (free_mask(load_arena("arenas/score-maze.toml"), 2.0), 2.0),
    }
    # wider than tall (the solver transposes), free nodes on the grid's edge, random posts
    wide = np.ones((23, 61), dtype=bool)
    for _ in range(12):
        i, j = rng.integers(0, 23), rng.integers(0, 61)
        wide[max(i - 2, 0):i + 2, max(j - 3, 0):j + 1] = False
    out["wide-edge"] = (wide, 1.0)
    # taller than 3 bands of B rows, with a hole: exercises the band centres
    tall = np.zeros((170, 13), dtype=bool)
    tall[1:-1, 1:-1] = True
    tall[20:150:7, 4:9] = False
    out["tall"] = (tall, 0.5)
    # 900 x 3 free strip: unscaled 1-D factors exp(a M / 2) would overflow (a M / 2 ~ 740)
    strip = np.zeros((902, 5), dtype=bool)
    strip[1:-1, 1:-1] = True
    strip[450, 2] = False
    out["strip"] = (strip, 1.0)
    return out


@pytest.mark.parametrize("name", ["paper-like", "maze", "wide-edge", "tall", "strip"])
def test_capacitance_backend_equals_superlu(name: str) -> None:
    free, h = _masks()[name]
    cap = PoissonSolver(free, h, PoissonSettings(backend="capacitance"))
    ref = PoissonSolver(free, h, PoissonSettings(backend="superlu"))
    assert (cap.backend, ref.backend) == ("capacitance", "superlu")
    fi, fj = np.nonzero(free)
    rng = np.random.default_rng(3)
    pick = rng.choice(fi.size, 6, replace=False)
    pts = np.c_[fj[pick], fi[pick]] * h + rng.uniform(0, 0.4 * h, size=(6, 2))
    pts = np.array([p for p in pts if cap.delta(p).sum() > 0])
    G, R = cap.solve_many(pts, strength=2.5), ref.solve_many(pts, strength=2.5)
    assert np.abs(G - R).max() <= 1e-11 * np.abs(R).max()
    assert np.all(G[:, ~free] == 0.0)
    # the discrete equation A u = b holds at every free node
    for k, p in enumerate(pts):
        res = cap.matrix @ G[k][free] - 2.5 * cap.delta(p)
        assert np.abs(res).max() <= 1e-11
    # a general right-hand side takes the two-solve path
    f = np.where(free, rng.normal(size=free.shape), 0.0)
    uc, ur = cap.solve_rhs(f), ref.solve_rhs(f)
    assert np.abs(uc - ur).max() <= 1e-11 * np.abs(ur).max()


def test_rectangle_green_matches_the_dense_inverse_across_bands() -> None:
    # a 5-wide strip 130 rows tall (several bands of 40 rows), the 1-D factors about centres
    # on either side of the source, against the dense matrix's inverse
    from groundstation.planning.poisson import _RectangleGreen

    ny, nx = 130, 5
    N = ny * nx
    A = 4.0 * np.eye(N)
    for r in range(ny):
        for c in range(nx):
            k = r * nx + c
            if c + 1 < nx:
                A[k, k + 1] = A[k + 1, k] = -1.0
            if r + 1 < ny:
                A[k, k + nx] = A[k + nx, k] = -1.0
    Ginv = np.linalg.inv(A)
    g = _RectangleGreen(ny, nx)
    ph = g.phi(np.arange(nx))
    for r_src, c_src in ((0, 0), (64, 2), (129, 4), (41, 1)):
        for cen in (float(r_src), 40.0, 100.0):
            rows = np.arange(ny)
            lo = rows <= r_src
            val = np.empty(ny * nx)
            # p(y_<) q(y_>) in both orders, all columns
            for c in range(nx):
                below = (ph[c] * ph[c_src] * g.p(rows, cen) * g.q(np.array([r_src]), cen)).sum(1)
                above = (ph[c] * ph[c_src] * g.q(rows, cen) * g.p(np.array([r_src]), cen)).sum(1)
                val[rows * nx + c] = np.where(lo, below, above)
            ref = Ginv[:, r_src * nx + c_src]
            assert np.isfinite(val).all()
            assert np.abs(val - ref).max() <= 1e-13 * np.abs(ref).max()


def test_auto_falls_back_and_strict_capacitance_says_why() -> None:
    free, h = _masks()["maze"]
    have = poisson._cholmod() is not None
    s = PoissonSolver(free, h, PoissonSettings(max_capacitance=10))
    assert s.backend == ("cholmod" if have else "superlu")
    with pytest.raises(ValueError, match="max_capacitance 10"):
        PoissonSolver(free, h, PoissonSettings(backend="capacitance", max_capacitance=10))
    with pytest.raises(ValueError, match="backend must be one of"):
        PoissonSolver(free, h, PoissonSettings(backend="umfpack"))
    assert PoissonSolver(free, h).backend == ("cholmod" if have else "capacitance")


def test_without_scikit_sparse_auto_falls_back_and_cholmod_says_why(monkeypatch) -> None:
    free, h = _masks()["maze"]
    monkeypatch.setattr(poisson, "_cholmod", lambda: None)    # as when the import fails
    assert PoissonSolver(free, h).backend == "capacitance"
    assert PoissonSolver(free, h, PoissonSettings(max_capacitance=10)).backend == "superlu"
    with pytest.raises(ValueError, match="needs scikit-sparse"):
        PoissonSolver(free, h, PoissonSettings(backend="cholmod"))


@pytest.mark.skipif(poisson._cholmod() is None, reason="scikit-sparse (CHOLMOD) not installed")
@pytest.mark.parametrize("name", ["paper-like", "maze", "wide-edge"])
@pytest.mark.parametrize("mode", ["simplicial", "supernodal"])
def test_cholmod_backend_equals_superlu(name: str, mode: str) -> None:
    free, h = _masks()[name]
    ch = PoissonSolver(free, h, PoissonSettings(backend="cholmod", cholmod_mode=mode))
    ref = PoissonSolver(free, h, PoissonSettings(backend="superlu"))
    assert ch.backend == "cholmod"
    fi, fj = np.nonzero(free)
    rng = np.random.default_rng(3)
    pts = np.stack([fj * h, fi * h], axis=1)[rng.choice(fi.size, 5, replace=False)] + 0.3 * h
    pts = np.array([p for p in pts if free[round(p[1] / h), round(p[0] / h)]])
    a, b = ch.solve_many(pts, 1.7), ref.solve_many(pts, 1.7)
    assert np.abs(a - b).max() <= 1e-10 * np.abs(b).max()
    f = rng.normal(size=free.shape)
    np.testing.assert_allclose(ch.solve_rhs(f), ref.solve_rhs(f), rtol=0, atol=1e-10 *
                               np.abs(ref.solve_rhs(f)).max())
