"""The HJ planner as the mission uses it: value functions (cached per target) and optimal paths
from the car's current pose.

The value function is :func:`groundstation.planning.hj.solve_value_function` on the free mask inflated
by the car's footprint (``inflation`` cm, from the tag centre). Paths follow the
characteristics (16)-(17): from the pose, each step of ``ds`` cm takes the control
(right, straight, left at curvature ``1/rho``) whose arc of ``probe`` cm lands on the lowest
value, which is the bang-bang rule ``theta' = -sign(phi_theta) / rho`` evaluated on the
interpolated value function, until the pose lies within the target disk.

Reversing where it pays (``PlannerSettings.reverse_fallback``, on by default): when no forward
path exists from the car's pose (its forward value is infinite, or the extraction finds no
path), the planner solves the Reeds-Shepp value function of the same target (forward and
reverse gear, a cost per change of direction; solved only then, and cached) and returns its
plan, whose ``directions`` mark the reverse moves; the executive drives it segment by segment
(:meth:`PathPlan.segments`). With ``reverse_margin`` finite it also does so when the forward
value exceeds the Reeds-Shepp one by more than that margin (100 cm by default: detours round
obstacles, never an open floor's loop). Once a target's Reeds-Shepp value is solved, later
paths to it (the replans on the way) compare both values at no cost and take the Reeds-Shepp
plan where it saves more than the margin, or, once a path to it has reversed (or with an
infinite margin), more than ``switch_cost``. Wherever a forward path exists that is not that
much longer, nothing changes.
"""

from __future__ import annotations

import dataclasses
import math
import threading
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from groundstation.geometry import arc_points, polyline_length
from groundstation.planning.arena import Arena, clearance_at, inflate
from groundstation.planning.hj import HJSettings, ValueFunction, solve_value_function

__all__ = ["HJPlanner", "PathPlan", "PathPlanner", "PlannerSettings", "trace_path"]


@dataclass(frozen=True)
class PathPlan:
    """A path from a pose to a target: ``poses`` (n, 3) x cm, y cm, theta rad, ``length`` cm,
    ``min_clearance`` cm; ``directions`` (n,) +1 forward / -1 reverse, the direction of the
    move arriving at each pose (None: all forward; only a planner with ``reverse`` makes
    reverse moves)."""

    poses: np.ndarray
    length: float
    min_clearance: float
    target: tuple[float, float]
    directions: np.ndarray | None = None

    def segments(self) -> list[tuple[int, np.ndarray]]:
        """The path split where the direction changes: [(direction, poses (m, 3))], each
        segment starting at the pose where the previous one ended (the car stops there)."""
        if self.directions is None or len(self.poses) < 2:
            return [(1, self.poses)]
        d = np.asarray(self.directions)
        out: list[tuple[int, np.ndarray]] = []
        a = 0
        for i in range(2, len(d) + 1):
            if i == len(d) or d[i] != d[a + 1]:
                out.append((int(d[a + 1]), self.poses[a:i]))
                a = i - 1
        return out


class PathPlanner(Protocol):
    """A planner as the mission uses it (:class:`HJPlanner` is the one there is)."""

    solves: int
    """Value functions solved so far."""
    solve_s: float
    """Time spent solving them, s."""

    def prepare(self, target: tuple[float, float]) -> Any:
        """Solve (or fetch) what paths to ``target`` need (slow; the HJ planner: its value
        function)."""
        ...

    def extract(self, prepared: Any, pose: tuple[float, float, float]) -> PathPlan | None:
        """The optimal path from ``pose`` to the prepared target (None: unreachable)."""
        ...

    def traps(self, target: tuple[float, float], plan: PathPlan) -> bool:
        """Whether arriving at ``target`` along ``plan`` leaves the car stuck there."""
        ...

    def backoff(self, prepared: Any, pose: tuple[float, float, float],
                clearance_min: float = 4.2, two_stage: bool = True
                ) -> tuple[float, float] | None:
        """The reverse (curvature 1/cm, distance cm) after which a forward path exists."""
        ...


