"""Path extraction through narrow passages: every start with a finite value must get a
collision-free path to the target.

A battery of arenas (wall and post with a gap, a slot in a wall, an S-bend corridor, a dead
end, a concave corner), gaps 1.2-3x the car's inflated width (2 x (1.9 + h/2) cm). The value
function is solved on the obstacles inflated by the car's half width + h/2 (as
``groundstation plan`` does); a path must keep the car's half width from every obstacle and
wall on samples every 0.1 cm, turn at most 1/rho and end within the solver's arrival
radius (``vf.arrival_radius``: the target disk of 2 h widened by one cell, 3 cm; one
tolerance for the solver, the extraction, ``PathSettings(tol=None)``, and the reference).

A start whose solved value is finite but whose extraction fails is checked against the
independent lattice search (tests/planning/lattice_ref.py, no code shared with the planner,
to within the same 3 cm): if the lattice finds a path keeping the half width, the extraction
failed (test failure); if it finds none, the value function is wrong there (its state
constraint lets the car slide along a wall, see docs/numerics.md), and the extraction must
say so: ``Path.value`` is +inf (``big``) with a ``reason``, never a finite value without a
path. With ``foot_rule="level-set"`` the value function itself has no such start.
"""

from __future__ import annotations

import functools
import io
import itertools
import json
import math
from contextlib import redirect_stdout
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from groundstation.cli import main
from groundstation.planning.arena import Arena, Circle, Polygon, clearance_at, inflate
from groundstation.planning.hj import HJSettings, ValueFunction, solve_value_function
from groundstation.planning.paths import PathSettings, extract_path
from tests.planning.lattice_ref import clearance_raster, lattice_length

RHO = 15.0
H = 1.0
HALF = 1.9                         # the car's half width, cm
WIDTH = 2 * (HALF + 0.5 * H)       # the car's inflated width on the solver's mask, cm


def _rect(x0: float, y0: float, x1: float, y1: float) -> Polygon:
    return Polygon(((x0, y0), (x1, y0), (x1, y1), (x0, y1)))


def _post_gap(g: float) -> Arena:
    """A wall from the west side to x = 50 and a post of radius 6 cm a gap g east of it; a
    second gap of 8 cm between the post and the east wall part."""
    return Arena(f"post-gap-{g:.1f}", (100.0, 100.0),
                 (_rect(0, 46, 50, 54), Circle((50 + g + 6, 50), 6.0), _rect(70 + g, 46, 100, 54)))


def _slot(g: float) -> Arena:
    """A wall across the arena with one slot of width g in its middle."""
    return Arena(f"slot-{g:.1f}", (100.0, 100.0),
                 (_rect(0, 46, 50 - g / 2, 54), _rect(50 + g / 2, 46, 100, 54)))


def _s_bend(g: float) -> Arena:
    """Two walls across the arena with gaps of width g at alternate ends (an S-bend)."""
    return Arena(f"s-bend-{g:.1f}", (100.0, 100.0),
                 (_rect(0, 30, 70, 36), _rect(70 + g, 30, 100, 36),
                  _rect(30, 64, 100, 70), _rect(0, 64, 30 - g, 70)))


DEAD_END = Arena("dead-end", (100.0, 100.0),
                 (_rect(20, 40, 80, 46), _rect(20, 60, 80, 66), _rect(74, 46, 80, 60)))
CONCAVE = Arena("concave-corner", (100.0, 100.0),
                (Polygon(((20, 20), (80, 20), (80, 30), (30, 30), (30, 80), (20, 80))),))

CASES: list[tuple[Arena, tuple[float, float]]] = [
    (_post_gap(8.0), (30.0, 85.0)),              # the issue's arena: an 8 cm gap to a post
    (_post_gap(1.2 * WIDTH), (30.0, 85.0)),
    (_slot(1.2 * WIDTH), (50.0, 85.0)),
    (_slot(3.0 * WIDTH), (50.0, 85.0)),
    (_s_bend(1.5 * WIDTH), (50.0, 88.0)),
    (_s_bend(3.0 * WIDTH), (50.0, 88.0)),
    (DEAD_END, (10.0, 90.0)),
    (CONCAVE, (60.0, 60.0)),
]


