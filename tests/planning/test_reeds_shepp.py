"""The Reeds-Shepp car (``HJSettings(reverse=True)``): forward and reverse gear, a cost per
change of direction; against exact values in free space, in a dead-end lane too narrow to
turn in, and through the planner and ``groundstation plan --reverse``.

Exact reference (free space, shares no code with the solver): with a switch cost ``c``,
every path that changes direction is at least ``d + c`` long (``d`` the distance to the
target). A path without a change is a forward-only path of the pose or of the pose with its
heading flipped by pi (driving backwards); where the target lies outside the turning circles
their shortest is CS (checked as in test_hj.py against the minimum over the final heading of
the six Dubins words). So wherever ``min(CS forward, CS backward) <= d + c`` that minimum is
the exact Reeds-Shepp value with the penalty.
"""

from __future__ import annotations

import functools
import io
import itertools
import json
import math
from contextlib import redirect_stdout

import numpy as np
import pytest

from groundstation.cli import main
from groundstation.planning.arena import Arena, Polygon, clearance_at, inflate
from groundstation.planning.hj import HJSettings, ValueFunction, solve_value_function
from groundstation.planning.paths import PathSettings, extract_path_rs
from groundstation.planning.planner import HJPlanner, PlannerSettings
from tests.planning.dubins_ref import circle_margin, cs_length, dubins_point_length
from tests.planning.rs_ref import rs_point_lengths

RHO = 15.0
COST = 10.0
HALF = 1.9


def _free_square(L: float, h: float) -> np.ndarray:
    n = round(L / h) + 1
    free = np.zeros((n, n), dtype=bool)
    free[1:-1, 1:-1] = True
    return free


def _exact_starts(target: tuple[float, float], band: float, n: int, R: float, seed: int
                  ) -> tuple[np.ndarray, np.ndarray]:
    """n random starts within R of the target whose exact value is known (module docstring):
    poses (n, 3), values (n,)."""
    rng = np.random.default_rng(seed)
    poses: list[tuple[float, float, float]] = []
    refs: list[float] = []
    while len(poses) < n:
        r = R * math.sqrt(rng.uniform(0.04, 1.0))
        a = rng.uniform(0, 2 * math.pi)
        pose = (target[0] + r * math.cos(a), target[1] + r * math.sin(a),
                rng.uniform(0, 2 * math.pi))
        back = (pose[0], pose[1], pose[2] + math.pi)
        if min(circle_margin(pose, target, RHO), circle_margin(back, target, RHO)) < band:
            continue
        f, b = cs_length(pose, target, RHO), cs_length(back, target, RHO)
        if min(f, b) > r + COST:
            continue               # a path with a change of direction might be shorter
        best = pose if f <= b else back
        if abs(min(f, b) - dubins_point_length(best, target, RHO, 720)) > 1e-3:
            continue
        poses.append(pose)
        refs.append(min(f, b))
    return np.array(poses), np.array(refs)


FREE_L = 100.0
FREE_TARGET = (FREE_L / 2 + 0.3, FREE_L / 2 + 0.1)


@functools.lru_cache(maxsize=2)
def _free_vf(cost: float) -> ValueFunction:
    """The Reeds-Shepp value function in a free 100 cm square, 1 cm x 5 deg (cached)."""
    return solve_value_function(_free_square(FREE_L, 1.0), 1.0, FREE_TARGET,
                                HJSettings(rho=RHO, reverse=True, switch_cost=cost))


def _stats(err: np.ndarray) -> str:
    a = np.abs(err)
    return (f"median {np.median(a):.3f} p90 {np.percentile(a, 90):.3f} max {a.max():.3f} "
            f"signed min {err.min():.3f} cm")