@dataclass(frozen=True)
class PlannerSettings:
    h: float = 2.0
    """Grid spacing of the value function, cm."""
    dtheta_deg: float = 10.0
    """Heading spacing, degrees."""
    rho: float = 15.0
    """Minimum turning radius used for planning, cm (the car's limit, or a bit more)."""
    inflation: float = 6.0
    """Clearance the tag centre keeps from obstacles and walls, cm (the car's corner is at
    sqrt(3.5^2 + 1.9^2) = 4 cm from it)."""
    min_passage_nodes: int = 3
    """Passages of the inflated free region narrower than this many nodes are closed (a
    morphological opening): the car cannot follow a path through a one-node slot."""
    ds: float = 0.5
    """Path step, cm."""
    probe: float = 2.0
    """Arc length over which the three controls are compared, cm."""
    cache: int = 32
    """Value functions kept (LRU)."""
    reverse: bool = False
    """Plan for a car that also drives backwards (Reeds-Shepp; ``HJSettings.reverse``):
    paths may back out of places too narrow to turn in."""
    switch_cost: float = 10.0
    """With ``reverse`` (or the fallback): the cost of each change of direction, cm of
    travel."""
    reverse_fallback: bool = True
    """Where no forward path exists from the pose, plan for the Reeds-Shepp car instead (a
    second value function of the target, solved only then): the car backs out of places too
    narrow to turn in (module docstring)."""
    reverse_margin: float = 100.0
    """With ``reverse_fallback``: also take the Reeds-Shepp plan where the forward value
    exceeds the Reeds-Shepp value by more than this, cm; the second value function is solved
    for a leg only when its forward value exceeds the straight distance by the margin. 100 cm
    is more than any forward loop on an open floor costs (2 pi rho = 94 cm), so only detours
    round obstacles qualify (a pocket mission drove a 303 cm forward loop to a target 16 cm
    behind the car); inf: only where no forward path exists."""


def _key(point: tuple[float, float]) -> tuple[float, float]:
    """The caches' key of a target (x, y cm, rounded to 1 mm)."""
    return (round(point[0], 1), round(point[1], 1))


def _values(vf: ValueFunction, poses: np.ndarray) -> np.ndarray:
    """phi at ``poses`` (m, 3): trilinear, or the nearest node's value where the trilinear
    stencil touches an unreached node (a narrow passage one or two nodes wide, where the
    interpolation alone would close the way)."""
    v = vf.value_at(poses)
    bad = ~(v < 0.5 * vf.big)
    if np.any(bad):
        nt, ny, nx = vf.phi.shape
        q = poses[bad]
        k = np.round(q[:, 2] / vf.dtheta).astype(np.int64) % nt
        i = np.clip(np.round(q[:, 1] / vf.h).astype(np.int64), 0, ny - 1)
        j = np.clip(np.round(q[:, 0] / vf.h).astype(np.int64), 0, nx - 1)
        v = v.copy()
        v[bad] = vf.phi[k, i, j]
    return v


def trace_path(vf: ValueFunction, pose: tuple[float, float, float], rho: float,
               ds: float = 0.5, probe: float = 2.0, max_factor: float = 3.0) -> np.ndarray | None:
    """The optimal path (n, 3) from ``pose`` to ``vf.target``, or None if unreachable."""
    x, y, th = pose
    big = 0.5 * vf.big
    phi0 = float(_values(vf, np.array([[x, y, th]]))[0])
    if not phi0 < big:
        return None
    tx, ty = vf.target
    r_t = max(vf.target_radius, 1.0)
    ks = np.array([-1.0, -0.5, 0.0, 0.5, 1.0]) / rho
    pts = [(x, y, th)]
    n_max = int(max_factor * phi0 / ds) + 50
    for _ in range(n_max):
        if math.hypot(tx - x, ty - y) <= r_t:
            # inside the target disk: go on straight while that brings the car closer
            c, sn = math.cos(th), math.sin(th)
            along = (tx - x) * c + (ty - y) * sn
            n = int(max(0.0, along) / ds)
            pts.extend((x + (i + 1) * ds * c, y + (i + 1) * ds * sn, th) for i in range(n))
            return np.array(pts)
        k = math.nan
        # compare the controls' arcs of `probe` cm; closer looks where the passage is narrow
        for pr in (probe, 0.5 * probe, ds):
            cand = np.empty((len(ks), 3))
            for i, kk in enumerate(ks):
                if kk == 0.0:
                    cand[i] = (x + pr * math.cos(th), y + pr * math.sin(th), th)
                else:
                    t2 = th + kk * pr
                    cand[i] = (x + (math.sin(t2) - math.sin(th)) / kk,
                               y - (math.cos(t2) - math.cos(th)) / kk, t2)
            vals = _values(vf, cand)
            vals[2] -= 1e-9           # prefer straight on ties (less chatter)
            j = int(np.argmin(vals))
            if vals[j] < big:
                k = float(ks[j])
                break
        if math.isnan(k):
            return None
        if k == 0.0:
            x, y = x + ds * math.cos(th), y + ds * math.sin(th)
        else:
            t2 = th + k * ds
            x, y = x + (math.sin(t2) - math.sin(th)) / k, y - (math.cos(t2) - math.cos(th)) / k
            th = t2
        pts.append((x, y, th))
    return None


