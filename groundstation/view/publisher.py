"""The mission's one hook into the live view: :class:`ViewPublisher`.

The mission (its control loop, its camera thread, its progress lines) calls
``publish(channel, message)``; the call never blocks and never does the view's work: it puts a
reference into a slot (state channels: only the newest message is kept) or onto a bounded
deque (event channels: the oldest are dropped when nobody takes them). The view's own thread
(:class:`~groundstation.view.hub.ViewHub`) takes what was published ~10 times a second, turns
it into Foxglove messages and hands them to the page, the Foxglove server and the log; a slow
page or Foxglove client only loses messages of its own.

Input channels (what the mission publishes; the hub documents what it makes of them):

=====================  ============================================================
``config``             once: ``ViewConfig`` (arena, car size, algorithm, grid spacing)
``mission``            ``MissionSnapshot``: references to the executive's append-only
                       records, its phase and hold, the estimate, a link snapshot
``team``               ``TeamSnapshot``: a team mission (issue 19): one ``MissionSnapshot``
                       per car, the car ids, the team's phase and shared estimate
``camera``             ``(image (h, w, 3) uint8 BGR, TrackResult or None)``
``log``                ``(level, text)``: a progress line
=====================  ============================================================

Stop / Resume: the page's buttons call :meth:`ViewPublisher.stop` / :meth:`resume`, which call
the mission's :class:`MissionControls` (set with :meth:`set_controls`).
"""

from __future__ import annotations

import collections
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

__all__ = ["MissionControls", "MissionSnapshot", "TeamSnapshot", "ViewConfig",
           "ViewPublisher"]

#: channels whose every message counts (the rest keep only the newest)
EVENT_CHANNELS = frozenset({"log"})


class MissionControls(Protocol):
    """What the page's Stop / Resume buttons drive: ``stop()`` holds the car (speed 0
    commands) and pauses the mission; ``resume()`` lets it carry on; ``paused`` says which."""

    @property
    def paused(self) -> bool: ...

    def stop(self) -> None: ...

    def resume(self) -> None: ...


@dataclass(frozen=True)
class ViewConfig:
    """What does not change during a mission: the arena (``groundstation.planning.arena.Arena``,
    without its source), the car's footprint (cm), the algorithm, the discovery grid's
    spacing (cm), the true source when known (demo; ``None`` on a real testbed), the mode
    (``"live"`` or ``"replay"``)."""

    arena: Any
    car_length: float = 7.0
    car_width: float = 3.8
    algorithm: str = ""
    h: float = 1.0
    source: tuple[float, float] | None = None
    mode: str = "live"


@dataclass(frozen=True)
class MissionSnapshot:
    """One look at the mission, made by the control loop after a command went out.

    ``path``, ``samples``, ``planned``, ``targets``, ``stops`` are the executive's own
    append-only lists (``MissionRecord``), passed by reference: the hub reads the entries
    added since its last look. ``estimate`` is the strategy's latest immutable ``Estimate``;
    ``link`` a ``LinkSnapshot``; times are on the ground station's clock (s)."""

    t: float
    t0: float | None
    phase: str
    hold: str
    paused: bool
    error: str | None
    path: list[Any]
    samples: list[Any]
    planned: list[Any]
    targets: list[Any]
    stops: list[Any]
    estimate: Any
    link: Any
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class TeamSnapshot:
    """One look at a team mission: ``cars[k]`` is car ``ids[k]``'s
    :class:`MissionSnapshot` (its own records, phase, hold, link; its ``estimate`` is not
    used), ``estimate`` the team's shared one (drawn once), ``phase`` the team's
    (``done`` when the shared posterior was settled), ``t`` on the ground station's clock
    (s)."""

    t: float
    phase: str
    cars: tuple[MissionSnapshot, ...]
    ids: tuple[int, ...]
    estimate: Any = None
    paused: bool = False
    error: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)


class ViewPublisher:
    """Non-blocking ``publish(channel, message)``; see the module docstring."""

    def __init__(self, max_events: int = 2000) -> None:
        self._slots: dict[str, Any] = {}
        self._events: collections.deque[tuple[str, Any]] = collections.deque(maxlen=max_events)
        self._controls: MissionControls | None = None
        self.published = 0
        #: called (from the hub's thread) when the page's buttons are pressed, for logging
        self.on_control: Callable[[str], None] | None = None

    def publish(self, channel: str, message: Any) -> None:
        """Hand ``message`` to the view (a dict assignment or a deque append: O(1), no lock,
        no I/O, never blocks)."""
        if channel in EVENT_CHANNELS:
            self._events.append((channel, message))
        else:
            self._slots[channel] = message
        self.published += 1

    def take(self) -> tuple[dict[str, Any], list[tuple[str, Any]]]:
        """For the hub: the newest message of each state channel published since the last
        call, and the events in order."""
        slots: dict[str, Any] = {}
        for k in list(self._slots):
            v = self._slots.pop(k, None)
            if v is not None:
                slots[k] = v
        events: list[tuple[str, Any]] = []
        while True:
            try:
                events.append(self._events.popleft())
            except IndexError:
                break
        return slots, events

    # -- the buttons ------------------------------------------------------------------------

    def set_controls(self, controls: MissionControls | None) -> None:
        self._controls = controls

    @property
    def controllable(self) -> bool:
        return self._controls is not None

    @property
    def paused(self) -> bool:
        return bool(self._controls is not None and self._controls.paused)

    def stop(self) -> bool:
        """The Stop button; False when there is no mission to stop (replay)."""
        if self._controls is None:
            return False
        self._controls.stop()
        if self.on_control is not None:
            self.on_control("stop")
        return True

    def resume(self) -> bool:
        """The Resume button; False when there is no mission (replay)."""
        if self._controls is None:
            return False
        self._controls.resume()
        if self.on_control is not None:
            self.on_control("resume")
        return True