@dataclass
class Outcome:
    finite: int = 0
    reached: int = 0
    through: int = 0                 # paths that cross the wall line y = 50 (the gap)
    extraction_failures: list[tuple[float, float, float]] = field(default_factory=list)
    false_values: list[tuple[float, float, float]] = field(default_factory=list)
    #: starts without a path whose extraction still reports a finite value (or no reason)
    dishonest: list[tuple[float, float, float]] = field(default_factory=list)


def _dense(poses: np.ndarray) -> np.ndarray:
    pts = [poses[:1, :2]]
    for a, b in itertools.pairwise(poses):
        n = max(math.ceil(math.hypot(*(b[:2] - a[:2])) / 0.1), 1)
        t = np.arange(1, n + 1) / n
        pts.append(a[None, :2] + t[:, None] * (b[None, :2] - a[None, :2]))
    return np.concatenate(pts)


def _good(poses: np.ndarray, arena: Arena, target: tuple[float, float], tol: float) -> bool:
    if len(poses) < 2:
        return False
    if math.hypot(poses[-1, 0] - target[0], poses[-1, 1] - target[1]) > tol:
        return False
    if clearance_at(arena, _dense(poses)).min() <= HALF:
        return False
    dth = np.abs((np.diff(poses[:, 2]) + np.pi) % (2 * np.pi) - np.pi)
    ds = np.hypot(np.diff(poses[:, 0]), np.diff(poses[:, 1]))
    return bool(np.all(dth <= ds / RHO * 1.01 + 1e-9))


@functools.cache
def _solve(k: int, foot_rule: str = "nearest") -> ValueFunction:
    arena, target = CASES[k]
    return solve_value_function(inflate(arena, H, HALF + 0.5 * H), H, target,
                                HJSettings(rho=RHO, foot_rule=foot_rule))


@functools.cache
def _run(k: int, foot_rule: str = "nearest") -> Outcome:
    arena, target = CASES[k]
    vf = _solve(k, foot_rule)
    tol = vf.arrival_radius
    assert tol == 3 * H
    cl = functools.partial(clearance_at, arena)
    clear = clearance_raster(arena, 0.25)
    out = Outcome()
    for x in np.arange(7.0, 100.0, 14.0):
        for y in np.arange(7.0, 100.0, 14.0):
            if clearance_at(arena, np.array([[x, y]]))[0] <= HALF + 1.0:
                continue
            for deg in (0, 90, 180, 270):
                s = (float(x), float(y), math.radians(deg))
                if not float(vf.value_at(np.array([s]))[0]) < 0.5 * vf.big:
                    continue
                out.finite += 1
                p = extract_path(vf, s, PathSettings(margin=HALF, tol=None), clearance=cl)
                if p.reached and _good(p.poses, arena, target, tol):
                    assert p.value == p.solver_value and not p.reason
                    out.reached += 1
                    out.through += bool((np.sign(p.poses[:, 1] - 50.0) != np.sign(y - 50.0)).any())
                    continue
                if p.value < 0.5 * vf.big or not p.reason.startswith("no path"):
                    out.dishonest.append((float(x), float(y), float(deg)))
                if math.isfinite(lattice_length(arena, s, target, RHO, HALF, clear=clear, tol=tol)):
                    out.extraction_failures.append((float(x), float(y), float(deg)))
                else:
                    out.false_values.append((float(x), float(y), float(deg)))
    return out


@pytest.mark.parametrize("k", range(len(CASES)), ids=[c[0].name for c in CASES])
def test_every_finite_value_that_has_a_path_gets_one(k: int) -> None:
    o = _run(k)
    assert o.finite >= 40
    assert not o.extraction_failures, o.extraction_failures
    assert not o.dishonest, o.dishonest
    assert o.reached + len(o.false_values) == o.finite
    # (almost) every start reaches; in the gap arenas the paths do go through the gap
    assert o.reached >= 0.9 * o.finite
    if CASES[k][0].name.startswith(("post-gap", "slot", "s-bend")):
        assert o.through >= 10


