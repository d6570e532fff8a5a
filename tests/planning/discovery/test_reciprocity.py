"""Algorithm 1: reciprocity, the imaging functions (7)-(8) and the area, against brute force."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from groundstation.planning.discovery import DiscoveryProblem, ReciprocitySettings, make_strategy
from groundstation.planning.discovery.reciprocity import Reciprocity
from groundstation.planning.poisson import PoissonSolver
from tests.planning.discovery.reference import DenseGreen, box_mask, sample

H = 2.0
SOURCE = (23.3, 27.1)


@pytest.fixture(scope="module")
def world() -> tuple[np.ndarray, DenseGreen]:
    free = box_mask(22, 24, block=(6, 12, 5, 9))
    return free, DenseGreen(free, H)


def _problem(free: np.ndarray, green: DenseGreen) -> DiscoveryProblem:
    return DiscoveryProblem(free=free, h=H, green=green, start=(6.0, 6.0, 0.0), clearance_cm=2.5)


def test_every_noise_free_level_set_passes_through_the_source(
    world: tuple[np.ndarray, DenseGreen],
) -> None:
    free, green = world
    c = 2.5
    u = green.field(SOURCE, c)
    rng = np.random.default_rng(1)
    fi, fj = np.nonzero(free)
    for k in rng.choice(fi.size, 12, replace=False):
        z = (fj[k] * H + 0.37, fi[k] * H + 0.61)
        if not free[round(z[1] / H), round(z[0] / H)]:
            continue
        intensity = sample(u, H, z)
        v = c * green.solve_many(np.array([z]))[0]
        # reciprocity: v_k(S) = I_k exactly (up to round-off) ...
        assert sample(v, H, SOURCE) == pytest.approx(intensity, rel=1e-10)
        # ... so the level set {v_k = I_k} crosses the source's cell
        i0, j0 = math.floor(SOURCE[1] / H), math.floor(SOURCE[0] / H)
        corners = v[i0 : i0 + 2, j0 : j0 + 2] - intensity
        assert corners.min() <= 0.0 <= corners.max()


def test_poisson_solver_is_a_green_solver_matching_the_reference(
    world: tuple[np.ndarray, DenseGreen],
) -> None:
    free, green = world
    ps = PoissonSolver(free, H)
    pts = np.array([[10.3, 31.7], [40.1, 8.9]])
    np.testing.assert_allclose(ps.solve_many(pts), green.solve_many(pts), rtol=1e-9, atol=1e-14)


def test_pm_and_area_match_brute_force(world: tuple[np.ndarray, DenseGreen]) -> None:
    free, green = world
    s = ReciprocitySettings(epsilon=0.6, area_tol=1.0, d=6.0, sigma_rel_floor=0.0)
    strat = make_strategy("reciprocity", _problem(free, green), s)
    assert isinstance(strat, Reciprocity)
    u = green.field(SOURCE)
    stops = [(8.0, 34.0), (30.0, 10.0), (38.0, 30.0)]
    sig = []
    for z in stops:
        uz = sample(u, H, z) * 1.02  # a biased reading, so p_k < 1 at the source
        sig.append(0.2 * uz)
        strat.observe_stop(z[0], z[1], uz, 0.2 * uz, False, 10)
    # brute force: loop over every node, evaluate (7) and (8) from the definitions
    pm = np.zeros(free.shape)
    for i in range(free.shape[0]):
        for j in range(free.shape[1]):
            if not free[i, j]:
                continue
            tot = 0.0
            for z, sg in zip(stops, sig, strict=True):
                vk = green.solve_many(np.array([z]))[0][i, j]
                ik = sample(u, H, z) * 1.02
                tot += math.exp(-((vk - ik) ** 2) / sg**2)
            pm[i, j] = tot / len(stops)
    np.testing.assert_allclose(strat.pm, pm, rtol=1e-9, atol=1e-12)
    area = sum(
        H * H
        for i in range(free.shape[0])
        for j in range(free.shape[1])
        if free[i, j] and pm[i, j] >= 0.6
    )
    assert strat.area == pytest.approx(area)
    assert strat.area > 0


def test_next_point_is_in_the_superlevel_set_and_d_away(
    world: tuple[np.ndarray, DenseGreen],
) -> None:
    free, green = world
    s = ReciprocitySettings(d=6.0, area_tol=0.5)
    strat = make_strategy("reciprocity", _problem(free, green), s)
    assert isinstance(strat, Reciprocity)
    u = green.field(SOURCE)
    z = (10.0, 34.0)
    d = strat.observe_stop(z[0], z[1], sample(u, H, z), 1e-9, False, 10)
    assert d.target is not None
    v = green.solve_many(np.array([z]))[0]
    tx, ty = d.target
    assert math.hypot(tx - z[0], ty - z[1]) >= 6.0
    assert v[round(ty / H), round(tx / H)] > sample(u, H, z)
    # nearest: no admissible node is closer than the chosen one (by more than the tie band)
    X, Y = np.meshgrid(np.arange(free.shape[1]) * H, np.arange(free.shape[0]) * H)
    ok = strat.reachable & (np.hypot(X - z[0], Y - z[1]) >= 6.0) & (v > sample(u, H, z))
    dmin = np.hypot(X - z[0], Y - z[1])[ok].min()
    assert math.hypot(tx - z[0], ty - z[1]) <= dmin + s.tie_tol + 1e-9


def test_noise_free_run_finds_the_source(world: tuple[np.ndarray, DenseGreen]) -> None:
    free, green = world
    strat = make_strategy(
        "reciprocity",
        _problem(free, green),
        ReciprocitySettings(area_tol=12.0, d=6.0, sigma_rel_floor=0.1, epsilon=0.5),
    )
    u = green.field(SOURCE)
    pose = (6.0, 6.0, 0.0)
    d = strat.first_target(pose)
    assert d.maneuver == ()
    x, y = pose[:2]
    for _ in range(15):
        d = strat.observe_stop(x, y, sample(u, H, (x, y)), 1e-6 * sample(u, H, (x, y)), False, 10)
        if d.done:
            break
        assert d.target is not None
        x, y = d.target
    assert d.done
    est = strat.estimate()
    assert math.hypot(est.position[0] - SOURCE[0], est.position[1] - SOURCE[1]) <= H
    assert est.field_kind == "P_M" and est.field is not None
    assert 0 < est.region_area < 12.0


def test_two_pieces_are_two_locations_not_one() -> None:
    """The whole-mission failure on the paper-like arena: two stops near the start (readings
    2-3 % high, as a mission's were) give level sets that cross twice; both spots are small,
    so the area alone passes and argmax P_M may pick the mirror spot ~24 cm off. With
    ``connected`` the test needs one piece: the run measures on and lands at the source."""
    from groundstation.eval.scorecard import arena_start, build_world

    root = Path(__file__).resolve().parents[3]
    arena = root / "arenas" / "paper-like.toml"
    w = build_world(arena)
    start = arena_start(arena)
    bias = (1.032, 1.02)
    zs = [(15.0, 15.0), (9.0, 31.9)]
    plain = make_strategy("reciprocity", w.problem(start), ReciprocitySettings(connected=False))
    strat = make_strategy("reciprocity", w.problem(start), ReciprocitySettings())
    assert isinstance(plain, Reciprocity) and isinstance(strat, Reciprocity)
    for z, b in zip(zs, bias, strict=True):
        uz = float(w.u_true(np.array([z]))[0]) * b
        dp = plain.observe_stop(z[0], z[1], uz, 0.01 * uz, False, 30)
        d = strat.observe_stop(z[0], z[1], uz, 0.01 * uz, False, 30)
    assert dp.done and 0 < plain.area < plain.settings.area_tol
    assert strat.pieces == 2 and strat.area == plain.area and d.target is not None
    est = plain.estimate().position
    assert math.hypot(est[0] - w.source[0], est[1] - w.source[1]) > 15.0  # the mirror spot
    for _ in range(8):
        assert d.target is not None
        z = d.target
        uz = float(w.u_true(np.array([z]))[0]) * 1.02
        d = strat.observe_stop(z[0], z[1], uz, 0.01 * uz, False, 30)
        if d.done:
            break
    assert d.done and strat.pieces == 1 and len(strat.points) <= 10
    est = strat.estimate().position
    assert math.hypot(est[0] - w.source[0], est[1] - w.source[1]) < 3.0
