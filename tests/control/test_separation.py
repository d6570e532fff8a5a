"""Inter-car separation holds and the car-body contact test (pure)."""

from __future__ import annotations

import math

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


def test_give_way_breaks_a_standstill_once_by_the_higher_index() -> None:
    from groundstation.control.separation import GiveWay, separation_blockers

    close = [(50.0, 50.0, 0.0), (56.0, 50.0, math.pi)]     # nose to nose, 6 cm apart
    blockers = separation_blockers(close, 20.0, 8.0)
    assert blockers == [1, 0]
    gw = GiveWay(2, after_s=2.0)
    assert gw.update(0.0, blockers) == [False, False]
    assert gw.update(1.9, blockers) == [False, False]
    assert gw.update(2.0, blockers) == [False, True]       # car 1 gives way, car 0 waits
    assert gw.update(2.1, blockers) == [False, False]      # car 1's timer restarted
    # a car held by one that is not held by it gives way only after 3 x after_s
    gw2 = GiveWay(2, after_s=2.0)
    for t in (0.0, 2.0, 5.9):
        assert gw2.update(t, [1, None]) == [False, False]
    assert gw2.update(6.0, [1, None]) == [True, False]
    assert gw2.update(6.5, [None, None]) == [False, False]
