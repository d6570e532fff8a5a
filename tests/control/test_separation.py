"""Inter-car separation holds and the car-body contact test (pure)."""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from typing import Any

import numpy as np

from groundstation.control.separation import (
    ahead,
    bodies_overlap,
    min_separation,
    separation_holds,
)


def test_ahead_is_the_half_plane_in_front() -> None:
    assert ahead((0.0, 0.0, 0.0), (10.0, 1.0, 0.0))
    assert not ahead((0.0, 0.0, 0.0), (-10.0, 0.0, 0.0))
    assert ahead((0.0, 0.0, math.pi / 2), (0.0, 5.0, 0.0))


def test_a_car_holds_only_for_a_car_ahead_within_its_safety_distance() -> None:
    # car 1 drives towards car 0 from behind; car 0 faces away
    poses = [(50.0, 50.0, 0.0), (35.0, 50.0, 0.0)]
    assert separation_holds(poses, 20.0, 8.0) == ["", "separation: car 0 in the way"]
    assert separation_holds(poses, 14.0, 8.0) == ["", ""]          # out of range
    # head-on: the lower index keeps its right of way, unless they are very close
    head_on = [(50.0, 50.0, 0.0), (65.0, 50.0, math.pi)]
    assert separation_holds(head_on, 20.0, 8.0) == ["", "separation: car 0 in the way"]
    close = [(50.0, 50.0, 0.0), (56.0, 50.0, math.pi)]
    assert all(h for h in separation_holds(close, 20.0, 8.0))
    # reversing, "ahead" is behind the car
    rev = [(50.0, 50.0, math.pi), (65.0, 50.0, 0.0)]     # car 0 backs towards car 1
    assert separation_holds(rev, 20.0, 8.0, directions=[-1, 0]) == [
        "separation: car 1 in the way", ""]
    assert separation_holds(rev, 20.0, 8.0, directions=[1, 0]) == ["", ""]
    # unknown poses neither hold nor block
    assert separation_holds([None, (35.0, 50.0, 0.0)], 20.0, 8.0) == ["", ""]


def test_bodies_overlap_against_a_sampled_reference() -> None:
    L, W = 7.0, 1.9

    def inside(p: tuple[float, float, float], x: float, y: float) -> bool:
        c, s = math.cos(p[2]), math.sin(p[2])
        a = (x - p[0]) * c + (y - p[1]) * s
        b = -(x - p[0]) * s + (y - p[1]) * c
        return abs(a) <= L / 2 and abs(b) <= W

    def slow(p: tuple[float, float, float], q: tuple[float, float, float]) -> bool:
        c, s = math.cos(p[2]), math.sin(p[2])
        for i in range(41):
            for j in range(13):
                a, b = -L / 2 + L * i / 40, -W + 2 * W * j / 12
                if inside(q, p[0] + a * c - b * s, p[1] + a * s + b * c):
                    return True
        return False

    p = (0.0, 0.0, 0.3)
    for q in [(7.2, 0.0, 0.0), (6.5, 1.0, 0.3), (0.0, 3.7, 0.3), (0.0, 4.2, 0.3),
              (3.0, 3.0, 1.2), (5.5, 4.5, 2.0), (0.5, 0.5, 1.57), (9.0, 0.0, 1.57)]:
        assert bodies_overlap(p, q, L, W) == slow(p, q), q


def test_min_separation() -> None:
    assert min_separation([(0.0, 0.0, 0.0)]) == math.inf
    assert min_separation([(0.0, 0.0, 0.0), (3.0, 4.0, 1.0), (30.0, 0.0, 0.0)]) == 5.0


def _line(a: tuple[float, ...], b: tuple[float, float]) -> np.ndarray:
    """A straight path from ``a`` to ``b`` with nodes every ~1 cm (as a planner's), (m, 2)."""
    m = max(2, int(math.hypot(b[0] - a[0], b[1] - a[1])) + 1)
    return np.linspace(a[:2], b, m)