def test_free_space_against_the_exact_reeds_shepp_words() -> None:
    """Against tests/planning/rs_ref.py (the 48 Reeds-Shepp words, minimum over the final
    heading): with no switch cost the reference is exact everywhere; with the default cost
    the best word plus the cost per cusp (or a forward / backward Dubins path) is an upper
    bound, exact where the value is not lower (the solver never is)."""
    tgt = FREE_TARGET
    rng = np.random.default_rng(4)
    m = 150
    r = 30.0 * np.sqrt(rng.uniform(0.04, 1.0, m))
    a = rng.uniform(0, 2 * math.pi, m)
    poses = np.c_[tgt[0] + r * np.cos(a), tgt[1] + r * np.sin(a), rng.uniform(0, 2 * math.pi, m)]
    vf0 = _free_vf(0.0)
    assert vf0.converged
    err = vf0.value_at(poses) - rs_point_lengths(poses, tgt, RHO)
    # measured: median 0.36, p90 0.86, max 1.06 cm (-0.09 the lowest)
    a0 = np.abs(err)
    assert np.median(a0) <= 0.5, _stats(err)
    assert np.percentile(a0, 90) <= 1.2 and a0.max() <= 1.6, _stats(err)
    # with the switch cost: starts off the turning circles' rims (the target disk of the
    # solver is reached along them where the point is not; docs/numerics.md)
    vf = _free_vf(COST)
    band = vf.target_radius + 3 * vf.h
    keep = [min(circle_margin(tuple(p), tgt, RHO),
                circle_margin((p[0], p[1], p[2] + math.pi), tgt, RHO)) >= band for p in poses]
    q = poses[np.array(keep)]
    words = rs_point_lengths(q, tgt, RHO, COST)
    dub = np.array([min(dubins_point_length(tuple(p), tgt, RHO, 360),
                        dubins_point_length((p[0], p[1], p[2] + math.pi), tgt, RHO, 360))
                    for p in q])
    assert np.all(words <= dub + 1e-6)        # the words hold the cusp-free paths too
    err = vf.value_at(q) - np.minimum(words, dub)
    cusp = words < dub - 1e-6                 # a change of direction pays
    # measured (76 starts): median 0.17, p90 1.44, max 1.79 cm, never below (+0.03); the
    # 33 whose best word has a cusp: median 1.24 cm, p90 1.54 cm
    print("no switch cost:", _stats(vf0.value_at(poses) - rs_point_lengths(poses, tgt, RHO)))
    print(f"switch cost {COST:g} ({len(q)} starts, {cusp.sum()} with a cusp):", _stats(err),
          "| with a cusp:", _stats(err[cusp]))
    assert len(q) >= 60 and cusp.sum() >= 25, (len(q), cusp.sum())
    assert err.min() >= -0.2, _stats(err)
    assert np.median(np.abs(err)) <= 0.5, _stats(err)
    assert np.median(np.abs(err[cusp])) <= 2.0 and np.abs(err).max() <= 2.5, _stats(err[cusp])


def test_free_space_matches_the_exact_reeds_shepp_value() -> None:
    L, R = FREE_L, 30.0
    tgt = FREE_TARGET
    vf = _free_vf(COST)
    assert vf.converged and vf.gears is not None and vf.gears.shape == (2, 72, 101, 101)
    assert np.array_equal(vf.phi, np.minimum(vf.gears[0], vf.gears[1]))
    poses, refs = _exact_starts(tgt, vf.target_radius + 3 * vf.h, 150, R, seed=4)
    err = vf.value_at(poses) - refs
    # measured: median 0.15 cm, 90th percentile 0.22 cm, never below the exact value
    assert np.median(np.abs(err)) <= 0.5
    assert np.percentile(np.abs(err), 90) <= 0.8
    assert err.min() >= -0.2
    # straight backwards to a target behind: the distance
    back = np.array([[tgt[0] + 20.0, tgt[1], 0.0], [tgt[0], tgt[1] - 25.0, math.pi / 2]])
    assert vf.value_at(back) == pytest.approx([20.0, 25.0], abs=0.3)
    # reversing never costs more than forward only (away from the walls, where the forward
    # solve's state constraint lets values slide by up to 0.9 cm: docs/numerics.md), and a
    # change of direction costs what it says
    fwd = solve_value_function(_free_square(L, 1.0), 1.0, tgt, HJSettings(rho=RHO))
    m = fwd.reached()
    m[:, :12, :] = m[:, -12:, :] = m[:, :, :12] = m[:, :, -12:] = False
    assert np.all(vf.phi[m] <= fwd.phi[m] + 0.05)     # (both converged to 0.01 cm)
    g0, g1 = vf.gears
    assert np.all(g0 <= g1 + COST + 0.02) and np.all(g1 <= g0 + COST + 0.02)


def _rect(x0: float, y0: float, x1: float, y1: float) -> Polygon:
    return Polygon(((x0, y0), (x1, y0), (x1, y1), (x0, y1)))


#: a lane 1.5 turning radii wide from x = 40 to the east wall, closed there
LANE_W = 1.5 * RHO
LANE = Arena("dead-end-lane", (120.0, 100.0),
             (_rect(40, 0, 120, 50 - LANE_W / 2), _rect(40, 50 + LANE_W / 2, 120, 100)))


def _dense(poses: np.ndarray) -> np.ndarray:
    pts = [poses[:1, :2]]
    for a, b in itertools.pairwise(poses):
        n = max(math.ceil(math.hypot(*(b[:2] - a[:2])) / 0.1), 1)
        t = np.arange(1, n + 1) / n
        pts.append(a[None, :2] + t[:, None] * (b[None, :2] - a[None, :2]))
    return np.concatenate(pts)


