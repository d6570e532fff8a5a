"""The HJ planner as the mission uses it: value functions (cached per target) and optimal paths
from the car's current pose.

The value function is :func:`groundstation.hj.solve_value_function` on the free mask inflated
by the car's footprint (``inflation`` cm, from the tag centre). Paths follow the
characteristics (16)-(17): from the pose, each step of ``ds`` cm takes the control
(right, straight, left at curvature ``1/rho``) whose arc of ``probe`` cm lands on the lowest
value, which is the bang-bang rule ``theta' = -sign(phi_theta) / rho`` evaluated on the
interpolated value function, until the pose lies within the target disk.
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from groundstation.arena import Arena, clearance_at, inflate
from groundstation.hj import HJSettings, ValueFunction, solve_value_function
from groundstation.mission.executive import PathPlan

__all__ = ["HJPlanner", "PlannerSettings", "trace_path"]


@dataclass(frozen=True)
class PlannerSettings:
    h: float = 2.0
    """Grid spacing of the value function, cm."""
    dtheta_deg: float = 10.0
    """Heading spacing, degrees."""
    rho: float = 15.0
    """Minimum turning radius used for planning, cm (the car's limit, or a bit more)."""
    inflation: float = 5.5
    """Clearance the tag centre keeps from obstacles and walls, cm (the car's corner is at
    sqrt(3.5^2 + 1.9^2) = 4 cm from it)."""
    ds: float = 0.5
    """Path step, cm."""
    probe: float = 2.0
    """Arc length over which the three controls are compared, cm."""
    cache: int = 32
    """Value functions kept (LRU)."""


def trace_path(vf: ValueFunction, pose: tuple[float, float, float], rho: float,
               ds: float = 0.5, probe: float = 2.0, max_factor: float = 3.0) -> np.ndarray | None:
    """The optimal path (n, 3) from ``pose`` to ``vf.target``, or None if unreachable."""
    x, y, th = pose
    big = 0.5 * vf.big
    phi0 = float(vf.value_at(np.array([[x, y, th]]))[0])
    if not phi0 < big:
        return None
    tx, ty = vf.target
    r_t = max(vf.target_radius, 1.0)
    ks = np.array([-1.0 / rho, 0.0, 1.0 / rho])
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
        # candidate poses after `probe` cm with each control
        cand = np.empty((3, 3))
        for i, k in enumerate(ks):
            if k == 0.0:
                cand[i] = (x + probe * math.cos(th), y + probe * math.sin(th), th)
            else:
                t2 = th + k * probe
                cand[i] = (x + (math.sin(t2) - math.sin(th)) / k,
                           y - (math.cos(t2) - math.cos(th)) / k, t2)
        vals = vf.value_at(cand)
        # prefer straight on ties (less chatter)
        vals[1] -= 1e-9
        j = int(np.argmin(vals))
        if not vals[j] < big:
            return None
        k = float(ks[j])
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
        self.free = inflate(arena, settings.h, settings.inflation)
        self.hj = HJSettings(rho=settings.rho, dtheta_deg=settings.dtheta_deg)
        self._cache: OrderedDict[tuple[float, float], ValueFunction] = OrderedDict()
        self._lock = threading.Lock()
        self.solves = 0
        self.solve_s = 0.0

    def snap(self, target: tuple[float, float]) -> tuple[float, float]:
        """The free node (inflated mask) nearest to ``target``."""
        h = self.s.h
        ny, nx = self.free.shape
        X, Y = np.meshgrid(np.arange(nx) * h, np.arange(ny) * h)
        d = np.where(self.free, np.hypot(X - target[0], Y - target[1]), np.inf)
        i, j = np.unravel_index(int(np.argmin(d)), d.shape)
        return (float(X[i, j]), float(Y[i, j]))

    def prepare(self, target: tuple[float, float]) -> ValueFunction:
        key = (round(target[0], 1), round(target[1], 1))
        with self._lock:
            vf = self._cache.get(key)
            if vf is not None:
                self._cache.move_to_end(key)
                return vf
        goal = target
        try:
            vf = solve_value_function(self.free, self.s.h, goal, self.hj)
        except ValueError:
            goal = self.snap(target)      # the target lies too close to an obstacle
            vf = solve_value_function(self.free, self.s.h, goal, self.hj)
        with self._lock:
            self.solves += 1
            self.solve_s += vf.solve_s
            self._cache[key] = vf
            while len(self._cache) > self.s.cache:
                self._cache.popitem(last=False)
        return vf

    def extract(self, prepared: ValueFunction, pose: tuple[float, float, float]
                ) -> PathPlan | None:
        p = trace_path(prepared, pose, self.s.rho, self.s.ds, self.s.probe)
        if p is None or len(p) < 2:
            return None
        seg = np.hypot(np.diff(p[:, 0]), np.diff(p[:, 1]))
        clr = clearance_at(self.arena, p[:, :2])
        return PathPlan(p, float(seg.sum()), float(clr.min()), prepared.target)

    def backoff(self, prepared: ValueFunction, pose: tuple[float, float, float],
                clearance_min: float = 4.2) -> tuple[float, float] | None:
        """When no forward path exists from ``pose`` (the car faces an obstacle too closely):
        the reverse arc (curvature, distance cm) after which one does, the cheapest in reverse
        distance plus remaining value, whose swept points keep ``clearance_min``; None if no
        reverse arc of up to 30 cm helps."""
        from groundstation.controller import arc_points

        best: tuple[float, float, float] | None = None
        big = 0.5 * prepared.big
        for k in (0.0, 1.0 / self.s.rho, -1.0 / self.s.rho):
            for d in np.arange(4.0, 30.1, 2.0):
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

    def travel_time(self, speed: float) -> object:
        """A :data:`groundstation.discovery.TravelTime` oracle reading the cached value
        functions: seconds at ``speed`` (inf when unreachable); unsolved targets fall back to
        a straight-line estimate."""
        def tt(pose: tuple[float, float, float], targets: np.ndarray) -> np.ndarray:
            out = np.empty(len(targets))
            for i, (tx, ty) in enumerate(np.asarray(targets, dtype=float)):
                vf = self._cache.get((round(tx, 1), round(ty, 1)))
                if vf is None:
                    out[i] = math.hypot(tx - pose[0], ty - pose[1]) / speed
                else:
                    v = float(vf.value_at(np.array([pose]))[0])
                    out[i] = v / speed if v < 0.5 * vf.big else math.inf
            return out
        return tt