def _drive(paths: list[list[tuple[float, float]]], headings: list[float],
           seconds: float = 40.0,
           new_legs: dict[int, Callable[[tuple[float, float, float]], np.ndarray]] | None = None
           ) -> tuple[list[bool], float, Any]:
    """Two or more real :class:`Controller` s on an open floor, each car a unicycle
    integrated at 10 Hz, kept apart by :class:`Reservations` as the team loop does (a
    back-off is a straight maneuver and then the rest of the leg again; a change of target
    drives the path ``new_legs[car](pose)`` instead). Returns (arrived per car, the smallest distance
    between two cars, cm, the reservations)."""
    import numpy as np

    from groundstation.control.controller import Controller, ControllerSettings, Maneuver, Mode
    from groundstation.control.separation import Reservations, separation_blockers
    from groundstation.geometry import Pose

    s = ControllerSettings()
    n = len(paths)
    ctrls = [Controller(s, lambda x, y: np.full(np.shape(x), 50.0)) for _ in range(n)]
    pose = [(p[0][0], p[0][1], h) for p, h in zip(paths, headings, strict=True)]
    goal = [p[-1] for p in paths]
    for c, p in zip(ctrls, paths, strict=True):
        c.follow(np.array(p))
    res = Reservations(n, 20.0)
    done = [False] * n
    dirs = [1] * n
    retarget: dict[int, Callable[[tuple[float, float, float]], np.ndarray]] = {}
    sep = math.inf
    for k in range(int(seconds * 10)):
        now = k / 10
        poses = list(pose)
        rp = [c.path[c._idx:] if c.mode is Mode.FOLLOW and c.path is not None else None
              for c in ctrls]
        blockers = separation_blockers(poses, 20.0, 10.0, dirs)

        def clear(i: int, d: float, dr: int) -> bool:
            return True

        holds, acts = res.update(now, poses, rp, blockers, [goal[i] for i in range(n)],
                                 [c.mode is Mode.MANEUVER or done[i]
                                  for i, c in enumerate(ctrls)], done, clear, dirs)
        for i, a in enumerate(acts):
            if a is not None and a.kind == "back":
                ctrls[i].maneuver(Maneuver(0.0, a.direction, a.distance))
                dirs[i] = a.direction
            elif a is not None:          # the strategy's next choice, after backing off
                assert new_legs is not None and i in new_legs
                retarget[i] = new_legs.pop(i)
                if a.distance > 0:
                    ctrls[i].maneuver(Maneuver(0.0, a.direction, a.distance))
                    dirs[i] = a.direction
        for i, c in enumerate(ctrls):
            x, y, th = pose[i]
            out = c.update(now, Pose(x=x, y=y, theta=th, t=now), link_ok=holds[i] is None)
            if (out.maneuver_done or c.mode is Mode.FOLLOW) and i in retarget:
                leg = retarget.pop(i)(pose[i])
                goal[i] = (float(leg[-1, 0]), float(leg[-1, 1]))
                c.follow(leg)
                dirs[i] = 1
            elif out.maneuver_done:
                c.follow(_line((x, y), goal[i]))
                dirs[i] = 1
            if out.arrived:
                done[i] = True
                c.idle()
            v = out.speed if holds[i] is None else 0.0
            pose[i] = (x + v * 0.1 * math.cos(th), y + v * 0.1 * math.sin(th),
                       th + out.curvature * v * 0.1)
        sep = min(sep, min_separation(pose))
        if all(done):
            break
    arrived = [math.hypot(pose[i][0] - goal[i][0], pose[i][1] - goal[i][1]) < 3.0
               for i in range(n)]
    return arrived, sep, res


def test_reservations_a_crossing_car_backs_off_and_waits_until_the_other_has_passed() -> None:
    # car 0 drives east along y = 50; car 1 north along x = 70 and meets it at the crossing
    line0 = [(40.0 + 2 * k, 50.0) for k in range(41)]          # to (120, 50)
    line1 = [(70.0, 30.0 + 2 * k) for k in range(36)]          # to (70, 100)
    arrived, sep, res = _drive([line0, line1], [0.0, math.pi / 2])
    assert arrived == [True, True]
    kinds = [(car, kind, other) for _t, car, kind, other in res.log]
    assert kinds and all(k == (1, "back", 0) for k in kinds)   # only car 1 gives way
    assert len(kinds) <= 2
    assert sep >= 8.0      # the keeper drives on to the hard distance (10 cm) at 10 cm/s


def test_reservations_a_head_on_car_that_cannot_clear_changes_target_once() -> None:
    # a corridor: both paths on y = 50, head-on; backing off straight never leaves car 0's
    # path, so car 1 changes target (and only car 1)
    line0 = [(20.0 + 2 * k, 50.0) for k in range(51)]
    line1 = [(110.0 - 2 * k, 50.0) for k in range(46)]

    def turn_right_and_north(p: tuple[float, float, float]) -> np.ndarray:
        # heading west: a quarter circle of 16 cm to the right, then 40 cm north
        a = np.linspace(-math.pi / 2, -math.pi, 26)
        cx, cy = p[0], p[1] + 16.0
        arc = np.stack([cx + 16 * np.cos(a), cy + 16 * np.sin(a)], axis=1)
        return np.vstack([arc, _line(tuple(arc[-1]), (cx - 16, cy + 40))[1:]])

    arrived, sep, res = _drive([line0, line1], [0.0, math.pi],
                               new_legs={1: turn_right_and_north})
    assert arrived == [True, True]
    assert [(car, kind) for _t, car, kind, _o in res.log] == [(1, "retarget")]
    assert sep >= 8.0


