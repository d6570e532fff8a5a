"""Optimal paths (16)-(17) in free space and around obstacles; obstacle values against an
independent lattice search."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest

from groundstation.planning.arena import Arena, clearance_at, inflate, load_arena
from groundstation.planning.hj import HJSettings, ValueFunction, solve_value_function
from groundstation.planning.paths import Path, PathSettings, extract_path
from tests.planning.dubins_ref import dubins_point_length
from tests.planning.lattice_ref import clearance_raster, lattice_length

RHO = 15.0
MARGIN = 2.0  # clearance kept from the real obstacles, cm


def _check_path(p: Path, vf: ValueFunction, arena: Arena) -> None:
    assert p.reached
    assert math.hypot(p.poses[-1, 0] - vf.target[0], p.poses[-1, 1] - vf.target[1]) <= 1.0
    assert abs(p.length - p.value) <= 0.03 * p.value
    # collision-free on dense samples (every 0.1 cm along the chords of the poses)
    pts = []
    for a, b in zip(p.poses[:-1], p.poses[1:], strict=True):
        t = np.linspace(0, 1, max(int(math.hypot(*(b[:2] - a[:2])) / 0.1), 1) + 1)
        pts.append(a[None, :2] + t[:, None] * (b[None, :2] - a[None, :2]))
    dense = np.concatenate(pts)
    assert clearance_at(arena, dense).min() > 0.0
    # the turn rate never exceeds 1/rho
    dth = np.abs((np.diff(p.poses[:, 2]) + np.pi) % (2 * np.pi) - np.pi)
    ds = np.hypot(np.diff(p.poses[:, 0]), np.diff(p.poses[:, 1]))
    assert np.all(dth <= ds / RHO * 1.01 + 1e-9)


def test_paths_on_the_paper_arena_reach_the_target_and_match_the_value() -> None:
    arena = load_arena("arenas/paper-like.toml")
    vf = solve_value_function(inflate(arena, 1.0, 1.9), 1.0, (70.21, 70.21), HJSettings(rho=RHO))
    cl = functools.partial(clearance_at, arena)
    for sx, sy, deg in [(15, 15, 45), (130, 130, 180), (10, 130, -90), (100, 100, 180),
                        (130, 20, 90), (60, 100, -45), (120, 70, 90)]:
        p = extract_path(vf, (sx, sy, math.radians(deg)), clearance=cl)
        _check_path(p, vf, arena)
        assert p.min_clearance > 0.5
        assert p.poses.shape[1] == 3 and p.poses[0, 0] == sx


def test_free_space_path_length_close_to_exact() -> None:
    arena = Arena("open", (140.0, 140.0))
    vf = solve_value_function(inflate(arena, 1.0, 0.0), 1.0, (70.0, 70.0), HJSettings(rho=RHO))
    rng = np.random.default_rng(5)
    for _ in range(8):
        r, a = rng.uniform(30, 45), rng.uniform(0, 2 * math.pi)
        s = (70 + r * math.cos(a), 70 + r * math.sin(a), rng.uniform(0, 2 * math.pi))
        p = extract_path(vf, s)
        _check_path(p, vf, arena)
        exact = dubins_point_length(s, vf.target, RHO, 720)
        assert p.length == pytest.approx(exact, rel=0.03, abs=1.0)


def test_unreachable_start_gives_no_path() -> None:
    arena = load_arena("arenas/paper-like.toml")
    vf = solve_value_function(inflate(arena, 1.0, 1.9), 1.0, (70.21, 70.21), HJSettings(rho=RHO))
    p = extract_path(vf, (100.0, 105.0, 0.0))  # in the U's mouth, facing its closed end
    assert not p.reached and p.value == vf.big and len(p.poses) == 1


@pytest.mark.parametrize(
    ("name", "target", "starts"),
    [
        ("u-trap", (50.0, 15.0), [(10, 90, 0), (50, 55, 90), (45, 50, 90), (90, 90, 180)]),
        ("maze", (25.0, 110.0), [(20, 15, 0), (110, 60, 180), (30, 60, 90), (120, 110, 180)]),
    ],
)
def test_obstacle_arenas_against_lattice_search(name: str, target: tuple[float, float],
                                                starts: list[tuple[float, float, float]]) -> None:
    """Straight line blocked: values within 5 % of the lattice search, never below the
    free-space value, paths collision-free. The solver's state constraint is lenient by about
    h/2 (a foot counts when its nearest node is viable), so it solves on the obstacles
    inflated by MARGIN + h/2 while the lattice keeps exactly MARGIN."""
    arena = load_arena(f"arenas/{name}.toml")
    h = 1.0
    vf = solve_value_function(inflate(arena, h, MARGIN + 0.5 * h), h, target, HJSettings(rho=RHO))
    clear = clearance_raster(arena, 0.25)
    cl = functools.partial(clearance_at, arena)
    for sx, sy, deg in starts:
        s = (float(sx), float(sy), math.radians(deg))
        v = float(vf.value_at(np.array([s]))[0])
        free_v = dubins_point_length(s, target, RHO, 720)
        ref = lattice_length(arena, s, target, RHO, MARGIN, clear=clear)
        assert math.isfinite(ref)
        assert v >= free_v  # never below the free-space value
        assert abs(v - ref) <= 0.05 * ref, (s, v, ref)
        p = extract_path(vf, s, PathSettings(), clearance=cl)
        _check_path(p, vf, arena)
        assert p.min_clearance > 0.5
    # at least one start must be blocked (the obstacle matters)
    assert any(
        float(vf.value_at(np.array([(sx, sy, math.radians(d))]))[0])
        > 1.2 * dubins_point_length((sx, sy, math.radians(d)), target, RHO, 720)
        for sx, sy, d in starts
    )


def test_the_references_cs_shot_agrees_with_cs_to_point() -> None:
    """The lattice reference derives its final CS shot on its own (tangent construction in
    world coordinates); on an open floor both give the same length."""
    from groundstation.planning.paths import cs_to_point
    from tests.planning.lattice_ref import _cs_shot

    rng = np.random.default_rng(0)
    open_floor = np.full((2, 2), 1e9)
    for _ in range(500):
        x, y, tx, ty = rng.uniform(-50.0, 50.0, 4)
        th = float(rng.uniform(-np.pi, np.pi))
        rho = float(rng.uniform(5.0, 20.0))
        ref = _cs_shot(x, y, th, tx, ty, rho, open_floor, 1e6, 0.0)
        cs = cs_to_point((x, y, th), (tx, ty), rho)
        if cs is None:
            assert ref == np.inf
        else:
            assert ref == pytest.approx(cs[0], abs=1e-9)
