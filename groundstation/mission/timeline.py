"""Time bookkeeping of the ground station: car clock -> ground clock, and the pose history.

Pure logic; times are passed in.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

from groundstation.geometry import Pose

__all__ = ["CarClock", "PoseHistory"]


@dataclass
class CarClock:
    """Maps the car's clock (ms since boot) to the ground station's clock (s).

    The offset is the smallest ``t_rx - t_car`` seen since the car's (re)boot: the frame that
    crossed the link fastest. A new boot (``reset``) or the car's clock going backwards by more
    than a second starts over.
    """

    offset: float | None = None
    last_car_ms: int | None = None

    def reset(self) -> None:
        self.offset = None
        self.last_car_ms = None

    def observe(self, car_ms: int, t_rx: float) -> None:
        if self.last_car_ms is not None and car_ms < self.last_car_ms - 1000:
            self.reset()
        self.last_car_ms = car_ms
        off = t_rx - car_ms / 1000.0
        if self.offset is None or off < self.offset:
            self.offset = off

    def to_ground(self, car_ms: float) -> float | None:
        return None if self.offset is None else car_ms / 1000.0 + self.offset


class PoseHistory:
    """The last ``keep_s`` seconds of poses, interpolated at a given time."""

    def __init__(self, keep_s: float = 5.0) -> None:
        self.keep_s = keep_s
        self._t: list[float] = []
        self._p: list[Pose] = []

    def add(self, pose: Pose) -> None:
        if self._t and pose.t <= self._t[-1]:
            return
        self._t.append(pose.t)
        self._p.append(pose)
        cut = bisect.bisect_left(self._t, pose.t - self.keep_s)
        if cut > 64:
            del self._t[:cut]
            del self._p[:cut]

    @property
    def latest(self) -> Pose | None:
        return self._p[-1] if self._p else None

    def at(self, t: float, max_gap: float = 0.3) -> Pose | None:
        """Pose at ``t`` interpolated between the poses around it, or None when no pose lies
        within ``max_gap`` on either side (the tag was not seen then)."""
        ts = self._t
        if not ts:
            return None
        i = bisect.bisect_left(ts, t)
        if i == 0:
            return self._p[0] if ts[0] - t <= max_gap else None
        if i == len(ts):
            return self._p[-1] if t - ts[-1] <= max_gap else None
        a, b = self._p[i - 1], self._p[i]
        if b.t - a.t > 2 * max_gap:
            return None
        f = (t - a.t) / (b.t - a.t)
        dth = (b.theta - a.theta + math.pi) % (2 * math.pi) - math.pi
        return Pose(x=a.x + f * (b.x - a.x), y=a.y + f * (b.y - a.y), theta=a.theta + f * dth, t=t)