def test_reservations_swap_the_right_of_way_after_two_changes_of_target() -> None:
    from groundstation.control.separation import Reservations

    res = Reservations(2, 20.0, after_s=0.5)
    poses = [(50.0, 50.0, 0.0), (62.0, 50.0, math.pi)]
    paths = [np.array([[60.0 + k, 50.0] for k in range(40)]),
             np.array([[50.0 - k, 50.0] for k in range(40)])]
    busy, fin = [False, False], [False, False]
    seen = []
    for t in np.arange(0.0, 4.0, 0.1):
        _h, acts = res.update(float(t), poses, paths, [1, 0], [(99.0, 50.0), (1.0, 50.0)],
                              busy, fin, lambda i, d, dr: True)
        seen += [(i, a.kind) for i, a in enumerate(acts) if a is not None]
    # car 1 cannot clear car 0's path (a corridor): it changes target twice, then car 0
    # has to make room, and it does
    assert seen[:2] == [(1, "retarget"), (1, "retarget")]
    assert seen[2][0] == 0
    assert res.keeper(0, 1) == 1


def test_reservations_a_car_held_for_long_changes_target() -> None:
    from groundstation.control.separation import Reservations

    # car 1 stands in front of car 0 and never leaves (it is busy: measuring, say): car 0,
    # which has the right of way, changes target after stall_s (and only then)
    res = Reservations(2, 20.0, after_s=1.0, stall_s=10.0)
    poses = [(50.0, 50.0, 0.0), (65.0, 50.0, 0.0)]
    paths = [np.array([[50.0 + k, 50.0] for k in range(60)]), None]
    seen = []
    for t in np.arange(0.0, 12.0, 0.1):
        holds, acts = res.update(float(t), poses, paths, [1, None], [(110.0, 50.0), None],
                                 [False, True], [False, False], lambda i, d, dr: True)
        assert holds[0] == 1 or acts[0] is not None
        seen += [(round(float(t), 1), i, a.kind) for i, a in enumerate(acts) if a is not None]
    assert seen == [(10.0, 0, "retarget")]


def test_reservations_a_new_leg_that_crosses_another_cars_path_changes_target_once() -> None:
    from groundstation.control.separation import Reservations

    res = Reservations(2, 20.0, cross_window_cm=60.0)
    east = np.array([[40.0 + 2 * k, 50.0] for k in range(41)])     # (40, 50) to (120, 50)
    north = np.array([[70.0, 20.0 + 2 * k] for k in range(41)])    # crosses at 30 cm / 30 cm
    late = np.array([[110.0, -110.0 + 2 * k] for k in range(101)])  # at 160 cm / 70 cm
    assert res.crosses(north, east) and res.crosses(east, north)
    assert not res.crosses(late, east)                 # 160 vs 70 cm along: not together
    assert Reservations(2, 20.0, cross_window_cm=120.0).crosses(late, east)

    # slow reference: every pair of points 1 cm apart along each path
    def slow(a: np.ndarray, b: np.ndarray, win: float) -> bool:
        def pts(p: np.ndarray) -> list[tuple[float, float, float]]:
            out, s = [], 0.0
            for (x0, y0), (x1, y1) in itertools.pairwise(p):
                L = math.hypot(x1 - x0, y1 - y0)
                for f in np.arange(0.0, L, 1.0):
                    out.append((x0 + (x1 - x0) * f / L, y0 + (y1 - y0) * f / L, s + f))
                s += L
            return out
        return any(math.hypot(xa - xb, ya - yb) < 20.0 and abs(sa - sb) < win and sa >= 20.0
                   for xa, ya, sa in pts(a) for xb, yb, sb in pts(b))

    for a, b in ((north, east), (late, east), (east, late)):
        assert res.crosses(a, b) == slow(a, b, 60.0)
    # in update: car 1's new leg crosses car 0's: car 1 (not car 0) changes target, once per
    # leg, and at most twice before it measures
    poses = [(40.0, 50.0, 0.0), (70.0, 20.0, math.pi / 2)]
    fin = [False, False]
    acts_seen = []
    for t, tgt in ((0.0, (70.0, 100.0)), (0.1, (70.0, 100.0)), (0.2, (70.0, 101.0)),
                   (0.3, (70.0, 102.0))):
        _h, acts = res.update(t, poses, [east, north], [None, None], [(120.0, 50.0), tgt],
                              [False, False], fin, lambda i, d, dr: True)
        acts_seen.append([(i, a.kind, a.other, a.distance) for i, a in enumerate(acts)
                          if a is not None])
    assert acts_seen == [[(1, "retarget", 0, 0.0)], [], [(1, "retarget", 0, 0.0)], []]
    assert [(car, kind) for _t, car, kind, _o in res.log] == [(1, "cross"), (1, "cross")]
    # off by default
    plain = Reservations(2, 20.0)
    _h, acts = plain.update(0.0, poses, [east, north], [None, None],
                            [(120.0, 50.0), (70.0, 100.0)], [False, False], fin,
                            lambda i, d, dr: True)
    assert acts == [None, None]
