"""The no-stall rule's guard against stops that add nothing (``docs/discovery.md``, "No stall").

A :class:`RepeatGuard` sees every stop and every decision of one mission (the mission's
``Brain`` and the scorecard's harness hold one each): a decision whose next stop would lie
within ``REPEAT_RADIUS_CM`` (plus ``MARGIN_CM``) of two stops already measured goes back to the strategy
(``Strategy.reject_target(point, why, repeat=True)``) until it offers one that does not, at
most ``max_rejects`` times; then the mission ends, saying why. A decision whose reason
contains ``REPEAT_TAG`` repeats on purpose and passes. :func:`landed_repeat` is the same
check on where a stop really was measured (the mission's executive asks it at every stop).
Pure: no I/O, no clock.
"""

from __future__ import annotations

from collections.abc import Sequence

from groundstation.planning.discovery.api import (
    REPEAT_RADIUS_CM,
    REPEAT_TAG,
    Decision,
    Primitive,
    Strategy,
)
from groundstation.planning.discovery.common import integrate_primitive

__all__ = ["RepeatGuard", "landed_repeat", "next_stop", "reject"]


def landed_repeat(stops: Sequence[tuple[float, float]], x: float, y: float, reason: str,
                  radius: float = REPEAT_RADIUS_CM) -> str | None:
    """The reason to log for a stop measured at (``x``, ``y``) cm that is the third (or later)
    within ``radius`` cm of ``stops`` (x, y cm each, the earlier stops) although its decision's
    ``reason`` did not ask for it (no ``REPEAT_TAG``): the decision's point passed the check,
    but the car stopped up to the arrival tolerance away from it, and a stop's position is a
    noisy mean. None when the stop is not such a repeat or its reason says so already.
    Counted as ``earlier_nearby`` counts (strictly within ``radius``)."""
    if REPEAT_TAG in reason:
        return None
    r2 = radius * radius
    n = sum(1 for sx, sy in stops if (sx - x) ** 2 + (sy - y) ** 2 < r2)
    if n < 2:
        return None
    return (f"{REPEAT_TAG}: the stop landed at ({x:.1f}, {y:.1f}) cm, within {radius:g} cm of "
            f"{n} earlier stops, away from the point its decision checked ({reason})")


def reject(strategy: Strategy, point: tuple[float, float], why: str,
           repeat: bool = False) -> Decision:
    """``strategy``'s next-best decision after ``point`` was rejected; a strategy without
    ``reject_target`` ends the mission with that reason."""
    fn = getattr(strategy, "reject_target", None)
    if fn is None:
        return Decision(done=True, reason=f"{why}; the strategy has no other choice")
    d: Decision = fn(point, why, repeat)
    return d


def next_stop(d: Decision, pose: tuple[float, float, float] | None
              ) -> tuple[float, float] | None:
    """Where ``d`` will measure next (x, y cm): its target, or the end of its maneuver from
    ``pose`` (x, y cm, theta rad); None when it is ``done`` or a maneuver has no pose."""
    if d.target is not None:
        return (float(d.target[0]), float(d.target[1]))
    if d.maneuver is None or pose is None:
        return None
    p = pose
    for prim in d.maneuver:
        p = integrate_primitive(p, Primitive(prim.curvature, prim.direction, prim.distance))
    return (p[0], p[1])


class RepeatGuard:
    """See the module docstring. ``stops``: the stops measured so far (x, y cm);
    ``rejected``: the refusals since the last :meth:`take_rejected`, (point, why) each."""

    #: the check's margin over ``REPEAT_RADIUS_CM`` (cm). A maneuver's end is dead-reckoned
    #: and a stop's position is a noisy mean, so a predicted 2.1 cm can be a measured 1.9;
    #: but 1 cm stopped Algorithm 2's paper geometry (an 8 cm step, then a 6 cm reverse probe
    #: that ends 2.5 cm from the last z_{k,1} and z_{k,3}) after 7 stops, 42 cm off
    #: (paper-like, harness, seed 0), so the check is exact
    MARGIN_CM = 0.0

    def __init__(self, strategy: Strategy, max_rejects: int = 5,
                 radius: float = REPEAT_RADIUS_CM + MARGIN_CM) -> None:
        self.strategy = strategy
        self.max_rejects = max_rejects
        self.radius = radius
        self.stops: list[tuple[float, float]] = []
        self.rejected: list[tuple[tuple[float, float], str]] = []

    def add_stop(self, x: float, y: float) -> None:
        """A stop was measured at (x, y) cm."""
        self.stops.append((float(x), float(y)))

    def take_rejected(self) -> tuple[tuple[tuple[float, float], str], ...]:
        """The refusals since the last call (and forget them)."""
        out, self.rejected = tuple(self.rejected), []
        return out

    def nearby(self, pt: tuple[float, float]) -> int:
        """How many stops lie within ``radius`` cm of ``pt``."""
        r2 = self.radius * self.radius
        return sum(1 for sx, sy in self.stops if (sx - pt[0]) ** 2 + (sy - pt[1]) ** 2 < r2)

    def check(self, d: Decision, pose: tuple[float, float, float] | None) -> Decision:
        """``d``, or the strategy's first alternative whose next stop is not the third (or
        later) within ``radius`` cm of one point, or ``done`` with the reason."""
        for tries in range(self.max_rejects + 1):
            pt = next_stop(d, pose)
            if pt is None or REPEAT_TAG in d.reason:
                return d
            n = self.nearby(pt)
            if n < 2:
                return d
            why = (f"a stop at ({pt[0]:.1f}, {pt[1]:.1f}) cm would be number {n + 1} within "
                   f"{self.radius:g} cm of one point")
            if tries == self.max_rejects:
                return Decision(done=True, reason=f"no stall: {why}, and so was every "
                                f"alternative the strategy offered")
            self.rejected.append((pt, why))
            d = reject(self.strategy, pt, why, repeat=True)
        return d
