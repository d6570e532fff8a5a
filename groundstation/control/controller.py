"""Path following and maneuver execution: pure logic, time passed in, no I/O.

The :class:`Controller` turns the latest pose of the car into a steering setpoint
``(curvature, speed)`` at every control tick (the executive calls :meth:`Controller.update` at
>= 10 Hz and sends the result as a ``Command``). Its modes:

- ``FOLLOW``: pure pursuit along the current HJ path towards a measurement target, forwards
  or (a Reeds-Shepp plan's reverse segment, ``follow(path, direction=-1)``) backwards. It asks
  for a new path (``replan``) every ``replan_distance`` cm of travel and whenever the car strays more
  than ``stray_distance`` cm from the path (the paper's blue circles), and reports ``arrived``
  when the car has reached the end of the path.
- ``MANEUVER``: one of Algorithm 2's primitives (curvature, direction, distance) driven open
  loop on the measured travel.
- ``DWELL``: stopped at a measurement point; :class:`Dwell` averages the samples taken after the
  car has settled.
- ``IDLE``: stopped.

Safety, checked on every tick whatever the mode: the car is stopped (speed 0) when the pose is
older than ``pose_timeout`` (tag unseen), when the link is degraded, and whenever the arc the
command would drive over the next ``check_horizon`` seconds (extended by half the car's length)
comes closer than ``clearance_min`` to an obstacle or wall. A blocked arc is first retried at
half speed; if it is still blocked the car stops and, after ``blocked_recovery_s``, backs off
straight by ``recovery_distance`` when that is free.

Units: cm, s, radians; curvature in 1/cm (+ = left), speed in cm/s (negative = reverse).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from groundstation.geometry import Pose, arc_points, wrap_angle

__all__ = [
    "ControlOutput",
    "Controller",
    "ControllerSettings",
    "Dwell",
    "DwellResult",
    "Maneuver",
    "Mode",
]


@dataclass(frozen=True, slots=True)
class Maneuver:
    """A motion primitive: drive at ``curvature`` (1/cm, + left) in ``direction`` (+1 forward,
    -1 reverse) for ``distance`` cm of travel."""

    curvature: float
    direction: int
    distance: float


@dataclass(frozen=True)
class ControllerSettings:
    speed: float = 10.0
    """Cruise speed, cm/s (the car's limit is 15)."""
    min_speed: float = 3.0
    """Slowest forward speed while approaching a target, cm/s."""
    maneuver_speed: float = 6.0
    """Speed of Algorithm 2's primitives and of the back-off, cm/s."""
    rho: float = 15.0
    """Minimum turning radius, cm: |curvature| <= 1/rho."""
    lookahead: float = 6.0
    """Pure-pursuit look-ahead distance along the path, cm."""
    arrive_tolerance: float = 2.0
    """Arrived when this close to the end of the path, cm."""
    overshoot_tolerance: float = 5.0
    """Also arrived when past the end of the path and within this distance of it, cm."""
    slow_radius: float = 10.0
    """Start slowing down this far from the end of the path, cm."""
    replan_distance: float = 20.0
    """Re-extract the path after this much travel, cm (the paper's blue circles)."""
    stray_distance: float = 3.0
    """Re-extract the path when the car is this far from it, cm."""
    pose_timeout: float = 0.3
    """Stop when the newest pose is older than this, s."""
    check_horizon: float = 0.5
    """Look-ahead time of the collision check, s."""
    clearance_min: float = 4.0
    """Smallest allowed clearance of the car's reference point along the checked arc, cm
    (the car's corners are sqrt(3.5^2 + 1.9^2) = 4 cm from it)."""
    bumper_clearance: float = 2.0
    """Smallest allowed clearance of the leading bumper's centre, cm (half width 1.9)."""
    car_length: float = 7.0
    """Length of the car, cm; half of it extends the checked arc beyond the reference point."""
    dwell: float = 1.0
    """Averaging time at a measurement point, s."""
    settle: float = 0.3
    """Time after stopping before samples count, s."""
    blocked_recovery_s: float = 1.0
    """Time blocked before backing off, s."""
    recovery_distance: float = 5.0
    """Back-off distance, cm."""

    def __post_init__(self) -> None:
        for name in ("speed", "min_speed", "maneuver_speed", "rho", "lookahead",
                     "arrive_tolerance", "replan_distance", "stray_distance", "pose_timeout",
                     "check_horizon", "dwell"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"ControllerSettings.{name} must be > 0, got {v!r}")


class Mode(enum.Enum):
    IDLE = "idle"
    FOLLOW = "follow"
    MANEUVER = "maneuver"
    DWELL = "dwell"


@dataclass(frozen=True, slots=True)
class ControlOutput:
    """One tick's setpoint and what happened.

    ``hold`` names why the car is held still (``""`` when it is not): ``"stale-pose"``,
    ``"link"``, ``"blocked"``, ``"no-path"``. ``replan`` asks the executive for a new path from
    ``pose`` (the reason in ``replan_reason``). ``arrived``, ``maneuver_done`` and
    ``dwell_done`` are edge events (true on one tick only).
    """

    curvature: float
    speed: float
    mode: Mode
    hold: str = ""
    replan: bool = False
    replan_reason: str = ""
    arrived: bool = False
    maneuver_done: bool = False
    dwell_done: bool = False
    cross_track: float = 0.0


# --------------------------------------------------------------------------------- dwell
@dataclass(frozen=True, slots=True)
class DwellResult:
    """Average of the samples of one stop: ``u`` mean signal, ``sigma`` its standard error
    (from the per-sample sigmas), ``n`` samples, ``saturated`` fraction saturated, ``x, y`` the
    mean sensor position, ``adc`` the mean raw count."""

    u: float
    sigma: float
    n: int
    saturated: float
    x: float
    y: float
    adc: float
    t0: float
    t1: float


@dataclass
class Dwell:
    """Collects the samples of one stop: those taken in ``[t_start, t_start + duration]``."""

    t_start: float
    duration: float
    us: list[float] = field(default_factory=list)
    sigmas: list[float] = field(default_factory=list)
    sat: list[bool] = field(default_factory=list)
    xs: list[float] = field(default_factory=list)
    ys: list[float] = field(default_factory=list)
    adcs: list[float] = field(default_factory=list)

    @property
    def t_end(self) -> float:
        return self.t_start + self.duration

    def add(self, t: float, u: float, sigma: float, saturated: bool, x: float, y: float,
            adc: float) -> bool:
        """Count one calibrated sample taken at ``t`` if it falls in the window."""
        if not self.t_start <= t <= self.t_end:
            return False
        self.us.append(float(u))
        self.sigmas.append(float(sigma))
        self.sat.append(bool(saturated))
        self.xs.append(float(x))
        self.ys.append(float(y))
        self.adcs.append(float(adc))
        return True

    def result(self) -> DwellResult | None:
        if not self.us:
            return None
        n = len(self.us)
        sig = float(np.sqrt(np.mean(np.square(self.sigmas))) / math.sqrt(n))
        return DwellResult(float(np.mean(self.us)), sig, n, float(np.mean(self.sat)),
                           float(np.mean(self.xs)), float(np.mean(self.ys)),
                           float(np.mean(self.adcs)), self.t_start, self.t_end)


# ---------------------------------------------------------------------------- controller
class Controller:
    """Pure-logic path follower; see the module docstring.

    ``clearance`` maps point arrays ``(x, y)`` to clearance in cm (a :class:`ClearanceMap`).
    """

    def __init__(self, settings: ControllerSettings,
                 clearance: Callable[[np.ndarray, np.ndarray], np.ndarray]) -> None:
        self.s = settings
        self.clearance = clearance
        self.mode = Mode.IDLE
        self.path: np.ndarray | None = None     # [n, 2] or [n, 3] poses
        self._cum: np.ndarray | None = None     # arc length at each path node
        self._idx = 0                           # index of the closest node (monotone)
        self._fresh = True                      # search the whole path on the next tick
        self._since_replan = 0.0
        self._replan_pending = False
        self._last_pos: tuple[float, float] | None = None
        self._dir = 1                           # direction of the path followed: +1 / -1
        self._maneuver: Maneuver | None = None
        self._maneuver_done_dist = 0.0
        self._travel = 0.0                      # total measured travel, cm
        self._blocked_since: float | None = None
        self._recovering = False
        self._recovery_k = 0.0
        self.dwell: Dwell | None = None
        self.last_clearance = math.inf

    # ---------------------------------------------------------------- mode changes
    @property
    def travel(self) -> float:
        """Total measured travel since construction, cm."""
        return self._travel

    @property
    def direction(self) -> int:
        """Direction of the path being followed (or last followed): +1 forward, -1 reverse."""
        return self._dir

    def idle(self) -> None:
        self.mode = Mode.IDLE
        self.path = None
        self._maneuver = None
        self.dwell = None

    def follow(self, path: np.ndarray, direction: int = 1) -> None:
        """Follow ``path`` ([n, 2+] floor points, first near the car, last at the target)
        driving forwards (``direction`` +1) or backwards (-1: pure pursuit of the path behind
        the car, the speed negative; a reverse segment of a Reeds-Shepp plan)."""
        p = np.asarray(path, dtype=np.float64)
        if p.ndim != 2 or p.shape[0] < 1 or p.shape[1] < 2:
            raise ValueError("path must be an array [n, 2] or [n, 3] with n >= 1")
        if direction not in (1, -1):
            raise ValueError(f"follow: direction must be +1 or -1, got {direction}")
        self._dir = int(direction)
        self.path = p[:, :2].copy()
        seg = np.hypot(np.diff(self.path[:, 0]), np.diff(self.path[:, 1]))
        self._cum = np.concatenate([[0.0], np.cumsum(seg)])
        self._idx = 0
        self._fresh = True
        self._since_replan = 0.0
        self._replan_pending = False
        self._recovering = False
        self.mode = Mode.FOLLOW

    def maneuver(self, m: Maneuver) -> None:
        if m.direction not in (1, -1):
            raise ValueError(f"Maneuver.direction must be +1 or -1, got {m.direction}")
        if not m.distance > 0:
            raise ValueError(f"Maneuver.distance must be > 0, got {m.distance}")
        self._maneuver = m
        self._maneuver_done_dist = 0.0
        self._blocked_since = None
        self.mode = Mode.MANEUVER

    def start_dwell(self, now: float) -> Dwell:
        self.dwell = Dwell(now + self.s.settle, self.s.dwell)
        self.mode = Mode.DWELL
        self.path = None
        self._maneuver = None
        return self.dwell

    # ---------------------------------------------------------------- helpers
    def arc_clear(self, pose: Pose, curvature: float, speed: float,
                  horizon: float | None = None) -> float:
        """Safety margin of the arc driven over ``check_horizon`` at ``speed`` (``inf`` when
        stopped): the smallest of the reference point's clearance minus ``clearance_min``
        and the leading bumper's clearance minus ``bumper_clearance`` (the bumper's centre is
        half the car's length ahead of, or behind when reversing, the reference point),
        plus ``clearance_min`` so that the result compares against ``clearance_min``."""
        if speed == 0.0:
            return math.inf
        length = abs(speed) * (self.s.check_horizon if horizon is None else horizon)
        pts = arc_points(pose.x, pose.y, pose.theta, curvature, math.copysign(length, speed))
        n = len(pts)
        s_ = np.linspace(0.0, math.copysign(length, speed), n)
        th = pose.theta + curvature * s_
        off = math.copysign(0.5 * self.s.car_length, speed)
        bx = pts[:, 0] + off * np.cos(th)
        by = pts[:, 1] + off * np.sin(th)
        c_ref = float(np.min(self.clearance(pts[:, 0], pts[:, 1])))
        c_bump = float(np.min(self.clearance(bx, by)))
        return min(c_ref, c_bump - self.s.bumper_clearance + self.s.clearance_min)

    def _project(self, x: float, y: float) -> tuple[int, float, float]:
        """Closest path segment near the current index: (index, cross-track distance, along-track
        arc length of the projection)."""
        assert self.path is not None and self._cum is not None
        p = self.path
        n = len(p)
        if n == 1:
            return 0, math.hypot(x - p[0, 0], y - p[0, 1]), 0.0
        lo = self._idx
        hi = n - 1 if self._fresh else min(n - 1, lo + 60)
        self._fresh = False
        a = p[lo:hi]
        b = p[lo + 1:hi + 1]
        ab = b - a
        L2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12)
        tt = np.clip(((x - a[:, 0]) * ab[:, 0] + (y - a[:, 1]) * ab[:, 1]) / L2, 0.0, 1.0)
        qx = a[:, 0] + tt * ab[:, 0]
        qy = a[:, 1] + tt * ab[:, 1]
        d = np.hypot(x - qx, y - qy)
        j = int(np.argmin(d))
        i = lo + j
        along = float(self._cum[i] + tt[j] * math.sqrt(L2[j]))
        return i, float(d[j]), along

    def _lookahead_point(self, along: float) -> tuple[float, float]:
        assert self.path is not None and self._cum is not None
        s = along + self.s.lookahead
        cum = self._cum
        if s >= cum[-1]:
            return float(self.path[-1, 0]), float(self.path[-1, 1])
        i = int(np.searchsorted(cum, s, side="right") - 1)
        seg = cum[i + 1] - cum[i]
        f = (s - cum[i]) / seg if seg > 0 else 0.0
        q = self.path[i] + f * (self.path[i + 1] - self.path[i])
        return float(q[0]), float(q[1])

    def _pursuit(self, pose: Pose, gx: float, gy: float, direction: int = 1) -> float:
        """The pure-pursuit curvature (1/cm) towards (gx, gy). Backwards (``direction``
        -1) the car pursues with its tail: the forward rule for the heading turned by pi,
        whose curvature is the command's with the opposite sign (theta' = curvature x
        signed speed)."""
        dx, dy = gx - pose.x, gy - pose.y
        dist = math.hypot(dx, dy)
        kmax = 1.0 / self.s.rho
        if dist < 1e-6:
            return 0.0
        heading = pose.theta if direction > 0 else pose.theta + math.pi
        alpha = wrap_angle(math.atan2(dy, dx) - heading)
        if abs(alpha) > math.pi / 2:
            k = math.copysign(kmax, alpha)
        else:
            k = max(-kmax, min(kmax, 2.0 * math.sin(alpha) / dist))
        return k if direction > 0 else -k

    def _safe(self, now: float, pose: Pose, k: float, v: float, mode: Mode,
              **events: object) -> ControlOutput:
        """Apply the arc check to a wanted (k, v): full speed, else half, else stop.

        The checked arc starts at the pose's capture time: it spans ``check_horizon`` (the
        car may execute a command that long before its watchdog stops it) plus the pose's
        age, during which the car has already moved on the previous command."""
        horizon = self.s.check_horizon + max(0.0, now - pose.t)
        for f in (1.0, 0.5):
            c = self.arc_clear(pose, k, v * f, horizon)
            if c >= self.s.clearance_min:
                self._blocked_since = None
                self.last_clearance = c
                return ControlOutput(k, v * f, mode, **events)  # type: ignore[arg-type]
        if self._blocked_since is None:
            self._blocked_since = now
        return ControlOutput(0.0, 0.0, mode, hold="blocked", **events)  # type: ignore[arg-type]

    # ---------------------------------------------------------------- the tick
    def update(self, now: float, pose: Pose | None, link_ok: bool = True,
               pose_latency: float = 0.0) -> ControlOutput:
        """One control tick at time ``now`` with the newest pose (or None) and link health.

        ``pose.t`` is the capture time; ``pose_latency`` how much earlier than its arrival
        that is (staleness counts from the arrival: the tag is "unseen" when no frame arrived
        for ``pose_timeout``)."""
        if pose is not None:
            if self._last_pos is not None:
                step = math.hypot(pose.x - self._last_pos[0], pose.y - self._last_pos[1])
                if step < 20.0:   # ignore jumps (re-acquired tag)
                    self._travel += step
                    self._since_replan += step
                    self._maneuver_done_dist += step
            self._last_pos = (pose.x, pose.y)
        mode = self.mode
        if mode is Mode.DWELL:
            done = self.dwell is not None and now >= self.dwell.t_end
            return ControlOutput(0.0, 0.0, mode, dwell_done=done)
        if mode is Mode.IDLE:
            return ControlOutput(0.0, 0.0, mode)
        if pose is None or now - pose.t - pose_latency > self.s.pose_timeout:
            return ControlOutput(0.0, 0.0, mode, hold="stale-pose")
        if not link_ok:
            return ControlOutput(0.0, 0.0, mode, hold="link")
        if mode is Mode.MANEUVER:
            return self._update_maneuver(now, pose)
        return self._update_follow(now, pose)

    def _update_maneuver(self, now: float, pose: Pose) -> ControlOutput:
        m = self._maneuver
        assert m is not None
        if self._maneuver_done_dist >= m.distance:
            self._maneuver = None
            self.mode = Mode.IDLE
            return ControlOutput(0.0, 0.0, Mode.IDLE, maneuver_done=True)
        kmax = 1.0 / self.s.rho
        k = max(-kmax, min(kmax, m.curvature))
        out = self._safe(now, pose, k, m.direction * self.s.maneuver_speed, Mode.MANEUVER)
        if out.hold == "blocked" and self._blocked_since is not None \
                and now - self._blocked_since >= self.s.blocked_recovery_s:
            # The primitive cannot be completed safely: give it up, the strategy re-decides.
            self._maneuver = None
            self.mode = Mode.IDLE
            return ControlOutput(0.0, 0.0, Mode.IDLE, hold="blocked", maneuver_done=True)
        return out

    def _update_follow(self, now: float, pose: Pose) -> ControlOutput:
        if self.path is None:
            return ControlOutput(0.0, 0.0, Mode.FOLLOW, hold="no-path", replan=True,
                                 replan_reason="no-path")
        assert self._cum is not None
        if self._recovering:
            if self._maneuver_done_dist >= self.s.recovery_distance:
                self._recovering = False
                self._replan_pending = True
                return ControlOutput(0.0, 0.0, Mode.FOLLOW, replan=True,
                                     replan_reason="recovered")
            out = self._safe(now, pose, self._recovery_k, -self._dir * self.s.maneuver_speed,
                             Mode.FOLLOW)
            if out.hold == "blocked":
                self._recovering = False
            return out
        i, xtrack, along = self._project(pose.x, pose.y)
        self._idx = i
        end = self.path[-1]
        d_end = math.hypot(end[0] - pose.x, end[1] - pose.y)
        total = float(self._cum[-1])
        past_end = along >= total - 1e-6 and (
            len(self.path) < 2
            or (pose.x - end[0]) * (end[0] - self.path[-2, 0])
            + (pose.y - end[1]) * (end[1] - self.path[-2, 1]) >= 0)
        if d_end <= self.s.arrive_tolerance or (past_end and d_end <= self.s.overshoot_tolerance):
            self.mode = Mode.IDLE
            self.path = None
            return ControlOutput(0.0, 0.0, Mode.IDLE, arrived=True, cross_track=xtrack)
        replan = False
        reason = ""
        if not self._replan_pending:
            if xtrack > self.s.stray_distance:
                replan, reason = True, "strayed"
            elif self._since_replan >= self.s.replan_distance:
                replan, reason = True, "distance"
            elif past_end:
                replan, reason = True, "overshot"
            if replan:
                self._replan_pending = True
        gx, gy = self._lookahead_point(along)
        k = self._pursuit(pose, gx, gy, self._dir)
        remaining = max(0.0, total - along) if not past_end else d_end
        v = self.s.speed
        if remaining < self.s.slow_radius:
            v = max(self.s.min_speed, self.s.speed * remaining / self.s.slow_radius)
        v *= self._dir
        out = self._safe(now, pose, k, v, Mode.FOLLOW, replan=replan, replan_reason=reason,
                         cross_track=xtrack)
        if out.hold == "blocked":
            if self._blocked_since is not None \
                    and now - self._blocked_since >= self.s.blocked_recovery_s:
                kmax = 1.0 / self.s.rho
                for kb in (0.0, kmax, -kmax):
                    if self.arc_clear(pose, kb, -self._dir * self.s.maneuver_speed) \
                            >= self.s.clearance_min:
                        self._recovering = True
                        self._recovery_k = kb
                        self._maneuver_done_dist = 0.0
                        self._blocked_since = None
                        break
                else:
                    # boxed in: ask for a new path now and then
                    self._blocked_since = now
                    if not self._replan_pending:
                        self._replan_pending = True
                        return ControlOutput(0.0, 0.0, Mode.FOLLOW, hold="blocked",
                                             replan=True, replan_reason="blocked",
                                             cross_track=xtrack)
            elif not self._replan_pending:
                self._replan_pending = True
                return ControlOutput(0.0, 0.0, Mode.FOLLOW, hold="blocked", replan=True,
                                     replan_reason="blocked", cross_track=xtrack)
        return out

    def replan_failed(self) -> None:
        """The executive could not extract a new path: allow another request."""
        self._replan_pending = False
