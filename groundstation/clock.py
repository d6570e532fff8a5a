"""Injectable clocks: the ground station never reads the time itself, it asks a :class:`Clock`.

Two implementations:

- :class:`RealClock`: ``time.monotonic`` for intervals, and a wall-clock epoch fixed once at
  construction so that wall time (used for log timestamps) advances exactly with monotonic time
  (no jumps when NTP steps the system clock).
- :class:`VirtualClock`: time advances only when told to (``advance``, ``jump_to``), in the
  spirit of trio's ``MockClock``; optionally it also runs at ``rate`` times real time. In a
  lockstep simulation the executive advances it by one control period per step, so that a
  10-minute mission is tested in seconds and every run is identical.

Timing logic (heartbeats, link timeouts, pose staleness, log flushing) takes the clock as a
parameter and compares ``clock.monotonic()`` against deadlines; it never sleeps.
"""

from __future__ import annotations

import threading
import time
from typing import Protocol, runtime_checkable

__all__ = ["VIRTUAL_EPOCH_NS", "Clock", "RealClock", "VirtualClock"]

#: Wall time of a :class:`VirtualClock` at monotonic 0 unless told otherwise: 2026-01-01 UTC.
VIRTUAL_EPOCH_NS = 1_767_225_600 * 1_000_000_000


@runtime_checkable
class Clock(Protocol):
    """What the ground station needs to know about time."""

    def monotonic(self) -> float:
        """Seconds on a monotonic time line (the origin is arbitrary)."""
        ...

    def wall_ns(self) -> int:
        """Nanoseconds since the Unix epoch, advancing exactly with :meth:`monotonic`."""
        ...


class RealClock:
    """The machine's monotonic clock; wall time = epoch at construction + monotonic delta."""

    def __init__(self) -> None:
        self._mono0_ns = time.monotonic_ns()
        self._wall0_ns = time.time_ns()

    def monotonic(self) -> float:
        return time.monotonic()

    def wall_ns(self) -> int:
        return self._wall0_ns + (time.monotonic_ns() - self._mono0_ns)

    def __repr__(self) -> str:
        return f"RealClock(monotonic={self.monotonic():.6f})"


class VirtualClock:
    """A clock that stands still until advanced (thread-safe).

    ``rate`` > 0 makes it also run at ``rate`` x real time between explicit advances (like
    ``trio.testing.MockClock.rate``); the default 0 means time moves only through
    :meth:`advance` and :meth:`jump_to`.
    """

    def __init__(self, start: float = 0.0, *, rate: float = 0.0,
                 epoch_ns: int = VIRTUAL_EPOCH_NS) -> None:
        if rate < 0:
            raise ValueError(f"rate must be >= 0, got {rate}")
        self._lock = threading.Lock()
        self._base = float(start)
        self._rate = float(rate)
        self._real0 = time.perf_counter()
        self._epoch_ns = int(epoch_ns)

    def _now_locked(self) -> float:
        if self._rate == 0.0:
            return self._base
        return self._base + self._rate * (time.perf_counter() - self._real0)

    def monotonic(self) -> float:
        with self._lock:
            return self._now_locked()

    def wall_ns(self) -> int:
        return self._epoch_ns + round(self.monotonic() * 1e9)

    @property
    def rate(self) -> float:
        return self._rate

    @rate.setter
    def rate(self, value: float) -> None:
        if value < 0:
            raise ValueError(f"rate must be >= 0, got {value}")
        with self._lock:
            self._base = self._now_locked()
            self._real0 = time.perf_counter()
            self._rate = float(value)

    def advance(self, dt: float) -> float:
        """Move time forward by ``dt`` >= 0 seconds; returns the new time."""
        if dt < 0:
            raise ValueError(f"cannot advance by a negative time {dt}")
        with self._lock:
            self._base = self._now_locked() + dt
            self._real0 = time.perf_counter()
            return self._base

    def jump_to(self, t: float) -> float:
        """Set the time to ``t``, which must not be in the past; returns it."""
        with self._lock:
            now = self._now_locked()
            if t < now:
                raise ValueError(f"cannot go back in time from {now} to {t}")
            self._base = float(t)
            self._real0 = time.perf_counter()
            return self._base

    def __repr__(self) -> str:
        return f"VirtualClock(monotonic={self.monotonic():.6f}, rate={self._rate})"