def test_the_issue_arena_start_below_the_wall_goes_through_the_gap() -> None:
    """The arena of issue 18: a path of 33 cm that stopped at the post, `reached: false`."""
    arena, target = CASES[0]
    vf = _solve(0)
    s = (60.0, 20.0, math.radians(90.0))
    v = float(vf.value_at(np.array([s]))[0])
    assert v < 0.5 * vf.big
    p = extract_path(vf, s, PathSettings(margin=HALF), clearance=functools.partial(clearance_at, arena))
    assert p.reached and _good(p.poses, arena, target, 1.0)
    cross = p.poses[np.argmin(np.abs(p.poses[:, 1] - 50.0))]
    assert 50.0 < cross[0] < 58.0          # through the 8 cm gap between wall and post
    assert p.length <= 1.05 * v


def test_no_finite_value_without_a_path() -> None:
    """Every value the extraction reports finite has a path to within 2 cm (the battery
    above); the solved value function alone is finite without a path at 23 of the battery's
    starts (its state constraint's slide along walls, docs/numerics.md: 27 before the shared
    target tolerance), each reported +inf by the extraction with its reason. The bound
    catches a solver that slides more."""
    outs = [_run(k) for k in range(len(CASES))]
    assert not any(o.dishonest for o in outs)
    assert not any(o.extraction_failures for o in outs)
    assert sum(len(o.false_values) for o in outs) <= 23
    # the target-disk starts of the S-bends (an arc passing 1.40 cm from the target) now reach
    assert all((63.0, 77.0, 180.0) not in _run(k).false_values for k in (4, 5))


def test_level_set_foot_rule_has_no_finite_value_without_a_path() -> None:
    """``foot_rule="level-set"`` (viability judged at the foot's own position): on the issue's
    arena every start with a finite value reaches the target through a collision-free path
    (the default rule's value is finite without a path at 5 of them, measured), and the
    start below the wall still goes through the 8 cm gap."""
    arena, target = CASES[0]
    assert len(_run(0).false_values) >= 3
    o = _run(0, "level-set")
    assert o.finite >= 100 and o.reached == o.finite and o.through >= 10
    vf = _solve(0, "level-set")
    poses = np.array([(x, y, math.radians(d)) for x, y, d in _run(0).false_values])
    assert np.all(vf.value_at(poses) >= 0.5 * vf.big)
    s = (60.0, 20.0, math.radians(90.0))
    v = float(vf.value_at(np.array([s]))[0])
    p = extract_path(vf, s, PathSettings(margin=HALF), clearance=functools.partial(clearance_at, arena))
    assert p.reached and _good(p.poses, arena, target, 1.0)
    assert 50.0 < p.poses[np.argmin(np.abs(p.poses[:, 1] - 50.0))][0] < 58.0
    assert p.length <= 1.05 * v


def test_plan_reports_no_value_and_the_reason_where_no_path_follows_a_finite_value(
        tmp_path: Path) -> None:
    """The issue's symptom was ``groundstation plan`` printing a finite value with
    ``reached: false``: on the wall-and-post arena the start trapped below the wall (heading
    west, no room to turn) now has value null and the reason; the start below the gap reaches
    the target, within the arrival radius."""
    f = tmp_path / "post-gap.toml"
    f.write_text('name = "post-gap"\nsize = [100.0, 100.0]\n'
                 '[[obstacles]]\nkind = "polygon"\npoints = [[0, 46], [50, 46], [50, 54], [0, 54]]\n'
                 '[[obstacles]]\nkind = "circle"\ncenter = [64.0, 50.0]\nradius = 6.0\n'
                 '[[obstacles]]\nkind = "polygon"\n'
                 'points = [[78, 46], [100, 46], [100, 54], [78, 54]]\n')
    buf = io.StringIO()
    with redirect_stdout(buf):
        rc = main(["plan", "--arena", str(f), "--target", "30,85", "--start", "35,21,180",
                   "--start", "60,20,90", "--grid", "1,5", "--json"])
    assert rc == 0
    trapped, through = json.loads(buf.getvalue())["results"]
    assert (35.0, 21.0, 180.0) in _run(0).false_values
    assert trapped["value"] is None and trapped["reached"] is False
    assert trapped["reason"].startswith("no path: the value function is ")
    assert through["reached"] is True and "reason" not in through
    end = through["path"][-1]
    assert math.hypot(end[0] - 30.0, end[1] - 85.0) <= 3 * H
