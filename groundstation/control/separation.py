"""Inter-car separation for a team (pure; time and poses passed in).

Every car keeps its own controller; what a team adds is a *hold*: a car whose way ahead is
taken by another car within ``safety_cm`` is sent speed 0 until the other has moved on. When
two cars each have the other ahead, the lower car index keeps its right of way unless they
are closer than ``hard_cm``, where both hold (they never drive into each other).
:class:`Reservations` resolves what holds alone cannot (two cars in each other's way): path
reservation with a priority order, only the lower-priority car of a pair makes room.

:func:`bodies_overlap` is the contact test of two car bodies (rectangles), used to count
contacts between cars from the true poses.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from groundstation.geometry import polyline_prefix

__all__ = ["Reservations", "YieldAction", "ahead", "bodies_overlap",
           "min_separation", "path_distance", "separation_blockers", "separation_holds"]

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


def path_distance(point: tuple[float, float], path: np.ndarray) -> float:
    """The smallest distance (cm) from ``point`` (x, y cm) to the polyline ``path`` ((m, 2)
    cm, m >= 1; one point: the distance to it)."""
    p = np.asarray(path, dtype=float).reshape(-1, 2)
    x, y = float(point[0]), float(point[1])
    if p.shape[0] == 1:
        return float(math.hypot(x - p[0, 0], y - p[0, 1]))
    a, b = p[:-1], p[1:]
    ab = b - a
    L2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12)
    t = np.clip(((x - a[:, 0]) * ab[:, 0] + (y - a[:, 1]) * ab[:, 1]) / L2, 0.0, 1.0)
    return float(np.min(np.hypot(x - (a[:, 0] + t * ab[:, 0]), y - (a[:, 1] + t * ab[:, 1]))))


def _away_from(p: Pose3, other: Pose3) -> int:
    """The straight direction (+1 forward, -1 reverse) in which a car at pose ``p`` drives
    away from the car at ``other``: forward when ``other`` is behind it, else reverse."""
    ahead_of_p = (other[0] - p[0]) * math.cos(p[2]) + (other[1] - p[1]) * math.sin(p[2])
    return 1 if ahead_of_p < 0 else -1


@dataclass(frozen=True)
class YieldAction:
    """What :class:`Reservations` asks a car to do: ``kind`` "back" (drive ``distance`` cm
    straight in ``direction``, +1 forward / -1 reverse, then plan the leg again and wait) or
    "retarget" (back off ``distance`` cm in ``direction`` first when it is > 0, then hand
    the leg's target back to the strategy and take its next choice);
    ``other``: the car it makes room for."""

    kind: str
    other: int
    distance: float = 0.0
    direction: int = 0


class Reservations:
    """Path reservation with a priority order: the team's answer to cars that meet head-on
    (it replaced a rule by which both cars of a standstill backed off 12 cm and planned the
    same leg again, which two cars meeting head-on in a corridor repeated until the time
    limit).

    Each car's *reserved path* is what is left of the path it follows ((m, 2) cm, first
    point its position; a standing car reserves its position only). Car ``k`` has right of
    way over car ``y`` when it comes first in ``order`` (the car index at the start; a pair
    whose yielder could not make room twice swaps). Only the yielder of a pair ever acts:

    - a *conflict* is ``y`` in ``k``'s way (within ``safety_cm`` ahead of ``k`` and on its
      reserved path, one of them held by the other), or ``y`` held by ``k`` for
      ``3 * after_s``; ``k`` then holds too (at the safety distance, where it would drive
      on to the hard one), and after ``after_s`` of conflict ``y`` acts once (not while
      it backs off or measures);
    - ``y`` backs off the shortest straight distance (forward or reverse, the way that
      leads away from ``k``; ``step_cm`` steps up to ``back_max_cm``, free of obstacles by
      ``clear``) that puts it ``safety_cm + margin_cm`` from ``k``'s reserved path and
      position, and then *waits* there (held) until ``k``'s reserved path no longer comes
      within ``safety_cm`` of it and ``k`` is ``safety_cm`` from ``y``'s next
      ``2 safety_cm`` of path, i.e. until ``k`` has passed; then it drives its leg again;
    - when no back-off clears ``k``'s path (a corridor), or ``y`` has backed off
      ``max_backs`` times for the same target, ``y`` backs off as far as is free (up to
      ``back_max_cm / 2``: room to turn) and changes target (the strategy's next choice); the second change of target for the same keeper without the conflict going
      away swaps the pair's order (``k`` becomes the one to make room).

    With ``cross_window_cm`` > 0 (the lockstep team missions use 60 cm), a car's *new leg*
    (a target not seen before, once it follows a path) that crosses another car's reserved
    path (:meth:`crosses`: within ``safety_cm`` at points whose distances along the two
    paths differ by less than ``cross_window_cm``) changes target at once, before anyone
    holds ("cross" in the log): first come, first served; when both legs are new, the car of
    lower priority; at most ``cross_retargets`` times before the car measures again.

    While ``y`` makes room, ``k`` holds (until ``y`` is off its path, or done maneuvering and
    ``2 safety_cm`` away or driving away from ``k``); a car that maneuvers is never held by
    these rules (only by :func:`separation_blockers`), so that making room always ends. A car held by another (:func:`separation_blockers`: the other within ``safety_cm`` in
    front of it) whose next ``safety_cm`` of reserved path does not bring it any closer to
    the other drives on (a car turning away after a change of target). Pure: time, poses
    and paths are passed in. :meth:`update` returns each car's blocker
    (the hold: None = free) and each car's action (None = nothing to do now)."""

    def __init__(self, cars: int, safety_cm: float = 20.0, after_s: float = 1.0,
                 back_max_cm: float = 40.0, step_cm: float = 2.0, margin_cm: float = 2.0,
                 max_backs: int = 2, stall_s: float = 10.0, cross_window_cm: float = 0.0,
                 cross_retargets: int = 2) -> None:
        self.safety_cm = safety_cm
        self.after_s = after_s
        self.back_max_cm = back_max_cm
        self.step_cm = step_cm
        self.margin_cm = margin_cm
        self.max_backs = max_backs
        self.stall_s = stall_s
        self.cross_window_cm = cross_window_cm
        self.cross_retargets = cross_retargets
        #: (car, target) of each leg checked for crossings
        self._checked: set[tuple[int, tuple[float, float] | None]] = set()
        #: changes of target for crossings since each car last measured
        self._crossings = [0] * cars
        #: priority: a smaller rank has the right of way
        self.rank = list(range(cars))
        #: car -> the car whose reserved path it waits to clear
        self.waiting: list[int | None] = [None] * cars
        #: car -> the car it is making room for (that one holds meanwhile)
        self.room: list[int | None] = [None] * cars
        self._since: list[float | None] = [None] * cars
        self._held_since: list[float | None] = [None] * cars
        self._backs: dict[tuple[int, tuple[float, float] | None], int] = {}
        self._retargets: dict[tuple[int, int], int] = {}
        #: what was done: (t, car, kind, other)
        self.log: list[tuple[float, int, str, int]] = []

    def keeper(self, a: int, b: int) -> int:
        """Which of cars ``a`` and ``b`` has the right of way."""
        return a if self.rank[a] < self.rank[b] else b

    def update(self, now: float, poses: Sequence[Pose3 | None],
               paths: Sequence[np.ndarray | None], blockers: Sequence[int | None],
               targets: Sequence[tuple[float, float] | None], busy: Sequence[bool],
               finished: Sequence[bool], clear: Callable[[int, float, int], bool],
               directions: Sequence[int] | None = None
               ) -> tuple[list[int | None], list[YieldAction | None]]:
        """One tick: ``poses`` (x cm, y cm, theta rad, or None), ``paths`` (each car's
        reserved path (m, 2) cm or None = its position), ``blockers`` (from
        :func:`separation_blockers`), ``targets`` (each car's leg target, for the back-off
        count), ``busy`` (backing off, measuring: no new action), ``finished``; ``clear(i,
        d, direction)``: is car ``i``'s straight drive of ``d`` cm free of obstacles?
        ``directions``: each car's way of driving (+1 / -1, as :func:`separation_blockers`
        takes it)."""
        n = len(poses)
        holds = list(blockers)
        acts: list[YieldAction | None] = [None] * n
        s = self.safety_cm

        def reserved(k: int) -> np.ndarray | None:
            pk = poses[k]
            if pk is None:
                return None
            pth = paths[k]
            if pth is None or len(pth) == 0:
                return np.array([[pk[0], pk[1]]])
            return np.vstack([[pk[0], pk[1]], np.asarray(pth, dtype=float)[:, :2]])

        def on_path(y: int, k: int, q: tuple[float, float] | None = None,
                    dist: float | None = None) -> bool:
            py, rk = poses[y], reserved(k)
            if py is None or rk is None or finished[k]:
                return False
            pt = (py[0], py[1]) if q is None else q
            return path_distance(pt, rk) < (s if dist is None else dist)

        def next_part(i: int, length: float) -> np.ndarray | None:
            """The first ``length`` cm of car i's reserved path (>= 2 points), or None."""
            pth = reserved(i)
            if pth is None or len(pth) < 2:
                return None
            part = polyline_prefix(pth, length)
            return part if len(part) >= 2 else pth[:2]

        def approaching(i: int, j: int) -> bool:
            """Would car i's next safety_cm of reserved path bring it closer to car j?"""
            pi, pj, part = poses[i], poses[j], next_part(i, s)
            if pi is None or pj is None or part is None:
                return True
            now_d = math.hypot(pi[0] - pj[0], pi[1] - pj[1])
            return path_distance((pj[0], pj[1]), part) < now_d - 0.5

        def clear_ahead(i: int, j: int) -> bool:
            """Is car j at least safety_cm from car i's next 2 safety_cm of path?"""
            pj, part = poses[j], next_part(i, 2 * s)
            if pj is None or finished[j]:
                return True
            if part is None:
                pi = poses[i]
                assert pi is not None
                return math.hypot(pi[0] - pj[0], pi[1] - pj[1]) >= s
            return path_distance((pj[0], pj[1]), part) >= s

        # a car whose path leads away from the car that holds it drives on
        released = [False] * n
        for i in range(n):
            j = blockers[i]
            if j is not None and paths[i] is not None and not approaching(i, j):
                released[i] = True
                holds[i] = None
        # the keeper holds while the yielder makes room: until the yielder is off its path,
        # or (a change of target along it) twice the safety distance away and under way
        for y in range(n):
            k = self.room[y]
            if k is None:
                continue
            py, pk = poses[y], poses[k]
            far = py is None or pk is None or math.hypot(py[0] - pk[0], py[1] - pk[1]) >= 2 * s
            if finished[y] or finished[k] or not on_path(y, k) or (
                    not busy[y] and (far or (paths[y] is not None and not approaching(y, k)))):
                self.room[y] = None      # off k's path, or under way and leaving it
            elif holds[k] is None and not busy[k]:
                holds[k] = y
        # the waits: held until the keeper's reserved path is clear of the car
        for y in range(n):
            k = self.waiting[y]
            if k is None:
                continue
            if finished[y] or (not busy[y] and not on_path(y, k) and clear_ahead(y, k)):
                self.waiting[y] = None
            elif not busy[y]:
                holds[y] = k
        # how long each car has been held
        for i in range(n):
            if holds[i] is None:
                self._held_since[i] = None
            elif self._held_since[i] is None:
                self._held_since[i] = now
        # conflicts: the yielder y stands on the keeper k's reserved path
        conflict: list[int | None] = [None] * n
        for i in range(n):
            j = blockers[i]
            if j is None or finished[i] or finished[j]:
                continue
            k = self.keeper(i, j)
            y = j if k == i else i
            pk = poses[k]
            assert pk is not None
            dk = directions[k] if directions is not None else 1
            facing_k = (pk[0], pk[1], pk[2] + (math.pi if dk < 0 else 0.0))
            py = poses[y]
            assert py is not None
            if (k == i or ahead(facing_k, py)) and on_path(y, k):
                # y stands in k's way: k holds too (at the safety distance, not the hard
                # one) until y has made room
                if conflict[y] is None and not released[y]:    # (y drives away already)
                    conflict[y] = k
                if not finished[k] and holds[k] is None and not busy[k]:
                    holds[k] = y
            elif k != i and not released[y]:   # y held by k: waits, unless for long
                t0 = self._held_since[i]
                if t0 is not None and now - t0 >= 3 * self.after_s and conflict[y] is None \
                        and self.waiting[y] is None:
                    conflict[y] = k
        for y in range(n):
            k = conflict[y]
            if k is None:
                self._since[y] = None
                continue
            t_c = self._since[y]
            if t_c is None:
                self._since[y] = t_c = now
            if busy[y] or now - t_c < self.after_s:
                continue
            act = self._act(y, k, poses, on_path, targets, clear)
            if act is not None:
                acts[y] = act
                self.room[y] = k
                if holds[k] is None and not busy[k]:
                    holds[k] = y
                self._since[y] = None
                self._held_since[y] = None
                self.log.append((now, y, act.kind, k))
        # a new leg that crosses another car's reserved path where both would be at about
        # the same time: the car with the new leg changes target at once (first come, first
        # served), at most cross_retargets times until it measures
        fresh = []
        for i in range(n if self.cross_window_cm > 0 else 0):
            if busy[i]:
                self._crossings[i] = 0
            key = (i, targets[i])
            if (busy[i] or finished[i] or acts[i] is not None or paths[i] is None
                    or targets[i] is None or key in self._checked):
                continue
            self._checked.add(key)
            if self._crossings[i] < self.cross_retargets:
                fresh.append(i)
        for i in sorted(fresh, key=lambda c: -self.rank[c]):   # the lowest priority first
            for k in range(n):
                ak = acts[k]
                if k == i or finished[k] or self.room[k] == i or (
                        ak is not None and ak.kind == "retarget"):
                    continue           # (a car changing target leaves its path)
                if k in fresh and self.rank[k] > self.rank[i] and ak is None:
                    continue           # both legs new: the one of lower priority gives way
                rk = reserved(k)
                if rk is None or not self.crosses(reserved(i), rk):
                    continue
                self._crossings[i] += 1
                acts[i] = YieldAction("retarget", k)
                self.log.append((now, i, "cross", k))
                break
        # the safety net: a car held for stall_s on end (a standstill of three or more cars
        # that the pairwise rules above do not see) makes room and changes target; one car
        # per tick, the one with the lowest priority
        held_s = [0.0 if t0 is None else now - t0 for t0 in self._held_since]
        stalled = [i for i in range(n) if holds[i] is not None and acts[i] is None
                   and not busy[i] and not finished[i] and held_s[i] >= self.stall_s]
        if stalled:
            y = max(stalled, key=lambda i: self.rank[i])
            k = holds[y]
            assert k is not None
            acts[y] = self._retarget(y, k, poses, clear)
            self._held_since[y] = None
            self.room[y] = k
            self.log.append((now, y, "retarget", k))
        return holds, acts

    def crosses(self, a: np.ndarray | None, b: np.ndarray, step_cm: float = 4.0) -> bool:
        """Do paths ``a`` and ``b`` ((m, 2) cm each, from the cars' positions on) come within
        ``safety_cm`` of each other at points whose distances along their paths differ by
        less than ``cross_window_cm`` (two cars at about the same speed there at about the
        same time)? A car's own first ``safety_cm`` (where it stands beside the other) does
        not count."""
        if a is None or len(a) < 2:
            return False
        pa, sa = _resample(a, step_cm)
        pb, sb = _resample(b, step_cm)
        keep = sa >= self.safety_cm
        pa, sa = pa[keep], sa[keep]
        if not pa.size:
            return False
        d = np.hypot(pa[:, None, 0] - pb[None, :, 0], pa[:, None, 1] - pb[None, :, 1])
        near = (d < self.safety_cm) & (np.abs(sa[:, None] - sb[None, :]) < self.cross_window_cm)
        return bool(near.any())

    def _retarget(self, y: int, k: int, poses: Sequence[Pose3 | None],
                  clear: Callable[[int, float, int], bool]) -> YieldAction:
        """Back off as far as is free (away from ``k``, up to ``back_max_cm / 2``), then a new
        target."""
        py, pk = poses[y], poses[k]
        assert py is not None and pk is not None
        dr = _away_from(py, pk)
        far = 0.0
        for d in np.arange(self.step_cm, self.back_max_cm / 2 + 1e-9, self.step_cm):
            if not clear(y, float(d), dr):
                break
            far = float(d)
        self.waiting[y] = None
        return YieldAction("retarget", k, far, dr if far > 0 else 0)

    def _act(self, y: int, k: int, poses: Sequence[Pose3 | None],
             on_path: Callable[..., bool], targets: Sequence[tuple[float, float] | None],
             clear: Callable[[int, float, int], bool]) -> YieldAction | None:
        py, pk = poses[y], poses[k]
        assert py is not None and pk is not None
        if self.room[k] == y:            # k no longer makes room for y (the order swapped)
            self.room[k] = None
        if self.waiting[k] == y:
            self.waiting[k] = None
        key = (y, targets[y])
        if self._backs.get(key, 0) < self.max_backs:
            # forward or reverse: the one that leads away from k (never past it)
            dr = _away_from(py, pk)
            need = self.safety_cm + self.margin_cm
            for d in np.arange(self.step_cm, self.back_max_cm + 1e-9, self.step_cm):
                q = (py[0] + dr * d * math.cos(py[2]), py[1] + dr * d * math.sin(py[2]))
                if on_path(y, k, q, need) or not clear(y, float(d), dr):
                    continue
                self._backs[key] = self._backs.get(key, 0) + 1
                self.waiting[y] = k
                return YieldAction("back", k, float(d), dr)
        # no room on k's path: back off as far as is free (room to turn), then a new target
        pair = (min(y, k), max(y, k))
        self._retargets[pair] = self._retargets.get(pair, 0) + 1
        if self._retargets[pair] >= 2:
            # the yielder could not make room twice: the other makes room from now on
            self.rank[y], self.rank[k] = self.rank[k], self.rank[y]
            self._retargets[pair] = 0
        return self._retarget(y, k, poses, clear)


def _resample(path: np.ndarray, step_cm: float) -> tuple[np.ndarray, np.ndarray]:
    """Points every ``step_cm`` along the polyline ``path`` ((m, 2) cm) and their distances
    along it (cm): ((k, 2), (k,))."""
    p = np.asarray(path, dtype=float).reshape(-1, 2)
    if p.shape[0] == 1:
        return p, np.zeros(1)
    seg = np.hypot(*np.diff(p, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.arange(0.0, s[-1] + 1e-9, step_cm)
    return np.column_stack([np.interp(t, s, p[:, 0]), np.interp(t, s, p[:, 1])]), t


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