def test_every_start_in_a_dead_end_lane_backs_out_to_a_target_outside() -> None:
    target = (15.0, 50.0)
    free = inflate(LANE, 1.0, HALF + 0.5)
    vf = solve_value_function(free, 1.0, target, HJSettings(rho=RHO, reverse=True))
    fwd = solve_value_function(free, 1.0, target, HJSettings(rho=RHO))
    cl = functools.partial(clearance_at, LANE)
    starts = [(float(x), float(y), math.radians(d)) for x in (50, 65, 80, 95, 110)
              for y in (46, 50, 54) for d in range(0, 360, 45)]
    stuck_forward = switched = 0
    for s in starts:
        assert float(vf.value_at(np.array([s]))[0]) < 0.5 * vf.big, s
        stuck_forward += not float(fwd.value_at(np.array([s]))[0]) < 0.5 * fwd.big
        p = extract_path_rs(vf, s, PathSettings(margin=HALF), clearance=cl)
        assert p.reached, s
        assert math.hypot(p.poses[-1, 0] - target[0], p.poses[-1, 1] - target[1]) <= 1.0
        assert clearance_at(LANE, _dense(p.poses)).min() > HALF, s
        # curvature <= 1/rho between poses, and the path leaves the lane
        dth = np.abs((np.diff(p.poses[:, 2]) + np.pi) % (2 * np.pi) - np.pi)
        ds = np.hypot(np.diff(p.poses[:, 0]), np.diff(p.poses[:, 1]))
        assert np.all(dth <= ds / RHO * 1.01 + 1e-9), s
        assert p.poses[:, 0].min() < 40.0
        assert p.directions is not None and set(np.unique(p.directions)) <= {-1, 1}
        assert (p.directions == -1).any() or math.cos(s[2]) < 0.5
        switched += p.switches > 0
        # the value counts the switches' cost (the follower may add a little)
        assert p.length + COST * p.switches <= 1.25 * p.value + 2.0, s
    # forward only, every start facing the closed end (and more) is stuck
    assert stuck_forward >= 70                         # measured: 75 of 120
    assert switched >= 20                              # measured: 30


def test_planner_option_and_plan_cli_back_out() -> None:
    # the mission's planner (6 cm inflation, 2 cm x 10 deg) in the lane, facing its end
    pl = HJPlanner(LANE, PlannerSettings(reverse=True))
    vf = pl.prepare((15.0, 30.0))
    plan = pl.extract(vf, (100.0, 50.0, 0.0))
    assert plan is not None and plan.directions is not None
    assert len(plan.directions) == len(plan.poses)
    segs = plan.segments()
    assert segs[0][0] == -1                            # backs out of the lane first
    assert sum(len(q) for _, q in segs) == len(plan.poses) + len(segs) - 1
    assert math.hypot(plan.poses[-1, 0] - 15.0, plan.poses[-1, 1] - 30.0) <= 2.5
    assert plan.min_clearance > 4.0
    # forward only (the fallback off): no way out
    fwd = HJPlanner(LANE, PlannerSettings(reverse_fallback=False))
    assert fwd.extract(fwd.prepare((15.0, 30.0)), (100.0, 50.0, 0.0)) is None
    # the mission's default: the forward value function, then the Reeds-Shepp one only
    # where no forward path exists (and once solved, where it saves the switch cost)
    auto = HJPlanner(LANE)
    vf_f = auto.prepare((15.0, 30.0))
    open_floor = auto.extract(vf_f, (10.0, 80.0, -math.pi / 2))
    assert open_floor is not None and open_floor.directions is None and auto.solves == 1
    out = auto.extract(vf_f, (100.0, 50.0, 0.0))
    assert out is not None and out.directions is not None and (out.directions < 0).any()
    assert auto.solves == 2 and auto.reverse_plans == 1
    assert math.hypot(out.poses[-1, 0] - 15.0, out.poses[-1, 1] - 30.0) <= 2.5
    tt = auto.travel_time(10.0)(((100.0, 50.0, 0.0)), np.array([[15.0, 30.0]]))  # type: ignore[operator]
    assert 9.0 < float(tt[0]) < 12.0          # the Reeds-Shepp value, not inf
    # a finite reverse_margin: on the open floor, the target 22 cm behind the car is reached
    # straight backwards instead of by a forward loop; 22 cm ahead it is driven forwards
    # without solving the second value function
    m = HJPlanner(LANE, PlannerSettings(reverse_margin=20.0))
    vf_m = m.prepare((15.0, 30.0))
    ahead = m.extract(vf_m, (15.0, 8.0, math.pi / 2))
    assert ahead is not None and ahead.directions is None and m.solves == 1
    behind = m.extract(vf_m, (15.0, 52.0, math.pi / 2))
    assert behind is not None and behind.directions is not None and m.solves == 2
    assert (behind.directions < 0).all() and behind.length == pytest.approx(22.0, abs=1.5)
    # groundstation plan --reverse: out of the paper-like arena's U, nose in
    buf = io.StringIO()
    with redirect_stdout(buf):
        rc = main(["plan", "--arena", "arenas/paper-like.toml", "--target", "70.21,70.21",
                   "--start", "100,105,0", "--grid", "2,10", "--reverse", "--json"])
    assert rc == 0
    d = json.loads(buf.getvalue())
    r = d["results"][0]
    assert d["reverse"] is True and d["switch_cost"] == 10.0
    assert r["reached"] is True and r["switches"] >= 0 and -1 in r["directions"]
    assert main(["plan", "--arena", "arenas/paper-like.toml", "--target", "70,70",
                 "--start", "15,15,45", "--reverse", "--switch-cost", "-1"]) == 2


def test_reverse_settings_are_validated() -> None:
    with pytest.raises(ValueError, match="even"):
        HJSettings(dtheta_deg=40.0, reverse=True)
    with pytest.raises(ValueError, match="switch_cost"):
        HJSettings(reverse=True, switch_cost=-1.0)
