"""The exact Reeds-Shepp reference (tests/planning/rs_ref.py) checked on its own: every word
it proposes ends at the goal, known values, the problem's symmetries, never longer than the
forward or backward Dubins path, and never longer than any of 20 000 random paths to their
end poses (a sampling check of optimality)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tests.planning.dubins_ref import dubins_words
from tests.planning.rs_ref import (
    candidates,
    cusps,
    rs_costs,
    rs_length,
    rs_point_length,
    rs_point_lengths,
    rs_shortest,
    word_end,
)

RHO = 15.0


def _goals(n: int, seed: int, r: float = 4.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.c_[rng.uniform(-r, r, n), rng.uniform(-r, r, n), rng.uniform(-math.pi, math.pi, n)]


def _pose_err(a: tuple[float, float, float], b: tuple[float, float, float]) -> float:
    return math.hypot(a[0] - b[0], a[1] - b[1]) + abs(math.remainder(a[2] - b[2], 2 * math.pi))


def test_every_candidate_word_ends_at_the_goal() -> None:
    n_words = 0
    for g in _goals(40, seed=1):
        ws = list(candidates(*g))
        assert ws, g                     # the car can reach every pose
        for w in ws:
            assert _pose_err(word_end(w), tuple(g)) < 1e-8, (g, w)
        n_words += len(ws)
        # the vectorized costs are the minimum over the same words
        best = min(sum(abs(s) for _, s in w) for w in ws)
        assert rs_costs(g[:1], g[1:2], g[2:]) == pytest.approx([best], abs=1e-12)
    assert n_words > 40 * 5
    # the shortest word, scaled, from a pose that is not the origin
    start = (12.0, -7.0, 2.0)
    goal = (30.0, 4.0, -1.0)
    L, w = rs_shortest(start, goal, RHO)
    assert _pose_err(word_end(w, RHO, start), goal) < 1e-8
    assert sum(abs(s) for _, s in w) * RHO == pytest.approx(L)


def test_known_values() -> None:
    assert rs_length((0, 0, 0), (0, 0, 0), RHO) == pytest.approx(0.0, abs=1e-9)
    assert rs_length((0, 0, 0), (25, 0, 0), RHO) == pytest.approx(25.0)
    assert rs_length((0, 0, 0), (-25, 0, 0), RHO) == pytest.approx(25.0)   # straight back
    for a in (0.3, 1.0, 2.5):                # one arc of the turning circle, either way
        fwd = (RHO * math.sin(a), RHO * (1 - math.cos(a)), a)
        back = (-RHO * math.sin(a), RHO * (1 - math.cos(a)), -a)
        assert rs_length((0, 0, 0), fwd, RHO) == pytest.approx(RHO * a)
        assert rs_length((0, 0, 0), back, RHO) == pytest.approx(RHO * a)
    # reversing a car's heading on the spot takes cusps; no shorter than a turn of the
    # circle's quarter... and no longer than the three-point turn (C|C|C of pi/3 each: pi rho)
    turn = rs_length((0, 0, 0), (0, 0, math.pi), RHO)
    assert RHO * math.pi / 2 < turn <= RHO * math.pi + 1e-9
    # the point problem: straight ahead or behind, the distance; beside the car, a turn
    assert rs_point_length((0, 0, 0), (20, 0), RHO) == pytest.approx(20.0, abs=1e-6)
    assert rs_point_length((0, 0, 0), (-20, 0), RHO) == pytest.approx(20.0, abs=1e-6)
    # on the left turning circle, half a turn away: a cusp path is shorter than the arc
    side = rs_point_length((0, 0, 0), (0, 2 * RHO), RHO)
    assert 2 * RHO < side < RHO * math.pi - 1.0
    quarter = rs_point_length((0, 0, 0), (RHO, RHO), RHO)
    assert RHO * math.sqrt(2) < quarter <= RHO * math.pi / 2 + 1e-9
    # a cusp costs what it says
    s, w = rs_shortest((0, 0, 0), (0, 0, math.pi), RHO, switch_cost=10.0)
    assert s == pytest.approx(RHO * sum(abs(q) for _, q in w) + 10.0 * cusps(w))
    assert cusps(w) >= 1


def _moved(p: tuple[float, float, float]) -> tuple[float, float, float]:
    """``p`` rotated by 0.7 rad about the origin and shifted by (5, -3) cm."""
    c, s = math.cos(0.7), math.sin(0.7)
    return (c * p[0] - s * p[1] + 5.0, s * p[0] + c * p[1] - 3.0, p[2] + 0.7)


def test_symmetries() -> None:
    rng = np.random.default_rng(2)
    for _ in range(15):
        ax, ay, bx, by = (float(v) for v in rng.uniform(-40, 40, 4))
        a = (ax, ay, float(rng.uniform(-math.pi, math.pi)))
        b = (bx, by, float(rng.uniform(-math.pi, math.pi)))
        d = rs_length(a, b, RHO)
        assert rs_length(b, a, RHO) == pytest.approx(d, rel=1e-9, abs=1e-9)   # reversible
        # the same problem in another frame: rotated and shifted
        ma, mb = _moved(a), _moved(b)
        assert rs_length(ma, mb, RHO) == pytest.approx(d, rel=1e-9, abs=1e-9)
        # mirror image
        assert rs_length((a[0], -a[1], -a[2]), (b[0], -b[1], -b[2]), RHO) == \
            pytest.approx(d, rel=1e-9, abs=1e-9)
        assert d >= math.hypot(a[0] - b[0], a[1] - b[1]) - 1e-9


def test_never_longer_than_dubins_forward_or_backward() -> None:
    g = _goals(3000, seed=3, r=5.0)
    rs = rs_costs(g[:, 0], g[:, 1], g[:, 2])
    d = np.hypot(g[:, 0], g[:, 1])
    bearing = np.arctan2(g[:, 1], g[:, 0])
    fwd = np.nanmin(np.stack([np.sum(np.stack(w), axis=0) for w in
                              dubins_words(d, -bearing, g[:, 2] - bearing).values()]), axis=0)
    # backwards: the forward Dubins problem of the flipped headings
    bb = np.arctan2(g[:, 1], g[:, 0])
    back = np.nanmin(np.stack([np.sum(np.stack(w), axis=0) for w in
                               dubins_words(d, math.pi - bb, g[:, 2] + math.pi - bb).values()]),
                     axis=0)
    assert np.all(rs <= fwd + 1e-9) and np.all(rs <= back + 1e-9)
    assert np.all(rs >= d - 1e-9)
    # strictly shorter somewhere (a cusp pays), equal somewhere (forward is best)
    assert np.mean(rs < np.minimum(fwd, back) - 1e-3) > 0.3
    assert np.any(np.abs(rs - fwd) < 1e-9)


def test_no_random_path_is_shorter() -> None:
    """20 000 random paths of 1-5 segments (L, R, S, either direction): the reference's
    length to each end pose is at most the path's length, and equal for many short ones."""
    rng = np.random.default_rng(5)
    n = 20000
    nseg = rng.integers(1, 6, n)
    x = np.zeros(n)
    y = np.zeros(n)
    th = np.zeros(n)
    length = np.zeros(n)
    for k in range(5):
        on = k < nseg
        kind = rng.integers(-1, 2, n).astype(float)       # -1 right, 0 straight, +1 left
        s = rng.uniform(-1.5, 1.5, n) * on                 # normalized, signed
        th2 = th + kind * s
        straight = kind == 0
        with np.errstate(invalid="ignore", divide="ignore"):
            nx = np.where(straight, x + s * np.cos(th), x + (np.sin(th2) - np.sin(th)) / kind)
            ny = np.where(straight, y + s * np.sin(th), y - (np.cos(th2) - np.cos(th)) / kind)
        x, y, th = nx, ny, th2
        length += np.abs(s)
    rs = rs_costs(x, y, th)
    assert np.all(rs <= length + 1e-9)
    assert np.mean(np.abs(rs - length) < 1e-9) > 0.2      # those are the shortest already


def test_point_values_are_the_minimum_over_final_headings() -> None:
    poses = np.array([[10.0, 20.0, 1.0], [45.0, 30.0, 3.0], [40.0, 42.0, -2.0]])
    target = (40.0, 30.0)
    v = rs_point_lengths(poses, target, RHO)
    for p, val in zip(poses, v, strict=True):
        # brute force: every 0.05 deg of final heading, in the start's frame
        phi = np.linspace(-math.pi, math.pi, 7201) - p[2]
        dx, dy = (target[0] - p[0]) / RHO, (target[1] - p[1]) / RHO
        c, s = math.cos(p[2]), math.sin(p[2])
        brute = RHO * float(rs_costs(np.full_like(phi, c * dx + s * dy),
                                     np.full_like(phi, -s * dx + c * dy), phi).min())
        assert val == pytest.approx(brute, abs=1e-2)
        assert val <= brute + 1e-9
    assert rs_point_length(tuple(poses[0]), target, RHO) == pytest.approx(v[0])
