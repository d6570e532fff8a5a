"""Inter-car separation for a team (pure; time and poses passed in).

Every car keeps its own controller; what a team adds is a *hold*: a car whose way ahead is
taken by another car within ``safety_cm`` is sent speed 0 until the other has moved on. When
two cars each have the other ahead, the lower car index keeps its right of way unless they
are closer than ``hard_cm``, where both hold (they never drive into each other).

:func:`bodies_overlap` is the contact test of two car bodies (rectangles), used to count
contacts between cars from the true poses.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

__all__ = ["GiveWay", "ahead", "bodies_overlap", "min_separation", "separation_blockers",
           "separation_holds"]

Pose3 = tuple[float, float, float]


def ahead(p: Pose3, q: Pose3, half_angle_deg: float = 100.0) -> bool:
    """Does ``q`` (x cm, y cm, ...) lie within ``half_angle_deg`` of ``p``'s heading?"""
    b = math.atan2(q[1] - p[1], q[0] - p[0])
    d = abs((b - p[2] + math.pi) % (2 * math.pi) - math.pi)
    return d <= math.radians(half_angle_deg)


def separation_holds(poses: Sequence[Pose3 | None], safety_cm: float, hard_cm: float,
                     directions: Sequence[int] | None = None) -> list[str]:
    """One hold reason per car ("" = free to drive), from the cars' latest poses (x cm,
    y cm, theta rad; None = unknown, never blocks and is never held here).

    ``directions[i]`` is the way car ``i`` drives (+1 forward, -1 reversing, 0 standing:
    taken as forward); "ahead" is then behind the car when it reverses. The reason names the
    other car only (not the distance), so that a hold is one event, not one per tick."""
    return ["" if j is None else f"separation: car {j} in the way"
            for j in separation_blockers(poses, safety_cm, hard_cm, directions)]


def separation_blockers(poses: Sequence[Pose3 | None], safety_cm: float, hard_cm: float,
                        directions: Sequence[int] | None = None) -> list[int | None]:
    """The car that holds each car (None: free); see :func:`separation_holds`."""
    n = len(poses)
    dirs = list(directions) if directions is not None else [1] * n
    out: list[int | None] = [None] * n

    def facing(k: int) -> Pose3 | None:
        p = poses[k]
        if p is None:
            return None
        return (p[0], p[1], p[2] + (math.pi if dirs[k] < 0 else 0.0))

    for i in range(n):
        p = facing(i)
        if p is None:
            continue
        for j in range(n):
            q = facing(j)
            if j == i or q is None:
                continue
            d = math.hypot(q[0] - p[0], q[1] - p[1])
            if d >= safety_cm or not ahead(p, q):
                continue
            mutual = ahead(q, p)
            if not mutual or j < i or d < hard_cm:
                out[i] = j
                break
    return out


class GiveWay:
    """Breaks the standstills that holds alone cannot: a car held for ``after_s`` by a car
    that is itself held by it (each in the other's way, closer than the hard distance) gives
    way if it has the higher index; any car held for ``3 * after_s`` gives way. Giving way
    is the driver's to do (the executive backs the car off ``distance`` cm, away from the
    other, and plans its leg again)."""

    def __init__(self, cars: int, after_s: float = 2.0) -> None:
        self.after_s = after_s
        self._since: list[float | None] = [None] * cars

    def update(self, now: float, blockers: Sequence[int | None]) -> list[bool]:
        """Which cars should give way now (their timers restart)."""
        out = [False] * len(blockers)
        for i, j in enumerate(blockers):
            if j is None:
                self._since[i] = None
                continue
            t0 = self._since[i]
            if t0 is None:
                self._since[i] = now
                continue
            held = now - t0
            deadlock = blockers[j] == i and i > j
            if (deadlock and held >= self.after_s) or held >= 3 * self.after_s:
                out[i] = True
                self._since[i] = None
        return out


def _corners(p: Pose3, length: float, half_width: float) -> list[tuple[float, float]]:
    x, y, th = p
    c, s = math.cos(th), math.sin(th)
    hl = length / 2
    return [(x + a * c - b * s, y + a * s + b * c)
            for a, b in ((hl, half_width), (-hl, half_width), (-hl, -half_width),
                         (hl, -half_width))]


def bodies_overlap(p: Pose3, q: Pose3, length: float, half_width: float) -> bool:
    """Do two car bodies (rectangles ``length`` x 2 ``half_width`` cm centred on the poses,
    along their headings) overlap? Separating-axis test."""
    a, b = _corners(p, length, half_width), _corners(q, length, half_width)
    for th in (p[2], p[2] + math.pi / 2, q[2], q[2] + math.pi / 2):
        ux, uy = math.cos(th), math.sin(th)
        pa = [x * ux + y * uy for x, y in a]
        pb = [x * ux + y * uy for x, y in b]
        if max(pa) < min(pb) or max(pb) < min(pa):
            return False
    return True


def min_separation(poses: Sequence[Pose3]) -> float:
    """The smallest distance between two cars' reference points (cm; inf for < 2 cars)."""
    best = math.inf
    for i in range(len(poses)):
        for j in range(i + 1, len(poses)):
            best = min(best, math.hypot(poses[i][0] - poses[j][0], poses[i][1] - poses[j][1]))
    return best
