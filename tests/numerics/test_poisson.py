"""Poisson (1)/(3) against analytic Green's functions; symmetry; batching; sampling."""

from __future__ import annotations

import numpy as np
import pytest

from groundstation.arena import Arena, Grid, free_mask, load_arena
from groundstation.poisson import PoissonSolver, sample
from tests.numerics.greens import green_disk, green_square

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
