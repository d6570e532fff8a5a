"""The emulated car's body: a kinematic car with actuator lag, process noise, wheel slip and
collisions with the arena's walls and obstacles.

State: reference point (x, y) in cm (the roof tag's centre, also the body's centre), heading
``theta`` in rad counter-clockwise from +x, actual speed ``v`` (cm/s, signed) and actual path
curvature ``kappa`` (1/cm, + turns left). Inputs: the commanded speed and curvature, which
the steering servo and the motor follow with first-order lags. The car moves on exact arcs.

Braking to a stop (commanded speed 0: the firmware cut the drive, for a stop, the watchdog or
the e-stop): the motor driver shorts the motor, whose back-EMF torque decays the speed with the
time constant ``tau_brake``, and the gearbox's and tyres' dry friction adds a constant
deceleration ``brake_friction``: ``dv/dt = -v / tau_brake - brake_friction * sign(v)``, which
stops the car in the finite time ``tau_brake * ln(1 + |v0| / (brake_friction * tau_brake))``
(35 ms from 15 cm/s; it stands still under the stiction speed after 30 ms and 1 mm of travel)
instead of the pure lag's exponential tail (105 ms and 2.6 mm, issue 20 item 8).

The emulator's own implementation: it shares nothing with the ground station's models.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from firmware_sim.config import Arena, CarLimits, Circle, Polygon

CONTACT_RELEASE = 0.5
"""cm the car must move away from where it hit something before a new hit counts again."""


STICTION_SPEED = 0.2
"""cm/s: commanded to stop, the car halts once slower than this (static friction)."""


@dataclass(frozen=True)
class VehicleParams:
    min_turning_radius: float = 15.0   # cm; |kappa| <= 1 / min_turning_radius
    max_speed: float = 15.0            # cm/s; |v| <= max_speed
    half_width: float = 1.9            # cm
    length: float = 7.0                # cm
    tau_speed: float = 0.15            # s, motor/drive-train first-order lag (speeding up)
    tau_brake: float = 0.025           # s, lag when slowing down (the motor driver brakes)
    brake_friction: float = 200.0      # cm/s^2, dry friction when the drive is cut (speed 0)
    tau_steer: float = 0.08            # s, steering servo first-order lag
    heading_noise: float = 0.01        # rad / sqrt(s) at full speed (scales with |v|)
    speed_noise: float = 0.02          # relative speed noise, white
    slip_mean: float = 0.03            # mean fraction of wheel speed lost to slip
    slip_sigma: float = 0.015          # standard deviation of the slip (Ornstein-Uhlenbeck)
    slip_tau: float = 2.0              # s, correlation time of the slip

    @staticmethod
    def from_limits(car: CarLimits, **kw: float) -> VehicleParams:
        return VehicleParams(min_turning_radius=car.min_turning_radius,
                             max_speed=car.max_speed, half_width=car.half_width,
                             length=car.length, **kw)

    @property
    def max_curvature(self) -> float:
        return 1.0 / self.min_turning_radius


def _seg_intersect(p: tuple[float, float], q: tuple[float, float], a: tuple[float, float],
                   b: tuple[float, float]) -> bool:
    def cross(o: tuple[float, float], u: tuple[float, float], v: tuple[float, float]) -> float:
        return (u[0] - o[0]) * (v[1] - o[1]) - (u[1] - o[1]) * (v[0] - o[0])
    d1, d2 = cross(a, b, p), cross(a, b, q)
    d3, d4 = cross(p, q, a), cross(p, q, b)
    return (d1 > 0) != (d2 > 0) and (d3 > 0) != (d4 > 0)


def _inside(pt: tuple[float, float], poly: tuple[tuple[float, float], ...]) -> bool:
    x, y = pt
    inside = False
    n = len(poly)
    for i in range(n):
        x1, y1 = poly[i]
        x2, y2 = poly[(i + 1) % n]
        if (y1 > y) != (y2 > y):
            xi = x1 + (y - y1) * (x2 - x1) / (y2 - y1)
            if xi > x:
                inside = not inside
    return inside


class Collider:
    """Exact overlap test between the car's rectangular footprint and the arena."""

    def __init__(self, arena: Arena, half_length: float, half_width: float) -> None:
        self.arena = arena
        self.hl = half_length
        self.hw = half_width
        self.reach = math.hypot(half_length, half_width)
        self._bbox: list[tuple[float, float, float, float]] = []
        for ob in arena.obstacles:
            if isinstance(ob, Polygon):
                xs = [p[0] for p in ob.points]
                ys = [p[1] for p in ob.points]
                self._bbox.append((min(xs), min(ys), max(xs), max(ys)))
            else:
                cx, cy = ob.center
                self._bbox.append((cx - ob.radius, cy - ob.radius, cx + ob.radius,
                                   cy + ob.radius))

    def corners(self, x: float, y: float, theta: float) -> list[tuple[float, float]]:
        c, s = math.cos(theta), math.sin(theta)
        return [(x + a * c - b * s, y + a * s + b * c)
                for a, b in ((self.hl, self.hw), (-self.hl, self.hw), (-self.hl, -self.hw),
                             (self.hl, -self.hw))]

    def hits(self, x: float, y: float, theta: float) -> str | None:
        """What the footprint at this pose overlaps: ``"wall"``, ``"obstacle[i]"`` or None."""
        w, h = self.arena.size
        corners = self.corners(x, y, theta)
        for cx, cy in corners:
            if cx < 0 or cy < 0 or cx > w or cy > h:
                return "wall"
        c, s = math.cos(theta), math.sin(theta)
        reach = self.reach
        for i, ob in enumerate(self.arena.obstacles):
            x0, y0, x1, y1 = self._bbox[i]
            if x + reach < x0 or x - reach > x1 or y + reach < y0 or y - reach > y1:
                continue
            if isinstance(ob, Circle):
                dx, dy = ob.center[0] - x, ob.center[1] - y
                a, b = dx * c + dy * s, -dx * s + dy * c
                qa = max(-self.hl, min(self.hl, a))
                qb = max(-self.hw, min(self.hw, b))
                if math.hypot(a - qa, b - qb) < ob.radius:
                    return f"obstacle[{i}]"
                continue
            pts = ob.points
            if any(_inside(q, pts) for q in corners) or _inside((x, y), pts):
                return f"obstacle[{i}]"
            for px, py in pts:   # an obstacle vertex inside the footprint
                dx, dy = px - x, py - y
                if abs(dx * c + dy * s) < self.hl and abs(-dx * s + dy * c) < self.hw:
                    return f"obstacle[{i}]"
            n = len(pts)
            for j in range(n):
                a0, a1 = pts[j], pts[(j + 1) % n]
                for k in range(4):
                    if _seg_intersect(corners[k], corners[(k + 1) % 4], a0, a1):
                        return f"obstacle[{i}]"
        return None