class HJPlanner:
    """Thread-safe value-function cache and path extraction (see the module docstring)."""

    def __init__(self, arena: Arena, settings: PlannerSettings = PlannerSettings()) -> None:
        self.arena = arena
        self.s = settings
        free = inflate(arena, settings.h, settings.inflation)
        if settings.min_passage_nodes > 1:
            from scipy.ndimage import binary_opening

            r = settings.min_passage_nodes // 2
            yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
            free = binary_opening(free, structure=(xx * xx + yy * yy) <= r * r + r)
        self.free = free
        self.hj = HJSettings(rho=settings.rho, dtheta_deg=settings.dtheta_deg,
                             reverse=settings.reverse, switch_cost=settings.switch_cost)
        self.hj_rs = dataclasses.replace(self.hj, reverse=True)
        self._cache: OrderedDict[tuple[float, float], ValueFunction] = OrderedDict()
        self._rs_cache: OrderedDict[tuple[float, float], ValueFunction] = OrderedDict()
        #: Reeds-Shepp plans returned by :meth:`extract` in place of a forward one
        self.reverse_plans = 0
        #: targets (rounded) whose paths reversed already: later ones compare with switch_cost
        self._rs_used: set[tuple[float, float]] = set()
        self._lock = threading.Lock()
        self.solves = 0
        self.solve_s = 0.0
        #: where the car can always be driven back to (the start); see :meth:`traps`
        self.home: tuple[float, float] | None = None
        self._traps: set[tuple[float, float]] = set()

    def snap(self, target: tuple[float, float]) -> tuple[float, float]:
        """The free node (inflated mask) nearest to ``target``."""
        h = self.s.h
        ny, nx = self.free.shape
        X, Y = np.meshgrid(np.arange(nx) * h, np.arange(ny) * h)
        d = np.where(self.free, np.hypot(X - target[0], Y - target[1]), np.inf)
        i, j = np.unravel_index(int(np.argmin(d)), d.shape)
        return (float(X[i, j]), float(Y[i, j]))

    def prepare(self, target: tuple[float, float]) -> ValueFunction:
        def solve() -> ValueFunction:
            try:
                return solve_value_function(self.free, self.s.h, target, self.hj)
            except ValueError:            # the target lies too close to an obstacle
                return solve_value_function(self.free, self.s.h, self.snap(target), self.hj)

        return self._cached(self._cache, _key(target), self.s.cache, solve)

    def prepare_reverse(self, target: tuple[float, float]) -> ValueFunction:
        """The Reeds-Shepp value function (``HJSettings.reverse``) of ``target``, a point
        of the free mask (a forward value function's ``target``); cached like :meth:`prepare`."""
        return self._cached(self._rs_cache, _key(target), max(2, self.s.cache // 4),
                            lambda: solve_value_function(self.free, self.s.h, target,
                                                         self.hj_rs))

    def _cached(self, cache: OrderedDict[tuple[float, float], ValueFunction],
                key: tuple[float, float], limit: int,
                solve: Callable[[], ValueFunction]) -> ValueFunction:
        """``cache[key]`` (least recently used first out, at most ``limit`` entries), solved
        by ``solve()`` and counted in ``solves`` / ``solve_s`` when missing."""
        with self._lock:
            vf = cache.get(key)
            if vf is not None:
                cache.move_to_end(key)
                return vf
        vf = solve()
        with self._lock:
            self.solves += 1
            self.solve_s += vf.solve_s
            cache[key] = vf
            while len(cache) > limit:
                cache.popitem(last=False)
        return vf

    def extract(self, prepared: ValueFunction, pose: tuple[float, float, float]
                ) -> PathPlan | None:
        """The optimal path from ``pose``: :func:`groundstation.planning.paths.extract_path` (the
        numerics' integrator of (16)-(17)), falling back to :func:`trace_path`; where that finds
        none (or, with a finite ``reverse_margin``, where reversing saves more than it), the
        Reeds-Shepp plan of the same target (``reverse_fallback``; module docstring)."""
        if prepared.gears is not None:
            return self._extract_rs(prepared, pose)
        plan = self._extract_forward(prepared, pose)
        if not self.s.reverse_fallback or self.s.reverse:
            return plan
        if plan is not None:
            # a leg that needed reversing has its Reeds-Shepp value solved already: it is
            # compared at no cost (else a replan on the way out, where a forward path
            # exists again, would turn a short reverse into a long forward loop)
            key = _key(prepared.target)
            with self._lock:
                cached = self._rs_cache.get(key)
            margin = self.s.reverse_margin
            if cached is None and not math.isfinite(margin):
                return plan
            v_f = float(_values(prepared, np.array([pose]))[0])
            d = math.hypot(prepared.target[0] - pose[0], prepared.target[1] - pose[1])
            if cached is None and not v_f > d + margin:
                return plan                  # no Reeds-Shepp path can save the margin
            rs_vf = cached if cached is not None else self.prepare_reverse(prepared.target)
            if not math.isfinite(margin) or key in self._rs_used:
                margin = self.s.switch_cost  # a leg that reverses already: stay with it
            v_r = float(_values(rs_vf, np.array([pose]))[0])
            if not v_r + margin < v_f:
                return plan
        else:
            rs_vf = self.prepare_reverse(prepared.target)
        rs = self._extract_rs(rs_vf, pose)
        if rs is None:
            return plan
        with self._lock:
            self.reverse_plans += 1
            self._rs_used.add(_key(rs_vf.target))
        return rs

    def _extract_forward(self, prepared: ValueFunction, pose: tuple[float, float, float]
                         ) -> PathPlan | None:
        """:meth:`extract` for the forward-only value function."""
        p: np.ndarray | None = None
        try:
            from groundstation.planning.paths import extract_path

            res = extract_path(prepared, pose, clearance=self._clearance)
            if res.reached and len(res.poses) >= 2:
                p = np.asarray(res.poses, dtype=float)
                if math.hypot(p[0, 0] - pose[0], p[0, 1] - pose[1]) > 1e-6:
                    p = np.vstack([np.asarray(pose, dtype=float)[None, :], p])
        except ImportError:   # pragma: no cover - older trees
            p = None
        if p is None:
            p = trace_path(prepared, pose, self.s.rho, self.s.ds, self.s.probe)
        if p is None or len(p) < 2:
            return None
        return self._plan(p, prepared.target)

    def _extract_rs(self, prepared: ValueFunction, pose: tuple[float, float, float]
                    ) -> PathPlan | None:
        """:meth:`extract` for the Reeds-Shepp value function (forward and reverse moves)."""
        from groundstation.planning.paths import extract_path_rs

        res = extract_path_rs(prepared, pose, clearance=self._clearance)
        if not res.reached or len(res.poses) < 2:
            return None
        p = np.asarray(res.poses, dtype=float)
        d = np.asarray(res.directions, dtype=np.int64)
        if math.hypot(p[0, 0] - pose[0], p[0, 1] - pose[1]) > 1e-6:
            p = np.vstack([np.asarray(pose, dtype=float)[None, :], p])
            d = np.concatenate([d[:1], d])
        return self._plan(p, prepared.target, d)

    def _plan(self, p: np.ndarray, target: tuple[float, float],
              directions: np.ndarray | None = None) -> PathPlan:
        """The :class:`PathPlan` of poses ``p`` (n, 3) to ``target``: its length and least
        clearance (cm)."""
        return PathPlan(p, polyline_length(p), float(clearance_at(self.arena, p[:, :2]).min()),
                        target, directions=directions)

    def _clearance(self, pts: np.ndarray) -> np.ndarray:
        """Clearance beyond the planner's inflation less 1.5 cm (> 0: the tag centre may be
        there; the controller still keeps 4 cm)."""
        return (clearance_at(self.arena, np.asarray(pts, dtype=float)[:, :2])
                - (self.s.inflation - 1.5))

    def backoff(self, prepared: ValueFunction, pose: tuple[float, float, float],
                clearance_min: float = 4.2, two_stage: bool = True
                ) -> tuple[float, float] | None:
        """When no forward path exists from ``pose`` (the car faces an obstacle too closely):
        the reverse arc (curvature, distance cm) after which one does, the cheapest in reverse
        distance plus remaining value, whose swept points keep ``clearance_min``. If no arc of
        up to 60 cm helps and ``two_stage``: the straight reverse (0, distance) after which
        such an arc exists (nose-in in a pocket too narrow to turn in: out straight, then
        round). None if neither helps."""
        one = self._backoff_arc(prepared, pose, clearance_min)
        if one is not None or not two_stage:
            return one
        for d in np.arange(4.0, 60.1, 4.0):
            pts = arc_points(pose[0], pose[1], pose[2], 0.0, -float(d) - 7.5, step=1.0)
            if float(clearance_at(self.arena, pts).min()) < clearance_min:
                break
            x1 = pose[0] - float(d) * math.cos(pose[2])
            y1 = pose[1] - float(d) * math.sin(pose[2])
            if self._backoff_arc(prepared, (x1, y1, pose[2]), clearance_min) is not None:
                return (0.0, float(d))
        return None

    def _backoff_arc(self, prepared: ValueFunction, pose: tuple[float, float, float],
                     clearance_min: float) -> tuple[float, float] | None:
        """:meth:`backoff`'s one-arc search."""
        best: tuple[float, float, float] | None = None
        big = 0.5 * prepared.big
        for k in (0.0, 1.0 / self.s.rho, -1.0 / self.s.rho):
            for d in np.arange(4.0, 60.1, 2.0):
                pts = arc_points(pose[0], pose[1], pose[2], k, -float(d) - 7.5, step=1.0)
                if float(clearance_at(self.arena, pts).min()) < clearance_min:
                    break
                # reachable at d and still a little beyond (the car stops imprecisely)
                ok = True
                v = 0.0
                for dd in (float(d), float(d) + 2.0, float(d) + 4.0):
                    end = arc_points(pose[0], pose[1], pose[2], k, -dd)[-1]
                    th = pose[2] - k * dd
                    v = float(prepared.value_at(np.array([[end[0], end[1], th]]))[0])
                    if not v < big:
                        ok = False
                        break
                if ok:
                    cost = float(d) + v
                    if best is None or cost < best[0]:
                        best = (cost, k, float(d) + 2.0)
                    break
        return None if best is None else (best[1], best[2])

    def traps(self, target: tuple[float, float], plan: PathPlan) -> bool:
        """Whether arriving at ``target`` along ``plan`` leaves the car with no way out: from
        the plan's last pose neither a forward path to :attr:`home` nor a reverse maneuver
        (:meth:`backoff`) after which one exists (e.g. nose up across a pocket too narrow to
        turn in). Such targets are remembered: :meth:`travel_time` reports them unreachable
        afterwards. False when no ``home`` is set."""
        if self.home is None:
            return False
        e = plan.poses[-1]
        pose = (float(e[0]), float(e[1]), float(e[2]))
        home = self.prepare(self.home)
        if float(home.value_at(np.array([pose]))[0]) < 0.5 * home.big:
            return False
        if self.backoff(home, pose) is not None:
            return False
        with self._lock:
            self._traps.add(_key(target))
        return True

    def travel_time(self, speed: float) -> object:
        """A :data:`groundstation.planning.discovery.TravelTime` oracle reading the cached value
        functions: seconds at ``speed`` (inf when unreachable); unsolved targets fall back to
        a straight-line estimate."""
        def tt(pose: tuple[float, float, float], targets: np.ndarray) -> np.ndarray:
            out = np.empty(len(targets))
            for i, (tx, ty) in enumerate(np.asarray(targets, dtype=float)):
                key = _key((tx, ty))
                vf = self._cache.get(key)
                if key in self._traps:
                    out[i] = math.inf
                elif vf is None:
                    out[i] = math.hypot(tx - pose[0], ty - pose[1]) / speed
                else:
                    v = float(vf.value_at(np.array([pose]))[0])
                    rs = None if v < 0.5 * vf.big else self._rs_cache.get(_key(vf.target))
                    if rs is not None:       # no forward path; the Reeds-Shepp one counts
                        v = float(rs.value_at(np.array([pose]))[0])
                    out[i] = v / speed if v < 0.5 * vf.big else math.inf
            return out
        return tt
