"""HJ value function (13)-(14) against the exact free-space value; convergence; schemes."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from groundstation.planning.hj import HJSettings, ValueFunction, solve_value_function
from tests.planning.dubins_ref import circle_margin, cs_length, dubins_point_length

RHO = 15.0


def _free_square(L: float, h: float) -> np.ndarray:
    n = round(L / h) + 1
    free = np.zeros((n, n), dtype=bool)
    free[1:-1, 1:-1] = True
    return free


def _cs_starts(vf: ValueFunction, n: int, R: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """n random starts within R of the target whose optimal path is CS and whose target keeps
    a band of r_t + 3h off both turning circles; returns poses (n, 3) and exact values (n,)."""
    rng = np.random.default_rng(seed)
    tgt = vf.target
    band = vf.target_radius + 3 * vf.h
    poses: list[tuple[float, float, float]] = []
    refs: list[float] = []
    while len(poses) < n:
        r = R * math.sqrt(rng.uniform(0.04, 1.0))
        a = rng.uniform(0, 2 * math.pi)
        pose = (tgt[0] + r * math.cos(a), tgt[1] + r * math.sin(a), rng.uniform(0, 2 * math.pi))
        if circle_margin(pose, tgt, RHO) < band:
            continue
        ref = cs_length(pose, tgt, RHO)
        # the CS closed form must be the optimum: min over final heading of the Dubins words
        if abs(ref - dubins_point_length(pose, tgt, RHO, 720)) > 1e-3:
            continue
        poses.append(pose)
        refs.append(ref)
    return np.array(poses), np.array(refs)


def test_free_space_default_grid_matches_exact_cs_value() -> None:
    """1 cm x 5 deg, rho 15, 200 CS starts, padded domain (paths stay >= 15 cm off the walls)."""
    L, R = 150.0, 45.0
    vf = solve_value_function(_free_square(L, 1.0), 1.0, (L / 2 + 0.3, L / 2 + 0.1),
                              HJSettings(rho=RHO, dtheta_deg=5.0))
    assert vf.converged and vf.settings.scheme == "semi-lagrangian"
    poses, refs = _cs_starts(vf, 200, R, seed=1)
    err = np.abs(vf.value_at(poses) - refs)
    assert np.median(err) <= 1.5
    assert np.percentile(err, 90) <= 2.5
    # and it is an honest number, not a loose bound (measured: median 0.22 cm with the exact
    # values near the target, 0.42 cm without; issue 18 asks for <= 0.4 cm)
    assert np.median(err) <= 0.4
    # two threads (the theta circle split in two arcs) keep that accuracy
    two = solve_value_function(_free_square(L, 1.0), 1.0, vf.target,
                               HJSettings(rho=RHO, dtheta_deg=5.0, threads=2))
    assert two.converged and two.stats["threads"] == 2.0
    err2 = np.abs(two.value_at(poses) - refs)
    assert np.median(err2) <= 0.4 and np.percentile(err2, 90) <= 2.5


def test_halving_h_and_dtheta_roughly_halves_the_error() -> None:
    """Fixed target disk (4 cm), 2 cm x 10 deg -> 1 cm x 5 deg on a smaller padded domain."""
    L, R = 100.0, 25.0
    meds = []
    for h, dth in ((2.0, 10.0), (1.0, 5.0)):
        vf = solve_value_function(_free_square(L, h), h, (L / 2 + 0.3, L / 2 + 0.1),
                                  HJSettings(rho=RHO, dtheta_deg=dth, target_radius=4.0))
        poses, refs = _cs_starts(vf, 120, R, seed=2)
        meds.append(float(np.median(np.abs(vf.value_at(poses) - refs))))
    ratio = meds[0] / meds[1]
    assert 1.6 <= ratio <= 3.5, meds


def test_upwind_scheme_is_selectable_and_much_less_accurate_at_large_rho() -> None:
    L, R, rho = 100.0, 25.0, 20.0
    errs = {}
    for scheme in ("upwind", "semi-lagrangian"):
        vf = solve_value_function(_free_square(L, 1.0), 1.0, (50.3, 50.1),
                                  HJSettings(rho=rho, dtheta_deg=5.0, scheme=scheme))
        rng = np.random.default_rng(3)
        poses: list[tuple[float, float, float]] = []
        refs: list[float] = []
        while len(poses) < 60:
            pose = (50.3 + rng.uniform(-R, R), 50.1 + rng.uniform(-R, R), rng.uniform(0, 6.28))
            if math.hypot(pose[0] - 50.3, pose[1] - 50.1) < 8 or circle_margin(pose, vf.target, rho) < 5:
                continue
            ref = cs_length(pose, vf.target, rho)
            if abs(ref - dubins_point_length(pose, vf.target, rho, 720)) > 1e-3:
                continue
            poses.append(pose)
            refs.append(ref)
        errs[scheme] = float(np.median(np.abs(vf.value_at(np.array(poses)) - np.array(refs))
                                       / np.array(refs)))
    # measured: semi-Lagrangian ~1.5 %, upwind ~30 % (median relative error)
    assert errs["semi-lagrangian"] < 0.025
    assert errs["upwind"] > 0.10
    assert errs["upwind"] > 5 * errs["semi-lagrangian"]


def test_target_and_unreached_values_and_settings_validation() -> None:
    free = _free_square(60.0, 1.0)
    vf = solve_value_function(free, 1.0, (30.0, 30.0), HJSettings(rho=5.0, dtheta_deg=10.0))
    assert vf.phi.shape == (36, 61, 61)
    assert np.all(vf.phi[:, 30, 30] == 0.0)
    assert np.all(vf.phi[:, ~free] == vf.big)  # walls hold the large finite value
    assert np.isfinite(vf.phi).all()
    assert vf.target_radius == 2.0
    # values grow with distance along a straight approach
    assert vf.phi[0, 30, 10] == pytest.approx(20.0, abs=0.05)
    with pytest.raises(ValueError, match="target_radius"):
        solve_value_function(free, 1.0, (30.0, 30.0), HJSettings(target_radius=1.0))
    with pytest.raises(ValueError, match="dtheta"):
        HJSettings(dtheta_deg=7.0)
    with pytest.raises(ValueError, match="scheme"):
        HJSettings(scheme="eno")
    with pytest.raises(ValueError, match="foot_rule"):
        HJSettings(foot_rule="nearest-node")
    with pytest.raises(ValueError, match="semi-Lagrangian"):
        HJSettings(scheme="upwind", foot_rule="level-set")
    blocked = free.copy()
    blocked[25:36, 25:36] = False
    with pytest.raises(ValueError, match="no free node"):
        solve_value_function(blocked, 1.0, (30.0, 30.0))


def test_solver_tolerance_changes_values_by_little() -> None:
    free = _free_square(80.0, 1.0)
    a = solve_value_function(free, 1.0, (40.0, 40.0), HJSettings(tol=1e-2))
    b = solve_value_function(free, 1.0, (40.0, 40.0), HJSettings(tol=1e-6))
    m = b.reached()
    assert np.array_equal(a.reached(), m)
    assert np.abs(a.phi - b.phi)[m].max() <= 0.05
    assert a.passes < b.passes


def test_two_threads_give_the_one_thread_values_passes_and_updates_exactly() -> None:
    """The wavefront over the theta planes (``thread_mode="wavefront"``) keeps the serial
    Gauss-Seidel order, so every value is the same float, bit for bit: paper-like arena
    with obstacles at the default grid, the Reeds-Shepp car (two gears) and the upwind
    scheme on a coarser one. The one-thread solves of the semi-Lagrangian scheme run the
    vectorized kernel (the wavefront the scalar one), so this also checks the two kernels
    give the same floats. The split (default ``thread_mode``: two arcs of the theta circle,
    boundary planes exchanged once per pass) is not the serial order: the same nodes
    reached, values within a few times the tolerance of one thread's (measured max 0.011,
    0.008, 0.012 cm), converged, and the same floats from run to run (the exchange is at a
    barrier, so the timing does not enter)."""
    from groundstation.planning.arena import inflate, load_arena

    arena = load_arena("arenas/paper-like.toml")
    cases = [(1.0, HJSettings()), (2.0, HJSettings(reverse=True)),
             (2.0, HJSettings(scheme="upwind", dtheta_deg=10.0))]
    for n, (h, st) in enumerate(cases):
        free = inflate(arena, h, 1.9 + h / 2)
        one = solve_value_function(free, h, (70.21, 70.21), st)
        split = solve_value_function(free, h, (70.21, 70.21), replace(st, threads=2))
        assert split.converged and split.stats["threads"] == 2.0
        m = one.reached()
        assert np.array_equal(split.reached(), m)
        diff = np.abs(split.phi - one.phi)[m]
        assert diff.max() <= 5 * st.tol and 0 < np.median(diff) <= 0.1 * st.tol, (h, st)
        assert split.passes <= one.passes + 3
        if n == 1:   # the Reeds-Shepp car: both gears, and run to run
            assert split.gears is not None and one.gears is not None
            assert np.abs(split.gears - one.gears)[one.gears < 0.5 * st.big].max() <= 5 * st.tol
            again = solve_value_function(free, h, (70.21, 70.21), replace(st, threads=2))
            assert np.array_equal(again.phi, split.phi) and again.passes == split.passes
        two = solve_value_function(free, h, (70.21, 70.21),
                                   replace(st, threads=2, thread_mode="wavefront"))
        assert one.settings.threads == 1 and two.settings.threads == 2
        assert np.array_equal(one.phi, two.phi), (h, st)
        assert one.passes == two.passes and one.converged and two.converged
        assert one.stats["node_updates"] == two.stats["node_updates"]
        if st.reverse:
            assert one.gears is not None and two.gears is not None
            assert np.array_equal(one.gears, two.gears)
            # and the one-thread vectorized kernel (default) against the scalar one (the
            # wavefront above runs the scalar kernel): the same floats too
            scalar = solve_value_function(free, h, (70.21, 70.21),
                                          replace(st, sweep_kernel="scalar"))
            assert one.settings.sweep_kernel == "vector"
            assert scalar.gears is not None and np.array_equal(one.gears, scalar.gears)
            assert scalar.stats["node_updates"] == one.stats["node_updates"]
        assert np.count_nonzero(one.reached()) > 0.5 * one.phi.size   # a real solve
    with pytest.raises(ValueError, match="threads"):
        HJSettings(threads=0)
    with pytest.raises(ValueError, match="sweep_kernel"):
        HJSettings(sweep_kernel="simd")
    with pytest.raises(ValueError, match="thread_mode"):
        HJSettings(thread_mode="halves")