@dataclass
class VehicleState:
    x: float
    y: float
    theta: float
    v: float = 0.0
    kappa: float = 0.0


class Vehicle:
    """Integrates the car; ``step`` returns the name of what it hit when a collision starts."""

    def __init__(self, params: VehicleParams, arena: Arena, start: tuple[float, float, float],
                 seed: int = 0) -> None:
        self.p = params
        self.collider = Collider(arena, params.length / 2, params.half_width)
        self.state = VehicleState(*start)
        self.rng = np.random.default_rng(seed)
        self._nblock: list[list[float]] = []
        self._ni = 0
        self.slip = params.slip_mean
        self.collisions = 0
        self.in_contact = self.collider.hits(*start) is not None
        self._contact_at = start[:2]
        self.odometer = 0.0

    def _normals(self) -> tuple[float, float, float]:
        """Three standard normal draws (taken from a seeded block: fewer numpy calls)."""
        if self._ni >= len(self._nblock):
            self._nblock = self.rng.standard_normal((1024, 3)).tolist()
            self._ni = 0
        v = self._nblock[self._ni]
        self._ni += 1
        return (v[0], v[1], v[2])

    @property
    def pose(self) -> tuple[float, float, float]:
        return (self.state.x, self.state.y, self.state.theta)

    def place(self, x: float, y: float, theta: float) -> None:
        """Teleport (the user's hand): at rest, at the new pose."""
        self.state = VehicleState(x, y, theta)
        self.in_contact = self.collider.hits(x, y, theta) is not None
        self._contact_at = (x, y)

    def saturate(self, speed: float, curvature: float) -> tuple[float, float]:
        vmax, kmax = self.p.max_speed, self.p.max_curvature
        return (max(-vmax, min(vmax, speed)), max(-kmax, min(kmax, curvature)))

    def step(self, dt: float, speed_cmd: float, curvature_cmd: float) -> str | None:
        """Advance ``dt`` seconds under the commanded speed (cm/s) and curvature (1/cm)."""
        p, st = self.p, self.state
        v_cmd, k_cmd = self.saturate(speed_cmd, curvature_cmd)
        slowing = abs(v_cmd) < abs(st.v) or v_cmd * st.v < 0.0
        tau_v = p.tau_brake if slowing else p.tau_speed
        if v_cmd == 0.0 and st.v != 0.0 and p.brake_friction > 0.0:
            # drive cut: exact solution of dv/dt = -v / tau - a sign(v), stopping at 0
            at = p.brake_friction * p.tau_brake
            u = (abs(st.v) + at) * math.exp(-dt / p.tau_brake) - at
            st.v = math.copysign(u, st.v) if u > 0.0 else 0.0
        else:
            st.v += (v_cmd - st.v) * (1.0 - math.exp(-dt / tau_v))
        st.kappa += (k_cmd - st.kappa) * (1.0 - math.exp(-dt / p.tau_steer))
        if abs(st.v) < STICTION_SPEED and v_cmd == 0.0:
            st.v = 0.0
            return None
        n = self._normals()
        a = math.exp(-dt / p.slip_tau)
        self.slip = (p.slip_mean + (self.slip - p.slip_mean) * a
                     + p.slip_sigma * math.sqrt(1 - a * a) * n[0])
        ground = st.v * (1.0 - max(0.0, min(0.5, self.slip)))
        ground *= 1.0 + p.speed_noise * n[1]
        ds = ground * dt
        dtheta = ds * st.kappa + (p.heading_noise * math.sqrt(dt) * abs(st.v) / p.max_speed
                                  * n[2])
        if abs(dtheta) < 1e-9:
            nx = st.x + ds * math.cos(st.theta)
            ny = st.y + ds * math.sin(st.theta)
        else:
            r = ds / dtheta
            nx = st.x + r * (math.sin(st.theta + dtheta) - math.sin(st.theta))
            ny = st.y - r * (math.cos(st.theta + dtheta) - math.cos(st.theta))
        nth = (st.theta + dtheta + math.pi) % (2 * math.pi) - math.pi
        hit = self.collider.hits(nx, ny, nth)
        if hit is not None:
            st.v = 0.0                       # stopped by the obstacle, stays where it was
            if not self.in_contact:
                self.in_contact = True
                self._contact_at = (st.x, st.y)
                self.collisions += 1
                return hit
            return None
        if self.in_contact and math.hypot(nx - self._contact_at[0],
                                          ny - self._contact_at[1]) > CONTACT_RELEASE:
            self.in_contact = False
        st.x, st.y, st.theta = nx, ny, nth
        self.odometer += abs(ds)
        return None
